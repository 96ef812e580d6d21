"""Compaction of committed episodes' camera JPEGs into video: same reads, crash safety, status, waiting."""

from __future__ import annotations

import multiprocessing
import os
import random
import signal
import threading
import time

import numpy as np
import pytest

from storage.compaction import (
    CompactionStopped,
    Transcoder,
    compact_episode,
    recover_compactions,
    store_status,
)
from storage.framestore import CAMERA_NAMES, FrameStore, WriterAlive, decode_jpeg
from storage.training_data import SnapshotWindows
from storage.video import GOP, VideoCheckFailed, psnr_db
from tests.storage.test_framestore import _as_format_1, make_frame
from tests.waiting import wait_until

FRAMES = 72  # 36 images per camera: more than two GOPs
QUALITY_DB = 35.0  # the decoded quality the store promises against the source images (dB)
COLUMNS = ("state", "action", "privileged", "t_wall", "t_sim", "actor", "segment", "proposed_segment",
           "subtask", "progress", "phase", "clutch", "late_ms", "safety", "frame_index")


def _record(store: FrameStore, episode_id: int, n: int = FRAMES) -> None:
    with store.open_writer(episode_id) as writer:
        for i in range(n):
            writer.append(make_frame(i, cameras_every=2))


def _snapshot(store: FrameStore, episode_id: int) -> dict:
    """Everything a reader gives, images as the JPEG form decodes them."""
    reader = store.reader(episode_id)
    return {
        "columns": {c: reader.column(c) for c in COLUMNS},
        "times": {c: reader.camera_times(c) for c in CAMERA_NAMES},
        "images": {(c, i): reader.camera(c, i) for c in CAMERA_NAMES for i in range(len(reader))},
        "frames": [reader.frame(i, decode_cameras=False) for i in range(len(reader))],
    }


def _assert_reads_like(store: FrameStore, episode_id: int, expected: dict) -> None:
    reader = store.reader(episode_id)
    assert len(reader) == len(expected["frames"])
    for c in COLUMNS:
        got, want = reader.column(c), expected["columns"][c]
        if got.dtype.kind == "f":
            np.testing.assert_array_equal(got, want)  # byte-identical, NaN where it was NaN
        else:
            assert got.tolist() == want.tolist()
    for c in CAMERA_NAMES:
        np.testing.assert_array_equal(reader.camera_times(c), expected["times"][c])
    for (c, i), want in expected["images"].items():
        got = reader.camera(c, i)
        if want is None:
            assert got is None
        else:
            assert got.shape == want.shape and psnr_db(got, want) >= QUALITY_DB, (c, i)
    for i, want in enumerate(expected["frames"]):
        got = reader.frame(i)
        assert got.camera_times == want.camera_times and set(got.cameras) == set(want.camera_times)
        assert np.array_equal(got.state, want.state) and np.array_equal(got.action, want.action)


@pytest.fixture
def store(tmp_path) -> FrameStore:
    return FrameStore(tmp_path / "frames", chunk_size=16)


def test_an_episode_reads_the_same_before_and_after_compaction(store):
    _record(store, 5)
    expected = _snapshot(store, 5)
    stale = store.reader(5)  # opened before, on the JPEG chunks
    result = compact_episode(store, 5)
    assert result is not None and result.images == 3 * FRAMES // 2
    assert result.bytes_after < result.bytes_before and result.psnr_min_db >= QUALITY_DB
    names = sorted(p.name for p in store.episode_dir(5).iterdir())
    assert names == [".lock", "camera_left_wrist.mp4", "camera_overhead.mp4", "camera_right_wrist.mp4",
                     "frames.arrow", "manifest.json"]  # the JPEG chunks are gone
    assert store.reader(5).form == "video"
    _assert_reads_like(store, 5, expected)
    # a reader opened before the compaction finds its chunks gone and reads the video instead
    assert psnr_db(stale.camera("overhead", 40), expected["images"][("overhead", 40)]) >= QUALITY_DB
    assert stale.form == "video"
    assert compact_episode(store, 5) is None  # already video: nothing to do


