"""Round and budget schemas."""

from __future__ import annotations

import datetime as dt

from pydantic import BaseModel, ConfigDict, Field

from rac_core.vocabulary import RoundStatus
from server.api.schemas.common import PositiveInt32, PublicModel


class RoundOpen(BaseModel):
    """Open the experiment's next round; the budget defaults to the protocol's rule."""

    model_config = ConfigDict(json_schema_extra={"examples": [{}, {"budget": 3000}]})
    budget: PositiveInt32 | None = Field(None, description="Frames this round may charge")


class RoundPublic(PublicModel):
    """A round as the API returns it."""

    id: int
    experiment_id: int
    index: int = Field(description="k; 0 is the demonstration round")
    status: RoundStatus
    budget: int = Field(description="Frames")
    charged: int = Field(description="Frames charged so far")
    opened_at: dt.datetime
    closed_at: dt.datetime | None


class BudgetSummaryPublic(PublicModel):
    """Where a round's budget stands (frames)."""

    round_id: int
    status: RoundStatus
    budget: int
    charged: int
    remaining: int = Field(description="Frames left, never negative")
    overspend: int = Field(description="Frames charged past the budget by episodes running at close")
    charged_episodes: int
    recording_episodes: int
