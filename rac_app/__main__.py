"""``python -m rac_app`` is the same as the ``rac`` command."""

from rac_app.cli import app

app()
