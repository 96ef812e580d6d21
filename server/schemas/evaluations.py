"""Evaluation schemas."""

from __future__ import annotations

import datetime as dt
from typing import Any

from rac_core.vocabulary import EvaluationStatus
from server.schemas.common import PublicModel


class TrialPublic(PublicModel):
    """One seeded evaluation rollout."""

    id: int
    seed: int
    progress: int
    success: bool
    recoveries: int
    length: int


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
