"""Pure domain and ML code of the RaC console: no web, database or UI imports."""
