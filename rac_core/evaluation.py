"""Evaluation statistics and the policy's own recoveries (the paper's test-time-scaling analysis).

- success rate with a 95% Wilson score interval (good at small N and at rates near 0 or 1);
- mean progress with a 95% Student-t interval;
- milestone rates: per milestone, the share of trials that got at least that far (Wilson interval);
- self-recoveries: the number of times, per rollout, that the policy returns into the start
  region of the sub-task it is attempting after having left it for a while, without progress
  in between — a reset-and-retry, detected from state.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

from rac_core.errors import InvalidInput

Z95 = 1.959963984540054  # two-sided 95% normal quantile


@dataclass(frozen=True)
class Interval:
    """An estimate with its 95% interval."""

    estimate: float
    low: float
    high: float


def wilson_interval(successes: int, trials: int, z: float = Z95) -> Interval:
    """Wilson score interval of a binomial proportion."""
    if trials <= 0 or not 0 <= successes <= trials:
        raise InvalidInput(f"need 0 <= successes <= trials and trials > 0, got {successes}/{trials}")
    p = successes / trials
    denom = 1 + z * z / trials
    center = (p + z * z / (2 * trials)) / denom
    half = z * math.sqrt(p * (1 - p) / trials + z * z / (4 * trials * trials)) / denom
    low = 0.0 if successes == 0 else max(0.0, center - half)  # exact bounds at the extremes (no rounding dust)
    high = 1.0 if successes == trials else min(1.0, center + half)
    return Interval(p, low, high)


def mean_interval(values: Sequence[float], confidence: float = 0.95) -> Interval:
    """Mean with a Student-t confidence interval (degenerate for a single value)."""
    n = len(values)
    if n == 0:
        raise InvalidInput("need at least one value")
    mean = sum(values) / n
    if n == 1:
        return Interval(mean, mean, mean)
    from scipy import stats  # imported here: it takes about a second, and evaluation workers never need it

    var = sum((v - mean) ** 2 for v in values) / (n - 1)
    half = float(stats.t.ppf(0.5 + confidence / 2, n - 1)) * math.sqrt(var / n)
    return Interval(mean, mean - half, mean + half)


@dataclass(frozen=True)
class EvaluationSummary:
    """The figures an evaluation reports."""

    trials: int
    success: Interval
    progress: Interval
    recoveries_mean: float
    length_mean: float

    def as_dict(self) -> dict[str, float]:
        """Flat dict for storage and JSON."""
        return {
            "trials": self.trials,
            "success_rate": self.success.estimate, "success_low": self.success.low, "success_high": self.success.high,
            "progress_mean": self.progress.estimate, "progress_low": self.progress.low,
            "progress_high": self.progress.high,
            "recoveries_mean": self.recoveries_mean, "length_mean": self.length_mean,
        }


def summarize(successes: Sequence[bool], progress: Sequence[float], recoveries: Sequence[int],
              lengths: Sequence[int]) -> EvaluationSummary:
    """Summarise per-trial results."""
    n = len(successes)
    if not n or not (len(progress) == len(recoveries) == len(lengths) == n):
        raise InvalidInput("need one progress, recovery count and length per trial")
    return EvaluationSummary(
        trials=n,
        success=wilson_interval(sum(bool(s) for s in successes), n),
        progress=mean_interval([float(p) for p in progress]),
        recoveries_mean=sum(recoveries) / n,
        length_mean=sum(lengths) / n,
    )


def milestone_rates(furthest: Sequence[int], names: Sequence[str]) -> dict[str, Interval]:
    """Per milestone ``k`` (``names`` in order), the share of trials whose furthest milestone is
    ``>= k``, with its 95% Wilson interval.

    ``furthest`` holds one index into ``names`` per trial (-1: none reached). The rates never
    increase along ``names``. No trials: an empty dict.
    """
    n = len(furthest)
    if not n:
        return {}
    bad = [f for f in furthest if not -1 <= int(f) < len(names)]
    if bad:
        raise InvalidInput(f"furthest milestone indices must be in -1..{len(names) - 1}, got {bad[:5]}")
    return {name: wilson_interval(sum(1 for f in furthest if f >= k), n) for k, name in enumerate(names)}


class RecoveryCounter:
    """Counts self-recoveries from a per-tick predicate ``in_start_region(subtask, observation)``.

    A recovery is counted when, within one sub-task (no progress meanwhile), the robot is back in
    the sub-task's start region after having been outside it for at least ``min_outside_ticks``
    since it was last inside (or since the sub-task began). Entering the region for the first
    time after the sub-task began is not a recovery: that is just the approach.
    """

    def __init__(self, in_start_region: Callable[[int, object], bool], min_outside_ticks: int = 45) -> None:
        self.in_start_region = in_start_region
        self.min_outside_ticks = min_outside_ticks  # ticks outside before a return counts (45 = 0.75 s at 60 Hz)
        self.reset()

    def reset(self) -> None:
        """Start a new rollout."""
        self.recoveries = 0
        self._progress: int | None = None
        self._was_inside = False
        self._outside = 0

    def update(self, subtask: int, progress: int, observation: object) -> None:
        """Feed one tick."""
        if progress != self._progress:
            self._progress = progress
            self._was_inside = False
            self._outside = 0
        inside = bool(self.in_start_region(subtask, observation))
        if inside:
            if self._was_inside and self._outside >= self.min_outside_ticks:
                self.recoveries += 1
            self._was_inside = True
            self._outside = 0
        else:
            self._outside += 1
