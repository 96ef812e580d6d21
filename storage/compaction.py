"""Compaction: a committed episode's camera JPEGs become video files, in the background.

The live path stays as recorded (``storage.framestore``: JPEG chunks, fsync'd, a millisecond per
append at most); afterwards :func:`compact_episode` rewrites one episode under its lock:

1. per camera with images, every image is decoded from its JPEG and encoded into
   ``.tmp-camera_<name>.mp4`` (``storage.video``: H.264 4:4:4, a keyframe every 12 pictures), which
   is fsync'd, then decoded again from the file and checked against the source images
   (picture count, size, PSNR of each picture at least :data:`storage.video.VERIFY_MIN_PSNR_DB`);
   only then renamed to ``camera_<name>.mp4``;
2. the per-frame columns without the JPEG ones are written durably to ``frames.arrow``;
3. the format-2 manifest naming ``frames.arrow`` and the videos replaces the old manifest
   (fsync'd, atomic rename): the one commit point;
4. the JPEG chunks and their chunk journal, which the manifest no longer names, are removed.

A crash (kill -9) at any point therefore leaves either the old manifest, whose chunks are all
still there (plus videos or a table it does not name), or the new one, whose files are all there
(plus old chunks it does not name). Either way the episode reads whole; what no manifest names
is a leftover that :func:`recover_compactions` (``rac db recover``, and every compaction before
it starts) removes, and an episode still in JPEG form is compacted again.

:class:`Transcoder` compacts pending episodes one after the other and waits while a station
records if it cannot keep up with it; :class:`TranscoderProcess` runs one in its own process at
the lowest CPU priority (what ``rac serve`` and ``rac worker`` start); ``rac store compact`` runs
one in the foreground. :func:`store_status` counts episodes and bytes in each form.
"""

from __future__ import annotations

import json
import logging
import multiprocessing
import os
import threading
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from rac_core.errors import RacError
from storage.framestore import (
    CAMERA_NAMES,
    JPEG_FORMATS,
    MANIFEST,
    TMP_PREFIX,
    VIDEO_FORMAT_VERSION,
    VIDEO_TABLE,
    FrameReader,
    FrameStore,
    WriterAlive,
    _fsync_dir,
    _write_durably,
    decode_jpeg,
    manifest_files,
    video_name,
)
from storage.video import (
    CODEC,
    CRF,
    GOP,
    PIX_FMT,
    VERIFY_MIN_PSNR_DB,
    VideoCheckFailed,
    VideoEncoder,
    VideoStream,
    psnr_db,
)

log = logging.getLogger(__name__)

KEEP_UP_IMAGES_PER_S = 180.0  # what one station records: three cameras at 60 Hz (images/s)
RECORDING_CHECK_S = 0.5  # how often a running compaction looks for a station recording (s)
RECENT_MANIFEST_S = 10.0  # a JPEG episode whose manifest changed this recently may be recording (s)
MEASURE_S = 1.0  # busy time before a transcoder's own rate is trusted (s)
POLL_S = 5.0  # how often an idle transcoder looks for newly committed episodes (s)


class CompactionStopped(RacError):
    """The transcoder was stopped in the middle of an episode; the episode stays in JPEG form."""


@dataclass(frozen=True)
class CompactedEpisode:
    """What compacting one episode did."""

    episode_id: int
    images: int  # camera images moved into video files
    bytes_before: int  # the JPEG chunks' size (bytes)
    bytes_after: int  # the Arrow table's and the videos' size (bytes)
    seconds: float  # wall time it took
    psnr_db: float  # mean PSNR of the decoded pictures against their source images (dB)
    psnr_min_db: float  # the worst picture's (dB)


@dataclass(frozen=True)
class CompactionLeftover:
    """Files an interrupted compaction left in one episode's folder, removed by recovery."""

    episode_id: int
    dropped_files: tuple[str, ...]
    form: str  # the form the episode is in: "jpeg" (it will be compacted again) or "video" (it was finished)


