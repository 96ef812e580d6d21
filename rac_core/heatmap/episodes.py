"""From recorded episodes to gripper tracks: the glue between the frame record and the heatmap maths.

An episode as the heatmap builder needs it is :class:`EpisodeRecord`: per frame the sub-task and
each gripper's tool position in world coordinates (from the recorded state vector), and the
overhead images with the frame each was stored on. Two ways to turn it into tracks:

- :func:`projection_tracks` (tracker ``sim``): project every ``stride``-th frame's recorded tool
  positions through the simulator's overhead camera. Exact, needs no images.
- :func:`sam2_tracks` (tracker ``sam2``): run :class:`~rac_core.tracking.Sam2Tracker` over the
  stored overhead images (every ``stride``-th of them), prompted on the first image by the
  projection of the tool positions at the moment that image shows; the tracks are mapped back
  to episode frame indices.

The state vector's ``<arm>.ee_pos.{x,y,z}`` are tool positions in each arm's robot base frame;
in the simulator a base frame has the world's orientation and sits at ``ARM_BASES[arm]``, so
world = base position + ``ARM_BASES[arm]`` (:func:`tool_world_from_state`).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import cv2
import numpy as np

from rac_core.errors import InvalidInput
from rac_core.vocabulary import HeatmapTracker  # noqa: F401  (re-exported: older imports name it here)
from rac_core.heatmap.maps import Heatmap
from rac_core.tracking import (
    GripperTracker,
    GripperTracks,
    PinholeCamera,
    ProjectionTracker,
    Progress,
    prompts_from_projection,
)


class NoOverheadImages(InvalidInput):
    """An episode has no stored overhead images, which the SAM2 tracker needs."""


class MissingStateFields(InvalidInput):
    """The recorded state vector lacks the tool positions the heatmap needs."""


@dataclass
class EpisodeRecord:
    """One recorded episode, reduced to what the heatmap needs.

    ``images`` holds only the overhead frames that were stored (cameras run slower than the
    control loop); ``image_frames[k]`` is the episode frame ``images[k]`` was stored on and
    ``image_times[k]`` the sim time the image shows.
    """

    episode_id: int  # the episode's id in the database
    subtask: np.ndarray  # (N,) int sub-task of each frame
    t_sim: np.ndarray  # (N,) float64 sim time of each frame (s)
    tool_world: dict[str, np.ndarray]  # gripper name -> (N, 3) tool position, world frame (m)
    image_frames: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))  # (K,) episode frame index
    image_times: np.ndarray = field(default_factory=lambda: np.zeros(0))  # (K,) time each image shows (s)
    images: list[np.ndarray] = field(default_factory=list)  # K uint8 HxWx3 RGB overhead images

    def __post_init__(self) -> None:
        self.subtask = np.asarray(self.subtask).astype(np.int64)
        self.t_sim = np.asarray(self.t_sim, dtype=np.float64)
        n = len(self.subtask)
        if self.t_sim.shape != (n,):
            raise InvalidInput(f"episode {self.episode_id}: {n} sub-task entries but {len(self.t_sim)} times")
        for name, traj in self.tool_world.items():
            if np.asarray(traj).shape != (n, 3):
                raise InvalidInput(f"episode {self.episode_id}: tool {name!r} positions must be ({n}, 3)")
        self.image_frames = np.asarray(self.image_frames, dtype=np.int64)
        self.image_times = np.asarray(self.image_times, dtype=np.float64)
        if not len(self.image_frames) == len(self.image_times) == len(self.images):
            raise InvalidInput(f"episode {self.episode_id}: image frames, times and images differ in number")

    def __len__(self) -> int:
        return len(self.subtask)


def tool_world_from_state(
    state: np.ndarray,
    state_names: Sequence[str],
    arm_bases: Mapping[str, np.ndarray],
) -> dict[str, np.ndarray]:
    """``{arm: (N, 3)}`` world tool positions from recorded states ``(N, D)``.

    ``<arm>.ee_pos.{x,y,z}`` are in the arm's base frame, which has the world's orientation and
    its origin at ``arm_bases[arm]`` (metres).
    """
    s = np.asarray(state, dtype=np.float64)
    names = list(state_names)
    if s.ndim != 2 or s.shape[1] != len(names):
        raise InvalidInput(f"states must be (N, {len(names)}) for the given state names, got {s.shape}")
    out = {}
    for arm, base in arm_bases.items():
        keys = [f"{arm}.ee_pos.{a}" for a in "xyz"]
        missing = [k for k in keys if k not in names]
        if missing:
            raise MissingStateFields(f"the state has no {missing}", fields=missing)
        cols = [names.index(k) for k in keys]
        out[arm] = s[:, cols] + np.asarray(base, dtype=np.float64)
    return out


def projection_tracks(
    record: EpisodeRecord,
    camera: PinholeCamera,
    *,
    stride: int = 1,
    grippers: Sequence[str] | None = None,
    progress: Progress | None = None,
) -> GripperTracks:
    """Tracks of every ``stride``-th episode frame from the recorded tool positions (exact)."""
    names = tuple(grippers or record.tool_world)
    missing = [g for g in names if g not in record.tool_world]
    if missing:
        raise InvalidInput(f"episode {record.episode_id} has no tool positions for {missing}", grippers=missing)
    tracker = ProjectionTracker(camera, {g: record.tool_world[g] for g in names}, stride=stride)
    return tracker.track(None, progress=progress)


def state_at(record: EpisodeRecord, t: float) -> int:
    """Index of the last frame whose sim time is at or before ``t`` (the state an image shows)."""
    i = int(np.searchsorted(record.t_sim, t, side="right")) - 1
    return min(max(i, 0), len(record) - 1)


def sam2_tracks(
    record: EpisodeRecord,
    tracker: GripperTracker,
    camera: PinholeCamera,
    *,
    grippers: Sequence[str] | None = None,
    box_radius_m: float | None = 0.04,
    progress: Progress | None = None,
) -> GripperTracks:
    """Track the grippers through the episode's stored overhead images with an image tracker.

    The prompts on the first image are the projections of the tool positions of the frame that
    image shows (by sim time). The tracker's frame stride applies to the stored images; the
    returned tracks are indexed by episode frame.
    """
    if not record.images:
        raise NoOverheadImages(
            f"episode {record.episode_id} has no stored overhead images; record with the overhead camera "
            "or build with the sim tracker",
            episode_id=record.episode_id,
        )
    names = tuple(grippers or record.tool_world)
    first = state_at(record, float(record.image_times[0]))
    world = {g: record.tool_world[g][first : first + 1] for g in names}
    prompts = prompts_from_projection(camera, world, frame=0, box_radius_m=box_radius_m)
    tracks = tracker.track(record.images, prompts, progress=progress)
    return GripperTracks(
        grippers=tracks.grippers,
        frame_indices=record.image_frames[tracks.frame_indices],
        positions=tracks.positions,
        valid=tracks.valid,
        image_size=tracks.image_size,
    )



def colour_map_image(
    heatmap: Heatmap,
    subtask: int | None = None,
    *,
    gripper: str | None = None,
    colormap: int = cv2.COLORMAP_JET,
    box_colour: tuple[int, int, int] = (255, 255, 255),
) -> np.ndarray:
    """The bare colour-mapped heatmap (RGB uint8, the heatmap's image size) with the start boxes.

    ``gripper=None`` shows the pixel-wise maximum of the grippers' maps, as the overlay does;
    ``subtask=None`` the map pooled over all sub-tasks (without start boxes).
    """
    if gripper is None:
        if heatmap.grippers:
            heat = np.max([heatmap.map(subtask, g) for g in heatmap.grippers], axis=0)
        else:
            heat = np.zeros(heatmap.image_size, np.float32)
    else:
        heat = heatmap.map(subtask, gripper)
    grey = np.rint(np.clip(heat, 0.0, 1.0) * 255).astype(np.uint8)
    image = cv2.cvtColor(cv2.applyColorMap(grey, colormap), cv2.COLOR_BGR2RGB)
    if subtask is not None:
        for g, b in heatmap.start_boxes_of(subtask).items():
            if gripper in (None, g):
                cv2.rectangle(image, (b[0], b[1]), (b[2], b[3]), box_colour, 1)
    return image
