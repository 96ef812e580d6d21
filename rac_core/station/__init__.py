"""The station's control loop: every tick decide who drives, filter the action, apply it, publish it.

One :class:`StationLoop` owns one backend. Each tick (60 Hz by default):

    observe -> arbitration (consume requested events) -> action from the policy runner or the
    human input -> safety filter -> backend.act -> publish the frame to subscribers

The loop never waits on the database, rendering, the UI or inference: subscribers receive a
:class:`TickRecord` and must only enqueue it (the recorder hands it to the frame store's
background writer), the policy runner infers on its own thread, cameras render in their own
process, and input threads only *request* arbitration events (see ``rac_core.arbitration``).

Time: in real-time mode the loop sleeps to nominal tick times ``t0 + k / hz``; a tick that starts
late is counted, and when the loop falls more than one period behind it drops the missed slots
(counted as dropped) instead of bursting to catch up. In headless mode (scripted studies, tests)
ticks run back to back, faster than real time, and inference is waited for (a virtual clock):
runs are deterministic for a seed.

CPU priority: in real-time mode the loop's thread asks the OS for the nice level
``StationConfig.control_nice`` (-10 by default: ahead of the console's publisher threads, the
render process and a browser on the same machine). Without the right to raise its priority
(``CAP_SYS_NICE`` or a ``RLIMIT_NICE`` that allows it) it logs that once and runs at the process's
level; ``StationLoop.control_nice`` says which level it got.

The package, one concept per module (every public name is importable from ``rac_core.station``):
``config`` (``StationConfig``, ``EpisodeSpec``, the episode time limit's defaults), ``records``
(``TickRecord``, ``EpisodeSummary``, ``StationSnapshot``, ``LoopStats``, ``Subscriber``),
``human`` (``HumanInput``, ``TeleopInput``, ``NoHuman``), ``virtual_time``
(``VirtualTimeRunner``), ``pacing`` (``Pacer``: tick times) and ``loop`` (``StationLoop``).
"""

from rac_core.station.config import EPISODE_LIMIT_S, LIVE_EPISODE_LIMIT_S, EpisodeSpec, StationConfig
from rac_core.station.human import HumanInput, NoHuman, TeleopInput
from rac_core.station.loop import StationLoop
from rac_core.station.pacing import Pacer
from rac_core.station.records import (
    LATE_TOLERANCE_S,
    LATE_WINDOW_TICKS,
    EpisodeSummary,
    LoopStats,
    StationSnapshot,
    Subscriber,
    TickRecord,
)
from rac_core.station.virtual_time import VirtualTimeRunner

__all__ = [
    "EPISODE_LIMIT_S",
    "LATE_TOLERANCE_S",
    "LATE_WINDOW_TICKS",
    "LIVE_EPISODE_LIMIT_S",
    "EpisodeSpec",
    "EpisodeSummary",
    "HumanInput",
    "LoopStats",
    "NoHuman",
    "Pacer",
    "StationConfig",
    "StationLoop",
    "StationSnapshot",
    "Subscriber",
    "TeleopInput",
    "TickRecord",
    "VirtualTimeRunner",
]
