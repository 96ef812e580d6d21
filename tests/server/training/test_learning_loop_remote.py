"""The learning loop when another worker on the same database claims its round's job first.

A study scales out by running `rac worker` on other machines against the same PostgreSQL: any
of them may claim a round's job before the loop's own worker does. The loop then waits for that
job, ends the round with the checkpoint that worker registered, and fails with the job's error
when that worker's training fails. Both backends (SQLite and PostgreSQL, when CI provides it).
"""

from __future__ import annotations

import dataclasses
import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest

from rac_core.errors import Conflict
from rac_core.vocabulary import JobStatus
from server.training.learning_loop import LearningLoop, LoopPlan
from server.training.worker import JobOutcome, TrainingWorker, WorkerConfig
from storage.db import Database
from storage.framestore import FrameStore
from storage.models import Checkpoint, Evaluation, TrainingJob
from storage.repositories import job_queue
from storage.repositories.snapshots import ROUND0_FROM
from tests.waiting import wait_for

pytestmark = pytest.mark.slow

REMOTE = "other-machine:1"
# no "device": the loop's own worker trains on the CPU, a remote worker on its own default
TRAINING = {"policy": "sim-cpu", "policy_overrides": {"hidden": 64, "depth": 2}, "steps": 30, "batch_size": 32,
            "lr": 1e-3, "log_every": 10, "checkpoint_every": 1000}
POLL_S = 0.1  # the loop's polls of a job another worker holds (s); its default second is idle test time
PLAN = LoopPlan(demos=2, rounds=1, round_budget=1500, max_round_episodes=3, trials=2, eval_episode_s=3.0, training=TRAINING, workers=1)


def _job(db: Database) -> TrainingJob | None:
    with db.session() as s:
        job = s.query(TrainingJob).order_by(TrainingJob.id.desc()).first()
        if job is not None:
            s.expunge(job)
        return job


@contextmanager
def _remote_worker(db: Database, store: FrameStore, artifacts: Path) -> Iterator[list[JobOutcome]]:
    """A worker of another machine serving the queue in a thread (one job); yields its outcomes."""
    remote = TrainingWorker(db, store, artifacts, WorkerConfig(worker_id=REMOTE, poll_s=0.05, device="cpu"))
    outcomes: list[JobOutcome] = []
    thread = threading.Thread(target=lambda: outcomes.extend(remote.run_forever(max_jobs=1)), daemon=True)
    thread.start()
    try:
        yield outcomes
    finally:
        remote.stop()
        thread.join(timeout=300)


def _remote_claims_first(db: Database, stage: str) -> Callable[[str, int], None]:
    """An ``on_stage`` that, when the loop is about to train, lets the remote worker claim the job first."""
    def on_stage(name: str, _total: int) -> None:
        if name == stage:  # the round closed and queued its job; the loop's own worker asks next
            wait_for(lambda: _job(db), lambda j: j is not None and j.claimed_by == REMOTE, timeout=120,
                     what=f"the remote worker claims the job of {stage}", show=lambda j: j and (j.status, j.claimed_by))
    return on_stage


def _run_with_remote_worker(db: Database, tmp_path, remote_store: FrameStore) -> tuple[LearningLoop, list[str],
                                                                                      list[JobOutcome]]:
    """Round 0 of a loop while a remote worker serves the queue; it claims the job before the loop asks."""
    artifacts = tmp_path / "artifacts"  # shared with the remote worker (a network folder across machines)
    said: list[str] = []
    loop = LearningLoop(db, FrameStore(tmp_path / "frames"), artifacts, PLAN, say=said.append,
                        on_stage=_remote_claims_first(db, "round 0: train"))
    loop.wait_poll_s = POLL_S
    loop.create_experiment("remote")
    with _remote_worker(db, remote_store, artifacts) as outcomes:
        loop.run_round(0, None)
    return loop, said, outcomes


