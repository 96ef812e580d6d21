"""Automatic recovery/correction labeller, from the paper's formal definition (section 4.1).

A human segment starting at the intervention point ``t`` is a **recovery** if the state it
reaches lies in the distribution of demo states visited *before* ``t`` (the demo prefixes
``D_full[0:t]``), a **correction** if it lies in the distribution of demo states visited *after*
``t`` (``D_full[t+1:H]``). Demos and rollouts do not share a clock, so "time" is the demo's
*progress index*: per demo frame a non-decreasing number, by default normalised time ``t/(T-1)``;
for long-horizon tasks pass ``subtask + fraction of it`` so that demos align across sub-tasks.

How the labeller reads one intervention (human frames ``h_0 .. h_(n-1)``):

1. Features are z-scored with the demo states' mean and standard deviation.
2. Distances are the mean Euclidean distance to the ``k`` nearest demo states (kNN); a state is
   *in distribution* when that distance is below a threshold calibrated on the demos themselves
   (a quantile of leave-one-demo-out kNN distances, times a margin).
3. Each human frame gets a progress estimate: the mean progress of its ``k`` nearest demo states.
4. The intervention point ``tau`` is the progress of the last in-distribution policy frames before
   the takeover (or given by the caller).
5. A correction follows the demos forward from a familiar state: its frames are in distribution,
   their progress does not decrease and they are no longer closing in on the demos. A recovery
   is everything before: out-of-distribution states returning to the demos, or a rewind back
   along them (progress decreasing). The split
   ``m`` is the best two-piece fit: it minimises the number of recovery frames that look like
   correction plus correction frames that do not.
6. Rule 1 checks, with the paper's definition: the recovery must reach a prefix state
   (``d_prefix(h_m)`` within the threshold) and be non-empty, and the correction must end in the
   suffix distribution (``d_suffix(h_(n-1))`` within the threshold).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from enum import StrEnum

import numpy as np
from scipy.spatial import cKDTree

from rac_core.errors import InvalidInput
from rac_core.vocabulary import Actor, SegmentKind

# Entries of the sim's state/privileged vectors that describe *where things are*: tool positions,
# gripper openings and object positions. Velocities, forces and commands are left out: they are
# noisy and make neighbouring demo states look far apart.
DEFAULT_FEATURE_PATTERNS = (".ee_pos.", ".gripper_opening", ".pos.")
DEFAULT_FEATURE_EXCLUDE = ("_vel", "platform.")


def feature_indices(
    names: Sequence[str],
    patterns: Sequence[str] = DEFAULT_FEATURE_PATTERNS,
    exclude: Sequence[str] = DEFAULT_FEATURE_EXCLUDE,
) -> np.ndarray:
    """Indices of the entries of ``names`` that contain one of ``patterns`` and none of ``exclude``."""
    picked = [
        i
        for i, name in enumerate(names)
        if any(p in name for p in patterns) and not any(x in name for x in exclude)
    ]
    if not picked:
        raise InvalidInput(f"no feature matches {list(patterns)} among {len(names)} names")
    return np.array(picked, dtype=np.int64)


class Rule1Violation(StrEnum):
    """Why an intervention does not follow rule 1 (recover, then correct)."""

    NO_RECOVERY = "no_recovery"  # no recovery frames, or they never reach a demo-prefix state
    CORRECTION_MISSES_SUFFIX = "correction_misses_suffix"  # the correction never reaches the demo suffix


@dataclass(frozen=True)
class DemoTrajectory:
    """One round-0 demonstration: its states and their progress index."""

    states: np.ndarray  # (T, D) features, e.g. proprioception + privileged object poses
    progress: np.ndarray | None = None  # (T,) non-decreasing progress index; None: t / (T - 1)

    def progress_or_time(self) -> np.ndarray:
        """The progress index, normalised time when none was given."""
        n = len(self.states)
        if self.progress is None:
            return np.linspace(0.0, 1.0, n) if n > 1 else np.zeros(1)
        return np.asarray(self.progress, dtype=np.float64)


@dataclass(frozen=True)
class LabellerConfig:
    """Parameters of the kNN labeller."""

    k: int = 5  # neighbours averaged for distances and progress estimates
    threshold_quantile: float = 0.95  # quantile of the demos' leave-one-out kNN distances
    threshold_margin: float = 1.5  # the in-distribution threshold is margin * that quantile
    progress_window: int = 3  # frames on each side for the progress slope
    backward_tolerance: float = 0.3  # progress falling faster than this share of demo speed is a rewind
    approach_rate: float = 0.05  # share of the threshold per frame: distance to the demos falling faster = recovering
    context_frames: int = 10  # policy frames before the takeover used to locate the intervention point


@dataclass(frozen=True)
class InterventionProposal:
    """The labeller's reading of one intervention (episode frame indices, end exclusive)."""

    start: int  # first human frame
    end: int  # one past the last human frame
    split: int  # first correction frame (start <= split <= end)
    intervention_progress: float  # tau: demo progress at the takeover
    violations: frozenset[Rule1Violation]  # rule-1 problems (empty: recover-then-correct)
    distance_prefix: np.ndarray = field(repr=False)  # per human frame, kNN distance to demo prefixes
    distance_suffix: np.ndarray = field(repr=False)  # per human frame, kNN distance to demo suffixes
    progress: np.ndarray = field(repr=False)  # per human frame, estimated demo progress
    threshold: float = 0.0  # in-distribution kNN distance (normalised units)

    @property
    def recovery_frames(self) -> int:
        """Number of frames proposed as recovery."""
        return self.split - self.start

    @property
    def correction_frames(self) -> int:
        """Number of frames proposed as correction."""
        return self.end - self.split

    def labels(self) -> list[SegmentKind]:
        """The proposed label of each human frame, in order."""
        return [SegmentKind.RECOVERY] * self.recovery_frames + [SegmentKind.CORRECTION] * self.correction_frames


