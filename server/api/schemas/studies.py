"""Studies (``rac study run``): which the DB holds, how far each got, and each one's report."""

from __future__ import annotations

import datetime as dt
from typing import Any

from pydantic import BaseModel, ConfigDict

from server.study.state import StudyState


class StudyArmRounds(BaseModel):
    """One arm of a study and the rounds its report holds."""

    arm: str
    rounds_done: int  # rounds in the report (round 0, the shared pi_0, included)
    rounds_total: int  # rounds it will run (round 0 included)


class StudySummary(BaseModel):
    """A study whose report is in the DB: when it was last written and how far the arms got."""

    name: str
    updated_at: dt.datetime  # when the report was last written (after a step, or at the study's end)
    complete: bool  # every step done and the figures drawn
    state: StudyState  # running while its runner beats (server.study.state)
    heartbeat_at: dt.datetime | None  # the runner's last sign of life (None: it never beat)
    arms: list[StudyArmRounds]
    rounds_done: int  # over every arm
    rounds_total: int


class StudyReportBody(BaseModel):
    """A study's report, exactly as ``DIR/report.json`` holds it (while the study runs: the steps done
    so far, and every figure's ``file`` is null: the PNGs are drawn at the end)."""

    model_config = ConfigDict(json_schema_extra={"examples": [{
        "study": "quick", "config": {"name": "quick", "arms": ["rac"]}, "experiments": {"round-0": 1, "rac": 2},
        "rows": [{"arm": "rac", "round": 0, "human_frames": 600, "success": 0.5}],
        "findings": [{"finding": "Success grows with self-recoveries per rollout", "verdict": "not testable"}],
        "figures": {"scaling": {"file": "scaling.png", "data": {}}}}]})

    study: str
    config: dict[str, Any]
    experiments: dict[str, int]  # arm (and "round-0") -> experiment id
    rows: list[dict[str, Any]]  # the table: one row per arm and round
    findings: list[dict[str, Any]]  # the paper's findings, each with its numbers and verdict
    figures: dict[str, dict[str, Any]]  # figure name -> {"file": PNG name or null, "data": what it plots}
