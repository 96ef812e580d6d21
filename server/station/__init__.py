"""The station as the service runs it: recorder subscriber, station manager, scripted collection."""
