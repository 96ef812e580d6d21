"""The crash-safe, append-only frame store: one folder of chunk files per episode.

Layout under the store's root (``Settings.frames_dir``)::

    episode_00000042/
        manifest.json          # the commit record: committed frame count, shapes (a few hundred bytes)
        chunks.jsonl           # the chunk journal: one line per chunk, appended as chunks are written
        chunk_00000000.arrow   # frames 0..59
        chunk_00000060.arrow   # frames 60..119
        .lock                  # flock(2)-ed by the one live writer (and by recovery)

A chunk is one Arrow IPC *file* (random access, memory-mapped by readers) holding one
record batch with a row per frame. Per-frame columns: ``frame_index`` (int64),
``t_wall`` / ``t_sim`` (float64, s), ``state`` / ``action`` (fixed-size lists of
float32), ``privileged`` (nullable list of float32), ``actor``, ``segment``,
``proposed_segment`` (nullable), ``phase`` (strings), ``subtask`` / ``progress``
(int32), ``clutch`` (bool), ``late_ms`` (float64), ``safety`` (list of strings: the
limits that acted). Each camera of :data:`CAMERA_NAMES` has two nullable columns,
``camera.<name>.jpeg`` (binary JPEG bytes, RGB images encoded with OpenCV) and
``camera.<name>.t`` (float64 capture time, s); null on frames where that camera
delivered nothing (cameras run slower than the control loop).

Commit protocol (the manifest is the only commit point):

1. the chunk is written to ``.tmp-chunk_<first frame>.arrow``, fsync'd and renamed to its
   final name;
2. a line naming it (``{"file", "first", "count", "bytes"}``, compact JSON) is appended to
   ``chunks.jsonl`` and the journal fsync'd, then the directory fsync'd (the rename, and
   the journal's creation on the first chunk);
3. the manifest (format 3), which holds the committed frame count but no chunk list, is written to
   ``.tmp-manifest.json``, fsync'd and renamed over ``manifest.json`` (atomic replace), and
   the directory fsync'd again;
4. only then does the writer report the frames committed.

The committed chunks are the journal's first lines, up to ``committed_frames``: a line past
that count (or a torn last line) belongs to a chunk whose commit never landed, and readers,
which read the manifest first and the journal after it, never look at it. Each commit
therefore writes one chunk, one journal line and a manifest of fixed size, whatever the
episode's length (the manifest used to list every chunk, so a commit at an hour's episode
rewrote and fsync'd some 360 kB, and encoding it held the writer thread and the GIL 17-23 ms);
a reader reads the whole journal once, when it opens.

A crash therefore leaves at most a temp file, a chunk that no committed line names, or a
journal line past the committed count; :meth:`FrameStore.recover` removes the files (the
journal's extra line stays, unread). Readers only ever open chunks the committed lines
name, so every committed frame stays readable whatever moment the crash hit. Manifests of
format 1 (written before the journal) list their chunks themselves and read as before.

Compacted episodes (``storage.compaction``: committed episodes whose cameras were turned into
video in the background) have a manifest of format 2 instead: one Arrow file ``frames.arrow``
with every per-frame column but the JPEG ones, and per camera one MP4 file ``camera_<name>.mp4``
(``storage.video``) holding one picture per image, listed under the manifest's ``videos``.
Readers serve both forms the same way; the JPEG chunks and their journal are removed only after
the format-2 manifest has replaced the old one, and everything the current manifest does not
name is a leftover that recovery removes.

Encoding and disk writes, the commits included, run on a background writer thread
(``frame-writer-<episode>``): :meth:`FrameWriter.append` validates and enqueues, which is cheap
enough for a 60 Hz control loop.
"""

from __future__ import annotations

import bisect
import contextlib
import fcntl
import io
import json
import math
import os
import queue
import threading
import zipfile
from collections import OrderedDict
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from rac_core.backend import ACTION_DIM, CAMERA_NAMES
from rac_core.errors import Conflict, InvalidInput, NotFound, RacError
from rac_core.frame import Frame  # the record the station produces; stored here as it is
from rac_core.vocabulary import Actor, SegmentKind
from storage.video import VideoStream

FORMAT_VERSION = 3  # version of the manifest / chunk layout the live writer writes (JPEG chunks, journal)
LISTED_FORMAT_VERSION = 1  # JPEG chunks listed in the manifest itself (episodes written before the journal)
VIDEO_FORMAT_VERSION = 2  # version of a compacted episode's manifest (one Arrow file, cameras as video)
JPEG_FORMATS = (LISTED_FORMAT_VERSION, FORMAT_VERSION)  # manifests of episodes in JPEG chunks
READABLE_FORMATS = (LISTED_FORMAT_VERSION, VIDEO_FORMAT_VERSION, FORMAT_VERSION)
EXPORT_FORMAT_VERSION = 1  # version of the zip export's layout (``FrameStore.write_export``)
JPEG_QUALITY = 90  # OpenCV JPEG quality (0-100) of stored camera frames
READER_CACHE_CHUNKS = 16  # chunks a reader keeps decoded per-frame columns of

MANIFEST = "manifest.json"
CHUNK_JOURNAL = "chunks.jsonl"  # a format-3 episode's chunk list, one line per chunk
VIDEO_TABLE = "frames.arrow"  # a compacted episode's per-frame columns (no JPEG columns)
LOCK = ".lock"
TMP_PREFIX = ".tmp-"

# Columns a reader serves through ``column(name)``.
COLUMNS = (
    "frame_index",
    "t_wall",
    "t_sim",
    "state",
    "privileged",
    "action",
    "actor",
    "segment",
    "proposed_segment",
    "subtask",
    "progress",
    "phase",
    "clutch",
    "late_ms",
    "safety",
)


