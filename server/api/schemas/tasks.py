"""Task schemas."""

from __future__ import annotations

import datetime as dt

from pydantic import BaseModel, ConfigDict, Field, field_validator

from server.api.schemas.common import Name, PublicModel, Text


UNIQUE = {"uniqueItems": True}  # the spec says what _unique enforces, so clients (and fuzzers) know


def _unique(names: list[str] | None) -> list[str] | None:
    if names is not None and len(set(names)) != len(names):
        raise ValueError("sub-task names must be unique")
    return names


class TaskCreate(BaseModel):
    """A new task: a unique name and its ordered, unique sub-task names."""

    model_config = ConfigDict(
        json_schema_extra={
            "examples": [
                {
                    "name": "shirt-hanging",
                    "description": "Bimanual: pick up a shirt, hang it on a hanger, put it on the rack",
                    "subtasks": ["pick_hanger", "insert_hanger", "hang_on_rack"],
                }
            ]
        }
    )
    name: Name
    description: Text = ""
    subtasks: list[Name] = Field(min_length=1, max_length=64, description="Ordered sub-task names",
                                 json_schema_extra=UNIQUE)

    _check = field_validator("subtasks")(_unique)


class TaskUpdate(BaseModel):
    """Changes to a task; sub-tasks may change only while no experiment uses it."""

    model_config = ConfigDict(json_schema_extra={"examples": [{"description": "Longer description"}]})
    name: Name | None = None
    description: Text | None = None
    subtasks: list[Name] | None = Field(None, min_length=1, max_length=64, json_schema_extra=UNIQUE)

    _check = field_validator("subtasks")(_unique)


class TaskPublic(PublicModel):
    """A task as the API returns it."""

    id: int
    name: str
    description: str
    subtasks: list[str]
    created_at: dt.datetime
