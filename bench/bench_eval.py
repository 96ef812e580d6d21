"""Evaluation speed: lock-step batched trials over the cores vs the one-at-a-time station loop.

Rolls a checkpoint out on the same seeds twice in one run: once trial by trial through
``server.training.evaluate.run_trials`` (one simulator, the station loop on its virtual clock, one policy
call per re-plan of one trial), once with ``rac_core.sim.batch_eval.run_parallel`` (N simulators
in lock-step per worker process, ONE batched policy call per re-plan, one process per core).
Prints simulated seconds of all trials per wall second for both, the speed-up, and whether every
seed gave the same trial both ways (same progress, length, recoveries, milestone).

Without ``--checkpoint`` it evaluates an untrained ``sim-cpu`` network (random weights), whose
trials all run to the time limit: the slowest case.

Usage:
    python bench/bench_eval.py --trials 20 --episode-s 20
    python bench/bench_eval.py --checkpoint W/artifacts/checkpoints/job-000001/last.pt --trials 50
    python bench/bench_eval.py --checkpoint ... --trials 16 --episode-s 10 --batched-only
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from rac_core.policy.config import named_config
from rac_core.policy.inference import FlowPolicy
from rac_core.policy.model import build_model
from rac_core.policy.normalize import compute_stats
from rac_core.policy.trainer import save_checkpoint
from rac_core.sim.batch_eval import CheckpointSource, RolloutSettings, default_workers, run_parallel
from server.training.evaluate import run_trials


def untrained_checkpoint(folder: Path) -> str:
    """A random-weight ``sim-cpu`` checkpoint with the statistics of small actions near the tools."""
    config = named_config("sim-cpu")
    torch.manual_seed(0)
    model = build_model(config)
    rng = np.random.default_rng(0)
    samples = [{"state": rng.normal(size=config.state_dim).astype(np.float32),
                "privileged": rng.normal(size=config.privileged_dim).astype(np.float32),
                "actions": (0.01 * rng.normal(size=(config.chunk, 14))).astype(np.float32)} for _ in range(64)]
    payload = {"format": "rac-flow-policy/1", "policy_config": config.to_dict(),
               "normalizer": compute_stats(samples).to_dict(), "model": model.state_dict(), "optimizer": {},
               "step": 0, "loss": None, "train_config": {}}
    return str(save_checkpoint(folder / "untrained.pt", payload))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", default=None)
    ap.add_argument("--trials", type=int, default=20)
    ap.add_argument("--seed", type=int, default=10_000)
    ap.add_argument("--episode-s", type=float, default=20.0)
    ap.add_argument("--workers", type=int, default=None, help="processes of the batched run (default: cores)")
    ap.add_argument("--batched-only", action="store_true",
                    help="skip the one-at-a-time run (it takes about as long as the trials' simulated time)")
    args = ap.parse_args()
    torch.set_num_threads(1)
    console = Console(stderr=True)
    ckpt = args.checkpoint or untrained_checkpoint(Path(tempfile.mkdtemp(prefix="bench-eval-")))
    seeds = list(range(args.seed, args.seed + args.trials))
    settings = RolloutSettings(max_episode_s=args.episode_s)
    workers = args.workers or default_workers()

    with Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                  console=console, transient=True) as bar:
        alone, alone_wall = None, None
        if not args.batched_only:
            task = bar.add_task("one at a time", total=len(seeds))
            policy = FlowPolicy(ckpt, seed=0, precision="float64")
            t0 = time.perf_counter()
            alone = run_trials(policy, trials=len(seeds), seed=seeds[0], max_episode_s=args.episode_s,
                               on_trial=lambda _r: bar.advance(task))
            alone_wall = time.perf_counter() - t0
        task = bar.add_task(f"batched, {workers} processes", total=len(seeds))
        t0 = time.perf_counter()
        batched = run_parallel(CheckpointSource(ckpt, seed=0), seeds, settings, workers=workers,
                               on_trial=lambda _r: bar.advance(task))
        batched_wall = time.perf_counter() - t0

    sim_s = sum(r.length for r in batched) / 60.0
    batched_rt = sim_s / batched_wall
    print(f"checkpoint: {ckpt if args.checkpoint else 'untrained sim-cpu'}; {len(seeds)} trials of at most "
          f"{args.episode_s:g} s, {sim_s:.0f} simulated s in all")
    if alone is not None:
        print(f"one at a time: {alone_wall:.1f} s wall, {sim_s / alone_wall:.1f}x real time")
    print(f"batched ({workers} processes): {batched_wall:.1f} s wall, {batched_rt:.1f}x real time")
    if alone is not None:
        alone_rt = sim_s / alone_wall
        same = sum(a == b for a, b in zip(alone, batched))
        print(f"speed-up {batched_rt / alone_rt:.2f}x; same trial both ways for {same}/{len(seeds)} seeds")


if __name__ == "__main__":
    main()
