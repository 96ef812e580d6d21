"""Episode schemas."""

from __future__ import annotations

import datetime as dt
from typing import Any

from pydantic import BaseModel, ConfigDict, Field

from rac_core.vocabulary import EpisodeMode, EpisodeStatus, Outcome
from server.api.schemas.common import NonEmptyText, PublicModel


class EpisodePublic(PublicModel):
    """An episode as the API returns it (its frames are a separate download)."""

    id: int
    round_id: int
    station_id: int | None
    operator_id: int | None
    mode: EpisodeMode
    status: EpisodeStatus
    outcome: Outcome | None
    progress: int
    milestone: int | None = Field(
        description="Index of the furthest milestone reached (-1: none; null: not tracked, e.g. a real robot)"
    )
    failure_reason: str | None = Field(
        None, description="Why the episode failed as the station saw it (time limit, a controller fault); null otherwise"
    )
    length: int
    human_frames: int
    intervened: bool
    seed: int | None
    initial_config: dict[str, Any]
    policy_checkpoint_id: int | None
    excluded: bool
    exclude_reason: str | None
    started_at: dt.datetime
    ended_at: dt.datetime | None


class EpisodeExclude(BaseModel):
    """Why an episode is left out of training."""

    model_config = ConfigDict(json_schema_extra={"examples": [{"reason": "operator bumped the table at frame 212"}]})
    reason: NonEmptyText
