"""``rac export lerobot``: an experiment's frames as a LeRobot v3.0 dataset (``server.interop.lerobot_format``).

What goes out: the Algorithm 1 frames of rounds ``a..b`` (what a training run of those rounds
uses), exactly the frames of a recorded snapshot, or every committed frame (``all_frames``).
Each contiguous range of an episode becomes one LeRobot episode (an intervened RaC episode adds
one range of human frames, an HG-DAgger episode one per intervention), so LeRobot's rule that an
episode's frames are contiguous from 0 holds.

Features: ``observation.state``, ``action``, ``observation.privileged`` (where recorded),
``observation.images.{overhead,left_wrist,right_wrist}`` as video, lerobot's ``timestamp``,
``frame_index``, ``episode_index``, ``index``, ``task_index``, and ours: ``rac.segment`` (the
operator's label), ``rac.proposed_segment`` (the labeller's), ``rac.actor``, ``rac.phase``,
``rac.subtask``, ``rac.progress``, ``rac.clutch``, ``rac.late_ms``, ``rac.t_wall``, ``rac.t_sim``,
``rac.episode_id`` and ``rac.frame_index`` (where the frame came from), and per camera
``rac.image_t.{camera}``, the capture time of the image the row shows (it changes where a new
camera image starts, so an import stores images on exactly the frames that had them).
Per episode, ``meta/episodes`` adds where it came from and how it went: ``rac/episode_id``,
``rac/round_index``, ``rac/mode``, ``rac/outcome``, ``rac/progress``, ``rac/milestone``, ``rac/seed``,
``rac/failure_reason``, ``rac/policy_checkpoint_id`` (the checkpoint whose policy drove it;
null for a demonstration or a scripted policy) and ``rac/t_wall_origin``, the epoch time (s) of the
recorded episode's first tick: ``rac.t_wall`` counts seconds from it (epoch seconds do not survive
the float32 lerobot reads them as; the origin plus the offset gives the recorded time exactly).

Time: ``timestamp`` is the backend's clock at the observation (``t_sim``) since the episode's first
exported frame: the simulator's time, which is on the ``1 / fps`` grid lerobot needs to find a
row's video frame. An episode whose clock strays off that grid by more than lerobot's tolerance
gets the grid times instead (counted in the summary); the wall-clock time each tick actually ran
is always kept in ``rac.t_wall`` (seconds since the episode's first tick, see below).

Cameras run slower than the control loop (15 Hz against 60 Hz): a row's video frame is the newest
image recorded at or before it (before the first one, the first one). Videos are encoded with
PyAV (h264 or AV1, yuv420p, a keyframe every 2 frames and CRF 30 as lerobot records), one frame at
a time as the frames are read, a thread per camera: nothing holds an episode's images in memory.

Copied instead of encoded: when every selected episode is compacted (``storage.compaction``: its
cameras kept as H.264 video) and each exported row of a camera has an image of its own, one
picture after the other (cameras at the dataset's rate, e.g. ``--fps 15`` with 15 Hz cameras),
that camera's stored packets are copied into the dataset's file with new timestamps, no decode
and no re-encode (``ExportSummary.copied_cameras``; h264 only, the stored codec). A range that
starts between two keyframes takes the pictures from the keyframe before it along (its
``from_timestamp`` skips them); LeRobot only reads a file at the timestamps of its rows.
A copied camera's ``video.pix_fmt`` in info.json is the stored streams' (yuv444p since the store
keeps full chroma, yuv420p for episodes compacted before), an encoded one's yuv420p: the info
says what the files hold.

One camera, one setup: a camera is copied only when all its selected streams share one codec
setup (pixel format and H.264 parameter sets), since a LeRobot feature has one pixel format and
the packets of one file must decode with one set of parameters. A selection mixing episodes
compacted in 4:2:0 with 4:4:4 ones (or any two setups) has that camera encoded, all of it,
as JPEG episodes are: the mix only exists for stores compacted before the switch to 4:4:4,
and copying the majority while encoding the rest into files of their own would keep a second
kind of video file per camera for that transition alone. ``copied_cameras`` says which
cameras were copied.

The dataset is written to ``<out>.partial`` and renamed to ``out`` when complete, so a failed or
interrupted export leaves no half dataset under ``out``.
"""

