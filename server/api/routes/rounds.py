"""Rounds: everyone reads; supervisors open and close them."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Body, status

from server.api.deps import AnyUser, PageDep, PathId, SessionDep, Supervisor
from server.api.errors import ERROR_RESPONSES
from server.api.routes._pages import to_page
from server.api.schemas.common import Page
from server.api.schemas.rounds import BudgetSummaryPublic, RoundOpen, RoundPublic
from storage.repositories import budget
from storage.repositories import experiments as experiments_repo

router = APIRouter(tags=["rounds"], responses=ERROR_RESPONSES)


@router.get("/experiments/{experiment_id}/rounds", response_model=Page[RoundPublic])
def list_rounds(experiment_id: PathId, session: SessionDep, _: AnyUser, page: PageDep) -> Page[RoundPublic]:
    """The experiment's rounds in index order."""
    result = experiments_repo.list_rounds(session, experiment_id, offset=page.offset, limit=page.limit)
    return to_page(RoundPublic, result)


@router.post(
    "/experiments/{experiment_id}/rounds", response_model=RoundPublic, status_code=status.HTTP_201_CREATED
)
def open_round(
    experiment_id: PathId,
    session: SessionDep,
    _: Supervisor,
    body: Annotated[RoundOpen | None, Body()] = None,
) -> RoundPublic:
    """Open the next round (409 while the previous one is still collecting or all rounds exist)."""
    rnd = budget.open_round(session, experiment_id, budget=body.budget if body else None)
    return RoundPublic.model_validate(rnd)


@router.get("/rounds/{round_id}", response_model=RoundPublic)
def get_round(round_id: PathId, session: SessionDep, _: AnyUser) -> RoundPublic:
    """One round."""
    return RoundPublic.model_validate(budget.get_round(session, round_id))


@router.post("/rounds/{round_id}/close", response_model=RoundPublic)
def close_round(round_id: PathId, session: SessionDep, _: Supervisor) -> RoundPublic:
    """Close a collecting round by hand (409 if it is not collecting)."""
    return RoundPublic.model_validate(budget.close_round(session, round_id))


@router.get("/rounds/{round_id}/budget", response_model=BudgetSummaryPublic)
def budget_summary(round_id: PathId, session: SessionDep, _: AnyUser) -> BudgetSummaryPublic:
    """Budget, charged and remaining frames, overspend, and episode counts of a round."""
    return BudgetSummaryPublic.model_validate(budget.budget_summary(session, round_id))