@dataclass(frozen=True)
class StoreStatus:
    """How the frame store keeps its episodes: how many, how many camera images, how many bytes."""

    episodes_jpeg: int  # committed episodes still in JPEG chunks (pending compaction)
    episodes_video: int  # compacted episodes (cameras as video)
    images: int  # camera images of all committed episodes, either form
    images_jpeg: int  # of them, still JPEG
    bytes_jpeg: int  # size of the episodes in JPEG form (bytes)
    bytes_video: int  # size of the compacted episodes (bytes)
    bytes_video_before: int  # what the compacted episodes took in JPEG form (bytes)

    def as_dict(self) -> dict[str, int]:
        """The figures by name (``rac store status --json``)."""
        return asdict(self)


def _compaction_file(name: str) -> bool:
    bare = name.removeprefix(TMP_PREFIX)
    return bare == VIDEO_TABLE or (bare.startswith("camera_") and bare.endswith(".mp4"))


def _nominal_fps(times: np.ndarray) -> int:
    """A player's rate for a camera captured at ``times`` (s): the median interval, rounded."""
    if len(times) < 2:
        return 15
    dt = float(np.median(np.diff(times)))
    return int(min(240, max(1, round(1.0 / dt)))) if dt > 0 else 15


def _files_bytes(directory: Path, names: set[str]) -> int:
    total = 0
    for name in names:
        try:
            total += (directory / name).stat().st_size
        except FileNotFoundError:
            pass
    return total


def _encode_camera(reader: FrameReader, camera: str, directory: Path, gate: Callable[[], None],
                   on_image: Callable[[int], None] | None) -> dict[str, Any]:
    """Write and check one camera's video; returns its manifest entry (the file has its final name)."""
    times = reader.camera_times(camera)
    frames = np.flatnonzero(~np.isnan(times))
    height, width = reader.cameras[camera]
    final = video_name(camera)
    tmp = directory / f"{TMP_PREFIX}{final}"
    encoder = VideoEncoder(tmp, height, width, _nominal_fps(times[frames]))
    try:
        for i in frames:
            gate()
            encoder.add(reader.camera(camera, int(i)))
            if on_image is not None:
                on_image(1)
        size = encoder.close()
    except BaseException:
        encoder.abort()
        tmp.unlink(missing_ok=True)
        raise
    # the check: decode the file as written and compare each picture with its source image
    stream = VideoStream(tmp)
    if len(stream) != len(frames) or (stream.height, stream.width) != (height, width):
        raise VideoCheckFailed(
            f"episode {reader.episode_id} camera {camera}: the video has {len(stream)} pictures of "
            f"{stream.width}x{stream.height}, the source {len(frames)} images of {width}x{height}",
            episode_id=reader.episode_id, camera=camera)
    scores = np.empty(len(frames))
    for k, i in enumerate(frames):
        gate()
        scores[k] = psnr_db(stream.image(k), reader.camera(camera, int(i)))
    worst = float(scores.min())
    if worst < VERIFY_MIN_PSNR_DB:
        raise VideoCheckFailed(
            f"episode {reader.episode_id} camera {camera}: picture {int(scores.argmin())} decodes "
            f"{worst:.1f} dB from its source (at least {VERIFY_MIN_PSNR_DB:g} dB needed)",
            episode_id=reader.episode_id, camera=camera)
    os.replace(tmp, directory / final)
    _fsync_dir(directory)
    return {"file": final, "pictures": len(frames), "codec": CODEC, "pix_fmt": PIX_FMT, "crf": CRF, "gop": GOP,
            "bytes": size, "psnr_db": round(float(scores.mean()), 3), "psnr_min_db": round(worst, 3)}


