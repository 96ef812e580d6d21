"""Alembic migrations of the RaC console schema (script location of ``storage.migrate``)."""
