"""The HTTP side of the service: the FastAPI app, auth, routes, schemas, deps, error mapping, the
request body guard, log redaction, ``GET /metrics``, the supervisor overview and the static pages."""
