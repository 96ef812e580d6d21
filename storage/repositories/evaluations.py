"""Evaluations: seeded trials of a checkpoint and their summary."""

from __future__ import annotations

import datetime as dt
from typing import Any

from sqlalchemy import select
from sqlalchemy.orm import Session, selectinload

from rac_core.errors import Conflict, InvalidInput, NotFound
from rac_core.vocabulary import EvaluationStatus
from storage.models import Evaluation, EvaluationTrial, utcnow
from storage.repositories.checkpoints import get_checkpoint
from storage.repositories.common import Page, check_milestone, flush, paginate
from storage.repositories.experiments import get_experiment


def create_evaluation(
    session: Session,
    *,
    num_trials: int,
    checkpoint_id: int | None = None,
    experiment_id: int | None = None,
    seed: int = 0,
) -> Evaluation:
    """Start an evaluation of a checkpoint (its experiment is filled in from the checkpoint)."""
    if num_trials < 1:
        raise InvalidInput(f"num_trials must be >= 1, got {num_trials}", field="num_trials")
    if checkpoint_id is not None:
        ckpt = get_checkpoint(session, checkpoint_id)
        if experiment_id is not None and experiment_id != ckpt.experiment_id:
            raise Conflict(
                f"checkpoint {checkpoint_id} belongs to experiment {ckpt.experiment_id}, not {experiment_id}",
                checkpoint_id=checkpoint_id,
            )
        experiment_id = ckpt.experiment_id
    elif experiment_id is not None:
        get_experiment(session, experiment_id)
    evaluation = Evaluation(
        checkpoint_id=checkpoint_id,
        experiment_id=experiment_id,
        num_trials=num_trials,
        seed=seed,
        status=EvaluationStatus.RUNNING,
    )
    session.add(evaluation)
    flush(session, "evaluation")
    return evaluation


def add_trial(
    session: Session,
    evaluation_id: int,
    *,
    seed: int,
    progress: int,
    success: bool,
    length: int,
    recoveries: int = 0,
    milestone: int | None = None,
) -> EvaluationTrial:
    """Record one trial of a running evaluation.

    ``milestone``: index of the furthest milestone the rollout reached (-1: none; ``None``: not
    tracked, e.g. not a simulated rollout).
    """
    evaluation = get_evaluation(session, evaluation_id)
    if evaluation.status != EvaluationStatus.RUNNING:
        raise Conflict(f"evaluation {evaluation_id} is {evaluation.status.value}", evaluation_id=evaluation_id)
    check_milestone(milestone)
    trial = EvaluationTrial(
        evaluation_id=evaluation_id, seed=seed, progress=progress, success=success, length=length,
        recoveries=recoveries, milestone=milestone,
    )
    session.add(trial)
    flush(session, f"trial of evaluation {evaluation_id}")
    return trial


def finish_evaluation(
    session: Session, evaluation_id: int, *, summary: dict[str, Any], status: EvaluationStatus = EvaluationStatus.COMPLETE
) -> Evaluation:
    """Store the summary (success rate, intervals) and end a running evaluation."""
    evaluation = get_evaluation(session, evaluation_id)
    if evaluation.status != EvaluationStatus.RUNNING:
        raise Conflict(f"evaluation {evaluation_id} is already {evaluation.status.value}", evaluation_id=evaluation_id)
    evaluation.summary = dict(summary)
    evaluation.status = EvaluationStatus(status)
    flush(session, f"evaluation {evaluation_id}")
    return evaluation


INTERRUPTED_SUMMARY = {"error": "interrupted"}  # what an evaluation that did not run to its end is left with


def fail_running(session: Session, *, older_than: dt.timedelta | None = None) -> list[int]:
    """Mark evaluations left ``running`` as ``failed`` (summary ``{"error": "interrupted"}``); returns their ids.

    For crash recovery: an evaluation whose process died stays ``running`` forever, since only
    that process ends it. Its recorded trials are kept. Evaluations have no heartbeat, so one
    that a live ``rac eval`` is running now would be failed too (its next trial is then refused);
    ``older_than`` spares those created within that time.
    """
    stmt = select(Evaluation).where(Evaluation.status == EvaluationStatus.RUNNING).order_by(Evaluation.id)
    if older_than is not None:
        stmt = stmt.where(Evaluation.created_at < utcnow() - older_than)
    if session.get_bind().dialect.name == "postgresql":
        stmt = stmt.with_for_update(skip_locked=True)
    ids = []
    for evaluation in session.scalars(stmt):
        evaluation.status = EvaluationStatus.FAILED
        evaluation.summary = dict(INTERRUPTED_SUMMARY)
        ids.append(evaluation.id)
    flush(session, "interrupted evaluations")
    return ids


def get_evaluation(session: Session, evaluation_id: int) -> Evaluation:
    """The evaluation with this id (trials loaded), or NotFound."""
    evaluation = session.scalar(
        select(Evaluation).where(Evaluation.id == evaluation_id).options(selectinload(Evaluation.trials))
    )
    if evaluation is None:
        raise NotFound(f"evaluation {evaluation_id} does not exist", evaluation_id=evaluation_id)
    return evaluation


def list_evaluations(
    session: Session,
    *,
    experiment_id: int | None = None,
    checkpoint_id: int | None = None,
    status: EvaluationStatus | None = None,
    offset: int = 0,
    limit: int = 50,
) -> Page[Evaluation]:
    """Evaluations by id (without trials), optionally filtered."""
    stmt = select(Evaluation).order_by(Evaluation.id)
    if experiment_id is not None:
        stmt = stmt.where(Evaluation.experiment_id == experiment_id)
    if checkpoint_id is not None:
        stmt = stmt.where(Evaluation.checkpoint_id == checkpoint_id)
    if status is not None:
        stmt = stmt.where(Evaluation.status == status)
    return paginate(session, stmt, offset=offset, limit=limit)