def compact_episode(
    store: FrameStore,
    episode_id: int,
    *,
    gate: Callable[[], None] | None = None,
    on_image: Callable[[int], None] | None = None,
) -> CompactedEpisode | None:
    """Turn a committed episode's camera JPEGs into video (see the module docstring).

    ``gate()`` is called before each image is encoded or checked: it may wait (a station records)
    or raise (:class:`CompactionStopped`: the episode stays JPEG, its half-written files removed).
    ``on_image(n)`` counts images encoded. Returns None when there is nothing to do (no committed
    frames, or already compacted). Raises WriterAlive while a writer (or recovery) holds the
    episode, VideoCheckFailed when a video does not decode back to its images (the episode stays
    JPEG).
    """
    gate = gate or (lambda: None)
    started = time.perf_counter()
    with store.recovery_lock(episode_id) as (committed, _dropped):
        manifest = store.manifest(episode_id)
        if not committed or manifest is None or manifest.get("format_version") not in JPEG_FORMATS:
            return None
        directory = store.episode_dir(episode_id)
        reader = FrameReader(directory, int(episode_id), manifest)
        bytes_before = _files_bytes(directory, manifest_files(manifest))  # the chunks (and their journal)
        try:
            videos = {cam: _encode_camera(reader, cam, directory, gate, on_image)
                      for cam in CAMERA_NAMES if cam in reader.cameras}
            table = reader.table()
            table = table.drop_columns([c for c in table.column_names if c.endswith(".jpeg")])
            sink = pa.BufferOutputStream()
            with pa.ipc.new_file(sink, table.schema) as ipc:
                ipc.write_table(table)
            data = sink.getvalue()
            _write_durably(directory, VIDEO_TABLE, memoryview(data))
            compacted = {
                **manifest,
                "format_version": VIDEO_FORMAT_VERSION,
                "chunks": [{"file": VIDEO_TABLE, "first": 0, "count": committed, "bytes": data.size}],
                "videos": videos,
                "compacted": {"bytes_before": bytes_before, "at": time.time()},
            }
            _write_durably(directory, MANIFEST, json.dumps(compacted, indent=1).encode())  # the commit point
        except BaseException:
            store._drop_uncommitted(episode_id)  # this attempt's files: the old manifest names none
            raise
        store._drop_uncommitted(episode_id)  # the JPEG chunks, no longer named
    images = sum(v["pictures"] for v in videos.values())
    scores = [v["psnr_db"] for v in videos.values()]
    return CompactedEpisode(
        episode_id=int(episode_id), images=images, bytes_before=bytes_before,
        bytes_after=data.size + sum(v["bytes"] for v in videos.values()),
        seconds=time.perf_counter() - started,
        psnr_db=float(np.average(scores, weights=[v["pictures"] for v in videos.values()])) if scores else 99.0,
        psnr_min_db=min((v["psnr_min_db"] for v in videos.values()), default=99.0),
    )


def recover_compactions(store: FrameStore) -> list[CompactionLeftover]:
    """Remove what interrupted compactions left (half-written videos and tables, or the JPEG
    chunks of an episode whose compaction had committed); one entry per episode cleaned.

    Episodes held by a live writer are left alone; episodes in JPEG form stay pending and are
    compacted again.
    """
    found = []
    for episode_id in store.episode_ids():
        manifest = store.manifest(episode_id)
        if manifest is None or not manifest.get("committed_frames"):
            continue  # no commit yet: a writer's business (storage.recovery), never a compaction's
        try:
            with store.recovery_lock(episode_id) as (_committed, dropped):
                pass
        except WriterAlive:
            continue
        form = "video" if manifest.get("format_version") == VIDEO_FORMAT_VERSION else "jpeg"
        if dropped and (form == "video" or any(_compaction_file(n) for n in dropped)):
            found.append(CompactionLeftover(episode_id, tuple(dropped), form))
    return found