def test_an_episode_written_before_the_chunk_journal_compacts_alike(store):
    _record(store, 6)
    _as_format_1(store, 6)
    expected = _snapshot(store, 6)
    jpeg_bytes = store_status(store).bytes_jpeg
    result = compact_episode(store, 6)
    assert result is not None and result.images == 3 * FRAMES // 2 and result.bytes_before == jpeg_bytes
    assert not any(p.name.startswith("chunk") for p in store.episode_dir(6).iterdir())
    assert store.reader(6).form == "video"
    _assert_reads_like(store, 6, expected)


def test_random_reads_decode_the_pictures_reading_in_order_does(store):
    _record(store, 1, n=4 * GOP * 2)
    compact_episode(store, 1)
    in_order = [store.reader(1).camera("left_wrist", i) for i in range(0, 4 * GOP * 2, 2)]
    reader = store.reader(1)
    for k in random.Random(3).sample(range(len(in_order)), 20) + [0, len(in_order) - 1, GOP, GOP - 1]:
        assert np.array_equal(reader.camera("left_wrist", 2 * k), in_order[k]), k


def test_training_samples_with_images_match_before_and_after(store):
    _record(store, 2)
    entries = [{"episode_id": 2, "ranges": [[0, FRAMES - 1]]}]
    windows = SnapshotWindows(store, entries, horizon=8, cameras=("overhead", "right_wrist"))
    before = [windows[i] for i in range(0, FRAMES, 7)]
    compact_episode(store, 2)
    after = SnapshotWindows(store, entries, horizon=8, cameras=("overhead", "right_wrist"))
    for b, a in zip(before, (after[i] for i in range(0, FRAMES, 7)), strict=True):
        np.testing.assert_array_equal(a["state"], b["state"])
        np.testing.assert_array_equal(a["actions"], b["actions"])
        for cam in ("overhead", "right_wrist"):
            assert psnr_db(a["images"][cam], b["images"][cam]) >= QUALITY_DB


def test_the_zip_export_of_a_compacted_episode_has_every_image(store, tmp_path):
    import io
    import zipfile

    _record(store, 3)
    compact_episode(store, 3)
    buf = io.BytesIO()
    store.write_export(3, buf)
    with zipfile.ZipFile(buf) as zf:
        jpgs = [n for n in zf.namelist() if n.endswith(".jpg")]
        assert len(jpgs) == 3 * FRAMES // 2
        image = decode_jpeg(zf.read("cameras/overhead/10.jpg"))
    assert psnr_db(image, store.reader(3).camera("overhead", 10)) >= QUALITY_DB


