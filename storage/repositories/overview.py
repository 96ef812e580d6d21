"""Which experiments' data the supervisor's page shows has changed: a few aggregates, nothing per row.

The page polls every couple of seconds while most of a campaign's data stands still; reading every
experiment's rounds, episodes, segments, jobs and evaluations again each time would cost the server
far more than the page is worth (a training job's heartbeat alone changes one experiment every few
seconds). ``change_marks`` is eight GROUP BY queries, each grouped by experiment, whose counts,
sums and maxima move whenever a row is added, deleted or updated in a way the page shows (a round
charged or closed, an episode finished or excluded, a segment relabelled, a job's heartbeat or
status, an evaluation's trial); the page's reader re-reads only the experiments whose marks moved.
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
    Task,
    TrainingJob,
)


def change_marks(session: Session) -> dict[int, tuple[Any, ...]]:
    """Experiment id -> aggregates of its rows that differ whenever what the page shows of it differs."""
    queries = (
        select(Experiment.id, Experiment.name, Experiment.status, Experiment.round_budget, Experiment.num_rounds,
               Experiment.config, Task.name, Task.subtasks).join(Task, Task.id == Experiment.task_id),
        select(Round.experiment_id, Round.status, func.count(), func.max(Round.id), func.sum(Round.charged),
               func.sum(Round.budget)).group_by(Round.experiment_id, Round.status),
        select(Round.experiment_id, Episode.status, Episode.outcome, Episode.excluded, func.count(),
               func.max(Episode.id), func.sum(Episode.human_frames))
        .join(Round, Round.id == Episode.round_id)
        .group_by(Round.experiment_id, Episode.status, Episode.outcome, Episode.excluded),
        select(Round.experiment_id, Segment.kind, Segment.labeled_by, func.count(), func.max(Segment.id),
               func.sum(Segment.last_frame - Segment.first_frame))
        .join(Episode, Episode.id == Segment.episode_id).join(Round, Round.id == Episode.round_id)
        .group_by(Round.experiment_id, Segment.kind, Segment.labeled_by),
        select(TrainingJob.experiment_id, TrainingJob.status, func.count(), func.max(TrainingJob.id),
               func.max(TrainingJob.heartbeat_at), func.max(TrainingJob.finished_at))
        .group_by(TrainingJob.experiment_id, TrainingJob.status),
        select(Evaluation.experiment_id, Evaluation.status, func.count(), func.max(Evaluation.id))
        .group_by(Evaluation.experiment_id, Evaluation.status),
        select(Evaluation.experiment_id, func.count(), func.max(EvaluationTrial.id))
        .join(Evaluation, Evaluation.id == EvaluationTrial.evaluation_id).group_by(Evaluation.experiment_id),
        select(Checkpoint.experiment_id, func.count(), func.max(Checkpoint.id)).group_by(Checkpoint.experiment_id),
    )
    marks: dict[int, list[Any]] = {}
    for table, query in enumerate(queries):
        for row in session.execute(query).all():
            if row[0] is None:  # an evaluation of no experiment: the page does not show it
                continue
            marks.setdefault(int(row[0]), []).append((table, *(_plain(v) for v in row[1:])))
    return {exp_id: tuple(sorted(rows, key=repr)) for exp_id, rows in marks.items()}


def _plain(value: Any) -> Any:
    """A value that compares (JSON columns come back as dicts and lists)."""
    return repr(value) if isinstance(value, (dict, list)) else value
