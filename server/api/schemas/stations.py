"""Station schemas."""

from __future__ import annotations

import datetime as dt
from typing import Literal

from pydantic import BaseModel, ConfigDict

from server.api.schemas.common import Id, Name, PublicModel


class StationCreate(BaseModel):
    """A new station."""

    model_config = ConfigDict(json_schema_extra={"examples": [{"name": "sim-1", "backend": "sim"}]})
    name: Name
    backend: Literal["sim", "robot"] = "sim"


class StationAssign(BaseModel):
    """Assign a user as the station's operator (null unassigns)."""

    model_config = ConfigDict(json_schema_extra={"examples": [{"user_id": 3}, {"user_id": None}]})
    user_id: Id | None


class StationPublic(PublicModel):
    """A station as the API returns it."""

    id: int
    name: str
    backend: str
    operator_id: int | None
    created_at: dt.datetime
