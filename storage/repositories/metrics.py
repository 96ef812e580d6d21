"""Aggregates a metrics scrape reads from the database: a few GROUP BY counts, nothing per row.

These are the numbers every station and worker of a deployment share (episodes, budgets,
training jobs); what one process measures itself (loop timing, latencies) never touches the DB.
"""

from __future__ import annotations

import datetime as dt
from dataclasses import dataclass
from typing import Any

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from rac_core.vocabulary import JobStatus
from storage.models import Episode, Round, TrainingJob


@dataclass(frozen=True)
class EpisodeCount:
    """Episodes of one experiment with one mode, status and outcome."""

    experiment_id: int
    mode: str
    status: str
    outcome: str  # "none" while an episode has no outcome yet
    count: int


@dataclass(frozen=True)
class RoundBudget:
    """A round's frame budget B and the frames charged to it so far."""

    experiment_id: int
    round_index: int
    status: str
    budget: int  # frames
    charged: int  # frames


@dataclass(frozen=True)
class RunningJob:
    """A training job a worker holds, with its last heartbeat and progress report."""

    job_id: int
    experiment_id: int
    worker: str
    heartbeat_at: dt.datetime | None
    progress: dict[str, Any]


def episode_counts(session: Session) -> list[EpisodeCount]:
    """Episodes per (experiment, mode, status, outcome)."""
    rows = session.execute(
        select(Round.experiment_id, Episode.mode, Episode.status, Episode.outcome, func.count())
        .join(Round, Episode.round_id == Round.id)
        .group_by(Round.experiment_id, Episode.mode, Episode.status, Episode.outcome)
    ).all()
    return [
        EpisodeCount(int(exp), str(mode), str(status), str(outcome) if outcome is not None else "none", int(n))
        for exp, mode, status, outcome, n in rows
    ]


def round_budgets(session: Session) -> list[RoundBudget]:
    """Budget and charged frames of every round."""
    rows = session.execute(
        select(Round.experiment_id, Round.index, Round.status, Round.budget, Round.charged).order_by(Round.id)
    ).all()
    return [RoundBudget(int(e), int(i), str(s), int(b), int(c)) for e, i, s, b, c in rows]


def job_states(session: Session) -> dict[str, int]:
    """Training jobs per status (every status present, zero where none)."""
    counts = {status.value: 0 for status in JobStatus}
    for status, n in session.execute(select(TrainingJob.status, func.count()).group_by(TrainingJob.status)).all():
        counts[str(status)] = int(n)
    return counts


def running_jobs(session: Session) -> list[RunningJob]:
    """The jobs workers hold right now."""
    rows = session.scalars(select(TrainingJob).where(TrainingJob.status == JobStatus.RUNNING).order_by(TrainingJob.id))
    return [
        RunningJob(job.id, job.experiment_id, job.claimed_by or "", job.heartbeat_at, dict(job.progress or {}))
        for job in rows
    ]
