"""How the station loop runs and what it runs: the loop's configuration, an episode's spec, and
the episode time limit's defaults."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from rac_core.arbitration import ArbitrationMode
from rac_core.runtime import ChunkRunnerConfig

# The episode time limit's defaults, the one home of both: a setting (Settings.max_episode_s, a
# CollectPlan's, a rollout's) passes its value down to StationConfig.max_episode_s and the sim.
EPISODE_LIMIT_S = 60.0  # default time limit of an episode (s): scripted collection, rollouts, the simulator
LIVE_EPISODE_LIMIT_S = 120.0  # default on a live station, where a person drives (s)


@dataclass(frozen=True)
class StationConfig:
    """How the loop runs."""

    control_hz: float = 60.0  # tick rate (Hz); must match the backend's control rate
    record_camera_hz: float = 15.0  # rate at which camera frames are recorded and published (Hz)
    max_episode_s: float = EPISODE_LIMIT_S  # an episode that runs this long ends as a failure (s)
    realtime: bool = True  # sleep to nominal tick times; False: back-to-back ticks, virtual clock
    chunk_wait_s: float = 10.0  # headless mode: longest wait for a chunk before counting a stall (s)
    runner: ChunkRunnerConfig = field(default_factory=ChunkRunnerConfig)  # chunk request point
    control_nice: int | None = -10  # nice level the loop thread asks for in real-time mode (None: leave it)


@dataclass(frozen=True)
class EpisodeSpec:
    """What to run: mode, seed and the identity the recorder files it under."""

    mode: ArbitrationMode
    seed: int | None = None
    episode_id: int | None = None  # the DB episode this run records into (None: not recorded)
    max_episode_s: float | None = None  # overrides StationConfig.max_episode_s
    metadata: dict[str, Any] = field(default_factory=dict)  # free-form, passed to subscribers
