"""The learning loop end to end: round-0 demos, then RaC rounds, every checkpoint evaluated.

Runs ``server.learning_loop.LearningLoop`` in a fresh work folder (SQLite, frame store,
checkpoints): ``--demos`` scripted demonstrations with the expert's per-episode variation, the
worker trains the ``--policy`` preset on them (pi_0), then ``--rounds`` RaC rounds in which the
scripted operator intervenes on the previous checkpoint's roll-outs until the round's
``--budget`` frames are charged (an intervened episode charges its whole length, only its human
frames enter the dataset), each followed by training from scratch on D_0..k. Every checkpoint
is evaluated on the same ``--trials`` unseen seeds (``--eval-seed`` on; demos use seeds 0..,
round k seeds 1000 k ..) in lock-step batches over the cores.

Prints each stage as it ends and a table of the checkpoints; with ``--json`` the last line is one
JSON object: ``checkpoints`` (per checkpoint in round order: round, human_frames, success,
progress, subtask_success, milestones, trials and more), ``eval_realtime_factor`` (simulated
seconds per wall second over all evaluations) and ``train_samples_per_s`` (mean over trainings).

The default budget, 12000 frames a round, is about 15% of the demos' 78000 frames: roughly ten
intervened episodes of 15-25 s each.

Usage:
    python bench/bench_learning.py --json
    python bench/bench_learning.py --demos 10 --rounds 1 --steps 500 --trials 10   # a quick look
    python bench/bench_learning.py --rounds 1 --policy-overrides '{"action_frame": "absolute"}'  # a variant of the preset
"""

from __future__ import annotations

import argparse
import json
import logging
import tempfile
import time
from pathlib import Path

import torch
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

from server.learning_loop import LearningLoop, LoopPlan
from storage import migrate
from storage.db import Database
from storage.framestore import FrameStore


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--workdir", default=None, help="a fresh folder for DB, frames and checkpoints (default: temp)")
    ap.add_argument("--demos", type=int, default=50)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--budget", type=int, default=12_000, help="frames charged per RaC round")
    ap.add_argument("--trials", type=int, default=50)
    ap.add_argument("--eval-seed", type=int, default=10_000)
    ap.add_argument("--episode-s", type=float, default=40.0, help="evaluation time limit (s)")
    ap.add_argument("--policy", default="sim-cpu")
    ap.add_argument("--steps", type=int, default=10_000)
    ap.add_argument("--batch-size", type=int, default=256)
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--policy-overrides", type=json.loads, default=None, metavar="JSON",
                    help='PolicyConfig fields changed from the preset, e.g. \'{"action_frame": "absolute"}\'')
    ap.add_argument("--workers", type=int, default=None, help="evaluation processes (default: cores)")
    ap.add_argument("--json", action="store_true", help="print the results as one JSON object, last line")
    args = ap.parse_args()
    torch.set_num_threads(1)
    logging.basicConfig(level=logging.WARNING)

    training = {"policy": args.policy, "steps": args.steps, "batch_size": args.batch_size, "lr": args.lr,
                "lr_schedule": "cosine", "warmup_steps": min(300, args.steps // 10), "log_every": 100,
                "checkpoint_every": max(1000, args.steps), "device": "cpu", "seed": 0}
    if args.policy_overrides:
        training["policy_overrides"] = args.policy_overrides
    plan = LoopPlan(demos=args.demos, rounds=args.rounds, round_budget=args.budget, trials=args.trials,
                    eval_seed=args.eval_seed, eval_episode_s=args.episode_s, training=training,
                    workers=args.workers)
    work = Path(args.workdir) if args.workdir else Path(tempfile.mkdtemp(prefix="bench-learning-"))
    work.mkdir(parents=True, exist_ok=True)
    url = f"sqlite:///{work / 'rac.db'}"
    migrate.upgrade(url)
    db = Database(url)
    print(f"work folder {work}; plan {plan}", flush=True)
    started = time.perf_counter()
    columns = (TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TextColumn("{task.fields[note]}"),
               TimeElapsedColumn(), TimeRemainingColumn())
    with Progress(*columns, console=Console(stderr=True), transient=True) as bar:
        current = [None]

        def stage(name: str, total: int) -> None:
            if current[0] is not None:
                bar.remove_task(current[0])
            current[0] = bar.add_task(name, total=total, note="")

        def trained(p) -> None:
            bar.update(current[0], completed=p.step, note=f"loss {p.loss:.4f}, {p.samples_per_s:.0f} samples/s")

        loop = LearningLoop(db, FrameStore(work / "frames"), work / "artifacts", plan, say=bar.console.print,
                            on_stage=stage, on_episode=lambda _e: bar.advance(current[0]), on_train=trained,
                            on_trial=lambda _t: bar.advance(current[0]))
        reports = loop.run(f"bench-learning-{time.time_ns()}")
    wall = time.perf_counter() - started

    print(f"{'round':>5} {'human frames':>12} {'success':>7} {'progress':>8} {'sub-task 1/2/3':>16} "
          f"{'train s':>7} {'samples/s':>9} {'eval s':>6} {'x real time':>11}")
    for r in reports:
        sub = "/".join(f"{v:.2f}" for v in r.subtask_success)
        print(f"{r.round:>5} {r.human_frames:>12} {r.success:>7.2f} {r.progress:>8.2f} {sub:>16} "
              f"{r.train_wall_s:>7.0f} {r.train_samples_per_s:>9.0f} {r.eval_wall_s:>6.0f} "
              f"{r.eval_realtime_factor:>11.1f}")
    for r in reports:
        s = r.summary
        print(f"round {r.round} milestones: " + ", ".join(
            f"{name} {m['rate']:.2f} [{m['low']:.2f}, {m['high']:.2f}]" for name, m in s["milestones"].items()))
    print(f"whole run: {wall / 60:.1f} min", flush=True)
    sim_s = sum(r.eval_realtime_factor * r.eval_wall_s for r in reports)
    out = {
        "checkpoints": [{k: v for k, v in r.as_dict().items() if k != "summary"} for r in reports],
        "eval_realtime_factor": round(sim_s / sum(r.eval_wall_s for r in reports), 2),
        "train_samples_per_s": round(sum(r.train_samples_per_s for r in reports) / len(reports), 1),
        "wall_min": round(wall / 60, 1),
    }
    if args.json:
        print(json.dumps(out))


if __name__ == "__main__":
    main()
