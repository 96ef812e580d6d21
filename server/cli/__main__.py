"""``python -m server.cli`` is the same as the ``rac`` command."""

from server.cli import app

app()