from __future__ import annotations

import shutil
import time
from concurrent.futures import ThreadPoolExecutor
from collections.abc import Callable
from dataclasses import dataclass, field
from fractions import Fraction
from pathlib import Path
from typing import Any, Literal

import av
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from rac_core.backend import ACTION_DIM, CAMERA_NAMES
from rac_core.errors import Conflict, InvalidInput
from server.interop import lerobot_format as fmt
from storage.db import Database
from storage.framestore import FrameReader, FrameStore
from storage.video import CODEC as STORED_CODEC, VideoStream
from storage.repositories import exports

VideoCodec = Literal["h264", "av1"]
ENCODERS = {"h264": "libx264", "av1": "libsvtav1"}  # PyAV encoder per --video-codec
# lerobot's recording defaults: a keyframe every 2 frames (fast random access), CRF 30. h264 is
# "ultrafast": the libx264 in PyAV's wheel encodes 224x224 at about 560 frames/s so and at 17 with
# "veryfast" on this project's 2-core machine (bench/bench_export.py); the files come out larger
ENCODER_OPTIONS = {
    "h264": {"crf": "30", "g": "2", "preset": "ultrafast"},
    "av1": {"crf": "30", "g": "2", "preset": "10"},
}
ENCODE_PIX_FMT = "yuv420p"  # pixel format of encoded (not copied) videos: lerobot's, what web browsers play
STATS_IMAGE_EVERY = 10  # per-episode image stats from every 10th video frame ...
STATS_IMAGE_STRIDE = 4  # ... and every 4th pixel in each direction (lerobot samples and downsamples too)
ROBOT_TYPE = "rac_bimanual"  # info.json's robot_type

# our extra per-frame features: name -> (frame-store column, lerobot dtype)
EXTRA_FEATURES: dict[str, tuple[str, str]] = {
    "rac.segment": ("segment", "string"),
    "rac.proposed_segment": ("proposed_segment", "string"),
    "rac.actor": ("actor", "string"),
    "rac.phase": ("phase", "string"),
    "rac.subtask": ("subtask", "int64"),
    "rac.progress": ("progress", "int64"),
    "rac.clutch": ("clutch", "bool"),
    "rac.late_ms": ("late_ms", "float64"),
    "rac.t_wall": ("t_wall", "float64"),
    "rac.t_sim": ("t_sim", "float64"),
}


# per-episode metadata of ours in meta/episodes (null where the episode has none)
EPISODE_META_TYPES = {"rac/progress": pa.int64(), "rac/milestone": pa.int64(), "rac/seed": pa.int64(),
                      "rac/failure_reason": pa.string(), "rac/policy_checkpoint_id": pa.int64(),
                      "rac/t_wall_origin": pa.float64()}


def image_key(camera: str) -> str:
    """The lerobot feature name of one of our cameras."""
    return f"observation.images.{camera}"


def image_time_key(camera: str) -> str:
    """Our feature holding the capture time of the image a row shows (s; NaN: no image yet)."""
    return f"rac.image_t.{camera}"


@dataclass(frozen=True)
class ExportSummary:
    """What an export wrote."""

    out: Path
    episodes: int  # LeRobot episodes (contiguous ranges)
    source_episodes: int  # recorded episodes they came from
    frames: int
    fps: int
    cameras: tuple[str, ...]
    seconds: float  # wall time of the export
    grid_timestamp_episodes: int  # episodes whose clock strayed off the 1/fps grid (grid times written)
    bytes: int  # size of the dataset on disk
    copied_cameras: tuple[str, ...] = ()  # cameras whose stored video packets were copied, not re-encoded

    @property
    def frames_per_s(self) -> float:
        """Export speed (frames per second of wall time)."""
        return self.frames / max(self.seconds, 1e-9)


@dataclass
class _Rolling:
    """The file currently written for one kind of output, and when to start the next."""

    limit_bytes: int
    number: int = 0  # how many files of this kind were started before the current one
    bytes: int = 0  # bytes written to the current file

    def where(self) -> tuple[int, int]:
        return fmt.chunk_file(self.number)


