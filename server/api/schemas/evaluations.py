"""Evaluation schemas."""

from __future__ import annotations

import datetime as dt
from typing import Any

from pydantic import BaseModel, Field, computed_field

from rac_core.vocabulary import EvaluationStatus
from server.api.schemas.common import PublicModel


class TrialPublic(PublicModel):
    """One seeded evaluation rollout."""

    id: int
    seed: int
    progress: int
    milestone: int | None = Field(
        description="Index of the furthest milestone reached (-1: none; null: not tracked)"
    )
    success: bool
    recoveries: int
    length: int


class MilestoneRate(BaseModel):
    """The share of trials that got at least as far as a milestone, with its 95% Wilson interval."""

    rate: float
    low: float
    high: float


class EvaluationPublic(PublicModel):
    """An evaluation without its trials (list view)."""

    id: int
    checkpoint_id: int | None
    experiment_id: int | None
    num_trials: int
    seed: int
    status: EvaluationStatus
    summary: dict[str, Any]
    created_at: dt.datetime


class EvaluationDetail(EvaluationPublic):
    """An evaluation with its trials."""

    trials: list[TrialPublic]

    @computed_field(description="Milestone name -> share of the trials (those that tracked their furthest "
                                "milestone) that got at least that far, with its 95% Wilson interval; the same "
                                "shape as the summary's `milestones`, and empty when no trial tracked one")
    @property
    def milestones(self) -> dict[str, MilestoneRate]:
        """Milestone rates of the trials that tracked their furthest milestone."""
        return milestone_rates_of([t.milestone for t in self.trials])


def milestone_rates_of(furthest: list[int | None]) -> dict[str, MilestoneRate]:
    """Milestone name -> rate among the trials that tracked one (``None`` left out; so is an index no
    milestone has)."""
    if all(f is None for f in furthest):
        return {}
    from rac_core.evaluation import milestone_rates
    from rac_core.sim.milestones import MILESTONES  # the simulator, loaded only once there is something to name

    tracked = [f for f in furthest if f is not None and -1 <= f < len(MILESTONES)]
    return {name: MilestoneRate(rate=i.estimate, low=i.low, high=i.high)
            for name, i in milestone_rates(tracked, MILESTONES).items()}
