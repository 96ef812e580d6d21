"""Whether anything the supervisor's page shows has changed: a few aggregates, nothing per row.

The page polls every couple of seconds while the campaign's data mostly stands still; reading
every experiment's rounds, episodes, segments, jobs and evaluations again each time would cost
the server far more than the page is worth. ``change_marks`` is a handful of GROUP BY counts,
sums and maxima that move whenever a row is added, deleted or updated in a way the page shows
(a round charged or closed, an episode finished or excluded, a segment relabelled, a job's
heartbeat or status, an evaluation's trial); the page's reader compares it with the last one.
"""

from __future__ import annotations

from typing import Any

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from storage.models import (
    Checkpoint,
    Episode,
    Evaluation,
    EvaluationTrial,
    Experiment,
    Round,
    Segment,
    Station,
    Task,
    TrainingJob,
)


def change_marks(session: Session) -> tuple[Any, ...]:
    """Aggregates that differ whenever the experiments' data the supervisor page shows differs."""
    queries = (
        select(func.count(), func.max(Experiment.id), func.max(Task.id)).select_from(Experiment)
        .join(Task, Task.id == Experiment.task_id),
        select(Experiment.status, func.count()).group_by(Experiment.status).order_by(Experiment.status),
        select(Round.status, func.count(), func.max(Round.id), func.sum(Round.charged), func.sum(Round.budget))
        .group_by(Round.status).order_by(Round.status),
        select(Episode.status, Episode.outcome, Episode.excluded, func.count(), func.max(Episode.id),
               func.sum(Episode.human_frames)).group_by(Episode.status, Episode.outcome, Episode.excluded)
        .order_by(Episode.status, Episode.outcome, Episode.excluded),
        select(Segment.kind, Segment.labeled_by, func.count(), func.max(Segment.id),
               func.sum(Segment.last_frame - Segment.first_frame)).group_by(Segment.kind, Segment.labeled_by)
        .order_by(Segment.kind, Segment.labeled_by),
        select(TrainingJob.status, func.count(), func.max(TrainingJob.id), func.max(TrainingJob.heartbeat_at),
               func.max(TrainingJob.finished_at)).group_by(TrainingJob.status).order_by(TrainingJob.status),
        select(Evaluation.status, func.count(), func.max(Evaluation.id)).group_by(Evaluation.status)
        .order_by(Evaluation.status),
        select(func.count(), func.max(EvaluationTrial.id)).select_from(EvaluationTrial),
        select(func.count(), func.max(Checkpoint.id)).select_from(Checkpoint),
        select(func.count(), func.max(Station.id)).select_from(Station),
    )
    return tuple(tuple(tuple(row) for row in session.execute(q).all()) for q in queries)