def _jpeg_images(directory: Path, manifest: dict[str, Any]) -> int:
    """Camera images in an episode's JPEG chunks (from the Arrow validity counts: nothing decoded)."""
    total = 0
    for chunk in manifest["chunks"]:
        with pa.memory_map(str(directory / chunk["file"]), "r") as source:
            table = pa.ipc.open_file(source).read_all()
        total += sum(table.num_rows - table.column(f"camera.{cam}.jpeg").null_count for cam in CAMERA_NAMES)
    return total


def store_status(store: FrameStore) -> StoreStatus:
    """Count the committed episodes, images and bytes in each form."""
    episodes = {"jpeg": 0, "video": 0}
    images = {"jpeg": 0, "video": 0}
    size = {"jpeg": 0, "video": 0}
    before = 0
    for episode_id in store.episode_ids():
        manifest = store.manifest(episode_id)
        if manifest is None or not manifest.get("committed_frames"):
            continue
        directory = store.episode_dir(episode_id)
        try:
            if manifest.get("format_version") == VIDEO_FORMAT_VERSION:
                form = "video"
                images["video"] += sum(v["pictures"] for v in manifest["videos"].values())
                before += int(manifest.get("compacted", {}).get("bytes_before", 0))
            else:
                form = "jpeg"
                images["jpeg"] += _jpeg_images(directory, manifest)
            size[form] += _files_bytes(directory, manifest_files(manifest))
        except FileNotFoundError:
            continue  # compacted (or removed) while counted: the next status counts it
        episodes[form] += 1
    return StoreStatus(episodes_jpeg=episodes["jpeg"], episodes_video=episodes["video"],
                       images=images["jpeg"] + images["video"], images_jpeg=images["jpeg"],
                       bytes_jpeg=size["jpeg"], bytes_video=size["video"], bytes_video_before=before)


@dataclass
class TranscoderStats:
    """Running totals of a transcoder (what ``/metrics`` shows)."""

    images: int = 0  # images compacted
    episodes: int = 0  # episodes compacted
    bytes_before: int = 0  # their JPEG size (bytes)
    bytes_after: int = 0  # their size as video (bytes)
    busy_s: float = 0.0  # wall time spent compacting (s)
    waiting_s: float = 0.0  # wall time spent waiting for a station to stop recording (s)
    pending: int = 0  # episodes in JPEG form at the last look
    failed: int = 0  # episodes whose compaction failed (they stay JPEG)

    @property
    def images_per_s(self) -> float:
        """Compaction rate while busy (images/s); 0 before the first image."""
        return self.images / self.busy_s if self.busy_s > 0 else 0.0


