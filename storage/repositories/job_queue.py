"""The training-job queue as workers see it: claim, heartbeat, finish, re-queue stale jobs.

Claiming is atomic on both backends: PostgreSQL uses ``SELECT ... FOR UPDATE SKIP LOCKED``
so concurrent workers never wait on each other's rows; SQLite serialises writers with
``BEGIN IMMEDIATE`` and the claim is a conditional ``UPDATE ... WHERE status = 'queued'``
whose row count tells whether this worker won.
"""

from __future__ import annotations

import datetime as dt
from typing import Any

from sqlalchemy import select, update
from sqlalchemy.orm import Session

from rac_core.errors import Conflict, NotFound
from rac_core.vocabulary import JobStatus
from storage.models import TrainingJob, utcnow


def enqueue(
    session: Session, experiment_id: int, *, round_id: int | None = None, config: dict[str, Any] | None = None
) -> TrainingJob:
    """Add a queued job. Idempotent per round: a queued or running job of the round is returned
    (the newest, when ``POST /training-jobs`` queued several for it)."""
    if round_id is not None:
        existing = session.scalars(
            select(TrainingJob)
            .where(TrainingJob.round_id == round_id, TrainingJob.status.in_([JobStatus.QUEUED, JobStatus.RUNNING]))
            .order_by(TrainingJob.id.desc())
            .limit(1)
        ).first()
        if existing is not None:
            return existing
    job = TrainingJob(experiment_id=experiment_id, round_id=round_id, config=config or {}, status=JobStatus.QUEUED)
    session.add(job)
    session.flush()
    return job


def claim_next(session: Session, worker_id: str, *, experiment_id: int | None = None) -> TrainingJob | None:
    """Claim the oldest queued job (of ``experiment_id`` only, if given) for ``worker_id``, or None."""
    dialect = session.get_bind().dialect.name
    query = select(TrainingJob).where(TrainingJob.status == JobStatus.QUEUED).order_by(TrainingJob.id).limit(1)
    if experiment_id is not None:
        query = query.where(TrainingJob.experiment_id == experiment_id)
    if dialect == "postgresql":
        query = query.with_for_update(skip_locked=True)
    job = session.execute(query).scalar_one_or_none()
    if job is None:
        return None
    now = utcnow()
    won = session.execute(
        update(TrainingJob)
        .where(TrainingJob.id == job.id, TrainingJob.status == JobStatus.QUEUED)
        .values(
            status=JobStatus.RUNNING,
            claimed_by=worker_id,
            heartbeat_at=now,
            started_at=now,
            attempts=TrainingJob.attempts + 1,
        )
        .execution_options(synchronize_session=False)
    ).rowcount
    if won != 1:
        return None
    session.refresh(job)
    return job


def _owned(session: Session, job_id: int, worker_id: str) -> TrainingJob:
    job = session.execute(select(TrainingJob).where(TrainingJob.id == job_id).with_for_update()).scalar_one_or_none()
    if job is None:
        raise NotFound(f"training job {job_id} does not exist", job_id=job_id)
    if job.status != JobStatus.RUNNING or job.claimed_by != worker_id:
        raise Conflict(
            f"training job {job_id} is {job.status.value} and claimed by {job.claimed_by!r}, not {worker_id!r}",
            job_id=job_id,
        )
    return job


def heartbeat(session: Session, job_id: int, worker_id: str, progress: dict[str, Any] | None = None) -> TrainingJob:
    """Record that the worker is alive (and its progress). Conflict if the job was taken away."""
    job = _owned(session, job_id, worker_id)
    job.heartbeat_at = utcnow()
    if progress is not None:
        job.progress = dict(progress)
    session.flush()
    return job


def succeed(session: Session, job_id: int, worker_id: str, *, checkpoint_id: int | None) -> TrainingJob:
    """Mark the job succeeded with its checkpoint."""
    job = _owned(session, job_id, worker_id)
    job.status = JobStatus.SUCCEEDED
    job.checkpoint_id = checkpoint_id
    job.finished_at = utcnow()
    session.flush()
    return job


def fail(session: Session, job_id: int, worker_id: str, *, error: str) -> TrainingJob:
    """Mark the job failed with the error text."""
    job = _owned(session, job_id, worker_id)
    job.status = JobStatus.FAILED
    job.error = error[:10_000]
    job.finished_at = utcnow()
    session.flush()
    return job


def requeue_stale(session: Session, *, stale_after: dt.timedelta, experiment_id: int | None = None) -> list[int]:
    """Put running jobs (of ``experiment_id`` only, if given) whose heartbeat is older than
    ``stale_after`` back in the queue."""
    cutoff = utcnow() - stale_after
    query = select(TrainingJob).where(TrainingJob.status == JobStatus.RUNNING, TrainingJob.heartbeat_at < cutoff)
    if experiment_id is not None:
        query = query.where(TrainingJob.experiment_id == experiment_id)
    if session.get_bind().dialect.name == "postgresql":
        query = query.with_for_update(skip_locked=True)
    ids = []
    for job in session.scalars(query):
        job.status = JobStatus.QUEUED
        job.claimed_by = None
        job.error = f"re-queued: worker heartbeat older than {stale_after.total_seconds():.0f} s"
        ids.append(job.id)
    session.flush()
    return ids
