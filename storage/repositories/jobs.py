"""Training jobs: enqueued by supervisors, claimed and run by workers."""

from __future__ import annotations

from typing import Any

from sqlalchemy import select
from sqlalchemy.orm import Session

from rac_core.errors import Conflict, NotFound
from rac_core.vocabulary import JobStatus
from storage.models import TrainingJob, utcnow
from storage.repositories.checkpoints import check_round_of_experiment
from storage.repositories.common import Page, flush, paginate
from storage.repositories.experiments import get_experiment

CANCELLED_PREFIX = "cancelled"  # error text of a job cancelled before a worker claimed it


def enqueue_job(
    session: Session, *, experiment_id: int, round_id: int | None = None, config: dict[str, Any] | None = None
) -> TrainingJob:
    """Queue a training run for an experiment (optionally on the data up to one round)."""
    get_experiment(session, experiment_id)
    check_round_of_experiment(session, experiment_id, round_id)
    job = TrainingJob(
        experiment_id=experiment_id, round_id=round_id, status=JobStatus.QUEUED, config=dict(config or {})
    )
    session.add(job)
    flush(session, "training job")
    return job


def get_job(session: Session, job_id: int) -> TrainingJob:
    """The job with this id, or NotFound."""
    job = session.get(TrainingJob, job_id)
    if job is None:
        raise NotFound(f"training job {job_id} does not exist", job_id=job_id)
    return job


def list_jobs(
    session: Session,
    *,
    experiment_id: int | None = None,
    status: JobStatus | None = None,
    offset: int = 0,
    limit: int = 50,
) -> Page[TrainingJob]:
    """Jobs by id, optionally of one experiment or status."""
    stmt = select(TrainingJob).order_by(TrainingJob.id)
    if experiment_id is not None:
        stmt = stmt.where(TrainingJob.experiment_id == experiment_id)
    if status is not None:
        stmt = stmt.where(TrainingJob.status == status)
    return paginate(session, stmt, offset=offset, limit=limit)


def cancel_job(session: Session, job_id: int, *, by: str) -> TrainingJob:
    """Cancel a queued job (it ends ``failed`` with a 'cancelled by ...' error). Conflict otherwise."""
    job = session.execute(select(TrainingJob).where(TrainingJob.id == job_id).with_for_update()).scalar_one_or_none()
    if job is None:
        raise NotFound(f"training job {job_id} does not exist", job_id=job_id)
    if job.status != JobStatus.QUEUED:
        raise Conflict(f"training job {job_id} is {job.status.value}; only a queued job can be cancelled", job_id=job_id)
    job.status = JobStatus.FAILED
    job.error = f"{CANCELLED_PREFIX} by {by}"
    job.finished_at = utcnow()
    flush(session, f"training job {job_id}")
    return job


def newest_job_of_round(session: Session, round_id: int) -> TrainingJob | None:
    """The round's most recently queued training job (a re-queued round has several), or None."""
    return session.scalars(
        select(TrainingJob).where(TrainingJob.round_id == round_id).order_by(TrainingJob.id.desc()).limit(1)
    ).first()
