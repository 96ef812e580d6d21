"""Checkpoints: everyone reads; supervisors register them."""

from __future__ import annotations

from fastapi import APIRouter, status

from server.api.deps import AnyUser, FilterId, PageDep, PathId, SessionDep, Supervisor
from server.api.errors import ERROR_RESPONSES
from server.api.routes._pages import to_page
from server.api.schemas.checkpoints import CheckpointCreate, CheckpointPublic
from server.api.schemas.common import Page
from storage.repositories import checkpoints as repo

router = APIRouter(prefix="/checkpoints", tags=["checkpoints"], responses=ERROR_RESPONSES)


@router.get("", response_model=Page[CheckpointPublic])
def list_checkpoints(
    session: SessionDep, _: AnyUser, page: PageDep, experiment_id: FilterId = None, round_id: FilterId = None
) -> Page[CheckpointPublic]:
    """Checkpoints, optionally of one experiment or round."""
    result = repo.list_checkpoints(
        session, experiment_id=experiment_id, round_id=round_id, offset=page.offset, limit=page.limit
    )
    return to_page(CheckpointPublic, result)


@router.post("", response_model=CheckpointPublic, status_code=status.HTTP_201_CREATED)
def create_checkpoint(body: CheckpointCreate, session: SessionDep, _: Supervisor) -> CheckpointPublic:
    """Register a checkpoint artifact (404 for an unknown experiment or round, 409 for a round of another one)."""
    return CheckpointPublic.model_validate(repo.create_checkpoint(session, **body.model_dump()))


@router.get("/{checkpoint_id}", response_model=CheckpointPublic)
def get_checkpoint(checkpoint_id: PathId, session: SessionDep, _: AnyUser) -> CheckpointPublic:
    """One checkpoint."""
    return CheckpointPublic.model_validate(repo.get_checkpoint(session, checkpoint_id))
