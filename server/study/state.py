"""Whether a study runs: its report says it is complete, or its runner's heartbeat says it is alive.

The runner's parent process beats every ``HEARTBEAT_S`` while it runs (``storage.repositories.studies.beat``);
a study that is not complete and has not beaten for ``STALE_AFTER_S`` was killed, crashed or lost its
machine, and ``rac study run --resume`` continues it.
"""

from __future__ import annotations

import datetime as dt
from typing import Literal

HEARTBEAT_S = 10.0  # how often a running study marks itself alive
STALE_AFTER_S = 60.0  # no heartbeat for this long: the study stopped (several missed beats, not one slow one)

StudyState = Literal["complete", "running", "stopped"]


def study_state(complete: bool, heartbeat_at: dt.datetime | None, now: dt.datetime) -> StudyState:
    """``complete`` when every step is done; ``running`` when the runner beat within STALE_AFTER_S;
    else ``stopped``."""
    if complete:
        return "complete"
    if heartbeat_at is not None and (now - heartbeat_at).total_seconds() <= STALE_AFTER_S:
        return "running"
    return "stopped"
