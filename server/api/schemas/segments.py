"""Segment schemas."""

from __future__ import annotations

import datetime as dt

from pydantic import BaseModel, ConfigDict, Field

from rac_core.vocabulary import LabeledBy, SegmentKind
from server.api.schemas.common import FrameIndex, PublicModel, StrictFloat


class SegmentCreate(BaseModel):
    """A label for frames ``first_frame..last_frame`` (inclusive) of an episode."""

    model_config = ConfigDict(
        json_schema_extra={"examples": [{"kind": "recovery", "first_frame": 120, "last_frame": 180}]}
    )
    kind: SegmentKind
    first_frame: FrameIndex
    last_frame: FrameIndex
    labeled_by: LabeledBy = LabeledBy.OPERATOR
    score: StrictFloat | None = Field(None, description="Labeller's score of the split (finite)")


class SegmentUpdate(BaseModel):
    """Changes to a segment label."""

    # an update of SegmentCreate's example segment (frames 120..180): its start stays before its end
    model_config = ConfigDict(json_schema_extra={"examples": [{"kind": "correction", "first_frame": 150}]})
    kind: SegmentKind | None = None
    first_frame: FrameIndex | None = None
    last_frame: FrameIndex | None = None
    score: StrictFloat | None = None


class SegmentPublic(PublicModel):
    """A segment as the API returns it."""

    id: int
    episode_id: int
    kind: SegmentKind
    first_frame: int
    last_frame: int
    labeled_by: LabeledBy
    score: float | None
    created_at: dt.datetime
