"""Types shared by the API schemas: bounded names and texts, JSON objects, ids and pages."""

from __future__ import annotations

import math
from typing import Annotated, Any, Generic, TypeVar

from pydantic import AfterValidator, BaseModel, ConfigDict, Field, StringConstraints

MAX_INT32 = 2**31 - 1  # largest value of an INTEGER column on PostgreSQL

# A name: 1-128 printable characters after trimming (no control characters).
Name = Annotated[str, StringConstraints(strip_whitespace=True, min_length=1, max_length=128, pattern=r"^[^\x00-\x1f\x7f]+$")]
# Free text without NUL bytes (PostgreSQL refuses them), at most 10 000 characters.
Text = Annotated[str, StringConstraints(max_length=10_000, pattern=r"^[^\x00]*$")]
# A non-empty free text.
NonEmptyText = Annotated[str, StringConstraints(strip_whitespace=True, min_length=1, max_length=10_000, pattern=r"^[^\x00]+$")]
Id = Annotated[int, Field(ge=1, le=MAX_INT32)]  # ids are INTEGER columns
FrameIndex = Annotated[int, Field(ge=0, le=MAX_INT32, description="Frame index, 0-based")]


def _finite(value: Any, path: str = "") -> None:
    if isinstance(value, float) and not math.isfinite(value):
        raise ValueError(f"{path or 'value'} must be a finite number, got {value}")
    if isinstance(value, dict):
        for k, v in value.items():
            _finite(v, f"{path}.{k}" if path else str(k))
    elif isinstance(value, list):
        for i, v in enumerate(value):
            _finite(v, f"{path}[{i}]")


def _finite_json(value: dict[str, Any]) -> dict[str, Any]:
    _finite(value)
    return value


# A JSON object whose numbers are all finite (JSON has no NaN or infinity).
JsonObject = Annotated[dict[str, Any], AfterValidator(_finite_json)]

T = TypeVar("T")


class Page(BaseModel, Generic[T]):
    """One page of a list route."""

    items: list[T]
    total: int = Field(description="Items matching the filters, over all pages")
    offset: int = Field(description="Items skipped before this page")
    limit: int = Field(description="Page size asked for")


class PublicModel(BaseModel):
    """Base of the response schemas: built from ORM rows."""

    model_config = ConfigDict(from_attributes=True)