class _VideoWriter:
    """One camera's mp4 files: frames encoded as they come, a new file past the size limit."""

    def __init__(self, root: Path, key: str, codec: VideoCodec, fps: int, size: tuple[int, int]) -> None:
        self.root, self.key, self.codec, self.fps = root, key, codec, fps
        self.height, self.width = size
        self.files = _Rolling(fmt.VIDEO_FILE_SIZE_MB * 1024 * 1024)
        self._container: Any = None
        self._stream: Any = None
        self._frames_in_file = 0
        self.total_bytes = 0

    def begin_episode(self) -> tuple[int, int, float]:
        """Open (or roll over to) the file this episode goes in: (chunk, file, from_timestamp)."""
        if self._container is not None and self.files.bytes >= self.files.limit_bytes:
            self._close()
            self.files.number += 1
            self.files.bytes = 0
        if self._container is None:
            self._open()
        chunk, file = self.files.where()
        return chunk, file, self._frames_in_file / self.fps

    def _open(self) -> None:
        chunk, file = self.files.where()
        path = self.root / fmt.VIDEO_PATH.format(video_key=self.key, chunk_index=chunk, file_index=file)
        path.parent.mkdir(parents=True, exist_ok=True)
        self._container = av.open(str(path), "w")
        stream = self._container.add_stream(ENCODERS[self.codec], rate=self.fps,
                                            options=dict(ENCODER_OPTIONS[self.codec]))
        stream.width, stream.height, stream.pix_fmt = self.width, self.height, ENCODE_PIX_FMT
        stream.codec_context.time_base = Fraction(1, self.fps)
        self._stream = stream
        self._frames_in_file = 0

    def add(self, rgb: np.ndarray) -> None:
        """Encode one frame (uint8 HxWx3) at the next 1/fps slot of the file."""
        frame = av.VideoFrame.from_ndarray(rgb, format="rgb24")
        frame.pts = self._frames_in_file
        frame.time_base = Fraction(1, self.fps)
        self._mux(self._stream.encode(frame))
        self._frames_in_file += 1

    def end_episode(self) -> float:
        """The to_timestamp of the episode just added."""
        return self._frames_in_file / self.fps

    def _mux(self, packets) -> None:
        for packet in packets:
            self.files.bytes += packet.size
            self.total_bytes += packet.size
            self._container.mux(packet)

    def _close(self) -> None:
        self._mux(self._stream.encode(None))  # flush the encoder's delayed frames
        self._container.close()
        self._container = self._stream = None

    def close(self) -> None:
        """Finish the current file."""
        if self._container is not None:
            self._close()


class _PacketCopier:
    """One camera's mp4 files made of stored video packets, copied as they are: the remux twin of
    :class:`_VideoWriter` (same files, same rolling; pictures get the file's 1/fps timestamps)."""

    def __init__(self, root: Path, key: str, fps: int, template: Path) -> None:
        self.root, self.key, self.fps, self.template = root, key, fps, template
        self.files = _Rolling(fmt.VIDEO_FILE_SIZE_MB * 1024 * 1024)
        self._container: Any = None
        self._stream: Any = None
        self._frames_in_file = 0
        self._lead_in = 0
        self.total_bytes = 0

    def begin_episode(self) -> tuple[int, int, float]:
        """Open (or roll over to) the file this episode goes in: (chunk, file, -); the episode's
        from_timestamp is known once its first packets are copied (``from_timestamp``)."""
        if self._container is not None and self.files.bytes >= self.files.limit_bytes:
            self.close()
            self.files.number += 1
            self.files.bytes = 0
        if self._container is None:
            chunk, file = self.files.where()
            path = self.root / fmt.VIDEO_PATH.format(video_key=self.key, chunk_index=chunk, file_index=file)
            path.parent.mkdir(parents=True, exist_ok=True)
            self._container = av.open(str(path), "w")
            with av.open(str(self.template)) as source:
                self._stream = self._container.add_stream_from_template(source.streams.video[0])
            self._stream.time_base = Fraction(1, self.fps)
            self._frames_in_file = 0
        chunk, file = self.files.where()
        return chunk, file, self._frames_in_file / self.fps

    def copy(self, video: VideoStream, first: int, last: int) -> float:
        """Copy pictures ``first..last`` (and those from the keyframe before ``first``); returns
        the from_timestamp of picture ``first`` in the file."""
        key = video.keyframe_at_or_before(first)
        start = (self._frames_in_file + first - key) / self.fps
        for k in range(key, last + 1):
            packet = av.Packet(video.packet_bytes(k))
            packet.stream = self._stream
            packet.pts = packet.dts = self._frames_in_file
            packet.duration = 1
            packet.time_base = Fraction(1, self.fps)
            packet.is_keyframe = video.packets[k].keyframe
            self.files.bytes += packet.size
            self.total_bytes += packet.size
            self._container.mux(packet)
            self._frames_in_file += 1
        return start

    def end_episode(self) -> float:
        """The to_timestamp of the episode just added."""
        return self._frames_in_file / self.fps

    def close(self) -> None:
        """Finish the current file."""
        if self._container is not None:
            self._container.close()
            self._container = self._stream = None