class InvalidFrame(InvalidInput):
    """A frame handed to the writer is malformed (dtype, shape, NaN, index); nothing was written."""


class UnknownCamera(InvalidInput):
    """A camera name outside :data:`CAMERA_NAMES`."""


class UnknownColumn(InvalidInput):
    """A column name outside :data:`COLUMNS`."""


class FrameIndexOutOfRange(NotFound):
    """A reader was asked for a frame index outside ``0 <= i < len(reader)``."""


class WriterAlive(Conflict):
    """Another writer (in this or another process) holds the episode's lock."""


class WriterFailed(RacError):
    """The background writer thread hit an error (e.g. disk full); frames after the last commit are lost."""


class CorruptEpisode(RacError):
    """An episode's files contradict its manifest (a chunk journal shorter than the committed frames)."""


# ----------------------------------------------------------------------------- helpers


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY | os.O_DIRECTORY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _write_durably(directory: Path, name: str, data: bytes | memoryview, *, sync_dir: bool = True) -> None:
    """Write ``data`` to ``directory/name`` through a fsync'd temp file and an atomic rename
    (durable once the directory is fsync'd: here, or by the caller with ``sync_dir=False``)."""
    tmp = directory / f"{TMP_PREFIX}{name}"
    with open(tmp, "wb") as fh:
        fh.write(data)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, directory / name)
    if sync_dir:
        _fsync_dir(directory)


def _chunk_name(first: int) -> str:
    return f"chunk_{first:08d}.arrow"


def video_name(camera: str) -> str:
    """The file name of a compacted episode's video of ``camera``."""
    return f"camera_{camera}.mp4"


def manifest_files(manifest: dict[str, Any] | None) -> set[str]:
    """Every file a manifest (as :func:`read_manifest` returns it) names: chunks, a format-3
    episode's chunk journal, and a compacted episode's videos."""
    if manifest is None:
        return set()
    journal = {CHUNK_JOURNAL} if manifest.get("format_version") == FORMAT_VERSION else set()
    return ({c["file"] for c in manifest["chunks"]} | {v["file"] for v in (manifest.get("videos") or {}).values()}
            | journal)


def _journal_chunks(data: bytes, committed: int, episode_id: object) -> list[dict[str, Any]]:
    """The committed chunks of a chunk journal: its lines up to ``committed`` frames (any line
    after them, torn or whole, is a chunk whose commit never landed and is not read)."""
    chunks: list[dict[str, Any]] = []
    end = 0
    lines = iter(data.split(b"\n"))
    while end < committed:
        line = next(lines, b"")
        try:
            entry = json.loads(line)
            ok = entry["first"] == end and entry["count"] > 0
        except (ValueError, KeyError, TypeError):
            ok = False
        if not ok:
            raise CorruptEpisode(
                f"episode {episode_id}: its chunk journal covers {end} of its {committed} committed frames",
                episode_id=episode_id,
            )
        chunks.append(entry)
        end += entry["count"]
    if end != committed:
        raise CorruptEpisode(
            f"episode {episode_id}: its chunk journal's chunks end at frame {end}, not at its {committed} committed",
            episode_id=episode_id,
        )
    return chunks


def _stored_manifest(directory: Path) -> dict[str, Any] | None:
    """``manifest.json`` as stored (a format-3 one without its chunks); None when there is none."""
    try:
        return json.loads((directory / MANIFEST).read_bytes())
    except FileNotFoundError:
        return None


def read_manifest(directory: Path) -> dict[str, Any] | None:
    """An episode folder's committed manifest, with its ``chunks`` list whatever the format
    (a format-3 one's from the chunk journal); None when it has none yet.

    The manifest is read before the journal, so a line a live writer appends meanwhile lies past
    the committed count; a journal gone meanwhile means a compaction replaced the manifest, which
    is then read again.
    """
    for _attempt in range(3):
        manifest = _stored_manifest(directory)
        if manifest is None:
            return None
        if manifest.get("format_version") != FORMAT_VERSION:
            return manifest  # format 1 and 2 list their chunks (an unknown one is the reader's to refuse)
        try:
            data = (directory / CHUNK_JOURNAL).read_bytes()
        except FileNotFoundError:
            continue  # compacted since the manifest was read: read the new one
        manifest["chunks"] = _journal_chunks(data, int(manifest["committed_frames"]), manifest.get("episode_id"))
        return manifest
    raise CorruptEpisode(f"{directory.name}: its manifest is of format {FORMAT_VERSION} but it has no chunk journal")


def encode_jpeg(rgb: np.ndarray) -> bytes:
    """Encode a uint8 HxWx3 RGB image as the store's JPEG (quality :data:`JPEG_QUALITY`)."""
    return _encode_jpeg(rgb)


