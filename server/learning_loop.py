"""The learning loop of Algorithm 1, headless on the simulator, through the product's own path.

Round 0: the scripted expert records ``demos`` demonstrations (``rac collect``), the round is
closed, which queues its training job, and the worker trains pi_0 on D_0 (``rac worker``).
Round k >= 1: the station rolls out pi_(k-1) with the scripted RaC operator (it takes over when
failure looms, recovers, corrects the current sub-task; rule 2 ends the episode) until the
round's frame budget is spent, which closes the round and queues its job; the worker trains
pi_k on the aggregate D_0..k. After every training the checkpoint is evaluated on the same
unseen seeds (``rac eval``, lock-step batches over the cores).

**Every round trains from scratch on the aggregate**, as the paper does (Algorithm 1 retrains
pi_k on D_0..k). Fine-tuning pi_(k-1) would be cheaper, but the outside probe of this task
(an MLP trained with DAgger-style relabelling) lost ground in its warm-started second round,
and retraining keeps every checkpoint a function of its dataset snapshot alone, so rounds of
different experiments stay comparable. The cost is one full training per round.

``run_learning_loop`` returns one ``CheckpointReport`` per trained checkpoint.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from sqlalchemy import func, select

from rac_core.errors import Conflict
from rac_core.operators import OperatorConfig
from rac_core.policy.inference import FlowPolicy
from rac_core.policy.trainer import TrainProgress
from rac_core.sim.task import SUBTASKS, TASK_NAME
from rac_core.vocabulary import Protocol, RoundStatus
from server.evaluate import TrialResult, checkpoint_file, evaluate_checkpoint
from server.station.collect import CollectPlan, run_collection
from server.station.recorder import FinishedEpisode
from server.worker import TrainingWorker, WorkerConfig
from storage.db import Database
from storage.framestore import FrameStore
from storage.models import Checkpoint, Episode, Round
from storage.repositories import budget, experiments, tasks

DEMO_ROUND_BUDGET = 10**9  # round 0 is bounded by the number of demos, not by frames


@dataclass(frozen=True)
class LoopPlan:
    """Sizes of one run of the learning loop."""

    demos: int = 50  # round-0 scripted demonstrations
    rounds: int = 2  # RaC rounds after round 0
    round_budget: int = 12_000  # frames charged per RaC round (Algorithm 1: an intervened episode charges its length)
    max_round_episodes: int = 200  # a RaC round also stops after this many episodes
    trials: int = 50  # evaluation trials per checkpoint
    eval_seed: int = 10_000  # trial i uses eval_seed + i (demos use demo_seed.., rounds round_seed * k ..)
    eval_episode_s: float = 40.0  # evaluation time limit (a demo takes about 27 s)
    demo_seed: int = 0
    round_seed: int = 1_000  # episode i of round k uses round_seed * k + i
    demo_noise: float = 1.0  # the expert's per-episode variation in the demos
    collect_episode_s: float = 60.0
    training: dict[str, Any] = field(default_factory=dict)  # the experiment's config.training
    workers: int | None = None  # evaluation processes (default: one per core)


@dataclass(frozen=True)
class CheckpointReport:
    """One trained checkpoint and how it did."""

    round: int
    checkpoint_id: int
    dataset_frames: int  # frames in its training snapshot (D_0..k)
    human_frames: int  # of those collected so far, frames a human (the scripted operator) drove
    intervention_frames: int  # human frames of rounds >= 1 (recoveries and corrections)
    train_wall_s: float
    train_samples_per_s: float
    final_loss: float | None
    success: float
    progress: float
    subtask_success: list[float]  # share of trials that completed sub-task k (in order)
    milestones: dict[str, float]  # milestone name -> share of trials that reached it
    trials: int
    eval_wall_s: float
    eval_realtime_factor: float  # simulated seconds of all trials per wall second
    summary: dict[str, Any]  # the stored evaluation summary (intervals included)

    def as_dict(self) -> dict[str, Any]:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}


def _say(message: str) -> None:
    print(message, flush=True)


class LearningLoop:
    """One experiment's rounds on one database, frame store and artifacts folder."""

    def __init__(self, db: Database, store: FrameStore, artifacts: Path, plan: LoopPlan, *,
                 say: Callable[[str], None] = _say,
                 on_stage: Callable[[str, int], None] | None = None,
                 on_episode: Callable[[FinishedEpisode], None] | None = None,
                 on_train: Callable[[TrainProgress], None] | None = None,
                 on_trial: Callable[[TrialResult], None] | None = None) -> None:
        """``on_stage(name, total)`` is told when a stage starts (``collect``: episodes at most,
        ``train``: steps, ``evaluate``: trials); the other callbacks as its units complete."""
        self.db, self.store, self.artifacts, self.plan = db, store, Path(artifacts), plan
        self.say = say
        self.on_stage = on_stage or (lambda _name, _total: None)
        self.on_episode = on_episode
        self.on_trial = on_trial
        self.worker = TrainingWorker(db, store, self.artifacts, WorkerConfig(heartbeat_s=5.0, device="cpu"),
                                     on_progress=(lambda _job, p: on_train(p)) if on_train else None)
        self.experiment_id: int | None = None

    def create_experiment(self, name: str) -> int:
        with self.db.session() as s:
            task = tasks.create_task(s, name=f"{TASK_NAME}-{name}", subtasks=list(SUBTASKS))
            exp = experiments.create_experiment(s, name=name, task_id=task.id, protocol=Protocol.RAC,
                                                round_budget=self.plan.round_budget, num_rounds=self.plan.rounds,
                                                config={"training": self.plan.training})
            self.experiment_id = exp.id
        return self.experiment_id

    def _collect(self, index: int, policy: FlowPolicy | None) -> None:
        p = self.plan
        with self.db.session() as s:
            rnd = budget.open_round(s, self.experiment_id,
                                    budget=DEMO_ROUND_BUDGET if index == 0 else p.round_budget)
            round_id = rnd.id
        episodes = p.demos if index == 0 else p.max_round_episodes
        seed = p.demo_seed if index == 0 else p.round_seed * index
        operator = OperatorConfig(noise=p.demo_noise if index == 0 else 0.0)
        started = time.perf_counter()
        self.on_stage(f"round {index}: collect", episodes)
        report = run_collection(self.db, self.store, CollectPlan(
            experiment_id=self.experiment_id, round_index=index, episodes=episodes, seed=seed,
            max_episode_s=p.collect_episode_s, operator=operator), policy=policy, on_episode=self.on_episode)
        with self.db.session() as s:
            if budget.get_round(s, round_id).status == RoundStatus.COLLECTING:
                budget.close_round(s, round_id)  # queues the round's training job
        human = sum(e.summary.human_frames for e in report.episodes)
        failed = sum(any(iv.get("completed") is False for iv in ivs) for ivs in report.interventions)
        self.say(f"round {index}: {len(report.episodes)} episodes ({failed} left out: correction timed out), "
                 f"{human} human frames, "
                 f"{report.charged} of {report.budget} budget frames charged, "
                 f"{time.perf_counter() - started:.0f} s ({report.stopped_because})")

    def _train(self, index: int) -> tuple[int, float, float, float | None, int]:
        started = time.perf_counter()
        self.on_stage(f"round {index}: train", int(self.plan.training.get("steps", 0)) or 1)
        outcome = self.worker.run_once()
        if outcome is None or outcome.status != "succeeded":
            raise Conflict(f"training of round {index} did not succeed: {outcome}")
        wall = time.perf_counter() - started
        with self.db.session() as s:
            ckpt = s.get(Checkpoint, outcome.checkpoint_id)
            frames = int(ckpt.metrics.get("snapshot_frames", 0))
            rate = float(ckpt.metrics.get("samples_per_s") or 0.0)
        self.say(f"round {index}: trained checkpoint {outcome.checkpoint_id}, {outcome.steps} steps, "
                 f"loss {outcome.loss:.4f}, {wall:.0f} s, {frames} frames")
        return outcome.checkpoint_id, wall, rate, outcome.loss, frames

    def _human_frames(self, index: int) -> tuple[int, int]:
        with self.db.session() as s:
            rows = s.execute(
                select(Round.index, func.coalesce(func.sum(Episode.human_frames), 0))
                .join(Episode, Episode.round_id == Round.id)
                .where(Round.experiment_id == self.experiment_id, Round.index <= index)
                .group_by(Round.index)
            ).all()
        total = sum(int(n) for _, n in rows)
        return total, sum(int(n) for i, n in rows if i >= 1)

    def _evaluate(self, checkpoint_id: int) -> tuple[dict[str, Any], list[TrialResult], float]:
        p = self.plan
        results: list[TrialResult] = []

        def keep(result: TrialResult) -> None:
            results.append(result)
            if self.on_trial is not None:
                self.on_trial(result)

        started = time.perf_counter()
        self.on_stage("evaluate", p.trials)
        _, _, flat = evaluate_checkpoint(self.db, self.artifacts, checkpoint_id, trials=p.trials, seed=p.eval_seed,
                                         max_episode_s=p.eval_episode_s, on_trial=keep, workers=p.workers)
        return flat, results, time.perf_counter() - started

    def _policy(self, checkpoint_id: int) -> FlowPolicy:
        return FlowPolicy(checkpoint_file(self.db, self.artifacts, checkpoint_id), seed=0)

    def run_round(self, index: int, previous: int | None) -> CheckpointReport:
        """Collect round ``index`` (demos, or RaC on checkpoint ``previous``), train, evaluate."""
        self._collect(index, None if index == 0 else self._policy(previous))
        ckpt_id, train_wall, rate, loss, frames = self._train(index)
        flat, results, eval_wall = self._evaluate(ckpt_id)
        human, interventions = self._human_frames(index)
        n = len(results)
        report = CheckpointReport(
            round=index, checkpoint_id=ckpt_id, dataset_frames=frames, human_frames=human,
            intervention_frames=interventions, train_wall_s=round(train_wall, 1), train_samples_per_s=round(rate, 1),
            final_loss=loss, success=flat["success_rate"], progress=flat["progress_mean"],
            subtask_success=[sum(r.progress > k for r in results) / n for k in range(len(SUBTASKS))],
            milestones={name: m["rate"] for name, m in flat["milestones"].items()}, trials=n,
            eval_wall_s=round(eval_wall, 1),
            eval_realtime_factor=round(sum(r.length for r in results) / 60.0 / eval_wall, 2), summary=flat,
        )
        self.say(f"round {index}: checkpoint {ckpt_id}: success {report.success:.2f}, progress "
                 f"{report.progress:.2f}, sub-task success {report.subtask_success}, evaluation "
                 f"{eval_wall:.0f} s ({report.eval_realtime_factor:.1f}x real time)")
        return report

    def run(self, name: str) -> list[CheckpointReport]:
        """Round 0 and ``plan.rounds`` RaC rounds; one report per checkpoint, in round order."""
        self.create_experiment(name)
        reports: list[CheckpointReport] = []
        for index in range(self.plan.rounds + 1):
            reports.append(self.run_round(index, reports[-1].checkpoint_id if reports else None))
        return reports
