"""The ``rac`` command line: one typer sub-application per area, each in its own module.

``rac serve`` is added by the composition root (``rac_app.cli``, the ``rac`` entry point).
"""

from __future__ import annotations

import os

# sam2 shows a tqdm bar for every video it tracks (heatmap builds). tqdm reads TQDM_DISABLE once,
# when it is first imported, so the process entry point sets it before anything imports sam2.
os.environ.setdefault("TQDM_DISABLE", "1")

import typer  # noqa: E402

from server.cli import (collect, db, eval as eval_cmd, experiments, export, heatmap, policy, robot, sim, store, study,
                        users, worker)

app = typer.Typer(help="RaC console: collection service, simulator, training and evaluation.", no_args_is_help=True)
app.add_typer(db.app, name="db", help="Database migrations, checks and crash recovery.")
app.add_typer(users.user_app, name="user", help="Manage users (admin).")
app.add_typer(users.token_app, name="token", help="Manage API tokens (admin).")
app.add_typer(sim.app, name="sim", help="Run the MuJoCo simulator headless: scripted expert, renders.")
app.add_typer(heatmap.app, name="heatmap", help="Build and show guidance heatmaps.")
app.add_typer(policy.app, name="policy", help="Serve a policy checkpoint over a websocket.")
app.add_typer(export.export_app, name="export", help="Write datasets in other tools' formats (LeRobot v3.0).")
app.add_typer(export.import_app, name="import", help="Read datasets in other tools' formats (LeRobot v3.0).")
app.add_typer(study.app, name="study", help="Run a simulation study: protocols side by side at equal human frames.")
app.add_typer(robot.app, name="robot", help="Check the real xArm station against its robot config.")
app.add_typer(store.app, name="store", help="The frame store: JPEG and video episodes, compaction to video.")
experiments.register(app)
collect.register(app)
worker.register(app)
eval_cmd.register(app)

__all__ = ["app"]
