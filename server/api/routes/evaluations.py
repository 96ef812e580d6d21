"""Evaluations: everyone reads them with their trials."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Query

from rac_core.vocabulary import EvaluationStatus
from server.api.deps import AnyUser, FilterId, PageDep, PathId, SessionDep
from server.api.errors import ERROR_RESPONSES
from server.api.routes._pages import to_page
from server.api.schemas.common import Page
from server.api.schemas.evaluations import EvaluationDetail, EvaluationPublic
from storage.repositories import evaluations as repo

router = APIRouter(prefix="/evaluations", tags=["evaluations"], responses=ERROR_RESPONSES)


@router.get("", response_model=Page[EvaluationPublic])
def list_evaluations(
    session: SessionDep,
    _: AnyUser,
    page: PageDep,
    experiment_id: FilterId = None,
    checkpoint_id: FilterId = None,
    status: Annotated[EvaluationStatus | None, Query()] = None,
) -> Page[EvaluationPublic]:
    """Evaluations (summaries only), optionally filtered."""
    result = repo.list_evaluations(
        session,
        experiment_id=experiment_id,
        checkpoint_id=checkpoint_id,
        status=status,
        offset=page.offset,
        limit=page.limit,
    )
    return to_page(EvaluationPublic, result)


@router.get("/{evaluation_id}", response_model=EvaluationDetail)
def get_evaluation(evaluation_id: PathId, session: SessionDep, _: AnyUser) -> EvaluationDetail:
    """One evaluation with every trial."""
    return EvaluationDetail.model_validate(repo.get_evaluation(session, evaluation_id))