class _DataWriter:
    """The frame rows: parquet files of many episodes, a new file past the size limit."""

    def __init__(self, root: Path, schema: pa.Schema) -> None:
        self.root, self.schema = root, schema
        self.files = _Rolling(fmt.DATA_FILE_SIZE_MB * 1024 * 1024)
        self._writer: pq.ParquetWriter | None = None

    def add_episode(self, columns: dict[str, Any]) -> tuple[int, int]:
        """Write one episode's rows; returns the (chunk, file) they are in."""
        arrays = []
        for f in self.schema:
            values = columns[f.name]
            if isinstance(values, np.ndarray) and values.ndim == 2:  # vectors: a fixed-size list column
                arrays.append(pa.FixedSizeListArray.from_arrays(pa.array(values.ravel(), f.type.value_type),
                                                                values.shape[1]))
            else:
                arrays.append(pa.array(values, f.type))
        table = pa.Table.from_arrays(arrays, schema=self.schema)
        if self._writer is not None and self.files.bytes >= self.files.limit_bytes:
            self._writer.close()
            self._writer = None
            self.files.number += 1
            self.files.bytes = 0
        chunk, file = self.files.where()
        if self._writer is None:
            path = self.root / fmt.DATA_PATH.format(chunk_index=chunk, file_index=file)
            path.parent.mkdir(parents=True, exist_ok=True)
            self._writer = pq.ParquetWriter(path, self.schema)
        self._writer.write_table(table)
        self.files.bytes += table.nbytes
        return chunk, file

    def close(self) -> None:
        if self._writer is not None:
            self._writer.close()
            self._writer = None


@dataclass
class _StatsPool:
    """Values of one numeric feature over the whole dataset, for meta/stats.json."""

    parts: list[np.ndarray] = field(default_factory=list)

    def add(self, values: np.ndarray) -> None:
        self.parts.append(values)

    def stats(self, *, image: bool = False) -> dict[str, list]:
        return fmt.feature_stats(np.concatenate(self.parts), image=image)


