"""The viser operator console, the supervisor dashboard and the WebXR page."""
