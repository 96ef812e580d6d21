"""The SAM2 tracker: SAM2's video predictor follows each gripper from a prompt on the first frame."""

from __future__ import annotations

import logging
import tempfile
import warnings
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from rac_core.errors import InvalidInput
from rac_core.tracking.types import (
    CheckpointNotFound,
    GripperPrompt,
    GripperTracker,
    GripperTracks,
    InvalidCheckpoint,
    InvalidPrompt,
    Progress,
    TrackerFailed,
    UnknownSam2Config,
    check_frames,
    check_stride,
)

log = logging.getLogger(__name__)


def mask_centroid(
    mask: np.ndarray, *, min_area_px: int = 1, max_area_fraction: float = 1.0
) -> tuple[tuple[float, float], bool]:
    """Centroid ``(u, v)`` of a boolean HxW mask and whether it counts as a detection.

    A detection needs at least ``min_area_px`` pixels and at most ``max_area_fraction`` of the
    image; otherwise the centroid is ``(nan, nan)`` and the flag False.
    """
    m = np.asarray(mask, dtype=bool)
    if m.ndim != 2:
        raise InvalidInput(f"mask must be 2-D, got shape {m.shape}")
    area = int(m.sum())
    if area < max(1, min_area_px) or area > max_area_fraction * m.size:
        return (float("nan"), float("nan")), False
    vs, us = np.nonzero(m)
    return (float(us.mean()), float(vs.mean())), True


