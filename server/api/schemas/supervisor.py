"""The supervisor page's overview: every station, experiment, study (and, for an admin, user)."""

from __future__ import annotations

import datetime as dt

from pydantic import BaseModel


class Rate(BaseModel):
    """An estimate with its 95% interval."""

    estimate: float
    low: float
    high: float


class LoopWindowPublic(BaseModel):
    """A live station's loop timing over the last minute."""

    window_s: float  # seconds covered (less while the station is younger than a minute)
    ticks: int
    late_p99_ms: float | None  # 99th percentile of tick lateness (ms); null: no tick ran
    late_ticks: int
    dropped_ticks: int
    stall_ticks: int
    camera_hz: float  # camera frame sets the station published per second (Hz)


class StationCard(BaseModel):
    """One station: who drives it, what it does now and how healthy its loop is."""

    id: int
    name: str
    backend: str
    live: bool  # running in this server
    operator: str | None
    control_hz: float | None
    running: bool
    episode_id: int | None
    mode: str | None
    phase: str | None
    clutch: bool
    elapsed_s: float
    frame: int
    interventions: int  # in the current (or last) episode
    checkpoint: str | None  # the policy it runs (or will run next)
    round_id: int | None
    last_outcome: str | None
    last_error: str | None
    window: LoopWindowPublic | None
    trouble: list[str]  # why the station needs a look (empty: none)


class RoundRow(BaseModel):
    """One round against its budget, its episodes by outcome and its frames by segment kind."""

    id: int
    index: int
    status: str
    budget: int  # frames
    charged: int  # frames
    overspend: int  # frames
    episodes: dict[str, int]  # success / failure / aborted / incomplete / recording / excluded
    composition: dict[str, int]  # demo / recovery / correction frames (operator's labels win)


class JobRow(BaseModel):
    """One training job: state, loss history and, when it failed, its error."""

    id: int
    round_index: int | None
    status: str
    step: float | None
    loss: float | None
    error: str | None
    losses: list[tuple[float, float]]  # (step, loss), at most LOSS_POINTS of them


class MilestoneRate(Rate):
    """Share of trials that reached at least one milestone."""

    name: str


class EvaluationRow(BaseModel):
    """One evaluation: success, progress and milestone rates with 95% intervals."""

    id: int
    round_index: int | None
    checkpoint_id: int | None
    status: str
    trials: int
    success: Rate | None  # Wilson
    progress: Rate | None  # Student-t, sub-tasks
    recoveries_mean: float | None  # self-recoveries per trial
    milestones: list[MilestoneRate]
    profile: list[MilestoneRate]  # per sub-task k: share of trials that completed at least k sub-tasks (Wilson)


class CurvePointPublic(BaseModel):
    """One round's evaluated policy on the scaling curve."""

    round_index: int
    human_frames: int
    trials: int
    success: Rate
    progress: Rate


class AxisPublic(BaseModel):
    """A figure's axis as the page draws it: range and labelled ticks (``server.training.curves.nice_axis``)."""

    lo: float
    hi: float
    ticks: list[tuple[float, str]]  # (value, label); no two labels alike


class ExperimentCard(BaseModel):
    """One experiment with its rounds, jobs, evaluations and scaling curve."""

    id: int
    name: str
    protocol: str
    status: str
    task: str
    subtasks: list[str]
    round_budget: int
    num_rounds: int
    study: str | None  # the study it belongs to (``rac study run``), if any
    arm: str | None
    rounds: list[RoundRow]
    jobs: list[JobRow]
    evaluations: list[EvaluationRow]
    curve: list[CurvePointPublic]


class StudyArm(BaseModel):
    """One arm of a study and how far it got."""

    arm: str
    experiment_id: int
    rounds_done: int  # rounds trained (round 0 included)
    rounds_total: int  # rounds it will run (round 0 included)
    newest_success: Rate | None  # its newest round's evaluated success rate


class StudyProgress(BaseModel):
    """A study (its experiments in the DB) and its arms' progress."""

    name: str
    arms: list[StudyArm]
    done: int  # rounds done over all arms
    total: int


class UserRow(BaseModel):
    """A user as an admin sees it on the page."""

    id: int
    name: str
    role: str
    is_active: bool


class TokenRow(BaseModel):
    """A token's metadata (never its secret or its hash)."""

    id: int
    user: str
    name: str
    created_at: dt.datetime
    last_used_at: dt.datetime | None
    revoked: bool


class Viewer(BaseModel):
    """Who the page is signed in as."""

    name: str
    role: str


class Overview(BaseModel):
    """Everything the supervisor page shows, in one response (it polls this)."""

    generated_at: dt.datetime
    viewer: Viewer
    console_url: str  # where the viser console runs (the page's way back)
    stations: list[StationCard]
    experiments: list[ExperimentCard]
    curve_x: AxisPublic  # the x-axis (cumulative human frames) of the success and progress figures
    studies: list[StudyProgress]
    users: list[UserRow] | None  # admins only
    tokens: list[TokenRow] | None  # admins only
