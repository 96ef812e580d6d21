"""The last minute of a station's loop timing (what the supervisor page shows per station)."""

from __future__ import annotations

from types import SimpleNamespace

import pytest

from rac_core.station import LoopStats
from server.station.window import LoopWindow


class Clock:
    def __init__(self) -> None:
        self.t = 1000.0

    def __call__(self) -> float:
        return self.t


def tick(window: LoopWindow, stats: LoopStats, clock: Clock, *, late_ms: float = 0.0, dropped: int = 0,
         stalled: bool = False, cameras: bool = False) -> None:
    clock.t += 1 / 60
    stats.ticks += 1
    stats.late_ticks += late_ms > 2.0
    stats.dropped_ticks += dropped
    stats.stall_ticks += stalled
    window.on_step(SimpleNamespace(frame=SimpleNamespace(late_ms=late_ms), record_cameras=cameras))


def test_counts_and_p99_cover_the_last_minute_only():
    stats, clock = LoopStats(), Clock()
    window = LoopWindow(stats, clock=clock)
    for i in range(60 * 30):  # half a minute of trouble: late, dropped and stalled ticks
        tick(window, stats, clock, late_ms=30.0 if i % 10 == 0 else 0.5, dropped=1 if i % 100 == 0 else 0,
             stalled=i % 50 == 0, cameras=i % 3 == 0)
    r = window.reading()
    assert r.ticks == 1800 and r.late_ticks == 180 and r.dropped_ticks == 18 and r.stall_ticks == 36
    assert r.late_p99_ms == pytest.approx(30.0)
    assert r.camera_hz == pytest.approx(20.0, rel=0.02)
    for _ in range(60 * 61):  # then a clean minute: the trouble has left the window
        tick(window, stats, clock, late_ms=0.5, cameras=True)
    r = window.reading()
    assert (r.late_ticks, r.dropped_ticks, r.stall_ticks) == (0, 0, 0)
    assert r.late_p99_ms == pytest.approx(0.5) and r.window_s == 60.0
    assert r.ticks == pytest.approx(3600, abs=60)  # counts move in 1 s samples


def test_an_idle_station_reads_no_ticks_and_no_lateness():
    stats, clock = LoopStats(), Clock()
    window = LoopWindow(stats, clock=clock)
    tick(window, stats, clock, late_ms=50.0, stalled=True)
    clock.t += 120  # two minutes without an episode
    r = window.reading()
    assert r.ticks == 0 and r.stall_ticks == 0 and r.late_p99_ms is None and r.camera_hz == 0.0
