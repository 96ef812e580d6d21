"""``rac policy serve``: serve a checkpoint over a websocket (msgpack, metadata first, /healthz)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console

app = typer.Typer(no_args_is_help=True)


@app.command("serve")
def serve(
    checkpoint: Annotated[Path, typer.Option("--checkpoint", exists=True, dir_okay=False, help="Checkpoint file (.pt).")],
    host: Annotated[str, typer.Option("--host", help="Address to bind.")] = "127.0.0.1",
    port: Annotated[int, typer.Option("--port", min=1, max=65535, help="Port to bind.")] = 8765,
    device: Annotated[str, typer.Option("--device", help="Torch device: cpu, cuda, cuda:N.")] = "cpu",
    seed: Annotated[int, typer.Option("--seed", help="Seed of the sampling noise.")] = 0,
) -> None:
    """Serve a policy checkpoint so a station elsewhere can use it (client: server.station.remote_policy.RemotePolicy)."""
    from rac_core.errors import RacError
    from rac_core.policy.inference import FlowPolicy
    from server.station.remote_policy import PolicyServer

    console = Console(highlight=False)
    try:
        policy = FlowPolicy(checkpoint, device=device, seed=seed)
    except RacError as exc:
        console.print(f"[red]{exc}[/red]")
        raise typer.Exit(1) from None
    console.print(f"serving {policy.metadata.name} on ws://{host}:{port} (health: http://{host}:{port}/healthz)")
    try:
        PolicyServer(policy, host=host, port=port).serve_forever()
    except KeyboardInterrupt:
        pass
