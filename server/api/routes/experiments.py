"""Experiments: everyone reads, supervisors create and change."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Query, status

from rac_core.vocabulary import ExperimentStatus, Protocol
from server.api.deps import AnyUser, FilterId, PageDep, PathId, SessionDep, Supervisor
from server.api.errors import ERROR_RESPONSES
from server.api.routes._pages import to_page
from server.api.schemas.common import Page
from server.api.schemas.experiments import ExperimentCreate, ExperimentPublic, ExperimentUpdate
from storage.repositories import experiments as repo

router = APIRouter(prefix="/experiments", tags=["experiments"], responses=ERROR_RESPONSES)


@router.get("", response_model=Page[ExperimentPublic])
def list_experiments(
    session: SessionDep,
    _: AnyUser,
    page: PageDep,
    task_id: FilterId = None,
    protocol: Annotated[Protocol | None, Query()] = None,
    status: Annotated[ExperimentStatus | None, Query()] = None,
) -> Page[ExperimentPublic]:
    """Experiments, optionally of one task, protocol or status."""
    result = repo.list_experiments(
        session, task_id=task_id, protocol=protocol, status=status, offset=page.offset, limit=page.limit
    )
    return to_page(ExperimentPublic, result)


@router.post("", response_model=ExperimentPublic, status_code=status.HTTP_201_CREATED)
def create_experiment(body: ExperimentCreate, session: SessionDep, _: Supervisor) -> ExperimentPublic:
    """Create an experiment on a task (404 for an unknown task, 409 if the name is taken)."""
    exp = repo.create_experiment(session, **body.model_dump())
    return ExperimentPublic.model_validate(exp)


@router.get("/{experiment_id}", response_model=ExperimentPublic)
def get_experiment(experiment_id: PathId, session: SessionDep, _: AnyUser) -> ExperimentPublic:
    """One experiment."""
    return ExperimentPublic.model_validate(repo.get_experiment(session, experiment_id))


@router.patch("/{experiment_id}", response_model=ExperimentPublic)
def update_experiment(
    experiment_id: PathId, body: ExperimentUpdate, session: SessionDep, _: Supervisor
) -> ExperimentPublic:
    """Rename an experiment, change its status or replace its config."""
    exp = repo.update_experiment(session, experiment_id, **body.model_dump(exclude_none=True))
    return ExperimentPublic.model_validate(exp)
