"""The frame record: one control tick of one episode, as the station produces it and stores it.

The station loop builds one :class:`Frame` per tick (``TickRecord.frame``); the recorder hands it
to the frame store unchanged (``storage.framestore``, which re-exports it), and trainers and
exporters read the same record back. It lives in ``rac_core`` because the loop makes it and
``rac_core`` imports no storage.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from rac_core.vocabulary import Actor, SegmentKind


@dataclass(eq=False)
class Frame:
    """One control tick of one episode, as the station records it and trainers read it.

    Arrays are float32 (``state``, ``privileged``, ``action``) and uint8 HxWx3 RGB
    (``cameras``); the writer refuses other dtypes instead of converting silently.
    ``cameras`` holds only the cameras that delivered an image on this tick, each
    with its capture time in ``camera_times`` (defaults to ``t_wall`` when absent).
    """

    frame_index: int  # contiguous from 0 within the episode
    t_wall: float  # wall-clock time the tick actually ran (s since the epoch)
    t_sim: float  # simulation time (s); on a real robot the backend's clock
    state: np.ndarray  # float32 proprioception as the policy sees it (about 40-D)
    # float32 14-D command applied after the safety filter (in a ``dagger`` episode's oracle
    # segments the expert's, driven in a fork of the simulator: rac_core.operators.OracleLabels)
    action: np.ndarray
    actor: Actor  # who produced the stored action (dagger's oracle segments: human)
    segment: SegmentKind  # the operator's label of this frame
    proposed_segment: SegmentKind | None = None  # the labeller's proposal, if any
    subtask: int = 0  # index of the sub-task being attempted
    progress: int = 0  # sub-tasks completed so far
    phase: str = ""  # arbitration phase at this tick
    clutch: bool = False  # clutch engaged at this tick
    late_ms: float = 0.0  # how late the tick ran against its nominal time (ms)
    safety: tuple[str, ...] = ()  # names of the safety limits that acted on the action
    privileged: np.ndarray | None = None  # float32 object poses etc. (sim only)
    cameras: dict[str, np.ndarray] = field(default_factory=dict)  # name -> uint8 HxWx3 RGB
    camera_times: dict[str, float] = field(default_factory=dict)  # name -> capture time (s)
