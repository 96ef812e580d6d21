"""Training job schemas."""

from __future__ import annotations

import datetime as dt
from typing import Any

from pydantic import BaseModel, ConfigDict, Field

from rac_core.vocabulary import JobStatus
from server.api.schemas.common import Id, JsonObject, PublicModel


class JobCreate(BaseModel):
    """Queue a training run."""

    model_config = ConfigDict(
        json_schema_extra={"examples": [{"experiment_id": 1, "round_id": 2, "config": {"steps": 20000}}]}
    )
    experiment_id: Id
    round_id: Id | None = None
    config: JsonObject = Field(default_factory=dict)


class JobPublic(PublicModel):
    """A training job as the API returns it."""

    id: int
    experiment_id: int
    round_id: int | None
    status: JobStatus
    config: dict[str, Any]
    claimed_by: str | None
    heartbeat_at: dt.datetime | None
    progress: dict[str, Any]
    attempts: int
    error: str | None
    checkpoint_id: int | None
    created_at: dt.datetime
    started_at: dt.datetime | None
    finished_at: dt.datetime | None
