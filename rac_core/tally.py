"""Bucketed tallies the control loop can keep for free, and a metrics endpoint can read later.

A :class:`Tally` is a fixed set of bucket counts plus a running sum: ``observe(v)`` is a bisect
and two additions, no lock and no allocation, so the 60 Hz loop (or the thread that measures
something) can call it every tick. Readers on other threads call :meth:`Tally.read`, which
copies the counts; a reader may see one observation's count without its sum (or the reverse),
which a scrape tolerates. One thread writes a tally; any number may read it.

Bucket semantics follow Prometheus histograms: bucket ``i`` counts values ``v`` with
``bounds[i-1] < v <= bounds[i]``; the last bucket counts values above every bound.
"""

from __future__ import annotations

from bisect import bisect_left
from collections.abc import Sequence
from dataclasses import dataclass

# Upper bounds of the loop's lateness buckets (ms): one tick at 60 Hz is 16.7 ms
LATENESS_BOUNDS_MS = (0.1, 0.25, 0.5, 1.0, 2.0, 4.0, 8.0, 16.0, 33.0, 66.0, 133.0)
# Upper bounds of the inference latency buckets (s): a chunk of H=60 at 60 Hz must come within 0.5 s
INFERENCE_BOUNDS_S = (0.005, 0.01, 0.025, 0.05, 0.1, 0.2, 0.3, 0.5, 1.0, 2.0, 5.0)
# Upper bounds of the teleop message-to-action latency buckets (s); a sample is stale after 0.1 s
TELEOP_BOUNDS_S = (0.002, 0.005, 0.01, 0.02, 0.035, 0.05, 0.075, 0.1, 0.25, 0.5)


@dataclass(frozen=True)
class TallyReading:
    """A copy of a tally: per-bucket counts (not cumulative), their sum of values, the bounds."""

    bounds: tuple[float, ...]
    counts: tuple[int, ...]  # len(bounds) + 1 entries; the last is above every bound
    total: float  # sum of the observed values

    @property
    def count(self) -> int:
        """Observations in all buckets."""
        return sum(self.counts)

    def cumulative(self) -> list[tuple[float, int]]:
        """``[(upper bound, observations <= bound)]``, ending with ``(inf, count)``."""
        out, running = [], 0
        for bound, n in zip((*self.bounds, float("inf")), self.counts):
            running += n
            out.append((bound, running))
        return out


class Tally:
    """Counts of observed values per bucket and their sum (one writer thread, any readers)."""

    def __init__(self, bounds: Sequence[float]) -> None:
        self.bounds = tuple(sorted(float(b) for b in bounds))
        self._counts = [0] * (len(self.bounds) + 1)
        self._total = 0.0

    def observe(self, value: float) -> None:
        """Count ``value`` in its bucket (cheap enough for every control tick)."""
        self._counts[bisect_left(self.bounds, value)] += 1
        self._total += value

    def read(self) -> TallyReading:
        """A copy of the counts and the sum (safe from any thread)."""
        return TallyReading(self.bounds, tuple(self._counts), self._total)
