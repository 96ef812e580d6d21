"""Guidance heatmaps: where the demonstrations' grippers went, per sub-task, on the overhead image.

The operator recovers *toward where the demonstrations went*. From gripper tracks of chosen
episodes (usually the round-0 demos) :class:`HeatmapBuilder` counts, per sub-task and per
gripper, how often each overhead pixel was visited, and where each gripper started each sub-task
(a bounding box of its pixels on the first frames of that sub-task across the episodes).
:class:`Heatmap` keeps the raw counts; its maps are the counts Gaussian-smoothed
(``cv2.GaussianBlur``, sigma in pixels) and divided by their maximum, so 1 is the most visited
place and 0 never visited. :class:`HeatmapOverlay` blends the current sub-task's map onto the
live overhead frame at camera rate.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

import cv2
import numpy as np

from rac_core.errors import InvalidInput, NotFound
from rac_core.tracking import GripperTracks

FORMAT_VERSION = 1  # version of the .npz artifact layout


class UnknownSubtask(NotFound):
    """The heatmap has no sub-task with this index."""


class UnknownGripper(NotFound):
    """The heatmap has no gripper with this name."""


class InvalidHeatmapArtifact(InvalidInput):
    """A file is not a heatmap artifact this version can read."""


@dataclass(frozen=True)
class HeatmapParams:
    """How a heatmap was built; saved with it so it can be rebuilt the same way."""

    sigma_px: float = 6.0  # standard deviation of the Gaussian smoothing (pixels)
    start_frames: int = 3  # processed frames at the start of each sub-task that define its start box (frames)
    margin_px: int = 8  # margin added on every side of the start box (pixels)
    tracker: str = "sim"  # which tracker produced the gripper positions ("sim", "sam2")
    stride: int = 1  # the tracker's frame stride (frames)

    def __post_init__(self) -> None:
        if not self.sigma_px >= 0:
            raise InvalidInput(f"sigma_px must be >= 0, got {self.sigma_px!r}")
        if self.start_frames < 1:
            raise InvalidInput(f"start_frames must be >= 1, got {self.start_frames!r}")
        if self.margin_px < 0:
            raise InvalidInput(f"margin_px must be >= 0, got {self.margin_px!r}")
        if self.stride < 1:
            raise InvalidInput(f"stride must be >= 1, got {self.stride!r}")


Box = tuple[int, int, int, int]  # (u0, v0, u1, v1) inclusive pixel bounds


@dataclass
class Heatmap:
    """Visitation counts per sub-task and gripper on the overhead image, with start boxes.

    ``counts[s, g]`` is how many processed frames of sub-task ``subtasks[s]`` had gripper
    ``grippers[g]`` at each pixel. ``start_boxes[s, g]`` is ``(u0, v0, u1, v1)`` around where that
    gripper was when the sub-task started, or all -1 when it was never seen there.
    """

    grippers: tuple[str, ...]  # gripper names, the order of the second axis of counts
    subtasks: tuple[int, ...]  # sub-task indices, the order of the first axis of counts
    counts: np.ndarray  # (S, G, H, W) float32 visits per pixel (frames)
    start_boxes: np.ndarray  # (S, G, 4) int32 start box per sub-task and gripper, -1 where unknown
    params: HeatmapParams = field(default_factory=HeatmapParams)
    episodes: int = 0  # episodes that went into the counts
    frames: int = 0  # processed frames that went into the counts
    background: np.ndarray | None = None  # (H, W, 3) uint8 overhead frame to draw on when no live frame is given
    _cache: dict = field(default_factory=dict, init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        self.grippers = tuple(self.grippers)
        self.subtasks = tuple(int(s) for s in self.subtasks)
        self.counts = np.asarray(self.counts, dtype=np.float32)
        self.start_boxes = np.asarray(self.start_boxes, dtype=np.int32)
        s, g = len(self.subtasks), len(self.grippers)
        if self.counts.ndim != 4 or self.counts.shape[:2] != (s, g):
            raise InvalidInput(f"counts must be (S={s}, G={g}, H, W), got {self.counts.shape}")
        if self.start_boxes.shape != (s, g, 4):
            raise InvalidInput(f"start_boxes must be (S={s}, G={g}, 4), got {self.start_boxes.shape}")
        if self.background is not None:
            self.background = np.asarray(self.background, dtype=np.uint8)
            if self.background.shape != (*self.image_size, 3):
                raise InvalidInput(f"background must be {self.image_size} x 3, got {self.background.shape}")

    @property
    def image_size(self) -> tuple[int, int]:
        """``(height, width)`` of the overhead image the heatmap lies on (pixels)."""
        return int(self.counts.shape[2]), int(self.counts.shape[3])

    def subtask_slot(self, subtask: int) -> int:
        """Position of ``subtask`` on the first axis of :attr:`counts`."""
        try:
            return self.subtasks.index(int(subtask))
        except ValueError:
            raise UnknownSubtask(
                f"heatmap has sub-tasks {list(self.subtasks)}, not {subtask!r}", subtask=subtask
            ) from None

    def gripper_slot(self, gripper: str) -> int:
        """Position of ``gripper`` on the second axis of :attr:`counts`."""
        try:
            return self.grippers.index(gripper)
        except ValueError:
            raise UnknownGripper(
                f"heatmap has grippers {list(self.grippers)}, not {gripper!r}", gripper=gripper
            ) from None

    def map(self, subtask: int | None = None, gripper: str | None = None) -> np.ndarray:
        """The smoothed visitation map in [0, 1], (H, W) float32.

        ``subtask=None`` pools all sub-tasks, ``gripper=None`` all grippers (counts are summed
        before smoothing, so a pooled map weighs every visit the same). All zeros when nothing
        was visited.
        """
        key = ("map", subtask, gripper)
        if key not in self._cache:
            s = slice(None) if subtask is None else self.subtask_slot(subtask)
            g = slice(None) if gripper is None else self.gripper_slot(gripper)
            selected = self.counts[s, g]
            counts = selected.reshape(-1, *self.image_size).sum(axis=0, dtype=np.float32)
            self._cache[key] = smooth_and_normalise(counts, self.params.sigma_px)
        return self._cache[key]

    def start_box(self, subtask: int, gripper: str | None = None) -> Box | None:
        """``(u0, v0, u1, v1)`` inclusive pixel bounds where ``gripper`` starts sub-task ``subtask``.

        ``gripper=None`` gives the box around every gripper's start. None when never seen.
        """
        boxes = self.start_boxes[self.subtask_slot(subtask)]
        if gripper is not None:
            boxes = boxes[self.gripper_slot(gripper)][None]
        known = boxes[np.all(boxes >= 0, axis=1)]
        if len(known) == 0:
            return None
        return (
            int(known[:, 0].min()),
            int(known[:, 1].min()),
            int(known[:, 2].max()),
            int(known[:, 3].max()),
        )

    def start_boxes_of(self, subtask: int) -> dict[str, Box]:
        """The known start box of each gripper for sub-task ``subtask``."""
        out = {}
        for g in self.grippers:
            box = self.start_box(subtask, g)
            if box is not None:
                out[g] = box
        return out

    def save(self, path: Path | str) -> Path:
        """Write the heatmap as an ``.npz`` artifact (counts, boxes, parameters); return the path."""
        path = Path(path)
        meta = {
            "format_version": FORMAT_VERSION,
            "grippers": list(self.grippers),
            "subtasks": list(self.subtasks),
            "params": asdict(self.params),
            "episodes": int(self.episodes),
            "frames": int(self.frames),
        }
        arrays = {
            "meta": np.array(json.dumps(meta)),
            "counts": self.counts,
            "start_boxes": self.start_boxes,
        }
        if self.background is not None:
            arrays["background"] = self.background
        path.parent.mkdir(parents=True, exist_ok=True)
        # np.savez appends ".npz" to names without it; write to an explicit file handle instead
        with path.open("wb") as fh:
            np.savez_compressed(fh, **arrays)
        return path

    @classmethod
    def load(cls, path: Path | str) -> Heatmap:
        """Read an artifact written by :meth:`save`."""
        path = Path(path)
        if not path.is_file():
            raise NotFound(f"no heatmap artifact at {str(path)!r}", path=str(path))
        try:
            with np.load(path, allow_pickle=False) as z:
                meta = json.loads(str(z["meta"]))
                counts = z["counts"]
                boxes = z["start_boxes"]
                background = z["background"] if "background" in z.files else None
        except (OSError, ValueError, KeyError) as exc:
            raise InvalidHeatmapArtifact(f"{str(path)!r} is not a heatmap artifact: {exc}", path=str(path)) from exc
        if meta.get("format_version") != FORMAT_VERSION:
            raise InvalidHeatmapArtifact(
                f"{str(path)!r} has format {meta.get('format_version')!r}, this version reads {FORMAT_VERSION}",
                path=str(path),
            )
        return cls(
            grippers=tuple(meta["grippers"]),
            subtasks=tuple(meta["subtasks"]),
            counts=counts,
            start_boxes=boxes,
            params=HeatmapParams(**meta["params"]),
            episodes=meta["episodes"],
            frames=meta["frames"],
            background=background,
        )

    def render(
        self,
        subtask: int | None = None,
        *,
        frame: np.ndarray | None = None,
        opacity: float = 0.6,
        gripper: str | None = None,
    ) -> np.ndarray:
        """One overlay image (RGB uint8): ``frame``, else the stored background, else black."""
        if frame is None:
            frame = self.background if self.background is not None else np.zeros((*self.image_size, 3), np.uint8)
        return HeatmapOverlay(self, opacity=opacity, gripper=gripper).render(frame, subtask)


def smooth_and_normalise(counts: np.ndarray, sigma_px: float) -> np.ndarray:
    """Gaussian-smooth a (H, W) count image (zero outside the image) and scale its peak to 1."""
    heat = np.asarray(counts, dtype=np.float32)
    if sigma_px > 0:
        heat = cv2.GaussianBlur(heat, ksize=(0, 0), sigmaX=sigma_px, sigmaY=sigma_px, borderType=cv2.BORDER_CONSTANT)
    peak = float(heat.max()) if heat.size else 0.0
    if peak <= 0:
        return np.zeros_like(heat, dtype=np.float32)
    return np.clip(heat / peak, 0.0, 1.0).astype(np.float32)


class HeatmapBuilder:
    """Accumulates gripper visits from episodes' tracks into a :class:`Heatmap`.

    Each episode brings its tracks and, for every episode frame, the index of the sub-task that
    frame belongs to. Only valid positions that lie on the image are counted (rounded to the
    nearest pixel). With ``subtasks`` given, frames of other sub-tasks are left out (and counted
    in :attr:`skipped_frames`); otherwise the sub-tasks are those that occur.
    """

    def __init__(
        self,
        image_size: tuple[int, int],
        grippers: Sequence[str],
        *,
        subtasks: Sequence[int] | None = None,
        params: HeatmapParams | None = None,
    ) -> None:
        h, w = (int(x) for x in image_size)
        if h < 1 or w < 1:
            raise InvalidInput(f"image size must be positive, got {image_size!r}")
        if not grippers or len(set(grippers)) != len(grippers):
            raise InvalidInput(f"need distinct gripper names, got {list(grippers)!r}")
        self.image_size = (h, w)
        self.grippers = tuple(grippers)
        self.params = params or HeatmapParams()
        self._fixed_subtasks = None if subtasks is None else tuple(int(s) for s in subtasks)
        self._counts: dict[int, np.ndarray] = {}
        self._starts: dict[int, list[list[np.ndarray]]] = {}  # sub-task -> per gripper start pixels
        if self._fixed_subtasks is not None:
            for s in self._fixed_subtasks:
                self._slot(s)
        self.episodes = 0
        self.frames = 0
        self.skipped_frames = 0

    def _slot(self, subtask: int) -> np.ndarray:
        if subtask not in self._counts:
            self._counts[subtask] = np.zeros((len(self.grippers), *self.image_size), dtype=np.float32)
            self._starts[subtask] = [[] for _ in self.grippers]
        return self._counts[subtask]

    def add_episode(self, tracks: GripperTracks, subtask_of_frame: Sequence[int] | np.ndarray) -> None:
        """Count one episode's visits; ``subtask_of_frame[i]`` is episode frame ``i``'s sub-task."""
        if tuple(tracks.image_size) != self.image_size:
            raise InvalidInput(f"tracks are on a {tracks.image_size} image, the heatmap is {self.image_size}")
        missing = [g for g in self.grippers if g not in tracks.grippers]
        if missing:
            raise InvalidInput(f"tracks lack grippers {missing}", grippers=missing)
        sub = np.asarray(subtask_of_frame)
        if sub.ndim != 1 or not np.issubdtype(sub.dtype, np.integer):
            raise InvalidInput(f"subtask_of_frame must be a 1-D integer sequence, got {sub.dtype} {sub.shape}")
        if len(tracks) and (tracks.frame_indices.min() < 0 or tracks.frame_indices.max() >= len(sub)):
            raise InvalidInput(
                f"tracks reach frame {int(tracks.frame_indices.max())}, subtask_of_frame has {len(sub)} frames"
            )
        order = [tracks.grippers.index(g) for g in self.grippers]
        pos = tracks.positions[:, order]  # (T, G, 2)
        ok = tracks.valid[:, order].copy()
        h, w = self.image_size
        with np.errstate(invalid="ignore"):
            cols = np.rint(pos[..., 0])
            rows = np.rint(pos[..., 1])
            ok &= np.isfinite(cols) & np.isfinite(rows) & (cols >= 0) & (cols < w) & (rows >= 0) & (rows < h)
        frame_sub = sub[tracks.frame_indices]
        seen_start: dict[int, int] = {}
        for t in range(len(tracks)):
            s = int(frame_sub[t])
            if self._fixed_subtasks is not None and s not in self._fixed_subtasks:
                self.skipped_frames += 1
                continue
            counts = self._slot(s)
            self.frames += 1
            taken = seen_start.get(s, 0)
            for g in range(len(self.grippers)):
                if ok[t, g]:
                    counts[g, int(rows[t, g]), int(cols[t, g])] += 1.0
            # the start of a sub-task: its first processed frames in this episode with a gripper seen
            if taken < self.params.start_frames and ok[t].any():
                for g in np.flatnonzero(ok[t]):
                    self._starts[s][g].append(pos[t, g])
                seen_start[s] = taken + 1
        self.episodes += 1

    def build(self, *, background: np.ndarray | None = None) -> Heatmap:
        """The heatmap of everything added so far."""
        subtasks = self._fixed_subtasks if self._fixed_subtasks is not None else tuple(sorted(self._counts))
        h, w = self.image_size
        counts = (
            np.stack([self._counts[s] for s in subtasks])
            if subtasks
            else np.zeros((0, len(self.grippers), h, w), dtype=np.float32)
        )
        boxes = np.full((len(subtasks), len(self.grippers), 4), -1, dtype=np.int32)
        m = self.params.margin_px
        for i, s in enumerate(subtasks):
            for g, starts in enumerate(self._starts[s]):
                if not starts:
                    continue
                pts = np.stack(starts)
                lo = np.floor(pts.min(axis=0)) - m
                hi = np.ceil(pts.max(axis=0)) + m
                boxes[i, g] = [
                    int(np.clip(lo[0], 0, w - 1)),
                    int(np.clip(lo[1], 0, h - 1)),
                    int(np.clip(hi[0], 0, w - 1)),
                    int(np.clip(hi[1], 0, h - 1)),
                ]
        return Heatmap(
            grippers=self.grippers,
            subtasks=subtasks,
            counts=counts,
            start_boxes=boxes,
            params=self.params,
            episodes=self.episodes,
            frames=self.frames,
            background=background,
        )


def build_heatmap(
    episodes: Sequence[tuple[GripperTracks, Sequence[int] | np.ndarray]],
    *,
    grippers: Sequence[str] | None = None,
    subtasks: Sequence[int] | None = None,
    params: HeatmapParams | None = None,
    background: np.ndarray | None = None,
) -> Heatmap:
    """A heatmap from ``[(tracks, subtask_of_frame), ...]`` in one call (grippers of the first tracks by default)."""
    if not episodes:
        raise InvalidInput("need at least one episode to build a heatmap")
    first = episodes[0][0]
    builder = HeatmapBuilder(first.image_size, grippers or first.grippers, subtasks=subtasks, params=params)
    for tracks, sub in episodes:
        builder.add_episode(tracks, sub)
    return builder.build(background=background)


class HeatmapOverlay:
    """Blends a heatmap onto live overhead frames, fast enough to run at camera rate.

    Each pixel is ``(1 - a) * frame + a * colour`` with ``a = opacity * heat``, where ``heat`` is
    the chosen gripper's map or, for all grippers, the pixel-wise maximum of their maps: places the demos
    never visited show the frame untouched, the most visited ones the colour map at ``opacity``.
    The colour image and the weights are computed once per (sub-task, frame size), so a frame
    costs a copy, one ``cv2.blendLinear`` over the heated rectangle and the start boxes.
    ``opacity`` 0 returns the frame unchanged.
    """

    def __init__(
        self,
        heatmap: Heatmap,
        *,
        opacity: float = 0.6,
        colormap: int = cv2.COLORMAP_JET,
        gripper: str | None = None,
        box_colour: tuple[int, int, int] = (255, 255, 255),
        box_thickness: int = 1,
    ) -> None:
        if not 0.0 <= opacity <= 1.0:
            raise InvalidInput(f"opacity must be in [0, 1], got {opacity!r}")
        if gripper is not None:
            heatmap.gripper_slot(gripper)
        self.heatmap = heatmap
        self.opacity = float(opacity)  # weight of the colour map at the hottest pixel (0-1)
        self.colormap = colormap  # OpenCV colour map id
        self.gripper = gripper  # one gripper's map, or None for the maximum over all grippers' maps
        self.box_colour = box_colour  # RGB colour of the start boxes
        self.box_thickness = box_thickness  # line width of the start boxes (pixels)
        self._layers: dict[tuple[int | None, int, int], tuple] = {}  # (sub-task, H, W) -> layer()

    def layer(
        self, subtask: int | None, height: int, width: int
    ) -> tuple[tuple[slice, slice], np.ndarray, np.ndarray, np.ndarray, list[Box]]:
        """``(region, colour RGB, frame weight, colour weight, start boxes)`` precomputed for a frame size.

        ``region`` is the (rows, cols) rectangle holding any heat; the images and weights cover it.

        The start boxes are one per gripper (only the overlay's gripper when it has one); none
        for the pooled ``subtask=None`` map.
        """
        key = (subtask, height, width)
        if key not in self._layers:
            if self.gripper is None:
                # each gripper at its own scale: one that kept still must not drown one that roamed
                heat = np.max([self.heatmap.map(subtask, g) for g in self.heatmap.grippers], axis=0)
            else:
                heat = self.heatmap.map(subtask, self.gripper)
            boxes: list[Box] = []
            if subtask is not None:
                per_gripper = self.heatmap.start_boxes_of(subtask)
                boxes = [b for g, b in per_gripper.items() if self.gripper in (None, g)]
            hh, hw = self.heatmap.image_size
            if (hh, hw) != (height, width):
                heat = cv2.resize(heat, (width, height), interpolation=cv2.INTER_LINEAR)
                sx, sy = width / hw, height / hh
                boxes = [
                    (
                        int(round((b[0] + 0.5) * sx - 0.5)),
                        int(round((b[1] + 0.5) * sy - 0.5)),
                        int(round((b[2] + 0.5) * sx - 0.5)),
                        int(round((b[3] + 0.5) * sy - 0.5)),
                    )
                    for b in boxes
                ]
            heat = np.clip(heat, 0.0, 1.0)
            # only the rectangle holding any heat is blended; the rest of the frame is copied as is
            rows, cols = np.flatnonzero(heat.any(axis=1)), np.flatnonzero(heat.any(axis=0))
            if len(rows):
                roi = (slice(int(rows[0]), int(rows[-1]) + 1), slice(int(cols[0]), int(cols[-1]) + 1))
            else:
                roi = (slice(0, 0), slice(0, 0))
            heat = np.ascontiguousarray(heat[roi])
            grey = np.rint(heat * 255).astype(np.uint8)
            if grey.size:
                colour = cv2.cvtColor(cv2.applyColorMap(grey, self.colormap), cv2.COLOR_BGR2RGB)
            else:
                colour = np.zeros((*grey.shape, 3), np.uint8)
            w_colour = (self.opacity * heat).astype(np.float32)
            w_frame = (1.0 - w_colour).astype(np.float32)
            self._layers[key] = (roi, colour, w_frame, w_colour, boxes)
        return self._layers[key]

    def render(self, frame: np.ndarray, subtask: int | None) -> np.ndarray:
        """The overlaid frame (new array, RGB uint8, same shape as ``frame``)."""
        f = np.asarray(frame)
        if f.dtype != np.uint8 or f.ndim != 3 or f.shape[2] != 3:
            raise InvalidInput(f"frame must be uint8 HxWx3 RGB, got {f.dtype} {f.shape}")
        if self.opacity == 0.0:
            return f.copy()
        roi, colour, w_frame, w_colour, boxes = self.layer(subtask, f.shape[0], f.shape[1])
        out = f.copy()
        if colour.size:
            out[roi] = cv2.blendLinear(np.ascontiguousarray(f[roi]), colour, w_frame, w_colour)
        for b in boxes:
            cv2.rectangle(out, (b[0], b[1]), (b[2], b[3]), self.box_colour, self.box_thickness)
        return out


def encode_png(image_rgb: np.ndarray) -> bytes:
    """PNG bytes of an RGB uint8 image."""
    ok, buf = cv2.imencode(".png", cv2.cvtColor(np.ascontiguousarray(image_rgb), cv2.COLOR_RGB2BGR))
    if not ok:
        raise InvalidInput("could not encode the image as PNG")
    return buf.tobytes()


def visits_per_subtask(heatmap: Heatmap) -> Mapping[int, np.ndarray]:
    """Per sub-task, the total visits per gripper (G,) frames: how much data each map rests on."""
    return {s: heatmap.counts[i].reshape(len(heatmap.grippers), -1).sum(axis=1) for i, s in enumerate(heatmap.subtasks)}
