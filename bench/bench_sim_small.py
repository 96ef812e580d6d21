"""Acceptance experiment of the policy: ``sim-small`` on scripted demos vs an untrained policy.

End to end through the real pipeline:

1. record ``--demos`` scripted-expert demos of ``bimanual-assembly`` into round 0 of a fresh
   experiment (SQLite + frame store in a work folder) with ``run_collection``;
2. close the round (which queues its training job) and train ``sim-small`` on the round's
   dataset snapshot (``SnapshotWindows``) with one ``TrainingWorker.run_once``;
3. evaluate the trained checkpoint and an untrained network of the same configuration (random
   weights, the same normalisation statistics) with ``run_trials`` over the same seeds.

Prints demos collected and their wall time, training steps / final loss / wall time, mean
progress (sub-tasks done, 0..3) with its 95% interval and the success rate (95% Wilson) of both
policies, and the evaluation wall time.

Defaults (the configuration of the reported run): demos with the expert's noise setting 1
(grasp points, heights, speeds and hover points vary per episode), actions relative to the tool
pose with the wrist yaw as (cos 2 yaw, sin 2 yaw) (``action_frame="relative_topdown"``), the last
gripper command hidden from the network, chunk 30 of which the first 15 run before the next is
inferred, AdamW lr 1e-3 with 200 warm-up steps and a cosine decay, batch 64, 12000 steps;
evaluation episodes of at most 40 s (a demo takes about 25 s), the sampler's initial noise as
trained (``--noise-scale`` scales it), trained and untrained in two processes. ``--eval-checkpoint ID`` evaluates a checkpoint of ``--workdir``
again without collecting or training. The reported
run took about 25 minutes of training on one core.

Usage (CPU, one torch thread):
    python bench/bench_sim_small.py --demos 50 --trials 50
    python bench/bench_sim_small.py --workdir W --demos 10 --trials 5 --episode-s 30   # reuse W's demos
    python bench/bench_sim_small.py --workdir W --eval-checkpoint 1 --eval-seed 20000   # evaluate again
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import logging
import multiprocessing as mp
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np
import torch

from rac_core.evaluation import summarize
from rac_core.operators import OperatorConfig
from rac_core.policy.inference import FlowPolicy
from rac_core.policy.model import FlowMMDiT
from rac_core.policy.trainer import load_checkpoint
from rac_core.sim.env import STATE_NAMES
from rac_core.policy.normalize import Normalizer
from rac_core.vocabulary import Protocol
from server.training.evaluate import TrialResult, run_trials
from server.station.collect import CollectPlan, run_collection
from server.training.worker import TrainingWorker, WorkerConfig
from storage import migrate
from storage.db import Database
from storage.framestore import FrameStore
from storage.models import Checkpoint, Experiment
from storage.repositories import budget, experiments, job_queue, tasks


def collect(db: Database, store: FrameStore, args, training: dict) -> tuple[int, int, float, int]:
    """A fresh experiment with ``args.demos`` recorded demos in round 0; returns ids, wall time, frames."""
    with db.session() as s:
        task = tasks.create_task(s, name=f"bimanual-assembly-{time.time_ns()}",
                                 subtasks=["insert_block", "seat_cap", "place_on_platform"])
        exp = experiments.create_experiment(s, name=f"bench-sim-small-{time.time_ns()}", task_id=task.id,
                                            protocol=Protocol.RAC, round_budget=10**9, num_rounds=1,
                                            config={"training": training})
        rnd = budget.open_round(s, exp.id)
        exp_id, round_id = exp.id, rnd.id
    started = time.perf_counter()
    report = run_collection(db, store, CollectPlan(experiment_id=exp_id, round_index=0, episodes=args.demos,
                                                   seed=args.demo_seed, max_episode_s=args.demo_episode_s,
                                                   operator=OperatorConfig(noise=args.demo_noise)))
    wall = time.perf_counter() - started
    frames = sum(r.summary.length for r in report.episodes)
    progress = [r.summary.progress for r in report.episodes]
    print(f"demos: {len(report.episodes)} collected in {wall:.1f} s ({wall / max(1, len(report.episodes)):.2f} s each), "
          f"{frames} frames, demo progress mean {np.mean(progress):.2f}, "
          f"demo successes {sum(p == 3 for p in progress)}/{len(progress)}", flush=True)
    return exp_id, round_id, wall, frames


def describe(name: str, results: list[TrialResult], wall: float) -> dict:
    s = summarize([r.success for r in results], [r.progress for r in results],
                  [r.recoveries for r in results], [r.length for r in results])
    hist = np.bincount([r.progress for r in results], minlength=4).tolist()
    print(f"{name}: mean progress {s.progress.estimate:.3f} (95% CI {s.progress.low:.3f}..{s.progress.high:.3f}), "
          f"success {s.success.estimate:.3f} (95% Wilson {s.success.low:.3f}..{s.success.high:.3f}), "
          f"progress histogram 0/1/2/3 = {hist}, mean length {s.length_mean:.0f} frames, "
          f"recoveries/trial {s.recoveries_mean:.2f}; {len(results)} trials in {wall:.1f} s", flush=True)
    return s.as_dict()


def _evaluate(job: tuple) -> tuple[list[TrialResult], float]:
    """Roll out the trained checkpoint, or an untrained network of its configuration (random
    weights from seed 0, the checkpoint's normalisation statistics)."""
    name, path, trials, seed, episode_s, threads, request_at, noise_scale = job
    torch.set_num_threads(threads)
    if name == "trained":
        policy = FlowPolicy(path, seed=0, noise_scale=noise_scale)
    else:
        payload = load_checkpoint(path)
        config = FlowPolicy(path).config
        torch.manual_seed(0)
        policy = FlowPolicy.from_model(FlowMMDiT(config), Normalizer.from_dict(payload["normalizer"]), seed=0,
                                       noise_scale=noise_scale)
    t0 = time.perf_counter()
    results = run_trials(policy, trials=trials, seed=seed, max_episode_s=episode_s, request_at=request_at)
    return results, time.perf_counter() - t0


def train(db: Database, store: FrameStore, work: Path, args, training: dict) -> Path:
    """Record the demos (or reuse the work folder's), train on the round, return the checkpoint path."""
    meta_file = work / "demos.json"
    if not meta_file.exists():
        exp_id, round_id, _, _ = collect(db, store, args, training)
        with db.session() as s:
            budget.close_round(s, round_id)  # queues the round's training job
        meta_file.write_text(json.dumps({"experiment_id": exp_id, "round_id": round_id}))
    else:
        meta = json.loads(meta_file.read_text())
        exp_id, round_id = meta["experiment_id"], meta["round_id"]
        with db.session() as s:  # train the same round again with this run's settings
            job_queue.requeue_stale(s, stale_after=dt.timedelta(0))  # a job left running by an interrupted run
            exp = s.get(Experiment, exp_id)
            exp.config = {**(exp.config or {}), "training": training}
            job_queue.enqueue(s, exp_id, round_id=round_id, config=training)
        print(f"demos: reusing round {round_id} of {work}", flush=True)
    if args.collect_only:
        raise SystemExit(0)

    started = time.perf_counter()
    worker = TrainingWorker(db, store, work / "artifacts", WorkerConfig(heartbeat_s=5.0, device="cpu"))
    outcome = worker.run_once()
    if outcome is None or outcome.status != "succeeded":
        raise SystemExit(f"training failed: {outcome}")
    with db.session() as s:
        path = work / "artifacts" / s.get(Checkpoint, outcome.checkpoint_id).path
    wall = time.perf_counter() - started
    payload = load_checkpoint(path)
    print(f"training: {outcome.steps} steps, batch {args.batch_size}, lr {args.lr}, final loss {outcome.loss:.4f}, "
          f"{payload['dataset_size']} windows, wall {wall:.1f} s", flush=True)
    return path


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--demos", type=int, default=50)
    ap.add_argument("--demo-seed", type=int, default=0)
    ap.add_argument("--demo-episode-s", type=float, default=60.0)
    ap.add_argument("--demo-noise", type=float, default=1.0,
                    help="the scripted expert's noise setting for the demos (0: deterministic given the seed)")
    ap.add_argument("--trials", type=int, default=50)
    ap.add_argument("--eval-seed", type=int, default=10_000, help="trial i uses seed eval-seed + i (unseen by demos)")
    ap.add_argument("--episode-s", type=float, default=40.0, help="evaluation episode time limit (s)")
    ap.add_argument("--steps", type=int, default=12000)
    ap.add_argument("--batch-size", type=int, default=64)
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--lr-schedule", default="cosine", choices=["constant", "cosine"])
    ap.add_argument("--warmup-steps", type=int, default=200)
    ap.add_argument("--chunk", type=int, default=30, help="action chunk H (0: the preset's 60)")
    ap.add_argument("--action-frame", default="relative_topdown", choices=["absolute", "relative", "relative_topdown"])
    ap.add_argument("--drop-gripper-cmd", type=int, default=1,
                    help="1: hide the last gripper command (state features 15, 31) from the network")
    ap.add_argument("--request-at", type=int, default=0,
                    help="actions run from each chunk before the next is inferred (0: the runner's H // 2)")
    ap.add_argument("--noise-scale", type=float, default=1.0,
                    help="scale of the sampler's initial noise in the evaluation (1: as trained)")
    ap.add_argument("--eval-checkpoint", type=int, default=None,
                    help="skip collection and training: evaluate this checkpoint id of --workdir's DB")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--workdir", default=None, help="keep DB, frames and checkpoints here (reuses its demos)")
    ap.add_argument("--skip-untrained", action="store_true")
    ap.add_argument("--parallel-eval", type=int, default=1, help="1: trained and untrained in two processes")
    ap.add_argument("--collect-only", action="store_true", help="stop after recording the demos")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    logging.basicConfig(level=logging.WARNING)

    overrides: dict = {"action_frame": args.action_frame}
    if args.chunk:
        overrides["chunk"] = args.chunk
    if args.drop_gripper_cmd:
        overrides["state_dropped"] = [STATE_NAMES.index(f"{arm}.gripper_cmd") for arm in ("left", "right")]
    training = {"policy": "sim-small", "policy_overrides": overrides, "steps": args.steps,
                "batch_size": args.batch_size, "lr": args.lr, "lr_schedule": args.lr_schedule,
                "warmup_steps": args.warmup_steps, "log_every": 100, "checkpoint_every": 1000,
                "device": "cpu"}
    print(f"config: {json.dumps(training)}", flush=True)

    work = Path(args.workdir) if args.workdir else Path(tempfile.mkdtemp(prefix="bench-sim-small-"))
    work.mkdir(parents=True, exist_ok=True)
    url = f"sqlite:///{work / 'rac.db'}"
    migrate.upgrade(url)
    db = Database(url)
    store = FrameStore(work / "frames")
    if args.eval_checkpoint is not None:
        with db.session() as s:
            ckpt = s.get(Checkpoint, args.eval_checkpoint)
            if ckpt is None:
                raise SystemExit(f"no checkpoint {args.eval_checkpoint} in {work / 'rac.db'}")
            path = work / "artifacts" / ckpt.path
        payload = load_checkpoint(path)
        print(f"evaluating checkpoint {args.eval_checkpoint} ({payload['step']} steps, final loss {payload['loss']:.4f})",
              flush=True)
    else:
        path = train(db, store, work, args, training)

    names = ["trained"] + ([] if args.skip_untrained else ["untrained"])
    jobs = [(name, str(path), args.trials, args.eval_seed, args.episode_s, args.threads, args.request_at or None,
             args.noise_scale) for name in names]
    t0 = time.perf_counter()
    if args.parallel_eval and len(jobs) > 1:  # one process per policy, the same seeds
        with ProcessPoolExecutor(max_workers=len(jobs), mp_context=mp.get_context("spawn")) as pool:
            outputs = list(pool.map(_evaluate, jobs))
    else:
        outputs = [_evaluate(job) for job in jobs]
    eval_wall = time.perf_counter() - t0
    results = {}
    for name, (trials, wall) in zip(names, outputs):
        results[name] = describe(name, trials, wall)
        print(f"{name} per trial (progress, frames, failure):",
              [(r.progress, r.length, r.failure_reason) for r in trials], flush=True)
    print(f"eval wall time: {eval_wall:.1f} s for {len(names)} x {args.trials} trials of at most {args.episode_s:g} s "
          f"({'in parallel processes' if args.parallel_eval and len(jobs) > 1 else 'one after the other'})",
          flush=True)
    (work / f"results-{int(time.time())}.json").write_text(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
