"""Gripper tracking on the overhead camera: where each gripper is, in pixels, frame by frame.

Two trackers share one interface, :class:`GripperTracker`:

- :class:`Sam2Tracker` follows each gripper through the episode's overhead frames with SAM2's
  video predictor, prompted by a point or a box per gripper on the first frame. It is what a real
  camera needs. Weights come from a local checkpoint file; nothing is ever downloaded.
- :class:`ProjectionTracker` projects the gripper sites' known 3D world positions through the
  camera's pinhole model. In simulation that is exact, so it is also the reference SAM2 is
  measured against.

Pixel convention (OpenCV): ``u`` grows to the right, ``v`` downwards, and integer coordinates are
pixel *centres*, so pixel ``(row, col)`` is the point ``(u=col, v=row)`` and the image spans
``[-0.5, W-0.5] x [-0.5, H-0.5]``. The camera frame is OpenCV's too: x right, y down, z forward
(looking direction). MuJoCo cameras look down their -z axis with y up; :func:`camera_from_mujoco`
converts.

The package's modules, one concept each: ``types`` (prompts, tracks, errors, the interface),
``pinhole`` (camera maths), ``projection`` (:class:`ProjectionTracker`) and ``sam2_tracker``
(:class:`Sam2Tracker`). Everything is importable from ``rac_core.tracking`` as before.
"""

from __future__ import annotations

from rac_core.tracking.pinhole import (
    PinholeCamera,
    camera_from_backend,
    camera_from_mujoco,
    check_rigid,
    intrinsic_matrix,
    project_points,
)
from rac_core.tracking.projection import (
    ProjectionTracker,
    gripper_world_from_sites,
    prompt_from_projection,
    prompts_from_projection,
)
from rac_core.tracking.sam2_tracker import Sam2Tracker, mask_centroid
from rac_core.tracking.types import (
    CheckpointNotFound,
    GripperPrompt,
    GripperTracker,
    GripperTracks,
    InvalidCamera,
    InvalidCheckpoint,
    InvalidFrames,
    InvalidPrompt,
    Progress,
    TrackerFailed,
    UnknownSam2Config,
    UnsupportedCamera,
    check_frames,
    check_stride,
)

__all__ = [
    "CheckpointNotFound", "GripperPrompt", "GripperTracker", "GripperTracks", "InvalidCamera",
    "InvalidCheckpoint", "InvalidFrames", "InvalidPrompt", "PinholeCamera", "Progress",
    "ProjectionTracker", "Sam2Tracker", "TrackerFailed", "UnknownSam2Config", "UnsupportedCamera",
    "camera_from_backend", "camera_from_mujoco", "check_frames", "check_rigid", "check_stride",
    "gripper_world_from_sites", "intrinsic_matrix", "mask_centroid", "project_points",
    "prompt_from_projection", "prompts_from_projection",
]
