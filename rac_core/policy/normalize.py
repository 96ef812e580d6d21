"""Per-feature normalisation of state, privileged state and actions.

Statistics are computed once from the training snapshot and stored in the checkpoint, so
inference applies exactly the transform training used. Two modes:

- ``mean_std``: ``(x - mean) / std``;
- ``min_max``: maps [min, max] to [-1, 1].

Both are ``(x - offset) / scale``. A feature that never varies in the data (a gripper that is
never used, a rotation axis that stays fixed) gets scale 1, so it normalises to a constant
(0 for ``mean_std`` and ``min_max`` alike) instead of dividing by zero, and un-normalises
to exactly its constant value.

``bound`` (``PolicyConfig.normalization_bound``): no normalised training value lies farther than
this from 0. A feature that is almost always one value (a tool-down rotation axis that a few
tilted corrections move) has a tiny std, which puts those few frames tens of units out and lets
them dominate the loss; with a bound its scale is at least its range divided by the bound. A
feature spread like a bell curve (range within about 8 std over 50,000 samples) keeps its std
for any bound of 10 or more. Off by default: on the dagger aggregate of issue 26 (right-arm tilt
axes at |z| 92 and 136) a bound of 10 did not win back the sub-task the round had cost (sub-task
1 at 0.37 against 0.52 unbounded, 100 trials each).

Action statistics count only real chunk steps (``action_mask``); padded steps are ignored.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from rac_core.errors import InvalidInput
from rac_core.policy.config import NORMALIZATIONS

NORMALIZED_KEYS = ("state", "privileged", "actions")
_ZERO_SCALE = 1e-6  # a spread below this (in the feature's unit) counts as constant


@dataclass(frozen=True)
class FeatureStats:
    """Statistics of one feature vector over the training data (each field shape ``(D,)``)."""

    mean: np.ndarray
    std: np.ndarray
    min: np.ndarray
    max: np.ndarray
    count: int  # frames (or real chunk steps for actions) the statistics were computed from

    def to_dict(self) -> dict[str, Any]:
        return {
            "mean": self.mean.tolist(),
            "std": self.std.tolist(),
            "min": self.min.tolist(),
            "max": self.max.tolist(),
            "count": int(self.count),
        }

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> FeatureStats:
        arrays = {k: np.asarray(data[k], dtype=np.float64) for k in ("mean", "std", "min", "max")}
        return cls(count=int(data["count"]), **arrays)


class _Accumulator:
    """Streaming mean/variance (Chan et al. merge of per-batch moments), min and max."""

    def __init__(self) -> None:
        self.count = 0
        self.mean: np.ndarray | None = None
        self.m2: np.ndarray | None = None
        self.min: np.ndarray | None = None
        self.max: np.ndarray | None = None

    def add(self, rows: np.ndarray, key: str) -> None:
        rows = np.asarray(rows, dtype=np.float64)
        if rows.ndim != 2:
            raise InvalidInput(f"{key}: expected rows (N, D), got shape {rows.shape}", key=key)
        if rows.shape[0] == 0:
            return
        if not np.isfinite(rows).all():
            raise InvalidInput(f"{key}: non-finite values in the training data", key=key)
        if self.mean is not None and rows.shape[1] != self.mean.shape[0]:
            raise InvalidInput(
                f"{key}: feature size changed from {self.mean.shape[0]} to {rows.shape[1]}", key=key
            )
        n = rows.shape[0]
        mean = rows.mean(axis=0)
        m2 = ((rows - mean) ** 2).sum(axis=0)
        if self.mean is None:
            self.count, self.mean, self.m2 = n, mean, m2
            self.min, self.max = rows.min(axis=0), rows.max(axis=0)
            return
        total = self.count + n
        delta = mean - self.mean
        self.mean = self.mean + delta * (n / total)
        self.m2 = self.m2 + m2 + delta**2 * (self.count * n / total)
        self.count = total
        self.min = np.minimum(self.min, rows.min(axis=0))
        self.max = np.maximum(self.max, rows.max(axis=0))

    def result(self, key: str) -> FeatureStats:
        if self.mean is None:
            raise InvalidInput(f"{key}: no data to compute normalisation statistics from", key=key)
        return FeatureStats(
            mean=self.mean,
            std=np.sqrt(self.m2 / self.count),
            min=self.min,
            max=self.max,
            count=self.count,
        )


class Normalizer:
    """Applies and inverts the per-feature transform of each key (``state``, ``privileged``, ``actions``)."""

    def __init__(self, stats: Mapping[str, FeatureStats], mode: str = "mean_std", bound: float | None = None):
        if mode not in NORMALIZATIONS:
            raise InvalidInput(f"normalisation mode must be one of {NORMALIZATIONS}, got {mode!r}")
        if bound is not None and not bound > 0:
            raise InvalidInput(f"normalisation bound must be positive, got {bound!r}")
        self.mode, self.bound = mode, bound
        self.stats = dict(stats)
        self._offset: dict[str, np.ndarray] = {}
        self._scale: dict[str, np.ndarray] = {}
        self._constant: dict[str, np.ndarray] = {}  # features that never varied in the training data
        for key, st in self.stats.items():
            if mode == "mean_std":
                offset, spread = st.mean, st.std
            else:
                offset, spread = (st.max + st.min) / 2.0, (st.max - st.min) / 2.0
            if bound is not None:
                spread = np.maximum(spread, (st.max - st.min) / bound)
            self._offset[key] = offset.astype(np.float32)
            self._scale[key] = np.where(spread < _ZERO_SCALE, 1.0, spread).astype(np.float32)
            self._constant[key] = spread < _ZERO_SCALE

    def keys(self) -> Sequence[str]:
        return tuple(self.stats)

    def _params(self, key: str, like: Any) -> tuple[Any, Any]:
        if key not in self.stats:
            raise InvalidInput(f"no normalisation statistics for {key!r}; have {sorted(self.stats)}", key=key)
        offset, scale = self._offset[key], self._scale[key]
        if isinstance(like, torch.Tensor):
            return (
                torch.as_tensor(offset, device=like.device, dtype=like.dtype),
                torch.as_tensor(scale, device=like.device, dtype=like.dtype),
            )
        return offset, scale

    def normalize(self, key: str, x: Any) -> Any:
        """Normalised ``x`` (tensor or array, last axis = features)."""
        offset, scale = self._params(key, x)
        return (x - offset) / scale

    def unnormalize(self, key: str, x: Any) -> Any:
        """Inverse of ``normalize``, back in the feature's own unit.

        A feature that was constant in the training data comes back as exactly that constant
        (the network's output for it carries no information, only sampling noise).
        """
        offset, scale = self._params(key, x)
        out = x * scale + offset
        constant = self._constant[key]
        if not constant.any():
            return out
        if isinstance(x, torch.Tensor):
            return torch.where(torch.as_tensor(constant, device=x.device), offset, out)
        return np.where(constant, offset, out).astype(out.dtype, copy=False)

    def to_dict(self) -> dict[str, Any]:
        """Plain-Python form stored in checkpoints."""
        return {"mode": self.mode, "bound": self.bound, "stats": {k: v.to_dict() for k, v in self.stats.items()}}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> Normalizer:
        """A stored normaliser (one written before ``bound`` existed has none)."""
        return cls({k: FeatureStats.from_dict(v) for k, v in data["stats"].items()}, mode=data["mode"],
                   bound=data.get("bound"))


def compute_stats(samples: Iterable[Mapping[str, Any]], mode: str = "mean_std",
                  bound: float | None = None) -> Normalizer:
    """Statistics over training samples (``{"state": (S,), "privileged": (P,), "actions": (H, A),
    "action_mask": (H,)}``; leading batch axes are allowed). Images are ignored."""
    accs: dict[str, _Accumulator] = {}
    for sample in samples:
        for key in NORMALIZED_KEYS:
            value = sample.get(key)
            if value is None:
                continue
            arr = np.asarray(value.numpy() if isinstance(value, torch.Tensor) else value, dtype=np.float64)
            if arr.size == 0:
                continue
            if key == "actions":
                mask = sample.get("action_mask")
                rows = arr.reshape(-1, arr.shape[-1])
                if mask is not None:
                    m = np.asarray(mask.numpy() if isinstance(mask, torch.Tensor) else mask, dtype=bool)
                    rows = rows[m.reshape(-1)]
            else:
                rows = arr.reshape(-1, arr.shape[-1])
            accs.setdefault(key, _Accumulator()).add(rows, key)
    if "actions" not in accs or "state" not in accs:
        raise InvalidInput("training samples must contain 'state' and 'actions'")
    return Normalizer({k: acc.result(k) for k, acc in accs.items()}, mode=mode, bound=bound)


def compute_stats_from_dataset(dataset: Any, mode: str = "mean_std", max_samples: int = 50_000,
                               bound: float | None = None) -> Normalizer:
    """Statistics over a map-style dataset, reading at most ``max_samples`` evenly spaced samples.

    A dataset may provide ``lowdim(index)`` returning the sample without images; it is used
    when present so that no image is decoded for the statistics.
    """
    n = len(dataset)
    if n == 0:
        raise InvalidInput("cannot compute normalisation statistics of an empty dataset")
    indices = np.unique(np.linspace(0, n - 1, num=min(n, max_samples)).round().astype(int))
    getter = getattr(dataset, "lowdim", None) or dataset.__getitem__
    return compute_stats((getter(int(i)) for i in indices), mode=mode, bound=bound)


# ---------------------------------------------------------------------------------------------
# action frames (``PolicyConfig.action_frame``)


def _pose_columns(config: Any) -> list[tuple[int, int]]:
    """(first action column, first state column) of each arm's position + rotation vector."""
    return [(7 * arm, int(index)) for arm, index in enumerate(config.pose_index)]


def actions_to_policy_frame(actions: np.ndarray, state: np.ndarray, config: Any) -> np.ndarray:
    """Robot actions ``(..., H, A)`` as the network predicts them under ``config.action_frame``.

    ``relative``: per arm, the target position minus the tool position of ``state`` ``(..., S)``
    (both in the arm's base frame) and the target rotation vector minus the tool's, each
    component wrapped to (-pi, pi] so a half turn of the wrist is never learned as a full one;
    the gripper stays absolute. ``relative_topdown``: position offsets as above, and the target
    orientation (assumed tool-down, ``r = (0, 0, yaw)``) as ``(cos 2 yaw, sin 2 yaw, 0)``: a
    parallel gripper turned by half a turn grasps the same way, so both equivalent yaws map to
    one value and the representation has no wrap-around. ``absolute`` returns the actions unchanged.
    """
    if config.action_frame == "absolute":
        return actions
    out = np.array(actions, dtype=np.float32, copy=True)
    state = np.asarray(state, dtype=np.float32)[..., None, :]
    for a, s in _pose_columns(config):
        out[..., a : a + 3] -= state[..., s : s + 3]
        if config.action_frame == "relative_topdown":
            yaw = out[..., a + 5]
            out[..., a + 3], out[..., a + 4], out[..., a + 5] = np.cos(2 * yaw), np.sin(2 * yaw), 0.0
            continue
        rot = out[..., a + 3 : a + 6] - state[..., s + 3 : s + 6]
        out[..., a + 3 : a + 6] = np.pi - np.mod(np.pi - rot, 2 * np.pi)  # wrap to (-pi, pi]
    return out


def actions_from_policy_frame(actions: np.ndarray, state: np.ndarray, config: Any) -> np.ndarray:
    """Inverse of ``actions_to_policy_frame``: the network's chunk back in the robot's action units.

    Under ``relative_topdown`` the yaw is the one of the two half-turn-equivalent yaws nearest to
    the tool's current yaw (what the scripted expert does too), tilt zero.
    """
    if config.action_frame == "absolute":
        return actions
    out = np.array(actions, dtype=np.float32, copy=True)
    state = np.asarray(state, dtype=np.float32)[..., None, :]
    for a, s in _pose_columns(config):
        if config.action_frame == "relative_topdown":
            out[..., a : a + 3] += state[..., s : s + 3]
            half = np.arctan2(out[..., a + 4], out[..., a + 3]) / 2.0  # yaw modulo pi
            current = state[..., s + 5]
            step = np.mod(half - current + np.pi / 2, np.pi) - np.pi / 2  # in [-pi/2, pi/2)
            out[..., a + 3], out[..., a + 4], out[..., a + 5] = 0.0, 0.0, current + step
            continue
        out[..., a : a + 6] += state[..., s : s + 6]
    return out


def drop_state_features(state: Any, config: Any, key: str = "state") -> Any:
    """The normalised ``state`` ``(..., S)`` (or ``privileged`` with ``key="privileged"``) with the
    features of ``config.state_dropped`` (``config.privileged_dropped``) set to zero."""
    dropped = config.privileged_dropped if key == "privileged" else config.state_dropped
    if not dropped:
        return state
    state = state.clone() if isinstance(state, torch.Tensor) else np.array(state, copy=True)
    state[..., list(dropped)] = 0
    return state
