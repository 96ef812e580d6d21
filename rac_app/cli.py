"""The ``rac`` command: the server's sub-commands (``server.cli``) plus ``rac serve``, which starts
the API with the simulated station and the operator console (``rac_app.serve``)."""

from __future__ import annotations

from typing import Annotated

import typer

from server.cli import app
from server.cli.serve import err, load_settings, prepare_database, recover_crashed_episodes


@app.command("serve")
def serve(
    host: Annotated[str | None, typer.Option(help="Address to bind (default RAC_HOST, 127.0.0.1).", show_default=False)] = None,
    port: Annotated[int | None, typer.Option(help="Port to bind (default RAC_PORT, 8000).", show_default=False)] = None,
) -> None:
    """Run the REST API (docs at /docs); migrates the embedded SQLite database first."""
    import uvicorn

    from rac_app.serve import create_app

    settings = load_settings(host=host, port=port)
    prepare_database(settings)
    recover_crashed_episodes(settings)
    err.print(f"RaC API on http://{settings.host}:{settings.port}/api/v1 (docs: /docs), data in {settings.data_dir}")
    uvicorn.run(create_app(settings), host=settings.host, port=settings.port, log_level="info")


__all__ = ["app"]
