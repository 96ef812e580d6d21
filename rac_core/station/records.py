"""What the station loop reports: each tick's record, the episode's summary, the live snapshot,
the timing counters, and the subscriber interface that receives them."""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field

import numpy as np

from rac_core.arbitration import Event
from rac_core.backend import Observation, ToolPose
from rac_core.frame import Frame
from rac_core.station.config import EpisodeSpec
from rac_core.tally import LATENESS_BOUNDS_MS, Tally
from rac_core.vocabulary import Outcome


@dataclass
class TickRecord:
    """One tick as subscribers see it: the frame to record and the station's live state.

    ``frame`` is the record the recorder stores as it is (its cameras filled on the ticks whose
    camera frames are recorded); the other fields are the live state only the station's
    subscribers see.
    """

    frame: Frame
    episode_id: int | None
    observation: Observation  # the observation the action was chosen from
    record_cameras: bool  # True on ticks whose camera frames are recorded (record_camera_hz)
    stalled: bool  # the policy's next chunk was late: the robot held


LATE_WINDOW_TICKS = 36_000  # ticks whose lateness LoopStats.late_ms keeps (10 min at 60 Hz), for benchmarks


@dataclass
class LoopStats:
    """Timing counters of the loop over the whole run of the station, kept up to date every tick
    (a metrics scrape reads them from another thread; the loop only increments them)."""

    ticks: int = 0
    late_ticks: int = 0  # ticks that started more than LATE_TOLERANCE_S after their nominal time
    dropped_ticks: int = 0  # nominal tick slots skipped because the loop fell behind
    stall_ticks: int = 0  # policy ticks held because the next chunk was late
    # lateness of the newest LATE_WINDOW_TICKS ticks (ms), real-time mode: bounded, as the service
    # runs for days; the whole run's lateness is in the tally below
    late_ms: deque[float] = field(default_factory=lambda: deque(maxlen=LATE_WINDOW_TICKS))
    lateness: Tally = field(default_factory=lambda: Tally(LATENESS_BOUNDS_MS))  # late_ms bucketed (ms)


LATE_TOLERANCE_S = 0.002  # a tick starting this much after its nominal time counts as late (s)


@dataclass(frozen=True)
class EpisodeSummary:
    """How an episode ended, as the recorder and the API report it."""

    spec: EpisodeSpec
    outcome: Outcome
    aborted: bool
    end_event: Event | None
    progress: int
    length: int  # frames recorded
    human_frames: int
    intervened: bool
    interventions: int
    stall_ticks: int
    late_ticks: int
    dropped_ticks: int
    safety: dict[str, int]  # per safety limit, ticks it acted
    failure_reason: str | None
    policy_name: str | None


@dataclass(frozen=True)
class StationSnapshot:
    """The live state of the station, for the UI and the state stream (a copy; safe to keep)."""

    running: bool  # an episode is in progress
    episode_id: int | None
    mode: str | None
    phase: str | None
    clutch: bool
    subtask: int
    progress: int
    n_subtasks: int
    subtask_names: tuple[str, ...]
    frame: int  # frames of the current (or last) episode
    elapsed_s: float  # wall time since the episode started (s)
    late_ticks: int
    dropped_ticks: int
    stall_ticks: int
    interventions: int
    policy: str | None  # name of the policy that drives (or will drive the next episode)
    last_outcome: str | None  # outcome of the last finished episode
    last_error: str | None  # the last error the loop hit (an episode that crashed)
    # world poses of the tools' targets, per arm (the last applied action; before the first
    # episode, where the tools stand); empty when the loop has no RobotView
    tool_poses: tuple[ToolPose, ...] = ()
    # the robot model's qpos after the last tick (a read-only copy); None without a RobotView
    joint_positions: np.ndarray | None = None
    held: str | None = None  # why the robot waits for the operator's resume (Backend.hold_reason); None: it may move


class Subscriber:
    """Receives the loop's episodes and ticks; every method must return quickly (enqueue only)."""

    def on_episode_start(self, spec: EpisodeSpec, first: Observation) -> None:
        """A new episode began from observation ``first``."""

    def on_step(self, record: TickRecord) -> None:
        """One tick happened."""

    def on_episode_end(self, summary: EpisodeSummary) -> None:
        """The episode ended; no more ticks of it follow."""
