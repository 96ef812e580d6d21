"""Data in and out in the formats other tools of the field use (LeRobot datasets)."""
