"""The training-job queue: atomic claims, heartbeats, stale re-queueing."""

from __future__ import annotations

import datetime as dt
import multiprocessing as mp

import pytest

from rac_core.errors import Conflict
from rac_core.vocabulary import JobStatus, Protocol
from storage.db import Database
from storage.models import Experiment, Task, TrainingJob
from storage.repositories import job_queue


def _experiment(db: Database) -> int:
    with db.session() as s:
        task = Task(name="t", subtasks=["a"])
        s.add(task)
        s.flush()
        exp = Experiment(name="e", task_id=task.id, protocol=Protocol.RAC, round_budget=10, num_rounds=1)
        s.add(exp)
        s.flush()
        return exp.id


def _claim_all(url: str, worker: str, queue) -> None:
    db = Database(url)
    claimed = []
    while True:
        with db.session() as s:
            job = job_queue.claim_next(s, worker)
            if job is None:
                break
            claimed.append(job.id)
    db.dispose()
    queue.put((worker, claimed))


def test_concurrent_workers_never_claim_the_same_job(db, db_url):
    exp_id = _experiment(db)
    with db.session() as s:
        for _ in range(40):
            job_queue.enqueue(s, exp_id)
    # fresh processes, none holding the parent's connections, forked from a server that imported this
    # module once: the four cost one interpreter start-up, not four
    ctx = mp.get_context("forkserver")
    ctx.set_forkserver_preload([__name__])
    queue = ctx.Queue()
    workers = [ctx.Process(target=_claim_all, args=(db_url, f"w{i}", queue)) for i in range(4)]
    for w in workers:
        w.start()
    results = [queue.get(timeout=120) for _ in workers]
    for w in workers:
        w.join(timeout=60)
    claimed = [job_id for _, ids in results for job_id in ids]
    assert len(claimed) == 40
    assert len(set(claimed)) == 40, "a job was claimed twice"
    with db.session() as s:
        jobs = s.query(TrainingJob).all()
        assert all(j.status == JobStatus.RUNNING and j.attempts == 1 for j in jobs)


def test_stale_job_is_requeued_and_old_worker_is_refused(db):
    exp_id = _experiment(db)
    with db.session() as s:
        job_id = job_queue.enqueue(s, exp_id).id
    with db.session() as s:
        assert job_queue.claim_next(s, "dead-worker").id == job_id
    with db.session() as s:
        s.get(TrainingJob, job_id).heartbeat_at = dt.datetime.now(dt.UTC) - dt.timedelta(minutes=5)
    with db.session() as s:
        assert job_queue.requeue_stale(s, stale_after=dt.timedelta(seconds=60)) == [job_id]
    with db.session() as s:
        job = job_queue.claim_next(s, "live-worker")
        assert job is not None and job.id == job_id and job.attempts == 2
    with db.session() as s, pytest.raises(Conflict):
        job_queue.heartbeat(s, job_id, "dead-worker")
    with db.session() as s:
        job_queue.heartbeat(s, job_id, "live-worker", {"step": 10, "loss": 0.5})
        job_queue.succeed(s, job_id, "live-worker", checkpoint_id=None)
    with db.session() as s:
        job = s.get(TrainingJob, job_id)
        assert job.status == JobStatus.SUCCEEDED and job.progress["step"] == 10


def test_enqueue_is_idempotent_per_round(sqlite_db):
    from storage.repositories import budget

    exp_id = _experiment(sqlite_db)
    with sqlite_db.session() as s:
        rnd = budget.open_round(s, exp_id)
        a = job_queue.enqueue(s, exp_id, round_id=rnd.id)
        b = job_queue.enqueue(s, exp_id, round_id=rnd.id)
        assert a.id == b.id
