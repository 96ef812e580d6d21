"""``python -m server.cli``: the ``rac`` command without ``serve`` (``python -m rac_app`` has it all)."""

from server.cli import app

app()