def _encode_jpeg(rgb: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
    if not ok:  # pragma: no cover - OpenCV fails only on impossible inputs, which validation refuses
        raise WriterFailed("OpenCV could not encode a camera frame as JPEG")
    return buf.tobytes()


def decode_jpeg(data: bytes) -> np.ndarray:
    """Decode stored JPEG bytes back to a uint8 HxWx3 RGB image."""
    bgr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if bgr is None:
        raise InvalidInput("bytes are not a decodable JPEG image")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def _finite_scalar(name: str, value: object, index: int) -> float:
    try:
        number = float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        raise InvalidFrame(f"frame {index}: {name} must be a number, got {value!r}", field=name) from None
    if not math.isfinite(number):
        raise InvalidFrame(f"frame {index}: {name} must be finite, got {number}", field=name)
    return number


def _vector(name: str, value: object, index: int, dim: int | None) -> np.ndarray:
    if not isinstance(value, np.ndarray):
        raise InvalidFrame(f"frame {index}: {name} must be a float32 numpy array, got {type(value).__name__}", field=name)
    if value.dtype != np.float32:
        raise InvalidFrame(f"frame {index}: {name} must be float32, got {value.dtype}", field=name)
    if value.ndim != 1 or value.size == 0:
        raise InvalidFrame(f"frame {index}: {name} must be a non-empty 1-D vector, got shape {value.shape}", field=name)
    if dim is not None and value.shape[0] != dim:
        raise InvalidFrame(f"frame {index}: {name} must have {dim} entries, got {value.shape[0]}", field=name)
    if not np.isfinite(value).all():
        raise InvalidFrame(f"frame {index}: {name} contains NaN or infinity", field=name)
    return value.copy()


def _integer(name: str, value: object, index: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer):
        raise InvalidFrame(f"frame {index}: {name} must be an integer, got {value!r}", field=name)
    if value < 0:
        raise InvalidFrame(f"frame {index}: {name} must be >= 0, got {value}", field=name)
    return int(value)


# ----------------------------------------------------------------------------- writer


@dataclass
class _Dims:
    """Shapes fixed by the first frame that has them; every later frame must agree."""

    state: int | None = None
    privileged: int | None = None
    cameras: dict[str, tuple[int, int]] = field(default_factory=dict)


_FLUSH = object()
_STOP = object()


class FrameWriter:
    """Appends one episode's frames; encoding and fsync'd chunk writes run on a background thread.

    Obtain one from :meth:`FrameStore.open_writer`. ``append`` validates the frame on the
    caller's thread (raising :class:`InvalidFrame` before anything is queued), copies its
    arrays and enqueues it. Every ``chunk_size`` frames the writer thread commits a chunk;
    ``flush()`` commits what is pending as a short chunk and waits for it. Use it as a
    context manager or call ``close()``; frames appended but not committed when the
    process dies are lost, committed ones never are.
    """

    def __init__(
        self,
        directory: Path,
        episode_id: int,
        chunk_size: int,
        lock_fd: int,
        on_commit: Callable[[int], None] | None = None,
    ) -> None:
        self.episode_id = episode_id
        self.directory = directory
        self.chunk_size = chunk_size
        self._lock_fd: int | None = lock_fd
        self._on_commit = on_commit
        self._dims = _Dims()
        self._next_index = 0
        self._committed = 0
        self._journal_fd: int | None = None  # chunks.jsonl, opened on the first commit (writer thread)
        self.last_commit_bytes = 0  # what the last commit wrote besides its chunk: journal line and manifest (bytes)
        # Shapes as committed so far; touched by the writer thread only (``_dims`` is the caller's).
        self._committed_dims = _Dims()
        self._queue: queue.SimpleQueue[Any] = queue.SimpleQueue()
        self._error: BaseException | None = None
        self._closed = False
        self._thread = threading.Thread(target=self._run, name=f"frame-writer-{episode_id}", daemon=True)
        self._thread.start()

    # -- caller's thread

    @property
    def committed_frames(self) -> int:
        """Frames durably committed (readable after any crash from now on)."""
        return self._committed

    @property
    def appended_frames(self) -> int:
        """Frames accepted by ``append`` so far (committed or still queued)."""
        return self._next_index

    @property
    def pending_frames(self) -> int:
        """Frames accepted but not yet committed."""
        return self._next_index - self._committed

    def append(self, frame: Frame) -> None:
        """Validate ``frame`` and queue it for writing. Raises InvalidFrame; nothing is written then."""
        self._check_usable()
        item = self._validate(frame)
        self._next_index += 1
        self._queue.put(item)

    def flush(self) -> int:
        """Commit every appended frame (a short chunk if needed); returns the committed count."""
        self._check_usable()
        done = threading.Event()
        self._queue.put((_FLUSH, done))
        while not done.wait(0.5):
            if not self._thread.is_alive():  # pragma: no cover - the thread only ends on close
                raise WriterFailed(f"the writer thread of episode {self.episode_id} is gone", episode_id=self.episode_id)
        self._raise_error()
        return self._committed

    def close(self) -> int:
        """Commit what is pending, stop the writer thread and release the episode. Idempotent."""
        if self._closed:
            return self._committed
        self._closed = True
        try:
            if self._thread.is_alive():
                self._queue.put(_STOP)
                self._thread.join()
            self._raise_error()
        finally:
            self._release_lock()
        return self._committed

    def __enter__(self) -> FrameWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _check_usable(self) -> None:
        if self._closed:
            raise Conflict(f"the writer of episode {self.episode_id} is closed", episode_id=self.episode_id)
        self._raise_error()

    def _raise_error(self) -> None:
        if self._error is not None:
            raise WriterFailed(
                f"writing episode {self.episode_id} failed after {self._committed} committed frames: {self._error}",
                episode_id=self.episode_id,
            ) from self._error

    def _release_lock(self) -> None:
        if self._lock_fd is not None:
            os.close(self._lock_fd)  # closing the descriptor drops the flock
            self._lock_fd = None

    def _validate(self, frame: Frame) -> dict[str, Any]:
        if not isinstance(frame, Frame):
            raise InvalidFrame(f"expected a Frame, got {type(frame).__name__}")
        i = self._next_index
        index = frame.frame_index
        if isinstance(index, bool) or not isinstance(index, int | np.integer) or index != i:
            raise InvalidFrame(
                f"frame indices must be contiguous from 0: expected {i}, got {frame.frame_index!r}",
                field="frame_index",
                expected=i,
            )
        dims = self._dims
        state = _vector("state", frame.state, i, dims.state)
        action = _vector("action", frame.action, i, ACTION_DIM)
        privileged = None
        if frame.privileged is not None:
            privileged = _vector("privileged", frame.privileged, i, dims.privileged)
        try:
            actor = Actor(frame.actor)
            segment = SegmentKind(frame.segment)
            proposed = None if frame.proposed_segment is None else SegmentKind(frame.proposed_segment)
        except ValueError as exc:
            raise InvalidFrame(f"frame {i}: {exc}", field="actor/segment") from None
        if not isinstance(frame.phase, str):
            raise InvalidFrame(f"frame {i}: phase must be a string, got {frame.phase!r}", field="phase")
        if not isinstance(frame.clutch, bool | np.bool_):
            raise InvalidFrame(f"frame {i}: clutch must be a bool, got {frame.clutch!r}", field="clutch")
        try:
            safety = () if isinstance(frame.safety, str) else tuple(frame.safety)
        except TypeError:
            safety = (frame.safety,)  # not iterable: refused just below
        if isinstance(frame.safety, str) or not all(isinstance(s, str) for s in safety):
            raise InvalidFrame(f"frame {i}: safety must list limit names as strings, got {frame.safety!r}", field="safety")
        t_wall = _finite_scalar("t_wall", frame.t_wall, i)
        cameras: dict[str, tuple[np.ndarray, float]] = {}
        for name, image in frame.cameras.items():
            if name not in CAMERA_NAMES:
                raise UnknownCamera(f"frame {i}: unknown camera {name!r}; cameras are {list(CAMERA_NAMES)}", camera=name)
            if not isinstance(image, np.ndarray) or image.dtype != np.uint8:
                raise InvalidFrame(f"frame {i}: camera {name} must be a uint8 numpy array", field=f"cameras.{name}")
            if image.ndim != 3 or image.shape[2] != 3 or image.shape[0] == 0 or image.shape[1] == 0:
                raise InvalidFrame(f"frame {i}: camera {name} must be HxWx3, got shape {image.shape}", field=f"cameras.{name}")
            expected = dims.cameras.get(name)
            if expected is not None and image.shape[:2] != expected:
                raise InvalidFrame(
                    f"frame {i}: camera {name} is {image.shape[0]}x{image.shape[1]}, earlier frames were "
                    f"{expected[0]}x{expected[1]}",
                    field=f"cameras.{name}",
                )
            t = _finite_scalar(f"camera_times[{name}]", frame.camera_times.get(name, t_wall), i)
            cameras[name] = (np.ascontiguousarray(image).copy(), t)
        for name in frame.camera_times:
            if name not in frame.cameras:
                raise InvalidFrame(f"frame {i}: camera_times names {name!r} but cameras has no image for it", field="camera_times")
        item = {
            "frame_index": i,
            "t_wall": t_wall,
            "t_sim": _finite_scalar("t_sim", frame.t_sim, i),
            "state": state,
            "privileged": privileged,
            "action": action,
            "actor": actor.value,
            "segment": segment.value,
            "proposed_segment": None if proposed is None else proposed.value,
            "subtask": _integer("subtask", frame.subtask, i),
            "progress": _integer("progress", frame.progress, i),
            "phase": frame.phase,
            "clutch": bool(frame.clutch),
            "late_ms": _finite_scalar("late_ms", frame.late_ms, i),
            "safety": list(safety),
            "cameras": cameras,
            "camera_shapes": {name: image.shape[:2] for name, (image, _) in cameras.items()},
        }
        # Fix the shapes only once the whole frame is known to be valid.
        if dims.state is None:
            dims.state = state.shape[0]
        if privileged is not None and dims.privileged is None:
            dims.privileged = privileged.shape[0]
        for name, (image, _) in cameras.items():
            dims.cameras.setdefault(name, image.shape[:2])
        return item

    # -- writer thread

    def _run(self) -> None:
        try:
            self._serve()
        finally:
            if self._journal_fd is not None:
                os.close(self._journal_fd)
                self._journal_fd = None

    def _serve(self) -> None:
        pending: list[dict[str, Any]] = []
        while True:
            item = self._queue.get()
            if item is _STOP:
                self._commit_safely(pending)
                return
            if isinstance(item, tuple) and item[0] is _FLUSH:
                self._commit_safely(pending)
                item[1].set()
                continue
            if self._error is not None:
                continue  # drain: nothing more is written after a failure
            try:
                for name, (image, t) in item["cameras"].items():
                    item["cameras"][name] = (_encode_jpeg(image), t)
            except BaseException as exc:  # noqa: BLE001 - reported to the caller's thread
                self._error = exc
                continue
            pending.append(item)
            if len(pending) >= self.chunk_size:
                self._commit_safely(pending)

    def _commit_safely(self, pending: list[dict[str, Any]]) -> None:
        if not pending or self._error is not None:
            pending.clear()
            return
        try:
            self._commit(pending)
        except BaseException as exc:  # noqa: BLE001 - reported to the caller's thread
            self._error = exc
        pending.clear()

    def _commit(self, rows: list[dict[str, Any]]) -> None:
        first = rows[0]["frame_index"]
        dims = self._committed_dims
        dims.state = rows[0]["state"].shape[0]
        for row in rows:
            if row["privileged"] is not None and dims.privileged is None:
                dims.privileged = row["privileged"].shape[0]
            for name, hw in row["camera_shapes"].items():
                dims.cameras.setdefault(name, hw)
        table = _rows_to_table(rows, dims.state)
        sink = pa.BufferOutputStream()
        with pa.ipc.new_file(sink, table.schema) as ipc:
            ipc.write_table(table)
        data = sink.getvalue()
        name = _chunk_name(first)
        _write_durably(self.directory, name, memoryview(data), sync_dir=False)  # synced with the journal below
        line = json.dumps({"file": name, "first": first, "count": len(rows), "bytes": data.size},
                          separators=(",", ":")).encode() + b"\n"
        if self._journal_fd is None:
            self._journal_fd = os.open(self.directory / CHUNK_JOURNAL, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
        if os.write(self._journal_fd, line) != len(line):  # one write of well under a page
            raise WriterFailed(f"episode {self.episode_id}: the chunk journal took part of a line (disk full?)",
                               episode_id=self.episode_id)
        os.fsync(self._journal_fd)
        _fsync_dir(self.directory)  # the chunk's rename, and the journal's creation
        committed = first + len(rows)
        manifest = {
            "format_version": FORMAT_VERSION,
            "episode_id": self.episode_id,
            "committed_frames": committed,
            "chunk_size": self.chunk_size,
            "state_dim": dims.state,
            "action_dim": ACTION_DIM,
            "privileged_dim": dims.privileged,
            "cameras": {n: list(hw) for n, hw in sorted(dims.cameras.items())},
        }
        encoded = json.dumps(manifest, indent=1).encode()
        _write_durably(self.directory, MANIFEST, encoded)  # the commit point
        self.last_commit_bytes = len(line) + len(encoded)
        self._committed = committed
        if self._on_commit is not None:
            self._on_commit(committed)


def _rows_to_table(rows: list[dict[str, Any]], state_dim: int) -> pa.Table:
    columns: dict[str, pa.Array] = {
        "frame_index": pa.array([r["frame_index"] for r in rows], pa.int64()),
        "t_wall": pa.array([r["t_wall"] for r in rows], pa.float64()),
        "t_sim": pa.array([r["t_sim"] for r in rows], pa.float64()),
        "state": pa.FixedSizeListArray.from_arrays(
            pa.array(np.concatenate([r["state"] for r in rows]), pa.float32()), state_dim
        ),
        "privileged": pa.array([r["privileged"] for r in rows], pa.list_(pa.float32())),
        "action": pa.FixedSizeListArray.from_arrays(
            pa.array(np.concatenate([r["action"] for r in rows]), pa.float32()), ACTION_DIM
        ),
        "actor": pa.array([r["actor"] for r in rows], pa.string()),
        "segment": pa.array([r["segment"] for r in rows], pa.string()),
        "proposed_segment": pa.array([r["proposed_segment"] for r in rows], pa.string()),
        "subtask": pa.array([r["subtask"] for r in rows], pa.int32()),
        "progress": pa.array([r["progress"] for r in rows], pa.int32()),
        "phase": pa.array([r["phase"] for r in rows], pa.string()),
        "clutch": pa.array([r["clutch"] for r in rows], pa.bool_()),
        "late_ms": pa.array([r["late_ms"] for r in rows], pa.float64()),
        "safety": pa.array([r["safety"] for r in rows], pa.list_(pa.string())),
    }
    for name in CAMERA_NAMES:
        cams = [r["cameras"].get(name) for r in rows]
        columns[f"camera.{name}.jpeg"] = pa.array([None if c is None else c[0] for c in cams], pa.binary())
        columns[f"camera.{name}.t"] = pa.array([None if c is None else c[1] for c in cams], pa.float64())
    return pa.table(columns)


# ----------------------------------------------------------------------------- reader


@dataclass
class _Chunk:
    """One chunk's table (memory-mapped) and its per-frame columns as Python/numpy values."""

    table: pa.Table
    scalars: dict[str, Any]


class FrameReader:
    """Random access to an episode's committed frames, for trainers, exports and the console.

    The reader sees the frames committed when it was opened (``len(reader)``); chunks are
    memory-mapped and the most recently used ones keep their columns decoded. An episode
    reads the same whether its cameras are still JPEG chunks or already compacted to video
    (``form``); images of a compacted one come decoded from its videos. Safe to share
    between threads.
    """

    def __init__(self, directory: Path, episode_id: int, manifest: dict[str, Any]) -> None:
        self.episode_id = episode_id
        self.directory = directory
        self.manifest = manifest
        # (chunk entries, their first frames): replaced together when the episode gets compacted
        self._layout: tuple[list[dict[str, Any]], list[int]] = (manifest["chunks"], [c["first"] for c in manifest["chunks"]])
        self._len = int(manifest["committed_frames"])
        self._cache: OrderedDict[int, _Chunk] = OrderedDict()
        self._lock = threading.Lock()
        self._videos_meta: dict[str, dict[str, Any]] = manifest.get("videos") or {}
        self._videos: dict[str, VideoStream] = {}
        self._pictures: dict[str, np.ndarray] = {}

    def __len__(self) -> int:
        return self._len

    @property
    def form(self) -> str:
        """How the camera images are kept: ``"jpeg"`` (chunks, as recorded) or ``"video"`` (compacted)."""
        return "video" if self.manifest.get("format_version") == VIDEO_FORMAT_VERSION else "jpeg"

    def video(self, name: str) -> VideoStream | None:
        """The video of camera ``name`` of a compacted episode (None: JPEG form or no images)."""
        _check_camera(name)
        meta = self._videos_meta.get(name)
        if meta is None:
            return None
        with self._lock:
            stream = self._videos.get(name)
        if stream is None:
            stream = VideoStream(self.directory / meta["file"])
            with self._lock:
                stream = self._videos.setdefault(name, stream)
        return stream

    def picture_index(self, name: str) -> np.ndarray:
        """Per frame, the number of camera ``name``'s image in capture order (its picture in the
        video); -1 on frames without an image."""
        with self._lock:
            cached = self._pictures.get(name)
        if cached is None:
            have = ~np.isnan(self.camera_times(name))
            cached = np.where(have, np.cumsum(have) - 1, -1)
            with self._lock:
                self._pictures[name] = cached
        return cached

    def _video_image(self, name: str, i: int) -> np.ndarray | None:
        k = int(self.picture_index(name)[i])
        stream = self.video(name)
        if k < 0 or stream is None:
            return None
        return stream.image(k)

    @property
    def state_dim(self) -> int:
        """Length of the ``state`` vector."""
        return int(self.manifest["state_dim"])

    @property
    def privileged_dim(self) -> int:
        """Length of the ``privileged`` vector, 0 when no frame carries one."""
        return int(self.manifest["privileged_dim"] or 0)

    @property
    def cameras(self) -> dict[str, tuple[int, int]]:
        """Cameras that delivered at least one image: name -> (height, width)."""
        return {n: (hw[0], hw[1]) for n, hw in self.manifest["cameras"].items()}

    def _check_index(self, i: int) -> int:
        if isinstance(i, bool) or not isinstance(i, int | np.integer):
            raise InvalidInput(f"frame index must be an integer, got {i!r}")
        if not 0 <= i < self._len:
            raise FrameIndexOutOfRange(
                f"episode {self.episode_id} has {self._len} committed frames; no frame {i}",
                episode_id=self.episode_id,
                frame_index=int(i),
            )
        return int(i)

    def _open_table(self, meta: dict[str, Any]) -> pa.Table:
        with pa.memory_map(str(self.directory / meta["file"]), "r") as source:
            return pa.ipc.open_file(source).read_all()

    def _switch_to_compacted(self) -> bool:
        """A chunk file is gone: if the episode was compacted since this reader opened, read the
        compacted form from now on (same frames); False if that is not what happened."""
        try:
            manifest = json.loads((self.directory / MANIFEST).read_bytes())
        except FileNotFoundError:
            return False
        if manifest.get("format_version") != VIDEO_FORMAT_VERSION:
            return False
        with self._lock:
            if self.form != "video":
                self.manifest = manifest
                self._videos_meta = manifest.get("videos") or {}
                self._layout = (manifest["chunks"], [c["first"] for c in manifest["chunks"]])
                self._cache.clear()
        return True

    def _chunks(self) -> list[_Chunk]:
        """Every chunk, in frame order."""
        for attempt in (0, 1):
            try:
                return [self._chunk(meta) for meta in self._layout[0]]
            except FileNotFoundError:
                if attempt or not self._switch_to_compacted():
                    raise
        raise AssertionError("unreachable")  # pragma: no cover

    def table(self) -> pa.Table:
        """Every committed frame's stored columns as one Arrow table (JPEG columns only in JPEG form)."""
        for attempt in (0, 1):
            try:
                return pa.concat_tables([self._open_table(meta) for meta in self._layout[0]])
            except FileNotFoundError:
                if attempt or not self._switch_to_compacted():
                    raise
        raise AssertionError("unreachable")  # pragma: no cover

    def _chunk(self, meta: dict[str, Any]) -> _Chunk:
        key = meta["file"]
        with self._lock:
            cached = self._cache.get(key)
            if cached is not None:
                self._cache.move_to_end(key)
                return cached
        table = self._open_table(meta)
        scalars = {
            name: _column_values(table.column(name), name, self.state_dim, self.privileged_dim) for name in COLUMNS
        }
        for cam in CAMERA_NAMES:
            scalars[f"camera.{cam}.t"] = table.column(f"camera.{cam}.t").to_pylist()
        chunk = _Chunk(table=table, scalars=scalars)
        with self._lock:
            self._cache[key] = chunk
            while len(self._cache) > READER_CACHE_CHUNKS:
                self._cache.popitem(last=False)
        return chunk

    def _locate(self, i: int) -> tuple[_Chunk, int]:
        for attempt in (0, 1):
            metas, firsts = self._layout
            chunk_no = bisect.bisect_right(firsts, i) - 1
            try:
                return self._chunk(metas[chunk_no]), i - firsts[chunk_no]
            except FileNotFoundError:
                if attempt or not self._switch_to_compacted():
                    raise
        raise AssertionError("unreachable")  # pragma: no cover

    def frame(self, i: int, *, decode_cameras: bool = True) -> Frame:
        """Frame ``i``; its camera images decoded (or left out with ``decode_cameras=False``)."""
        i = self._check_index(i)
        chunk, row = self._locate(i)
        s = chunk.scalars
        cameras: dict[str, np.ndarray] = {}
        times: dict[str, float] = {}
        for cam in CAMERA_NAMES:
            t = s[f"camera.{cam}.t"][row]
            if t is None:
                continue
            times[cam] = t
            if decode_cameras:
                if self.form == "video":
                    image = self._video_image(cam, i)
                    if image is not None:
                        cameras[cam] = image
                else:
                    cameras[cam] = decode_jpeg(chunk.table.column(f"camera.{cam}.jpeg")[row].as_py())
        privileged = s["privileged"][row]
        proposed = s["proposed_segment"][row]
        return Frame(
            frame_index=int(s["frame_index"][row]),
            t_wall=float(s["t_wall"][row]),
            t_sim=float(s["t_sim"][row]),
            state=s["state"][row].copy(),
            action=s["action"][row].copy(),
            actor=Actor(s["actor"][row]),
            segment=SegmentKind(s["segment"][row]),
            proposed_segment=SegmentKind(proposed) if proposed else None,
            subtask=int(s["subtask"][row]),
            progress=int(s["progress"][row]),
            phase=str(s["phase"][row]),
            clutch=bool(s["clutch"][row]),
            late_ms=float(s["late_ms"][row]),
            safety=tuple(s["safety"][row]),
            privileged=None if np.isnan(privileged).all() else privileged.copy(),
            cameras=cameras,
            camera_times=times,
        )

    def column(self, name: str) -> np.ndarray:
        """One per-frame column over every committed frame.

        Vectors come back as 2-D float32 arrays (``privileged`` rows are NaN on frames
        without one); ``actor``, ``segment``, ``phase`` and ``proposed_segment`` as
        string arrays (``""`` where the labeller proposed nothing); ``safety`` as an
        object array of tuples; the rest as numeric or bool arrays.
        """
        if name not in COLUMNS:
            raise UnknownColumn(f"unknown column {name!r}; columns are {list(COLUMNS)}", column=name)
        parts = [chunk.scalars[name] for chunk in self._chunks()]
        if name == "safety":
            out = np.empty(self._len, dtype=object)
            out[:] = [row for part in parts for row in part]
            return out
        return np.concatenate(parts)

    def camera_times(self, name: str) -> np.ndarray:
        """Capture times (s) of camera ``name`` per frame; NaN where it delivered no image."""
        _check_camera(name)
        times = [t for chunk in self._chunks() for t in chunk.scalars[f"camera.{name}.t"]]
        return np.array([np.nan if t is None else t for t in times], dtype=np.float64)

    def camera_jpeg(self, name: str, i: int) -> bytes | None:
        """Camera ``name`` at frame ``i`` as JPEG bytes, or None if it had no image.

        The stored bytes unchanged for an episode in JPEG form; for a compacted one, the decoded
        video picture encoded as JPEG (quality :data:`JPEG_QUALITY`).
        """
        _check_camera(name)
        i = self._check_index(i)
        if self.form == "jpeg":
            chunk, row = self._locate(i)
            if self.form == "jpeg":  # (locating may find the episode compacted since the reader opened)
                return chunk.table.column(f"camera.{name}.jpeg")[row].as_py()
        image = self._video_image(name, i)
        return None if image is None else _encode_jpeg(image)

    def camera(self, name: str, i: int) -> np.ndarray | None:
        """Camera ``name`` at frame ``i`` decoded to uint8 HxWx3 RGB, or None if it had no image."""
        _check_camera(name)
        i = self._check_index(i)
        if self.form == "jpeg":
            chunk, row = self._locate(i)
            if self.form == "jpeg":
                data = chunk.table.column(f"camera.{name}.jpeg")[row].as_py()
                return None if data is None else decode_jpeg(data)
        return self._video_image(name, i)

    def __iter__(self) -> Iterator[Frame]:
        for i in range(self._len):
            yield self.frame(i)


def _check_camera(name: str) -> None:
    if name not in CAMERA_NAMES:
        raise UnknownCamera(f"unknown camera {name!r}; cameras are {list(CAMERA_NAMES)}", camera=name)


def _column_values(array: pa.ChunkedArray, name: str, state_dim: int, privileged_dim: int) -> Any:
    n = len(array)
    if name in ("state", "action"):
        dim = state_dim if name == "state" else ACTION_DIM
        flat = pa.concat_arrays([c.flatten() for c in array.chunks]) if n else pa.array([], pa.float32())
        return flat.to_numpy(zero_copy_only=False).reshape(n, dim)
    if name == "privileged":
        out = np.full((n, privileged_dim), np.nan, dtype=np.float32)
        for row, value in enumerate(array.to_pylist()):
            if value is not None:
                out[row] = value
        return out
    if name in ("actor", "segment", "phase", "proposed_segment"):
        return np.array(["" if v is None else v for v in array.to_pylist()], dtype=str)
    if name == "safety":
        return [tuple(v) for v in array.to_pylist()]
    return array.to_numpy()


# ----------------------------------------------------------------------------- store


class FrameStore:
    """Per-episode frame folders under ``root``; one live writer per episode, any number of readers."""

    def __init__(self, root: Path, chunk_size: int = 60) -> None:
        if chunk_size < 1:
            raise InvalidInput(f"chunk_size must be >= 1 frame, got {chunk_size}", chunk_size=chunk_size)
        self.root = Path(root)
        self.chunk_size = chunk_size  # frames per fsync'd chunk

    def episode_dir(self, episode_id: int) -> Path:
        """The folder holding episode ``episode_id``'s chunks and manifest."""
        if isinstance(episode_id, bool) or not isinstance(episode_id, int | np.integer) or episode_id < 0:
            raise InvalidInput(f"episode id must be a non-negative integer, got {episode_id!r}")
        return self.root / f"episode_{int(episode_id):08d}"

    def _manifest(self, episode_id: int) -> dict[str, Any] | None:
        return read_manifest(self.episode_dir(episode_id))

    def manifest(self, episode_id: int) -> dict[str, Any] | None:
        """The episode's committed manifest (None when it has none yet), with its ``chunks``
        whatever the format (:func:`read_manifest`)."""
        return self._manifest(episode_id)

    def episode_ids(self) -> list[int]:
        """Every episode with a folder in the store, in id order (committed frames or not)."""
        if not self.root.is_dir():
            return []
        ids = []
        for path in self.root.iterdir():
            name = path.name
            if name.startswith("episode_") and name[8:].isdigit() and path.is_dir():
                ids.append(int(name[8:]))
        return sorted(ids)

    def committed_frames(self, episode_id: int) -> int:
        """Frames durably committed for the episode (0 if it has none)."""
        manifest = _stored_manifest(self.episode_dir(episode_id))  # the count alone: no journal read
        return 0 if manifest is None else int(manifest["committed_frames"])

    def _lock(self, episode_id: int) -> int:
        directory = self.episode_dir(episode_id)
        if not directory.exists():
            self.root.mkdir(parents=True, exist_ok=True)
            directory.mkdir(exist_ok=True)
            _fsync_dir(self.root)
        fd = os.open(directory / LOCK, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            raise WriterAlive(
                f"episode {episode_id} has a live writer (its lock is held)", episode_id=episode_id
            ) from None
        return fd

    def _drop_uncommitted(self, episode_id: int) -> list[str]:
        """Remove temp files and chunks the manifest does not name; the caller holds the lock."""
        directory = self.episode_dir(episode_id)
        manifest = self._manifest(episode_id)
        keep = {MANIFEST, LOCK} | manifest_files(manifest)
        dropped = []
        for path in directory.iterdir():
            if path.name not in keep:
                path.unlink()
                dropped.append(path.name)
        if dropped:
            _fsync_dir(directory)
        return sorted(dropped)

    def open_writer(self, episode_id: int, *, on_commit: Callable[[int], None] | None = None) -> FrameWriter:
        """A writer for a new episode. Conflict if it already has frames or a live writer.

        ``on_commit(count)`` is called on the writer thread after each durable commit.
        """
        fd = self._lock(episode_id)
        try:
            committed = self.committed_frames(episode_id)
            if committed:
                raise Conflict(
                    f"episode {episode_id} already has {committed} committed frames; frames are append-only per recording",
                    episode_id=episode_id,
                )
            self._drop_uncommitted(episode_id)
        except BaseException:
            os.close(fd)
            raise
        return FrameWriter(self.episode_dir(episode_id), int(episode_id), self.chunk_size, fd, on_commit)

    def reader(self, episode_id: int) -> FrameReader:
        """Random access to the episode's committed frames. NotFound if it has none."""
        manifest = self._manifest(episode_id)
        if manifest is None or not manifest["committed_frames"]:
            raise NotFound(f"episode {episode_id} has no committed frames", episode_id=episode_id)
        if manifest.get("format_version") not in READABLE_FORMATS:
            raise Conflict(
                f"episode {episode_id} uses frame-store format {manifest.get('format_version')}, "
                f"this code reads {', '.join(map(str, READABLE_FORMATS))}",
                episode_id=episode_id,
            )
        return FrameReader(self.episode_dir(episode_id), int(episode_id), manifest)

    @contextlib.contextmanager
    def recovery_lock(self, episode_id: int) -> Iterator[tuple[int, list[str]]]:
        """Hold the episode while its crash leftovers are removed; yields (committed frames, dropped files).

        Raises WriterAlive if a writer still holds the episode. While held, no writer can open it.
        """
        if not self.episode_dir(episode_id).exists():
            yield 0, []
            return
        fd = self._lock(episode_id)
        try:
            dropped = self._drop_uncommitted(episode_id)
            yield self.committed_frames(episode_id), dropped
        finally:
            os.close(fd)

    def is_held(self, episode_id: int) -> bool:
        """Whether a writer (or recovery, or a compaction) holds the episode right now.

        Takes and drops the lock when free: call it only for an episode with committed frames
        (a writer never opens one of those), or it may make a writer's ``open_writer`` fail.
        """
        directory = self.episode_dir(episode_id)
        try:
            fd = os.open(directory / LOCK, os.O_RDWR | os.O_CREAT, 0o644)
        except FileNotFoundError:
            return False
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            return True
        finally:
            os.close(fd)
        return False

    def recover(self, episode_id: int) -> int:
        """Drop partial and temp chunk files left by a crash; returns the committed frame count."""
        with self.recovery_lock(episode_id) as (committed, _dropped):
            return committed

    def write_export(self, episode_id: int, fileobj: IO[bytes]) -> None:
        """Write the episode as a zip to ``fileobj``.

        Members: ``manifest.json`` (episode id, frame count, shapes, columns),
        ``frames.parquet`` (every per-frame column plus ``camera.<name>.t`` capture
        times, null where a camera had no image) and ``cameras/<name>/<index>.jpg``
        (the stored JPEG bytes, unchanged; for a compacted episode its decoded video pictures as
        JPEG). NotFound if the episode has no frames.
        """
        reader = self.reader(episode_id)
        frames = reader.table()
        jpeg_columns = [f"camera.{cam}.jpeg" for cam in CAMERA_NAMES]
        per_frame = frames.drop_columns([c for c in jpeg_columns if c in frames.column_names])
        parquet = io.BytesIO()
        pq.write_table(per_frame, parquet)
        manifest = {
            "format_version": EXPORT_FORMAT_VERSION,
            "episode_id": int(episode_id),
            "num_frames": len(reader),
            "state_dim": reader.state_dim,
            "action_dim": ACTION_DIM,
            "privileged_dim": reader.privileged_dim,
            "cameras": {n: list(hw) for n, hw in reader.cameras.items()},
            "columns": per_frame.column_names,
            "camera_files": "cameras/<name>/<frame_index>.jpg",
        }
        with zipfile.ZipFile(fileobj, "w") as zf:
            zf.writestr("manifest.json", json.dumps(manifest, indent=1), compress_type=zipfile.ZIP_DEFLATED)
            zf.writestr("frames.parquet", parquet.getvalue(), compress_type=zipfile.ZIP_STORED)
            indices = frames.column("frame_index").to_pylist()
            for cam, col in zip(CAMERA_NAMES, jpeg_columns, strict=True):
                if col in frames.column_names:
                    images = frames.column(col).to_pylist()
                else:  # compacted: the video's pictures, one per frame that had an image
                    have = ~np.isnan(reader.camera_times(cam))
                    images = [reader.camera_jpeg(cam, i) if have[i] else None for i in range(len(reader))]
                for index, data in zip(indices, images, strict=True):
                    if data is not None:
                        zf.writestr(f"cameras/{cam}/{index}.jpg", data, compress_type=zipfile.ZIP_STORED)