class SegmentLabeller:
    """Scores states against round-0 demos and proposes each intervention's recovery/correction split."""

    def __init__(self, demos: Sequence[DemoTrajectory], config: LabellerConfig | None = None) -> None:
        self.config = config or LabellerConfig()
        if len(demos) < 2:
            raise InvalidInput(f"the labeller needs at least 2 demonstrations, got {len(demos)}")
        dims = {np.asarray(d.states).shape[1] if np.asarray(d.states).ndim == 2 else -1 for d in demos}
        if len(dims) != 1 or -1 in dims:
            raise InvalidInput(f"every demo needs states of shape (T, D) with one D, got D in {sorted(dims)}")
        states = [np.asarray(d.states, dtype=np.float64) for d in demos]
        progress = [d.progress_or_time() for d in demos]
        for s, p in zip(states, progress, strict=True):
            if p.shape != (len(s),):
                raise InvalidInput(f"progress must have one entry per state, got {p.shape} for {len(s)} states")
            if np.any(np.diff(p) < 0) or not np.all(np.isfinite(s)):
                raise InvalidInput("demo progress must be non-decreasing and states finite")
        all_states = np.concatenate(states)
        self.dim = all_states.shape[1]
        self._mean = all_states.mean(axis=0)
        std = all_states.std(axis=0)
        self._std = np.where(std > 1e-9, std, 1.0)
        self._demo_states = [self._normalise(s) for s in states]
        self._states = self._normalise(all_states)
        self._progress = np.concatenate(progress)
        self._tree = cKDTree(self._states)
        steps = np.concatenate([np.diff(p) for p in progress if len(p) > 1])
        self.progress_per_frame = float(np.median(steps[steps > 0])) if np.any(steps > 0) else 1.0
        self.threshold = self._calibrate(self._demo_states)

    # -- scoring ----------------------------------------------------------------------------
    def _normalise(self, states: np.ndarray) -> np.ndarray:
        return (np.asarray(states, dtype=np.float64) - self._mean) / self._std

    def _k(self, n: int) -> int:
        return max(1, min(self.config.k, n))

    def _calibrate(self, demo_states: list[np.ndarray]) -> float:
        distances = []
        for i, own in enumerate(demo_states):
            others = np.concatenate([s for j, s in enumerate(demo_states) if j != i])
            k = self._k(len(others))
            d, _ = cKDTree(others).query(own, k=k)
            distances.append(np.asarray(d).reshape(len(own), -1).mean(axis=1))
        quantile = float(np.quantile(np.concatenate(distances), self.config.threshold_quantile))
        return self.config.threshold_margin * max(quantile, 1e-9)

    def distance(self, states: np.ndarray) -> np.ndarray:
        """Mean kNN distance of each state to all demo states (normalised units)."""
        z = self._check(states)
        d, _ = self._tree.query(z, k=self._k(len(self._states)))
        return np.asarray(d).reshape(len(z), -1).mean(axis=1)

    def progress_of(self, states: np.ndarray) -> np.ndarray:
        """Estimated demo progress of each state: mean progress of its k nearest demo states."""
        z = self._check(states)
        _, idx = self._tree.query(z, k=self._k(len(self._states)))
        return self._progress[np.asarray(idx).reshape(len(z), -1)].mean(axis=1)

    def split_distances(self, states: np.ndarray, tau: float) -> tuple[np.ndarray, np.ndarray]:
        """kNN distances to demo states before (progress <= tau) and after (progress > tau) ``tau``."""
        z = self._check(states)
        out = []
        for mask in (self._progress <= tau, self._progress > tau):
            if not np.any(mask):
                out.append(np.full(len(z), np.inf))
                continue
            subset = self._states[mask]
            d, _ = cKDTree(subset).query(z, k=self._k(len(subset)))
            out.append(np.asarray(d).reshape(len(z), -1).mean(axis=1))
        return out[0], out[1]

    def in_distribution(self, states: np.ndarray) -> np.ndarray:
        """Whether each state lies in the demo state distribution."""
        return self.distance(states) <= self.threshold

    def _check(self, states: np.ndarray) -> np.ndarray:
        arr = np.asarray(states, dtype=np.float64)
        if arr.ndim != 2 or arr.shape[1] != self.dim:
            raise InvalidInput(f"states must have shape (N, {self.dim}), got {arr.shape}")
        if not np.all(np.isfinite(arr)):
            raise InvalidInput("states must be finite")
        return self._normalise(arr)

    # -- proposals --------------------------------------------------------------------------
    def estimate_intervention_progress(self, context: np.ndarray, first_human: np.ndarray) -> float:
        """Demo progress at the takeover, from the policy frames just before it (``context``)."""
        context = np.asarray(context, dtype=np.float64).reshape(-1, self.dim)[-self.config.context_frames :]
        if len(context):
            inside = self.in_distribution(context)
            if np.any(inside):
                last = np.flatnonzero(inside)[-3:]
                return float(np.median(self.progress_of(context[last])))
        return float(self.progress_of(np.asarray(first_human).reshape(1, self.dim))[0])

    def propose(
        self,
        states: np.ndarray,
        start: int,
        end: int,
        intervention_progress: float | None = None,
    ) -> InterventionProposal:
        """Propose the split of the intervention covering frames ``[start, end)`` of an episode."""
        states = np.asarray(states, dtype=np.float64)
        if not 0 <= start < end <= len(states):
            raise InvalidInput(f"need 0 <= start < end <= {len(states)}, got start={start}, end={end}")
        human = states[start:end]
        tau = (
            float(intervention_progress)
            if intervention_progress is not None
            else self.estimate_intervention_progress(states[:start], human[0])
        )
        n = len(human)
        d_all = self.distance(human)
        progress = self.progress_of(human)
        d_pre, d_suf = self.split_distances(human, tau)
        inside = d_all <= self.threshold
        w = self.config.progress_window
        ahead = progress[np.minimum(np.arange(n) + w, n - 1)]
        behind = progress[np.maximum(np.arange(n) - w, 0)]
        span = np.maximum(np.minimum(np.arange(n) + w, n - 1) - np.maximum(np.arange(n) - w, 0), 1)
        slope = (ahead - behind) / span  # progress per frame
        forward = slope >= -self.config.backward_tolerance * self.progress_per_frame
        later = np.minimum(np.arange(n) + w, n - 1)
        approaching = (d_all - d_all[later]) / np.maximum(later - np.arange(n), 1) > (
            self.config.approach_rate * self.threshold
        )
        looks_correction = (inside & forward & ~approaching).astype(np.int64)
        # cost(m) = recovery frames that look like correction + correction frames that do not
        before = np.concatenate([[0], np.cumsum(looks_correction)])
        after_not = np.concatenate([np.cumsum((1 - looks_correction)[::-1])[::-1], [0]])
        cost = before + after_not
        m = int(np.argmin(cost))
        violations = set()
        if m == 0 or (m < n and d_pre[m] > self.threshold):
            violations.add(Rule1Violation.NO_RECOVERY)
        if m == n or d_suf[-1] > self.threshold:
            violations.add(Rule1Violation.CORRECTION_MISSES_SUFFIX)
        return InterventionProposal(
            start=start,
            end=end,
            split=start + m,
            intervention_progress=tau,
            violations=frozenset(violations),
            distance_prefix=d_pre,
            distance_suffix=d_suf,
            progress=progress,
            threshold=self.threshold,
        )

    def label_episode(self, states: np.ndarray, actors: Sequence[Actor | str]) -> list[InterventionProposal]:
        """Propose splits for every intervention (maximal run of human frames) of one episode."""
        if len(actors) != len(states):
            raise InvalidInput(f"need one actor per state, got {len(actors)} actors for {len(states)} states")
        human = np.array([Actor(a) == Actor.HUMAN for a in actors], dtype=bool)
        proposals = []
        i = 0
        while i < len(human):
            if not human[i]:
                i += 1
                continue
            j = i
            while j < len(human) and human[j]:
                j += 1
            proposals.append(self.propose(states, i, j))
            i = j
        return proposals