def test_status_counts_episodes_images_and_bytes_in_each_form(store):
    _record(store, 1)
    _record(store, 2)
    s = store_status(store)
    assert (s.episodes_jpeg, s.episodes_video, s.images, s.bytes_video) == (2, 0, 3 * FRAMES, 0)
    jpeg_bytes = s.bytes_jpeg
    compact_episode(store, 2)
    s = store_status(store)
    assert set(s.as_dict()) >= {"episodes_jpeg", "episodes_video", "images", "bytes_jpeg", "bytes_video"}
    assert (s.episodes_jpeg, s.episodes_video, s.images, s.images_jpeg) == (1, 1, 3 * FRAMES, 3 * FRAMES // 2)
    assert s.bytes_jpeg + s.bytes_video_before == jpeg_bytes and 0 < s.bytes_video < s.bytes_video_before


def test_an_episode_being_recorded_is_left_alone(store):
    writer = store.open_writer(4)
    for i in range(40):
        writer.append(make_frame(i, cameras_every=2))
    writer.flush()
    with pytest.raises(WriterAlive):
        compact_episode(store, 4)
    transcoder = Transcoder(store)
    assert transcoder.run_once() == [] and transcoder.station_recording()
    writer.close()
    assert not transcoder.station_recording()
    assert [r.episode_id for r in transcoder.run_once()] == [4]


def test_a_video_that_fails_its_check_leaves_the_jpegs(store, monkeypatch):
    _record(store, 6)
    expected = _snapshot(store, 6)
    monkeypatch.setattr("storage.compaction.VERIFY_MIN_PSNR_DB", 99.0)  # no lossy picture passes
    with pytest.raises(VideoCheckFailed, match="dB from its source"):
        compact_episode(store, 6)
    assert store.reader(6).form == "jpeg"
    assert not [p.name for p in store.episode_dir(6).iterdir() if p.name.endswith((".mp4", "frames.arrow"))]
    _assert_reads_like(store, 6, expected)
    transcoder = Transcoder(store)
    assert transcoder.run_once() == [] and "dB from its source" in transcoder.failures[6]


def test_a_stopped_compaction_leaves_the_episode_jpeg(store):
    _record(store, 7)
    stop = threading.Event()
    transcoder = Transcoder(store, stop=stop)
    stop.set()
    with pytest.raises(CompactionStopped):
        transcoder.compact(7)
    assert store.reader(7).form == "jpeg" and recover_compactions(store) == []


def test_the_transcoder_waits_while_a_station_records_if_it_cannot_keep_up(store):
    _record(store, 1)
    live = store.open_writer(2)  # a station recording
    for i in range(20):
        live.append(make_frame(i))
    live.flush()
    transcoder = Transcoder(store, keep_up_images_per_s=1e9, measure_s=0.0)  # can never keep up
    worker = threading.Thread(target=transcoder.run_once, daemon=True)
    worker.start()
    wait_until(lambda: transcoder.stats.waiting_s > 0 or transcoder.waiting, timeout=30)
    assert store.reader(1).form == "jpeg"
    live.close()
    worker.join(timeout=60)
    assert store.reader(1).form == "video" and store.reader(2).form == "video"


def _compact_in_child(root: str, episode_id: int) -> None:
    compact_episode(FrameStore(root, chunk_size=16), episode_id)
    os._exit(0)


def test_kill_9_during_compaction_loses_nothing(store):
    _record(store, 9, n=120)
    expected = _snapshot(store, 9)
    _record(store, 10, n=120)  # the same frames: timed once to spread the kills over a whole compaction
    started = time.perf_counter()
    compact_episode(store, 10)
    took = time.perf_counter() - started
    ctx = multiprocessing.get_context("fork")  # no imports in the child: the kill lands in the compaction
    rng = random.Random(0)
    seen = set()
    for _ in range(5):
        child = ctx.Process(target=_compact_in_child, args=(str(store.root), 9))
        child.start()
        time.sleep(rng.uniform(0.0, took))
        os.kill(child.pid, signal.SIGKILL)
        child.join()
        recover_compactions(store)
        reader = store.reader(9)
        seen.add(reader.form)
        _assert_reads_like(store, 9, expected)  # whole, in one form or the other
        assert not [p.name for p in store.episode_dir(9).iterdir() if p.name.startswith(".tmp-")]
    compact_episode(store, 9)
    _assert_reads_like(store, 9, expected)
    assert store.reader(9).form == "video"


def test_recovery_reports_and_removes_a_half_written_video(store):
    _record(store, 11)
    directory = store.episode_dir(11)
    (directory / ".tmp-camera_overhead.mp4").write_bytes(b"\x00" * 100)  # what a kill mid-encode leaves
    (directory / "camera_left_wrist.mp4").write_bytes(b"\x00" * 100)  # renamed, but no manifest names it
    leftovers = recover_compactions(store)
    assert [(x.episode_id, x.form, sorted(x.dropped_files)) for x in leftovers] == [
        (11, "jpeg", [".tmp-camera_overhead.mp4", "camera_left_wrist.mp4"])]
    assert recover_compactions(store) == []
    assert compact_episode(store, 11) is not None