class Transcoder:
    """Compacts committed episodes of a frame store one after the other until stopped.

    An episode is pending when its manifest is in JPEG form, it has committed frames, no writer
    holds it and (with ``db``) the database does not show it ``recording``. While a station
    records (a JPEG episode whose lock is held), the transcoder carries on only if its own rate
    keeps up with ``keep_up_images_per_s``; otherwise it waits until the recording ends, so the
    backlog never competes with a recording it would fall behind anyway.
    """

    def __init__(
        self,
        store: FrameStore,
        *,
        db: Any = None,
        keep_up_images_per_s: float = KEEP_UP_IMAGES_PER_S,
        measure_s: float = MEASURE_S,
        poll_s: float = POLL_S,
        stop: threading.Event | Any = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.store = store
        self.db = db  # storage.db.Database or None
        self.keep_up_images_per_s = keep_up_images_per_s  # rate needed to run beside a recording (images/s)
        self.measure_s = measure_s  # busy time before the measured rate counts (s)
        self.waiting = False  # True while it waits for a recording to end
        self.poll_s = poll_s  # seconds between looks for new episodes when idle
        self.stop_event = stop if stop is not None else threading.Event()
        self.stats = TranscoderStats()
        self.failures: dict[int, str] = {}  # episode -> why its compaction failed (not retried by this transcoder)
        self._done: set[int] = set()  # episodes known compacted: their manifests are not read again
        self._clock = clock
        self._next_check = 0.0
        self._started = clock()  # when the episode in progress started (s, on ``clock``)
        self._waited_before = 0.0  # stats.waiting_s when it started
        self._current: int | None = None  # the episode in progress (its lock is ours)
        self.on_stats: Callable[[TranscoderStats], None] | None = None  # called after each episode and wait

    # -- what to do
    def _recording_in_db(self) -> set[int]:
        if self.db is None:
            return set()
        from storage.repositories.budget import recording_episode_ids

        with self.db.session() as session:
            return set(recording_episode_ids(session))

    def pending(self) -> list[int]:
        """Episodes to compact now, oldest first."""
        recording = self._recording_in_db()
        out = []
        for episode_id in self.store.episode_ids():
            if episode_id in self._done or episode_id in self.failures or episode_id in recording:
                continue
            manifest = self.store.manifest(episode_id)
            if manifest is None or not manifest.get("committed_frames"):
                continue
            if manifest.get("format_version") == VIDEO_FORMAT_VERSION:
                self._done.add(episode_id)
                continue
            out.append(episode_id)
        self.stats.pending = len(out)
        return out

    def station_recording(self) -> bool:
        """Whether a writer holds a JPEG episode of the store right now (a station records)."""
        now = time.time()
        for episode_id in reversed(self.store.episode_ids()):
            if episode_id in self._done or episode_id == self._current:
                continue
            path = self.store.episode_dir(episode_id) / MANIFEST
            try:
                if now - path.stat().st_mtime > RECENT_MANIFEST_S:
                    continue
            except FileNotFoundError:
                continue  # no commit yet: never touch its lock (its writer may be opening it)
            if self.store.is_held(episode_id):
                return True
        return False

    # -- doing it
    def _gate(self) -> None:
        if self.stop_event.is_set():
            raise CompactionStopped("the transcoder was stopped")
        now = self._clock()
        if now < self._next_check:
            return
        self._next_check = now + RECORDING_CHECK_S
        busy = self.stats.busy_s + (now - self._started) - (self.stats.waiting_s - self._waited_before)
        rate = self.stats.images / busy if busy > 0 else 0.0
        if busy < self.measure_s or rate >= self.keep_up_images_per_s:
            return  # keeps up (or too early to tell): run beside the recording
        waited = self._clock()
        try:
            while self.station_recording():
                self.waiting = True
                if self.stop_event.wait(RECORDING_CHECK_S):
                    raise CompactionStopped("the transcoder was stopped")
        finally:
            self.waiting = False
            self.stats.waiting_s += self._clock() - waited

    def compact(self, episode_id: int, on_image: Callable[[int], None] | None = None) -> CompactedEpisode | None:
        """Compact one episode, counting it in ``stats``; failures are recorded, not raised
        (CompactionStopped is raised)."""
        started = self._started = self._clock()
        waiting = self._waited_before = self.stats.waiting_s
        self._current = episode_id

        def count(n: int) -> None:
            self.stats.images += n
            if on_image is not None:
                on_image(n)

        try:
            result = compact_episode(self.store, episode_id, gate=self._gate, on_image=count)
        except (CompactionStopped, KeyboardInterrupt):
            raise
        except WriterAlive:
            return None  # held by a writer or recovery: pending again at the next look
        except Exception as exc:  # noqa: BLE001 - one bad episode must not stop the others
            log.warning("compacting episode %s failed: %s", episode_id, exc)
            self.failures[episode_id] = str(exc)
            self.stats.failed += 1
            return None
        finally:
            self._current = None
            self.stats.busy_s += (self._clock() - started) - (self.stats.waiting_s - waiting)
        if result is not None:
            self._done.add(episode_id)
            self.stats.episodes += 1
            self.stats.bytes_before += result.bytes_before
            self.stats.bytes_after += result.bytes_after
        if self.on_stats is not None:
            self.on_stats(self.stats)
        return result

    def run_once(self, on_image: Callable[[int], None] | None = None) -> list[CompactedEpisode]:
        """Compact every episode pending now; returns what was compacted."""
        done = []
        for episode_id in self.pending():
            if self.stop_event.is_set():
                break
            result = self.compact(episode_id, on_image)
            if result is not None:
                done.append(result)
        return done

    def run_forever(self) -> None:
        """Compact pending episodes, then look for new ones every ``poll_s``, until ``stop`` is set."""
        recover_compactions(self.store)
        while not self.stop_event.is_set():
            try:
                self.run_once()
            except CompactionStopped:
                return
            except Exception as exc:  # noqa: BLE001 - e.g. the database is briefly unreachable
                log.warning("compaction pass failed: %s", exc)
            if self.on_stats is not None:
                self.on_stats(self.stats)
            self.stop_event.wait(self.poll_s)


# ----------------------------------------------------------------------------- its own process

_STAT_FIELDS = ("images", "episodes", "bytes_before", "bytes_after", "busy_s", "waiting_s", "pending", "failed")


def _transcoder_main(root: str, database_url: str | None, stop: Any, shared: Any, parent: int, poll_s: float) -> None:
    """The transcoder process: lowest CPU priority, exits when stopped or when its parent is gone."""
    os.nice(19)
    logging.basicConfig(level=logging.WARNING)
    db = None
    if database_url:
        from storage.db import Database

        db = Database(database_url)

    class _ParentWatch:
        """The stop event, also set once the parent process is gone (killed without stopping us)."""

        def is_set(self) -> bool:
            return stop.is_set() or os.getppid() != parent

        def wait(self, timeout: float) -> bool:
            deadline = time.monotonic() + timeout
            while not self.is_set():
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                stop.wait(min(left, 1.0))
            return True

    transcoder = Transcoder(FrameStore(Path(root)), db=db, poll_s=poll_s, stop=_ParentWatch())

    def publish(stats: TranscoderStats) -> None:
        with shared.get_lock():
            for k, name in enumerate(_STAT_FIELDS):
                shared[k] = float(getattr(stats, name))

    transcoder.on_stats = publish
    try:
        transcoder.run_forever()
    finally:
        if db is not None:
            db.dispose()


class TranscoderProcess:
    """A :class:`Transcoder` in its own process at nice 19, beside ``rac serve`` or ``rac worker``.

    ``database_url``: skip the episodes that database shows ``recording``. ``stats()`` reads the
    child's running totals (shared memory). Use as a context manager, or ``start()``/``stop()``.
    """

    def __init__(self, frames_dir: Path, database_url: str | None = None, *, poll_s: float = POLL_S) -> None:
        self.frames_dir = Path(frames_dir)
        self.database_url = database_url
        self.poll_s = poll_s
        ctx = multiprocessing.get_context("spawn")
        self._stop = ctx.Event()
        self._shared = ctx.Array("d", len(_STAT_FIELDS))
        self._process = ctx.Process(
            target=_transcoder_main, name="rac-transcoder", daemon=True,
            args=(str(self.frames_dir), database_url, self._stop, self._shared, os.getpid(), poll_s))

    def start(self) -> TranscoderProcess:
        """Start the child process."""
        self._process.start()
        return self

    def stop(self, timeout: float = 10.0) -> None:
        """Ask the child to stop (an episode in progress stays JPEG) and wait for it."""
        self._stop.set()
        if self._process.pid is not None:
            self._process.join(timeout)
            if self._process.is_alive():
                self._process.kill()
                self._process.join()

    @property
    def alive(self) -> bool:
        """Whether the child process runs."""
        return self._process.is_alive()

    def stats(self) -> TranscoderStats:
        """The child's totals as last published."""
        with self._shared.get_lock():
            values = list(self._shared)
        out = TranscoderStats()
        for name, value in zip(_STAT_FIELDS, values, strict=True):
            setattr(out, name, value if name.endswith("_s") else int(value))
        return out

    def __enter__(self) -> TranscoderProcess:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()
