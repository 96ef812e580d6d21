"""The learning loop end to end: round-0 demos, then rounds per arm, every checkpoint evaluated.

Runs ``server.training.learning_loop.LearningLoop`` in a fresh work folder (SQLite, frame store,
checkpoints): ``--demos`` scripted demonstrations with the expert's per-episode variation, the
worker trains the ``--policy`` preset on them with its recipe (pi_0), then, for each of
``--arms`` (protocols of ``rac study``: ``rac``, ``batched``, ``hg_dagger``, ``rac_rule2_only``,
and the oracle ``dagger`` where it exists), ``--rounds`` rounds on that same round 0 and pi_0:
the scripted operator intervenes on the previous checkpoint's roll-outs until the round's budget
is charged, then the worker trains from scratch on D_0..k (batched records full demos instead,
all K rounds' frames in its one round). Every checkpoint is evaluated on the same ``--trials``
unseen seeds (``--eval-seed`` on; demos use seeds 0.., round k seeds 1000 k ..) in lock-step
batches over the cores.

Rounds are sized as in the paper by default: each round k >= 1 may charge what round 0's demos
charged (``--budget`` sets another figure). Training follows the preset's recipe
(``rac_core.policy.recipes``: for ``sim-cpu`` 64 epochs of batch 256, lr 1e-3 cosine);
``--steps`` fixes the step count instead.

Prints each stage as it ends and a table of the checkpoints; with ``--json`` the last line is one
JSON object: ``checkpoints`` (per checkpoint: arm, round, human_frames, success, progress,
subtask_success, milestones, trials, and for rounds >= 1 interventions and
interventions_completed), ``eval_realtime_factor`` (simulated seconds per wall second over all
evaluations) and ``train_samples_per_s`` (mean over trainings).

Usage:
    python bench/bench_learning.py --arms rac,batched,dagger --trials 100 --json
    python bench/bench_learning.py --demos 10 --rounds 1 --steps 500 --trials 10   # a quick look
    python bench/bench_learning.py --rounds 1 --policy-overrides '{"chunk": 32}'  # a variant of the preset
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import tempfile
import time
from pathlib import Path

import torch
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

from rac_core.vocabulary import Protocol
from server.training.learning_loop import LearningLoop, LoopPlan
from server.study.config import ARMS
from storage import migrate
from storage.db import Database
from storage.framestore import FrameStore
from storage.repositories.snapshots import ROUND0_FROM


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--workdir", default=None, help="a fresh folder for DB, frames and checkpoints (default: temp)")
    ap.add_argument("--demos", type=int, default=LoopPlan.demos)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--arms", default="rac", help=f"comma-separated, among {', '.join(ARMS)}")
    ap.add_argument("--budget", type=int, default=None,
                    help="frames charged per round k >= 1 (default: what round 0's demos charged)")
    ap.add_argument("--trials", type=int, default=50)
    ap.add_argument("--eval-seed", type=int, default=10_000)
    ap.add_argument("--episode-s", type=float, default=40.0, help="evaluation time limit (s)")
    ap.add_argument("--policy", default="sim-cpu")
    ap.add_argument("--steps", type=int, default=None, help="optimizer steps (default: the recipe's epochs)")
    ap.add_argument("--batch-size", type=int, default=None, help="default: the recipe's")
    ap.add_argument("--lr", type=float, default=None, help="default: the recipe's")
    ap.add_argument("--policy-overrides", type=json.loads, default=None, metavar="JSON",
                    help='PolicyConfig fields changed from the preset, e.g. \'{"action_frame": "absolute"}\'')
    ap.add_argument("--workers", type=int, default=None, help="evaluation processes (default: cores)")
    ap.add_argument("--json", action="store_true", help="print the results as one JSON object, last line")
    args = ap.parse_args()
    torch.set_num_threads(1)
    logging.basicConfig(level=logging.WARNING)

    arms = [a for a in args.arms.split(",") if a]
    unknown = [a for a in arms if a not in ARMS]
    if unknown or not arms:
        ap.error(f"--arms: unknown arm {', '.join(unknown) or '(none)'}; known: {', '.join(ARMS)}")
    training = {"policy": args.policy, "device": "cpu", "seed": 0,
                **{k: v for k, v in (("steps", args.steps), ("batch_size", args.batch_size), ("lr", args.lr))
                   if v is not None}}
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

        def loop(arm_plan: LoopPlan) -> LearningLoop:
            return LearningLoop(db, FrameStore(work / "frames"), work / "artifacts", arm_plan, say=bar.console.print,
                                on_stage=stage, on_episode=lambda _e: bar.advance(current[0]), on_train=trained,
                                on_trial=lambda _t: bar.advance(current[0]))

        name = f"bench-learning-{time.time_ns()}"
        first = loop(plan)
        first.create_experiment(f"{name}/round-0")
        round0 = first.run_round(0, None)
        reports = [("round-0", round0)]
        for arm in arms:
            protocol, rule1 = ARMS[arm]
            arm_loop = loop(dataclasses.replace(plan, rule1=rule1))
            arm_loop.create_experiment(f"{name}/{arm}", protocol=protocol, config={ROUND0_FROM: first.experiment_id})
            previous = arm_loop.share_round0(first.experiment_id, round0.checkpoint_id)
            last = 1 if protocol == Protocol.BATCHED_DEMOS else plan.rounds  # batched: K rounds' frames in one
            for index in range(1, last + 1):
                report = arm_loop.run_round(index, previous)
                reports.append((arm, report))
                previous = report.checkpoint_id
    wall = time.perf_counter() - started

    print(f"{'arm':>14} {'round':>5} {'human frames':>12} {'success':>7} {'progress':>8} {'sub-task 1/2/3':>16} "
          f"{'interventions':>13} {'train s':>7} {'samples/s':>9} {'eval s':>6} {'x real time':>11}")
    for arm, r in reports:
        sub = "/".join(f"{v:.2f}" for v in r.subtask_success)
        done = "-" if r.interventions is None else f"{r.interventions_completed}/{r.interventions}"
        print(f"{arm:>14} {r.round:>5} {r.human_frames:>12} {r.success:>7.2f} {r.progress:>8.2f} {sub:>16} "
              f"{done:>13} {r.train_wall_s:>7.0f} {r.train_samples_per_s:>9.0f} {r.eval_wall_s:>6.0f} "
              f"{r.eval_realtime_factor:>11.1f}")
    for arm, r in reports:
        s = r.summary
        print(f"{arm} round {r.round} milestones: " + ", ".join(
            f"{name} {m['rate']:.2f} [{m['low']:.2f}, {m['high']:.2f}]" for name, m in s["milestones"].items()))
    print(f"whole run: {wall / 60:.1f} min", flush=True)
    reports_only = [r for _, r in reports]
    sim_s = sum(r.eval_realtime_factor * r.eval_wall_s for r in reports_only)
    out = {
        "checkpoints": [{"arm": arm, **{k: v for k, v in r.as_dict().items() if k != "summary"
                                        and not (r.round == 0 and k.startswith("interventions"))}}
                        for arm, r in reports],
        "eval_realtime_factor": round(sim_s / sum(r.eval_wall_s for r in reports_only), 2),
        "train_samples_per_s": round(sum(r.train_samples_per_s for r in reports_only) / len(reports_only), 1),
        "wall_min": round(wall / 60, 1),
    }
    if args.json:
        print(json.dumps(out))


if __name__ == "__main__":
    main()
