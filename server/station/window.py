"""A live station's loop health over the last minute, for the supervisor's page.

``LoopStats`` counts late, dropped and stalled ticks over the station's whole run; a supervisor
needs to see whether a station is in trouble *now*. :class:`LoopWindow` is a loop subscriber that
keeps every tick's lateness of the last ``window_s`` seconds and samples the loop's counters, so
:meth:`LoopWindow.reading` can report the lateness p99 and the late / dropped / stall counts of
that window, and how many camera frames the station published per second.

``on_step`` runs on the control thread: it appends to deques and returns (no lock, no copy of
the observation); ``reading`` runs on any other thread and works on copies.
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from rac_core.station import LoopStats, Subscriber, TickRecord

WINDOW_S = 60.0  # how far back the counts and the lateness p99 reach (s)
SAMPLE_EVERY_S = 1.0  # how often the loop's counters are sampled (s): the window's resolution
CAMERA_RATE_S = 5.0  # the camera rate is averaged over this many last seconds (s)


@dataclass(frozen=True)
class WindowReading:
    """The loop's health over the last ``window_s`` seconds."""

    window_s: float  # seconds covered (less than WINDOW_S while the station is younger)
    ticks: int  # ticks run in the window
    late_p99_ms: float | None  # 99th percentile of the ticks' lateness (ms); None: no tick ran
    late_ticks: int
    dropped_ticks: int
    stall_ticks: int
    camera_hz: float  # camera frame sets published per second over the last CAMERA_RATE_S (Hz)


class LoopWindow(Subscriber):
    """Keeps the last minute of a loop's timing (see the module docstring)."""

    def __init__(self, stats: LoopStats, *, window_s: float = WINDOW_S,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.stats = stats
        self.window_s = window_s
        self.clock = clock
        now = clock()
        self._late: deque[tuple[float, float]] = deque()  # (time, late_ms) per tick
        self._cameras: deque[float] = deque()  # times of ticks that published camera frames
        # (time, ticks, late, dropped, stalls) of the loop's counters; the oldest is the baseline
        self._samples: deque[tuple[float, int, int, int, int]] = deque([self._sample(now)])
        self._last = self._samples[0]  # the counters after the newest tick
        self._started = now

    def _sample(self, now: float) -> tuple[float, int, int, int, int]:
        s = self.stats
        return (now, s.ticks, s.late_ticks, s.dropped_ticks, s.stall_ticks)

    def on_step(self, record: TickRecord) -> None:
        now = self.clock()
        self._late.append((now, record.frame.late_ms))
        if record.record_cameras:
            self._cameras.append(now)
        self._last = self._sample(now)
        if now - self._samples[-1][0] >= SAMPLE_EVERY_S:
            self._samples.append(self._last)
        self._prune(now)

    def _prune(self, now: float) -> None:
        horizon = now - self.window_s
        while self._late and self._late[0][0] < horizon:
            self._late.popleft()
        while self._cameras and self._cameras[0] < now - CAMERA_RATE_S:
            self._cameras.popleft()
        # keep the newest sample at or before the horizon: it is the window's baseline
        while len(self._samples) > 1 and self._samples[1][0] <= horizon:
            self._samples.popleft()

    def reading(self) -> WindowReading:
        """The window as it stands now (safe from any thread)."""
        now = self.clock()
        horizon = now - self.window_s
        late = [ms for t, ms in list(self._late) if t >= horizon]
        samples = [*self._samples, self._last]  # the newest tick's too: a loop gone idle counts nothing since
        base = samples[0]
        for sample in samples:
            if sample[0] <= horizon:
                base = sample
        current = self._sample(now)
        cameras = [t for t in list(self._cameras) if t >= now - CAMERA_RATE_S]
        span = min(CAMERA_RATE_S, max(1e-9, now - self._started))
        return WindowReading(
            window_s=min(self.window_s, now - self._started),
            ticks=current[1] - base[1],
            late_p99_ms=float(np.percentile(late, 99)) if late else None,
            late_ticks=current[2] - base[2],
            dropped_ticks=current[3] - base[3],
            stall_ticks=current[4] - base[4],
            camera_hz=len(cameras) / span,
        )
