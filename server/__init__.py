"""FastAPI application, settings, auth, routes, the station and the worker entry points."""
