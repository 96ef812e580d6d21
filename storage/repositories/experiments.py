"""Experiments: one task, one protocol, a per-round frame budget and a number of rounds."""

from __future__ import annotations

from typing import Any

from sqlalchemy import select
from sqlalchemy.orm import Session

from rac_core.errors import Conflict, InvalidInput, NotFound
from rac_core.text import check_name
from rac_core.vocabulary import ExperimentStatus, Protocol
from storage.models import Experiment, Round
from storage.repositories.common import Page, flush, paginate
from storage.repositories.tasks import get_task


def _check_name_free(session: Session, name: str, *, except_id: int | None = None) -> None:
    """InvalidInput when ``name`` is no name (rac_core.text), Conflict when another experiment has it."""
    check_name(name)
    other = session.scalar(select(Experiment.id).where(Experiment.name == name))
    if other is not None and other != except_id:
        raise Conflict(f"an experiment named {name!r} already exists (id {other})", experiment_id=other)


def create_experiment(
    session: Session,
    *,
    name: str,
    task_id: int,
    protocol: Protocol,
    round_budget: int,
    num_rounds: int,
    config: dict[str, Any] | None = None,
) -> Experiment:
    """Create an experiment on an existing task. Budget in frames per round (> 0), K >= 1 rounds."""
    get_task(session, task_id)
    if round_budget <= 0:
        raise InvalidInput(f"round_budget must be > 0 frames, got {round_budget}", field="round_budget")
    if num_rounds < 1:
        raise InvalidInput(f"num_rounds must be >= 1, got {num_rounds}", field="num_rounds")
    _check_name_free(session, name)
    exp = Experiment(
        name=name,
        task_id=task_id,
        protocol=Protocol(protocol),
        round_budget=round_budget,
        num_rounds=num_rounds,
        config=dict(config or {}),
        status=ExperimentStatus.ACTIVE,
    )
    session.add(exp)
    flush(session, f"experiment {name!r}")
    return exp


def get_experiment(session: Session, experiment_id: int) -> Experiment:
    """The experiment with this id, or NotFound."""
    exp = session.get(Experiment, experiment_id)
    if exp is None:
        raise NotFound(f"experiment {experiment_id} does not exist", experiment_id=experiment_id)
    return exp


def list_experiments(
    session: Session,
    *,
    task_id: int | None = None,
    protocol: Protocol | None = None,
    status: ExperimentStatus | None = None,
    offset: int = 0,
    limit: int = 50,
) -> Page[Experiment]:
    """Experiments by id, optionally filtered."""
    stmt = select(Experiment).order_by(Experiment.id)
    if task_id is not None:
        stmt = stmt.where(Experiment.task_id == task_id)
    if protocol is not None:
        stmt = stmt.where(Experiment.protocol == protocol)
    if status is not None:
        stmt = stmt.where(Experiment.status == status)
    return paginate(session, stmt, offset=offset, limit=limit)


def update_experiment(
    session: Session,
    experiment_id: int,
    *,
    name: str | None = None,
    status: ExperimentStatus | None = None,
    config: dict[str, Any] | None = None,
    round_budget: int | None = None,
) -> Experiment:
    """Rename, change status, replace the config or the per-round budget (frames) of an experiment."""
    exp = get_experiment(session, experiment_id)
    if round_budget is not None:
        if isinstance(round_budget, bool) or not isinstance(round_budget, int) or round_budget <= 0:
            raise InvalidInput(f"round_budget must be > 0 frames, got {round_budget}", field="round_budget")
        exp.round_budget = round_budget
    if name is not None and name != exp.name:
        _check_name_free(session, name, except_id=experiment_id)
        exp.name = name
    if status is not None:
        exp.status = ExperimentStatus(status)
    if config is not None:
        exp.config = dict(config)
    flush(session, f"experiment {experiment_id}")
    return exp


def list_rounds(session: Session, experiment_id: int, *, offset: int = 0, limit: int = 50) -> Page[Round]:
    """The experiment's rounds by index. NotFound for an unknown experiment."""
    get_experiment(session, experiment_id)
    stmt = select(Round).where(Round.experiment_id == experiment_id).order_by(Round.index)
    return paginate(session, stmt, offset=offset, limit=limit)
