"""Training samples from the frame store through a dataset snapshot: action-chunk windows.

A sample is the observation at frame ``t`` of an included range ``[first, last]`` and the
action chunk ``a_t .. a_(t+H-1)``. Padding at range ends (a human segment that stops inside a
longer episode, or the episode's last frame): steps past ``last`` repeat the last included
action and get ``action_mask = 0``, so the loss ignores them and the policy never learns
the frames that Algorithm 1 left out (policy frames of an intervened episode). Holding the
last action is also what a robot does at the end of a demonstration, so sampled chunks stay
physically plausible.

Camera frames are decoded in ``__getitem__``, that is in the data-loader worker processes.
Cameras run slower than the control loop, so the image of frame ``t`` is the newest one
captured at or before ``t``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from rac_core.errors import InvalidInput
from storage.framestore import FrameReader, FrameStore


@dataclass(frozen=True)
class WindowIndex:
    """Where one sample comes from."""

    episode_id: int
    t: int  # frame of the observation
    last: int  # last included frame of the range this sample lies in


class SnapshotWindows:
    """A map-style dataset of action-chunk windows over a snapshot's frame ranges.

    ``snapshot_episodes`` is ``DatasetSnapshot.episodes``: ``[{"episode_id", "ranges"}]``.
    """

    def __init__(
        self,
        store: FrameStore,
        snapshot_episodes: Sequence[dict[str, Any]],
        *,
        horizon: int,
        cameras: Sequence[str] = (),
        with_privileged: bool = True,
    ) -> None:
        if horizon < 1:
            raise InvalidInput(f"horizon must be >= 1 frames, got {horizon}", horizon=horizon)
        self.store = store
        self.horizon = horizon  # frames per action chunk
        self.cameras = tuple(cameras)
        self.with_privileged = with_privileged
        self.index: list[WindowIndex] = []
        for entry in snapshot_episodes:
            episode_id = int(entry["episode_id"])
            committed = store.committed_frames(episode_id)
            for first, last in entry["ranges"]:
                if first < 0 or last >= committed or first > last:
                    raise InvalidInput(
                        f"snapshot range [{first}, {last}] of episode {episode_id} is outside its "
                        f"{committed} committed frames",
                        episode_id=episode_id,
                    )
                self.index.extend(WindowIndex(episode_id, t, last) for t in range(first, last + 1))
        self._readers: dict[int, FrameReader] = {}
        self._columns: dict[int, dict[str, np.ndarray]] = {}

    def __getstate__(self) -> dict[str, Any]:
        # Readers hold memory maps: each data-loader worker opens its own.
        state = self.__dict__.copy()
        state["_readers"] = {}
        state["_columns"] = {}
        return state

    def __len__(self) -> int:
        return len(self.index)

    def _episode(self, episode_id: int) -> tuple[FrameReader, dict[str, np.ndarray]]:
        reader = self._readers.get(episode_id)
        if reader is None:
            reader = self.store.reader(episode_id)
            columns = {"state": reader.column("state"), "action": reader.column("action")}
            if self.with_privileged:
                columns["privileged"] = np.nan_to_num(reader.column("privileged"))
            for cam in self.cameras:
                times = reader.camera_times(cam)
                have = np.where(np.isnan(times), -1, np.arange(len(times)))
                columns[f"latest.{cam}"] = np.maximum.accumulate(have)
            self._readers[episode_id] = reader
            self._columns[episode_id] = columns
        return reader, self._columns[episode_id]

    def lowdim(self, i: int) -> dict[str, Any]:
        """Sample ``i`` without camera images (read by normalisation statistics: no JPEG decoding)."""
        return self._sample(i, images=False)

    def __getitem__(self, i: int) -> dict[str, Any]:
        return self._sample(i, images=True)

    def _sample(self, i: int, *, images: bool) -> dict[str, Any]:
        where = self.index[i]
        reader, cols = self._episode(where.episode_id)
        steps = np.arange(where.t, where.t + self.horizon)
        valid = steps <= where.last
        actions = cols["action"][np.minimum(steps, where.last)].astype(np.float32)
        sample: dict[str, Any] = {
            "state": cols["state"][where.t].astype(np.float32),
            "actions": actions,
            "action_mask": valid.astype(np.float32),
        }
        if self.with_privileged:
            sample["privileged"] = cols["privileged"][where.t].astype(np.float32)
        if self.cameras and images:
            images = {}
            for cam in self.cameras:
                j = int(cols[f"latest.{cam}"][where.t])
                if j < 0:  # no image yet at this frame: use the episode's first one
                    j = int(np.argmax(cols[f"latest.{cam}"] >= 0))
                image = reader.camera(cam, j)
                if image is None:
                    raise InvalidInput(f"episode {where.episode_id} has no {cam} images", camera=cam)
                images[cam] = image
            sample["images"] = images
        return sample
