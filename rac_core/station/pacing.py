"""Tick timing: the nominal tick times of one episode, real time or a virtual clock."""

from __future__ import annotations

import time
from collections.abc import Callable

from rac_core.station.config import StationConfig
from rac_core.station.records import LATE_TOLERANCE_S, LoopStats


class Pacer:
    """The tick times of one episode, counting late and dropped ticks (see ``rac_core.station``).

    In real-time mode :meth:`next_tick` sleeps to the nominal time ``t0 + k / hz``; a tick that
    starts more than ``LATE_TOLERANCE_S`` late counts as late, and when the loop falls more than
    one period behind the missed slots are dropped (counted) instead of run in a burst. In
    headless mode it returns the virtual time of the next slot at once. ``t0`` is the time the
    pacer is made. The station's whole-run counters in ``stats`` are kept up to date as well.
    """

    def __init__(self, config: StationConfig, clock: Callable[[], float], stats: LoopStats) -> None:
        self.dt = 1.0 / config.control_hz  # one tick (s)
        self.realtime = config.realtime
        self._clock = clock
        self._stats = stats
        self.started = clock()  # t0 (s, on clock)
        self.slot = 0  # nominal tick slot (advances past dropped slots)
        self.late_ticks = 0  # this episode's
        self.dropped_ticks = 0  # this episode's

    def next_tick(self) -> tuple[float, float]:
        """Wait for the next tick's slot; return its time ``now`` and how late it started (s)."""
        late_s = 0.0
        if self.realtime:
            nominal = self.started + self.slot * self.dt
            now = self._clock()
            if now < nominal:
                time.sleep(nominal - now)
                now = self._clock()
            late_s = self._count_lateness(now - nominal)
        else:
            now = self.started + self.slot * self.dt  # virtual clock
        self.slot += 1
        self._stats.ticks += 1
        return now, late_s

    def _count_lateness(self, late_s: float) -> float:
        """Count a real-time tick that starts ``late_s`` after its slot; returns its lateness
        against the slot it runs in (after dropping the slots it missed)."""
        stats = self._stats
        if late_s > self.dt:  # fell behind: drop the missed slots instead of bursting
            missed = int(late_s // self.dt)
            self.dropped_ticks += missed
            stats.dropped_ticks += missed
            self.slot += missed
            late_s -= missed * self.dt
        if late_s > LATE_TOLERANCE_S:
            self.late_ticks += 1
            stats.late_ticks += 1
        stats.late_ms.append(late_s * 1000.0)
        stats.lateness.observe(late_s * 1000.0)
        return late_s

    def elapsed(self, frames: int) -> float:
        """Time since the episode started (s): the clock's in real time, ``frames`` ticks' headless."""
        return self._clock() - self.started if self.realtime else frames * self.dt