def test_the_loop_takes_the_checkpoint_a_remote_worker_trained(db_url, tmp_path):
    db = Database(db_url)
    try:
        store = FrameStore(tmp_path / "frames")  # the same frame store (shared across machines)
        loop, said, outcomes = _run_with_remote_worker(db, tmp_path, store)
        report_line = next(line for line in said if "checkpoint" in line and "success" in line)
        [outcome] = outcomes
        assert outcome.status == "succeeded"
        assert any(line.startswith(f"round 0: training on worker {REMOTE}") for line in said), said
        assert f"checkpoint {outcome.checkpoint_id}:" in report_line  # the round ended with the remote's checkpoint
        job = _job(db)
        assert (job.status, job.claimed_by, job.attempts) == (JobStatus.SUCCEEDED, REMOTE, 1)  # trained once
        with db.session() as s:
            ckpt = s.get(Checkpoint, outcome.checkpoint_id)
            assert ckpt.experiment_id == loop.experiment_id and ckpt.metrics["steps"] == TRAINING["steps"]
            evaluation = s.query(Evaluation).filter_by(checkpoint_id=ckpt.id).one()
            assert evaluation.num_trials == PLAN.trials
    finally:
        db.dispose()


def test_the_loop_fails_with_the_error_of_the_remote_workers_job(db_url, tmp_path):
    db = Database(db_url)
    try:
        # a remote machine that does not see the shared frame store: its training cannot read the frames
        with pytest.raises(Conflict) as failed:
            _run_with_remote_worker(db, tmp_path, FrameStore(tmp_path / "not-shared"))
        job = _job(db)
        assert (job.status, job.claimed_by) == (JobStatus.FAILED, REMOTE) and job.error
        assert "training of round 0 did not succeed" in str(failed.value) and job.error in str(failed.value)
        with db.session() as s:
            assert s.query(Checkpoint).count() == 0
    finally:
        db.dispose()


def test_an_arm_sharing_round0_on_postgres_takes_round1_from_a_remote_worker(postgres_url, tmp_path):
    """The study's path on PostgreSQL: an arm on another experiment's round 0 (``ROUND0_FROM``),
    its round 1 trained on D_0..1 by a remote worker."""
    db = Database(postgres_url)
    try:
        store, artifacts = FrameStore(tmp_path / "frames"), tmp_path / "artifacts"
        source = LearningLoop(db, store, artifacts, PLAN, say=lambda _line: None)
        source.create_experiment("round-0")
        pi0 = source.run_round(0, None)  # trained by the loop's own worker: nobody else serves the queue yet
        said: list[str] = []
        arm = LearningLoop(db, store, artifacts, PLAN, say=said.append,
                           on_stage=_remote_claims_first(db, "round 1: train"))
        arm.wait_poll_s = POLL_S
        arm.create_experiment("rac", config={ROUND0_FROM: source.experiment_id})
        shared = arm.share_round0(source.experiment_id, pi0.checkpoint_id)
        with _remote_worker(db, store, artifacts) as outcomes:
            report = arm.run_round(1, shared)
        [outcome] = outcomes
        assert outcome.status == "succeeded" and report.checkpoint_id == outcome.checkpoint_id
        assert any(line.startswith(f"round 1: training on worker {REMOTE}") for line in said), said
        assert report.intervention_frames > 0
        assert report.dataset_frames > pi0.dataset_frames  # the source's D_0 and the arm's round 1
        assert report.human_frames == pi0.human_frames + report.intervention_frames
        assert report.trials == PLAN.trials
        with db.session() as s:
            assert s.get(Checkpoint, report.checkpoint_id).experiment_id == arm.experiment_id
    finally:
        db.dispose()


def test_the_loop_trains_a_job_itself_once_the_remote_worker_stops_heartbeating(sqlite_url, tmp_path):
    db = Database(sqlite_url)
    try:
        def dead_worker_claims(name: str, _total: int) -> None:
            if name == "round 0: train":  # a remote worker claims the job, then its machine goes away
                with db.session() as s:
                    assert job_queue.claim_next(s, REMOTE) is not None

        said: list[str] = []
        loop = LearningLoop(db, FrameStore(tmp_path / "frames"), tmp_path / "artifacts", PLAN, say=said.append,
                            on_stage=dead_worker_claims)
        loop.worker.config = dataclasses.replace(loop.worker.config, stale_after_s=3.0)
        loop.wait_poll_s = POLL_S
        loop.create_experiment("dead-remote")
        report = loop.run_round(0, None)
        assert any(line.startswith(f"round 0: training on worker {REMOTE}") for line in said), said
        job = _job(db)
        # re-queued by the stale-heartbeat rule, then claimed and trained by the loop's own worker
        assert (job.status, job.claimed_by, job.attempts) == (JobStatus.SUCCEEDED, loop.worker.config.worker_id, 2)
        assert report.checkpoint_id == job.checkpoint_id and report.trials == PLAN.trials
    finally:
        db.dispose()