class LeRobotExporter:
    """Writes an experiment's frames from the DB and the frame store as a LeRobot v3.0 dataset."""

    def __init__(self, db: Database, store: FrameStore, *, control_hz: float) -> None:
        self.db = db
        self.store = store
        self.control_hz = control_hz  # rate the frames were recorded at (Hz)

    def export(
        self,
        experiment_id: int,
        out: Path,
        *,
        rounds: tuple[int, int] | None = None,
        snapshot_id: int | None = None,
        all_frames: bool = False,
        fps: int | None = None,
        codec: VideoCodec = "h264",
        progress: Callable[[int, int], None] | None = None,
    ) -> ExportSummary:
        """Export and return what was written; ``progress(frames_done, frames_total)`` as it goes.

        ``rounds``: (first, last) round indices, default all; ``snapshot_id``: exactly that snapshot's
        frames instead. ``fps``: the dataset's rate, dividing the control rate (default: the control
        rate; less keeps every n-th frame). Conflict if ``out`` exists and is not empty.
        """
        started = time.perf_counter()
        if codec not in ENCODERS:
            raise InvalidInput(f"video codec must be one of {sorted(ENCODERS)}, got {codec!r}", field="video_codec")
        step, fps = self._step(fps)
        out = Path(out)
        if out.exists() and (not out.is_dir() or any(out.iterdir())):
            raise Conflict(f"{out} exists and is not an empty folder", path=str(out))
        with self.db.session() as session:
            source = exports.export_source(session, experiment_id)
            if snapshot_id is not None:
                if rounds is not None or all_frames:
                    raise InvalidInput("give either --snapshot or --rounds/--all-frames, not both", field="snapshot")
                selection = exports.snapshot_selection(session, experiment_id, snapshot_id)
            else:
                first, last = rounds if rounds is not None else (0, 1_000_000)
                selection = exports.rounds_selection(session, experiment_id, first, last, all_frames=all_frames)
        if not selection:
            raise InvalidInput(f"experiment {experiment_id} has no frames to export for that selection",
                               experiment_id=experiment_id)
        readers = {e.episode_id: self.store.reader(e.episode_id) for e in selection}
        state_dim, privileged_dim, cameras = self._shapes(readers)
        copied = {cam: video for cam in cameras
                  if (video := self._copyable(readers, selection, step, codec, cam)) is not None}
        pix_fmts = {cam: copied[cam].pix_fmt if cam in copied else ENCODE_PIX_FMT for cam in cameras}
        features = self._features(state_dim, privileged_dim, cameras, fps, codec, pix_fmts)
        total = sum(len(range(a, b + 1, step)) for e in selection for a, b in e.ranges)

        partial = out.with_name(out.name + ".partial")
        if partial.exists():
            shutil.rmtree(partial)
        partial.mkdir(parents=True)
        task = source.task_description or source.task_name
        data = _DataWriter(partial, pa.schema([(k, fmt.arrow_type(f)) for k, f in features.items()
                                               if f["dtype"] != "video"]))
        videos: dict[str, _VideoWriter | _PacketCopier] = {
            cam: (_PacketCopier(partial, image_key(cam), fps, copied[cam].path) if cam in copied
                  else _VideoWriter(partial, image_key(cam), codec, fps, cameras[cam])) for cam in cameras}
        pools: dict[str, _StatsPool] = {k: _StatsPool() for k, f in features.items() if f["dtype"] != "string"}
        episode_rows: list[dict[str, Any]] = []
        done = grid_episodes = 0
        encoders = ThreadPoolExecutor(max_workers=max(1, len(videos)), thread_name_prefix="lerobot-video")
        try:
            for item in selection:
                reader = readers[item.episode_id]
                columns = {name: reader.column(name) for name in ("state", "action", "privileged", "frame_index",
                                                                    *(c for c, _ in EXTRA_FEATURES.values()))}
                latest = {cam: _latest_image_index(reader, cam) for cam in cameras}
                for first, last in item.ranges:
                    rows = np.arange(first, last + 1, step)
                    ep_index = len(episode_rows)
                    row, on_grid = self._rows(columns, rows, ep_index, done, fps, privileged_dim, item.episode_id)
                    for cam in cameras:
                        times = reader.camera_times(cam) if cam in reader.cameras else np.full(len(reader), np.nan)
                        held = latest[cam][rows]
                        row[image_time_key(cam)] = np.where(held >= 0, times[np.maximum(held, 0)], np.nan)
                    grid_episodes += not on_grid
                    ep_stats: dict[str, dict[str, list]] = {}
                    for key, values in row.items():
                        if key in pools:
                            pools[key].add(np.asarray(values))
                            ep_stats[key] = fmt.feature_stats(np.asarray(values))
                    meta: dict[str, Any] = {"episode_index": ep_index, "tasks": [task], "length": len(rows),
                                            "dataset_from_index": done, "dataset_to_index": done + len(rows)}
                    chunk, file = data.add_episode(row)
                    meta.update({"data/chunk_index": chunk, "data/file_index": file})
                    # one thread per camera: PyAV encodes (and OpenCV decodes the JPEGs) outside the GIL
                    starts = {cam: writer.begin_episode() for cam, writer in videos.items()}
                    jobs = {cam: (encoders.submit(self._copy, reader, cam, rows, writer)
                                  if isinstance(writer, _PacketCopier) else
                                  encoders.submit(self._encode, reader, cam, latest[cam], rows, writer, cameras[cam]))
                            for cam, writer in videos.items()}
                    for cam, writer in videos.items():
                        key = image_key(cam)
                        v_chunk, v_file, from_ts = starts[cam]
                        samples, copied_from = jobs[cam].result()
                        from_ts = from_ts if copied_from is None else copied_from
                        pools[key].add(samples)
                        ep_stats[key] = fmt.feature_stats(samples, image=True)
                        meta.update({f"videos/{key}/chunk_index": v_chunk, f"videos/{key}/file_index": v_file,
                                     f"videos/{key}/from_timestamp": from_ts,
                                     f"videos/{key}/to_timestamp": writer.end_episode()})
                    meta.update({"meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0,
                                 "rac/episode_id": item.episode_id, "rac/round_index": item.round_index,
                                 "rac/mode": item.mode, "rac/outcome": item.outcome or "",
                                 "rac/progress": item.progress, "rac/milestone": item.milestone,
                                 "rac/seed": item.seed, "rac/failure_reason": item.failure_reason,
                                 "rac/policy_checkpoint_id": item.policy_checkpoint_id,
                                 "rac/t_wall_origin": float(columns["t_wall"][0])})
                    for key, st in ep_stats.items():
                        meta.update({f"stats/{key}/{name}": value for name, value in st.items()})
                    episode_rows.append(meta)
                    done += len(rows)
                    if progress is not None:
                        progress(done, total)
        finally:
            encoders.shutdown(wait=True)
            data.close()
            for writer in videos.values():
                writer.close()
        self._write_meta(partial, features, episode_rows, pools, task, fps, done, cameras)
        if out.exists():
            out.rmdir()  # an empty folder, checked above
        partial.rename(out)
        size = sum(p.stat().st_size for p in out.rglob("*") if p.is_file())
        return ExportSummary(out, len(episode_rows), len(selection), done, fps, tuple(cameras),
                             time.perf_counter() - started, grid_episodes, size, tuple(copied))

    # -- pieces ------------------------------------------------------------------------------
    def _step(self, fps: int | None) -> tuple[int, int]:
        hz = self.control_hz
        if fps is None:
            fps = int(round(hz))
        if fps < 1 or abs(hz / fps - round(hz / fps)) > 1e-9:
            raise InvalidInput(f"--fps must divide the control rate of {hz:g} Hz, got {fps}", field="fps")
        return int(round(hz / fps)), int(fps)

    @staticmethod
    def _shapes(readers: dict[int, FrameReader]) -> tuple[int, int, dict[str, tuple[int, int]]]:
        state_dims = {r.state_dim for r in readers.values()}
        if len(state_dims) != 1:
            raise InvalidInput(f"the selected episodes have different state sizes {sorted(state_dims)}",
                               field="observation.state")
        privileged = {r.privileged_dim for r in readers.values()} - {0}
        if len(privileged) > 1:
            raise InvalidInput(f"the selected episodes have different privileged sizes {sorted(privileged)}",
                               field="observation.privileged")
        cameras: dict[str, tuple[int, int]] = {}
        for eid, reader in readers.items():
            for cam, hw in reader.cameras.items():
                if cameras.setdefault(cam, tuple(hw)) != tuple(hw):
                    raise InvalidInput(f"camera {cam} of episode {eid} is {hw[1]}x{hw[0]}, others "
                                       f"{cameras[cam][1]}x{cameras[cam][0]}", field=image_key(cam))
        ordered = {cam: cameras[cam] for cam in CAMERA_NAMES if cam in cameras}
        return state_dims.pop(), privileged.pop() if privileged else 0, ordered

    @staticmethod
    def _features(state_dim: int, privileged_dim: int, cameras: dict[str, tuple[int, int]], fps: int,
                  codec: VideoCodec, pix_fmts: dict[str, str]) -> dict[str, dict[str, Any]]:
        """The dataset's features; ``pix_fmts``: per camera, the pixel format its video files hold."""
        features: dict[str, dict[str, Any]] = {
            "observation.state": {"dtype": "float32", "shape": [state_dim], "names": None},
            "action": {"dtype": "float32", "shape": [ACTION_DIM], "names": None},
        }
        if privileged_dim:
            features["observation.privileged"] = {"dtype": "float32", "shape": [privileged_dim], "names": None}
        for cam, (h, w) in cameras.items():
            features[image_key(cam)] = {
                "dtype": "video", "shape": [h, w, 3], "names": ["height", "width", "channels"],
                "info": {"video.height": h, "video.width": w, "video.codec": codec, "video.pix_fmt": pix_fmts[cam],
                         "video.is_depth_map": False, "video.fps": fps, "video.channels": 3, "has_audio": False},
            }
        features.update({k: dict(v) for k, v in fmt.DEFAULT_FEATURES.items()})
        for name, (_, dtype) in EXTRA_FEATURES.items():
            features[name] = {"dtype": dtype, "shape": [1], "names": None}
        for cam in cameras:  # capture time of the image a row shows: a new value where a new image starts
            features[image_time_key(cam)] = {"dtype": "float64", "shape": [1], "names": None}
        features["rac.episode_id"] = {"dtype": "int64", "shape": [1], "names": None}
        features["rac.frame_index"] = {"dtype": "int64", "shape": [1], "names": None}
        return features

    @staticmethod
    def _rows(columns: dict[str, np.ndarray], rows: np.ndarray, ep_index: int, offset: int, fps: int,
              privileged_dim: int, episode_id: int) -> tuple[dict[str, Any], bool]:
        n = len(rows)
        grid = np.arange(n, dtype=np.float64) / fps
        clock = columns["t_sim"][rows] - columns["t_sim"][rows[0]]
        on_grid = bool(np.all(np.abs(clock - grid) <= fmt.TIMESTAMP_TOLERANCE_S))
        out: dict[str, Any] = {
            "observation.state": columns["state"][rows].astype(np.float32),
            "action": columns["action"][rows].astype(np.float32),
        }
        if privileged_dim:
            out["observation.privileged"] = columns["privileged"][rows].astype(np.float32)
        out.update({
            "timestamp": (clock if on_grid else grid).astype(np.float32),
            "frame_index": np.arange(n, dtype=np.int64),
            "episode_index": np.full(n, ep_index, dtype=np.int64),
            "index": np.arange(offset, offset + n, dtype=np.int64),
            "task_index": np.zeros(n, dtype=np.int64),
        })
        for name, (column, dtype) in EXTRA_FEATURES.items():
            values = columns[column][rows]
            out[name] = values.astype(str).tolist() if dtype == "string" else values.astype(dtype)
        # seconds since the recorded episode's first tick (its epoch time is the episode's
        # rac/t_wall_origin): epoch seconds read as float32, as lerobot reads them, are all alike
        out["rac.t_wall"] = columns["t_wall"][rows] - columns["t_wall"][0]
        out["rac.episode_id"] = np.full(n, episode_id, dtype=np.int64)
        out["rac.frame_index"] = columns["frame_index"][rows].astype(np.int64)
        return out, on_grid

    @staticmethod
    def _copyable(readers: dict[int, FrameReader], selection: list[Any], step: int, codec: VideoCodec,
                  cam: str) -> VideoStream | None:
        """A stored video of ``cam`` to take the file's codec parameters and pixel format from when
        every exported row of it is a stored picture of its own, in order, all of one codec setup
        (one pixel format, one set of H.264 parameters); None: encode instead."""
        if codec != STORED_CODEC:
            return None
        template: VideoStream | None = None
        for item in selection:
            reader = readers[item.episode_id]
            video = reader.video(cam) if reader.form == "video" and cam in reader.cameras else None
            if video is None or (template is not None and (video.pix_fmt != template.pix_fmt
                                                           or video.extradata != template.extradata)):
                return None
            template = template or video
            pictures = reader.picture_index(cam)
            for first, last in item.ranges:
                held = pictures[np.arange(first, last + 1, step)]
                if held[0] < 0 or np.any(np.diff(held) != 1):
                    return None
        return template

    @staticmethod
    def _copy(reader: FrameReader, cam: str, rows: np.ndarray, writer: _PacketCopier) -> tuple[np.ndarray, float]:
        """Copy the rows' stored pictures of one camera; returns image samples for the statistics
        (decoded, every STATS_IMAGE_EVERY-th row) and the episode's from_timestamp."""
        pictures = reader.picture_index(cam)[rows]
        video = reader.video(cam)
        assert video is not None  # checked by _copyable
        start = writer.copy(video, int(pictures[0]), int(pictures[-1]))
        samples = [video.image(int(k))[::STATS_IMAGE_STRIDE, ::STATS_IMAGE_STRIDE]
                   for k in pictures[::STATS_IMAGE_EVERY]]
        return np.stack(samples), start

    @staticmethod
    def _encode(reader: FrameReader, cam: str, latest: np.ndarray, rows: np.ndarray, writer: _VideoWriter,
                size: tuple[int, int]) -> tuple[np.ndarray, None]:
        """Encode the rows' images of one camera; returns the image samples for the statistics."""
        cached_index, cached = -2, np.zeros((*size, 3), dtype=np.uint8)  # black where a camera never delivered
        samples = []
        for j, s in enumerate(rows):
            k = int(latest[s])
            if k != cached_index:
                image = reader.camera(cam, k) if k >= 0 else None
                cached_index, cached = k, (image if image is not None else cached)
            writer.add(cached)
            if j % STATS_IMAGE_EVERY == 0:
                samples.append(cached[::STATS_IMAGE_STRIDE, ::STATS_IMAGE_STRIDE])
        return np.stack(samples), None

    @staticmethod
    def _write_meta(root: Path, features: dict[str, dict[str, Any]], episode_rows: list[dict[str, Any]],
                    pools: dict[str, _StatsPool], task: str, fps: int, frames: int,
                    cameras: dict[str, tuple[int, int]]) -> None:
        fmt.write_tasks(root, [task])
        stats = {key: pool.stats(image=features[key]["dtype"] == "video") for key, pool in pools.items()}
        fmt.write_json(root / fmt.STATS_PATH, stats)
        path = root / fmt.EPISODES_PATH.format(chunk_index=0, file_index=0)
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(_typed(pa.Table.from_pylist(episode_rows)), path)
        info = {
            "codebase_version": fmt.CODEBASE_VERSION,
            "robot_type": ROBOT_TYPE,
            "total_episodes": len(episode_rows),
            "total_frames": frames,
            "total_tasks": 1,
            "chunks_size": fmt.CHUNKS_SIZE,
            "data_files_size_in_mb": fmt.DATA_FILE_SIZE_MB,
            "video_files_size_in_mb": fmt.VIDEO_FILE_SIZE_MB,
            "fps": fps,
            "splits": {"train": f"0:{len(episode_rows)}"},
            "data_path": fmt.DATA_PATH,
            "video_path": fmt.VIDEO_PATH if cameras else None,
            "features": features,
        }
        fmt.write_json(root / fmt.INFO_PATH, info)


def _typed(table: pa.Table) -> pa.Table:
    """``table`` with each all-null column (no episode had a seed, say) given its real type."""
    for i, f in enumerate(table.schema):
        if pa.types.is_null(f.type):
            kind = EPISODE_META_TYPES.get(f.name, pa.string())
            table = table.set_column(i, pa.field(f.name, kind), table.column(i).cast(kind))
    return table


def _latest_image_index(reader: FrameReader, cam: str) -> np.ndarray:
    """Per frame, the index of the newest frame at or before it with an image of ``cam`` (the first
    image's index before it; -1 when the camera never delivered in this episode)."""
    if cam not in reader.cameras:
        return np.full(len(reader), -1, dtype=np.int64)
    have = ~np.isnan(reader.camera_times(cam))
    idx = np.where(have, np.arange(len(have)), -1)
    latest = np.maximum.accumulate(idx)
    first = int(np.argmax(have))
    latest[latest < 0] = first
    return latest