class Sam2Tracker(GripperTracker):
    """SAM2 video tracking of each gripper, one SAM2 object per gripper.

    The frames (every ``stride``-th) are written as JPEGs to a temporary folder, which is what
    the installed predictor reads; each gripper is prompted on the first frame with
    ``add_new_points_or_box``; ``propagate_in_video`` yields per-frame mask logits, and a
    gripper's position is the centroid of its mask (logits > 0).

    ``checkpoint`` is a local file; ``None`` builds randomly initialised weights, which is only
    useful for tests of the code path (the tracks mean nothing). ``image_size`` overrides the
    model's input resolution (the configs use 1024); a smaller one runs faster and is less
    accurate. The SAM2 state holds every processed frame in memory at that resolution
    (about 12 MB per frame at 1024), so long episodes want a stride.
    """

    name = "sam2"

    def __init__(
        self,
        *,
        config: str = "configs/sam2.1/sam2.1_hiera_t.yaml",
        checkpoint: Path | str | None,
        stride: int = 1,
        device: str | None = None,
        image_size: int | None = None,
        min_area_px: int = 4,
        max_area_fraction: float = 0.25,
        jpeg_quality: int = 95,
    ) -> None:
        self.config = config  # SAM2 model config name inside the sam2 package
        self.checkpoint = None if checkpoint is None else Path(checkpoint)  # local .pt file, None = random init
        if self.checkpoint is not None and not self.checkpoint.is_file():
            raise CheckpointNotFound(
                f"SAM2 checkpoint {str(self.checkpoint)!r} does not exist; set RAC_SAM2_CHECKPOINT to a local file "
                "(nothing is downloaded)",
                path=str(self.checkpoint),
            )
        self.stride = check_stride(stride)  # track every stride-th frame (frames)
        self.device = device or _default_device()  # torch device the model runs on
        if image_size is not None and (image_size < 64 or image_size % 16):
            raise InvalidInput(f"SAM2 image_size must be a multiple of 16 and >= 64, got {image_size}")
        self.image_size = image_size  # model input resolution (pixels, square); None = the config's
        self.min_area_px = min_area_px  # smallest mask that counts as a detection (pixels)
        self.max_area_fraction = max_area_fraction  # largest plausible gripper mask (fraction of image)
        self.jpeg_quality = jpeg_quality  # quality of the temporary JPEG frames (0-100)
        self._predictor: Any = None

    @property
    def predictor(self) -> Any:
        """The SAM2 video predictor, built on first use and kept for later episodes."""
        if self._predictor is None:
            self._predictor = self._build()
        return self._predictor

    def _build(self) -> Any:
        from hydra.errors import MissingConfigException
        from sam2.build_sam import build_sam2_video_predictor

        overrides = [] if self.image_size is None else [f"++model.image_size={self.image_size}"]
        try:
            predictor = build_sam2_video_predictor(
                self.config,
                ckpt_path=None if self.checkpoint is None else str(self.checkpoint),
                device=self.device,
                hydra_overrides_extra=overrides,
            )
        except MissingConfigException as exc:
            raise UnknownSam2Config(f"sam2 ships no model config {self.config!r}", config=self.config) from exc
        except Exception as exc:  # whatever a foreign file makes torch.load / load_state_dict raise
            if self.checkpoint is None:
                raise
            detail = f"{type(exc).__name__}: {exc}"
            raise InvalidCheckpoint(
                f"{str(self.checkpoint)!r} is not a SAM2 checkpoint for config {self.config!r} ({detail[:300]})",
                path=str(self.checkpoint),
            ) from exc
        log.info(
            "SAM2 video predictor %s on %s (image size %d, %s)",
            self.config,
            self.device,
            predictor.image_size,
            "random weights" if self.checkpoint is None else self.checkpoint.name,
        )
        return predictor

    def track(
        self,
        frames: Sequence[np.ndarray],
        prompts: Mapping[str, GripperPrompt],
        *,
        progress: Progress | None = None,
    ) -> GripperTracks:
        """Track each prompted gripper through every ``stride``-th frame with SAM2."""
        import torch

        height, width = check_frames(frames)
        if not prompts:
            raise InvalidPrompt("SAM2 needs a prompt (point or box) for at least one gripper on frame 0")
        for name, prompt in prompts.items():
            if not isinstance(prompt, GripperPrompt):
                raise InvalidPrompt(f"prompt for gripper {name!r} must be a GripperPrompt", gripper=name)
            prompt.check_inside(width, height, name)
        names = tuple(prompts)
        idx = self.processed_indices(len(frames))
        positions = np.full((len(idx), len(names), 2), np.nan)
        valid = np.zeros((len(idx), len(names)), dtype=bool)
        predictor = self.predictor
        autocast = (
            torch.autocast("cuda", dtype=torch.bfloat16)
            if str(self.device).startswith("cuda")
            else torch.autocast("cpu", enabled=False)
        )
        with tempfile.TemporaryDirectory(prefix="rac-sam2-") as folder, torch.inference_mode(), autocast:
            self._write_jpegs(frames, idx, Path(folder))
            with warnings.catch_warnings():
                # sam2's optional CUDA extension (hole filling) is not built in wheels; it says so per frame
                warnings.filterwarnings("ignore", message=r".*cannot import name '_C'.*")
                state = predictor.init_state(video_path=folder, offload_video_to_cpu=True)
                try:
                    for obj_id, name in enumerate(names):
                        p = prompts[name]
                        kwargs: dict[str, Any] = {}
                        if p.point is not None:
                            kwargs["points"] = np.array([p.point], dtype=np.float32)
                            kwargs["labels"] = np.array([1], dtype=np.int32)
                        if p.box is not None:
                            kwargs["box"] = np.array(p.box, dtype=np.float32)
                        predictor.add_new_points_or_box(state, frame_idx=0, obj_id=obj_id, **kwargs)
                    done = 0
                    for local_idx, obj_ids, mask_logits in predictor.propagate_in_video(state):
                        masks = (mask_logits[:, 0] > 0).cpu().numpy()
                        for k, obj_id in enumerate(obj_ids):
                            uv, ok = mask_centroid(
                                masks[k], min_area_px=self.min_area_px, max_area_fraction=self.max_area_fraction
                            )
                            positions[local_idx, obj_id] = uv
                            valid[local_idx, obj_id] = ok
                        done += 1
                        if progress is not None:
                            progress(done, len(idx))
                except (RuntimeError, ValueError) as exc:
                    raise TrackerFailed(f"SAM2 failed while tracking: {exc}") from exc
                finally:
                    predictor.reset_state(state)
        return GripperTracks(
            grippers=names, frame_indices=idx, positions=positions, valid=valid, image_size=(height, width)
        )

    def _write_jpegs(self, frames: Sequence[np.ndarray], idx: np.ndarray, folder: Path) -> None:
        # the predictor reads "<n>.jpg" in numeric order, n = position in the processed sequence
        params = [cv2.IMWRITE_JPEG_QUALITY, int(self.jpeg_quality)]
        for n, i in enumerate(idx):
            bgr = cv2.cvtColor(np.ascontiguousarray(frames[int(i)]), cv2.COLOR_RGB2BGR)
            if not cv2.imwrite(str(folder / f"{n:06d}.jpg"), bgr, params):
                raise TrackerFailed(f"could not write a temporary JPEG frame to {folder}")


def _default_device() -> str:
    import torch

    return "cuda" if torch.cuda.is_available() else "cpu"
