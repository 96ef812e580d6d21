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

``LearningLoop.run`` returns one ``CheckpointReport`` per trained checkpoint.

Other protocols (``rac study``): the experiment's protocol picks the station mode of rounds >= 1
(``arbitration_for``): ``hg_dagger`` hands back to the policy, ``batched_demos`` records full
demonstrations (its one round 1 spends K*B frames), ``dagger`` rolls pi_(k-1) out alone with the
scripted expert labelling every state it visits (each label a charged human frame: the upper
bound of on-policy data), and ``LoopPlan.rule1=False`` makes the RaC operator skip the recovery
("rule 2 only"). ``share_round0`` gives an experiment the round 0 and
pi_0 of another one instead of collecting and training its own: its snapshots take D_0 from that
experiment (``storage.repositories.snapshots.ROUND0_FROM``) and its round-0 checkpoint row names
the same artifact, so demos are recorded, charged, trained and evaluated once.

A round left half done (a killed run) is taken up where it stopped: collection goes on in a round
still collecting (with the next seeds), a round already trained keeps its checkpoint.

Training scales out through the claim queue: when another worker on the same database (a
``rac worker`` on another machine, sharing the data folder) claims a round's job first, the loop
waits for that job and takes its checkpoint, or fails with its error; a job whose worker stops
heartbeating is re-queued by the stale-job rule and trained by the loop itself.
"""

from __future__ import annotations

import datetime as dt
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from rac_core.errors import Conflict, NotFound
from rac_core.operators import DEMO_NOISE, OperatorConfig
from rac_core.policy.trainer import TrainProgress
from rac_core.sim.task import SUBTASKS, TASK_NAME
from rac_core.station import EPISODE_LIMIT_S
from rac_core.vocabulary import JobStatus, Protocol, RoundStatus
from server.training.evaluate import TrialResult, evaluate_checkpoint
from server.station.checkpoint_policy import CheckpointPolicy
from server.station.collect import CollectPlan, run_collection
from server.station.recorder import FinishedEpisode
from server.training.worker import JobOutcome, TrainingWorker, WorkerConfig
from storage.db import Database
from storage.framestore import FrameStore
from storage.models import TrainingJob, utcnow
from storage.repositories import budget, checkpoints, experiments, job_queue, jobs, segments, snapshots, tasks
from storage.repositories import episodes as episodes_repo

DEMO_ROUND_BUDGET = 10**9  # round 0 is bounded by the number of demos, not by frames


@dataclass(frozen=True)
class LoopPlan:
    """Sizes of one run of the learning loop."""

    demos: int = 100  # round-0 scripted demonstrations (N, fixed in advance as in the paper)
    rounds: int = 2  # RaC rounds after round 0
    # Frames charged per round k >= 1 (Algorithm 1: an intervened episode charges its length); None:
    # what round 0's demos charged, as the paper sizes its rounds (batched demos then spend K times that)
    round_budget: int | None = None
    max_round_episodes: int = 200  # a RaC round also stops after this many episodes
    trials: int = 50  # evaluation trials per checkpoint
    eval_seed: int = 10_000  # trial i uses eval_seed + i (demos use demo_seed.., rounds round_seed * k ..)
    eval_episode_s: float = 40.0  # evaluation time limit (a demo takes about 27 s)
    demo_seed: int = 0
    round_seed: int = 1_000  # episode i of round k uses round_seed * k + i
    demo_noise: float = DEMO_NOISE  # the expert's per-episode variation in the demos
    collect_episode_s: float = EPISODE_LIMIT_S
    rule1: bool = True  # rounds >= 1: the RaC operator recovers before correcting (False: "rule 2 only")
    training: dict[str, Any] = field(default_factory=dict)  # the experiment's config.training
    workers: int | None = None  # evaluation processes (default: one per core)


@dataclass(frozen=True)
class CheckpointReport:
    """One trained checkpoint and how it did."""

    round: int
    checkpoint_id: int
    dataset_frames: int  # frames in its training snapshot (D_0..k)
    human_frames: int  # frames a human (the scripted operator) drove in rounds 0..round (excluded ones too)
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
    # the scripted operator's interventions in this round's collection, and how many it finished
    # before its limit (None: round 0, or a round collected by an earlier run)
    interventions: int | None = None
    interventions_completed: int | None = None

    def as_dict(self) -> dict[str, Any]:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}


def _say(message: str) -> None:
    print(message, flush=True)


class LearningLoop:
    """One experiment's rounds on one database, frame store and artifacts folder."""

    wait_poll_s = 1.0  # between polls of a round's job that another worker trains (s)

    def __init__(self, db: Database, store: FrameStore, artifacts: Path, plan: LoopPlan, *,
                 say: Callable[[str], None] = _say,
                 on_stage: Callable[[str, int], None] | None = None,
                 on_episode: Callable[[FinishedEpisode], None] | None = None,
                 on_episode_start: Callable[[int, int], None] | None = None,
                 on_train: Callable[[TrainProgress], None] | None = None,
                 on_trial: Callable[[TrialResult], None] | None = None) -> None:
        """``on_stage(name, total)`` is told when a stage starts (``collect``: episodes at most,
        ``train``: steps, ``evaluate``: trials); ``on_episode_start(round, position)`` when the
        episode at ``position`` of a round (0 = its first) is committed as recording; the other
        callbacks as their units complete."""
        self.db, self.store, self.artifacts, self.plan = db, store, Path(artifacts), plan
        self.say = say
        self.on_stage = on_stage or (lambda _name, _total: None)
        self.on_episode = on_episode
        self.on_episode_start = on_episode_start
        self.on_trial = on_trial
        self.worker = TrainingWorker(db, store, self.artifacts, WorkerConfig(heartbeat_s=5.0, device="cpu"),
                                     on_progress=(lambda _job, p: on_train(p)) if on_train else None)
        self.experiment_id: int | None = None
        self.interventions: dict[int, tuple[int, int]] = {}  # round -> (interventions, completed), this run's

    def create_experiment(self, name: str, *, protocol: Protocol = Protocol.RAC,
                          config: dict[str, Any] | None = None) -> int:
        """A task and an experiment of ``protocol``; ``config`` is added to its config (with the training)."""
        with self.db.session() as s:
            task = tasks.create_task(s, name=f"{TASK_NAME}-{name}", subtasks=list(SUBTASKS))
            exp = experiments.create_experiment(s, name=name, task_id=task.id, protocol=protocol,
                                                round_budget=self.plan.round_budget or DEMO_ROUND_BUDGET,
                                                num_rounds=self.plan.rounds,
                                                config={"training": self.plan.training, **(config or {})})
            self.experiment_id = exp.id
        return self.experiment_id

    def share_round0(self, source_experiment_id: int, checkpoint_id: int) -> int:
        """Round 0 of this experiment is ``source_experiment_id``'s, trained into ``checkpoint_id``.

        The experiment must have been created with ``config={ROUND0_FROM: source_experiment_id}``.
        Its round 0 holds no episodes and is marked trained with no job; a checkpoint row of its
        own names pi_0's artifact. Returns that row's id (already there: the same id).
        """
        with self.db.session() as s:
            if snapshots.round0_source(s, self.experiment_id) != source_experiment_id:
                raise Conflict(f"experiment {self.experiment_id} does not take its round 0 from "
                               f"experiment {source_experiment_id}", experiment_id=self.experiment_id)
            existing = self._round_checkpoint(s, 0)
            if existing is not None:
                return existing
            rnd = budget.open_round(s, self.experiment_id, budget=DEMO_ROUND_BUDGET)
            budget.set_round_status(s, rnd.id, RoundStatus.TRAINED, expect=RoundStatus.COLLECTING)
            pi0 = checkpoints.get_checkpoint(s, checkpoint_id)
            ckpt = checkpoints.create_checkpoint(
                s, experiment_id=self.experiment_id, path=pi0.path, round_id=rnd.id, snapshot_id=pi0.snapshot_id,
                config=pi0.config, metrics={**pi0.metrics, "shared_from_checkpoint": checkpoint_id})
            return ckpt.id

    def _round_checkpoint(self, s, index: int) -> int | None:
        """The newest checkpoint trained on round ``index`` of this experiment, if any."""
        try:
            rnd = budget.round_by_index(s, self.experiment_id, index)
        except NotFound:
            return None
        rows = checkpoints.list_checkpoints(s, round_id=rnd.id, limit=1000).items
        return rows[-1].id if rows else None

    def _protocol(self) -> Protocol:
        with self.db.session() as s:
            return Protocol(experiments.get_experiment(s, self.experiment_id).protocol)

    def _size_rounds(self, s) -> None:
        """The experiment's per-round budget B: the plan's, or what its round 0's demos charged."""
        b = self.plan.round_budget
        if b is None:
            source = snapshots.round0_source(s, self.experiment_id) or self.experiment_id
            b = budget.round_by_index(s, source, 0).charged
        if b > 0 and experiments.get_experiment(s, self.experiment_id).round_budget != b:
            experiments.update_experiment(s, self.experiment_id, round_budget=b)

    def _collect(self, index: int, policy: CheckpointPolicy | None) -> None:
        p = self.plan
        demos = index == 0 or self._protocol() == Protocol.BATCHED_DEMOS
        with self.db.session() as s:
            try:
                rnd = budget.round_by_index(s, self.experiment_id, index)
            except NotFound:
                if index >= 1:
                    self._size_rounds(s)
                # None: the protocol's rule sizes the round from the experiment's (B; batched: K*B in its round 1)
                rnd = budget.open_round(s, self.experiment_id, budget=DEMO_ROUND_BUDGET if index == 0 else None)
            round_id, status = rnd.id, rnd.status
            # episodes that finished; one a killed run left unfinished is redone with its seed
            done = episodes_repo.count_finished(s, round_id)
        if status != RoundStatus.COLLECTING:
            return  # collected before (a resumed run)
        episodes = (p.demos if index == 0 else p.max_round_episodes) - done
        seed = (p.demo_seed if index == 0 else p.round_seed * index) + done  # a resumed round goes on with the next seeds
        operator = OperatorConfig(noise=p.demo_noise if demos else 0.0, recover=p.rule1)
        started = time.perf_counter()
        self.on_stage(f"round {index}: collect", max(episodes, 1))
        if episodes < 1:
            with self.db.session() as s:
                budget.close_round(s, round_id)
            return
        report = run_collection(self.db, self.store, CollectPlan(
            experiment_id=self.experiment_id, round_index=index, episodes=episodes, seed=seed,
            max_episode_s=p.collect_episode_s, operator=operator), policy=None if demos else policy,
            on_episode=self.on_episode,
            on_episode_start=None if self.on_episode_start is None else
            lambda i, _episode_id: self.on_episode_start(index, done + i))
        with self.db.session() as s:
            if budget.get_round(s, round_id).status == RoundStatus.COLLECTING:
                budget.close_round(s, round_id)  # queues the round's training job
        human = sum(e.summary.human_frames for e in report.episodes)
        failed = sum(any(iv.get("completed") is False for iv in ivs) for ivs in report.interventions)
        every = [iv for ivs in report.interventions for iv in ivs]
        self.interventions[index] = (len(every), sum(iv.get("completed") is True for iv in every))
        labelled = ""
        if report.labels:  # dagger: the oracle's segments, and how far the policy was from the expert
            segs = sum(label["segments"] for label in report.labels)
            compared = sum(label["compared"] for label in report.labels)
            differing = sum(label["differing"] for label in report.labels)
            labelled = (f" ({segs} oracle segments; {differing} of {compared} policy actions unlike the "
                        f"expert's from the same state)")
        self.say(f"round {index}: {len(report.episodes)} episodes ({failed} left out: correction timed out), "
                 f"{human} human frames{labelled}, "
                 f"{report.charged} of {report.budget} budget frames charged, "
                 f"{time.perf_counter() - started:.0f} s ({report.stopped_because})")

    def _train(self, index: int) -> tuple[int, float, float, float | None, int]:
        started = time.perf_counter()
        with self.db.session() as s:
            trained = self._round_checkpoint(s, index)
            if trained is None and budget.round_by_index(s, self.experiment_id, index).status == RoundStatus.TRAINING:
                # a killed run's job: train it again (only this experiment's: another may be training now)
                job_queue.requeue_stale(s, stale_after=dt.timedelta(0), experiment_id=self.experiment_id)
        if trained is not None:  # trained before (a resumed run)
            with self.db.session() as s:
                ckpt = checkpoints.get_checkpoint(s, trained)
                return (trained, float(ckpt.metrics.get("train_wall_s", 0.0)),
                        float(ckpt.metrics.get("samples_per_s") or 0.0), ckpt.metrics.get("final_loss"),
                        int(ckpt.metrics.get("snapshot_frames", 0)))
        self.on_stage(f"round {index}: train", int(self.plan.training.get("steps", 0)) or 1)
        outcome = self.worker.run_once(experiment_id=self.experiment_id)  # its own job, never another loop's
        if outcome is None or outcome.status == "lost":  # another worker holds it (a `rac worker` elsewhere)
            outcome = self._wait_for_job(index)
        if outcome.status != "succeeded":
            raise Conflict(f"training of round {index} did not succeed: {outcome.error or outcome.status}",
                           job_id=outcome.job_id)
        wall = time.perf_counter() - started
        with self.db.session() as s:
            ckpt = checkpoints.get_checkpoint(s, outcome.checkpoint_id)
            frames = int(ckpt.metrics.get("snapshot_frames", 0))
            rate = float(ckpt.metrics.get("samples_per_s") or 0.0)
            checkpoints.update_metrics(s, outcome.checkpoint_id, {"train_wall_s": round(wall, 1),
                                                                  "final_loss": outcome.loss})
        self.say(f"round {index}: trained checkpoint {outcome.checkpoint_id}, {outcome.steps} steps, "
                 f"loss {outcome.loss:.4f}, {wall:.0f} s, {frames} frames")
        return outcome.checkpoint_id, wall, rate, outcome.loss, frames

    def _round_job(self, index: int) -> TrainingJob | None:
        """The newest training job of round ``index`` of this experiment, if any."""
        with self.db.session() as s:
            rnd = budget.round_by_index(s, self.experiment_id, index)
            job = jobs.newest_job_of_round(s, rnd.id)
            if job is not None:
                s.expunge(job)
            return job

    def _wait_for_job(self, index: int) -> JobOutcome:
        """Round ``index``'s job as the worker that claimed it ends it, or as this loop does.

        Another worker on the same database (``rac worker`` on another machine) claimed the job
        first: poll its status. Its heartbeat sets the deadline: once it is older than the worker's
        ``stale_after_s``, ``run_once`` re-queues the job (the queue's stale-job rule) and claims it
        here; a job found queued again is claimed here too.
        """
        stale_after = dt.timedelta(seconds=self.worker.config.stale_after_s)
        holder = None
        while True:
            job = self._round_job(index)
            if job is None:
                raise Conflict(f"round {index} of experiment {self.experiment_id} has no training job")
            if job.status == JobStatus.SUCCEEDED:
                with self.db.session() as s:
                    metrics = checkpoints.get_checkpoint(s, job.checkpoint_id).metrics
                return JobOutcome(job.id, "succeeded", checkpoint_id=job.checkpoint_id,
                                  steps=int(metrics.get("steps", 0)), loss=metrics.get("final_loss"))
            if job.status == JobStatus.FAILED:
                return JobOutcome(job.id, "failed", error=job.error)
            beat = job.heartbeat_at
            if beat is not None and beat.tzinfo is None:
                beat = beat.replace(tzinfo=dt.UTC)  # SQLite keeps no zone: stored as UTC
            if job.status == JobStatus.QUEUED or beat is None or utcnow() > beat + stale_after:
                outcome = self.worker.run_once(experiment_id=self.experiment_id)
                if outcome is not None and outcome.status != "lost":
                    return outcome
            elif job.claimed_by != holder:
                holder = job.claimed_by
                self.on_stage(f"round {index}: training on worker {holder}", int(job.progress.get("steps") or 1))
                self.say(f"round {index}: training on worker {holder} (job {job.id})")
            time.sleep(self.wait_poll_s)

    def intervention_split(self, index: int) -> dict[str, int]:
        """Round ``index``'s human segments: recovery and correction frames, interventions."""
        with self.db.session() as s:
            return segments.human_frames_by_kind(s, budget.round_by_index(s, self.experiment_id, index).id)

    def human_frames(self, index: int) -> tuple[int, int]:
        """Human frames spent in rounds 0..``index`` (a shared round 0 included), and of those the
        ones of rounds >= 1: ``storage.repositories.episodes.cumulative_human_frames`` says which count."""
        with self.db.session() as s:
            cumulative = episodes_repo.cumulative_human_frames(s, self.experiment_id)
        return cumulative[index], cumulative[index] - cumulative.get(0, 0)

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

    def _policy(self, checkpoint_id: int) -> CheckpointPolicy:
        return CheckpointPolicy.load(self.db, self.artifacts, checkpoint_id)  # its episodes record the id

    def run_round(self, index: int, previous: int | None) -> CheckpointReport:
        """Collect round ``index`` (demos, or RaC on checkpoint ``previous``), train, evaluate."""
        self._collect(index, None if index == 0 else self._policy(previous))
        ckpt_id, train_wall, rate, loss, frames = self._train(index)
        flat, results, eval_wall = self._evaluate(ckpt_id)
        human, interventions = self.human_frames(index)
        n = len(results)
        report = CheckpointReport(
            round=index, checkpoint_id=ckpt_id, dataset_frames=frames, human_frames=human,
            intervention_frames=interventions, train_wall_s=round(train_wall, 1), train_samples_per_s=round(rate, 1),
            final_loss=loss, success=flat["success_rate"], progress=flat["progress_mean"],
            subtask_success=[sum(r.progress > k for r in results) / n for k in range(len(SUBTASKS))],
            milestones={name: m["rate"] for name, m in flat["milestones"].items()}, trials=n,
            eval_wall_s=round(eval_wall, 1),
            eval_realtime_factor=round(sum(r.length for r in results) / 60.0 / eval_wall, 2), summary=flat,
            **dict(zip(("interventions", "interventions_completed"), self.interventions.get(index, (None, None)),
                       strict=True)) if index >= 1 else {},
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
