"""The frame store: round trip, random access, chunk boundaries, bad input, export."""

from __future__ import annotations

import io
import json
import threading
import zipfile

import numpy as np
import pyarrow.parquet as pq
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from rac_core.errors import Conflict, InvalidInput, NotFound
from rac_core.vocabulary import Actor, SegmentKind
from storage.framestore import (
    ACTION_DIM,
    CAMERA_NAMES,
    Frame,
    FrameIndexOutOfRange,
    FrameStore,
    InvalidFrame,
    UnknownCamera,
    UnknownColumn,
    WriterAlive,
)

STATE_DIM = 40
H, W = 48, 64


def _image(i: int, cam: int) -> np.ndarray:
    """A smooth image whose mean colour encodes (frame, camera), so a mix-up is visible after JPEG."""
    y, x = np.mgrid[0:H, 0:W]
    img = np.empty((H, W, 3), np.uint8)
    img[..., 0] = (40 + 3 * (i % 50) + 0 * x).astype(np.uint8)
    img[..., 1] = (30 + 60 * cam + 0 * y).astype(np.uint8)
    img[..., 2] = ((x + y) % 64 + 100).astype(np.uint8)
    return img


def make_frame(i: int, *, cameras_every: int = 4, privileged: bool = True) -> Frame:
    """Frame ``i`` with deterministic content; cameras only every ``cameras_every`` frames."""
    human = (i // 10) % 2 == 1
    cams = {}
    times = {}
    if i % cameras_every == 0:
        for c, name in enumerate(CAMERA_NAMES):
            cams[name] = _image(i, c)
            times[name] = 1000.0 + i / 60 - 0.003 * c
    return Frame(
        frame_index=i,
        t_wall=1000.0 + i / 60 + 0.0001 * (i % 3),
        t_sim=i / 60,
        state=np.arange(STATE_DIM, dtype=np.float32) + i,
        action=np.full(ACTION_DIM, -i, dtype=np.float32),
        actor=Actor.HUMAN if human else Actor.POLICY,
        segment=SegmentKind.RECOVERY if human else SegmentKind.POLICY,
        proposed_segment=SegmentKind.CORRECTION if human and i % 2 else None,
        subtask=i // 25,
        progress=i // 30,
        phase="human" if human else "policy",
        clutch=human,
        late_ms=0.5 * (i % 4),
        safety=("workspace",) if i % 7 == 0 else (),
        privileged=np.linspace(0, 1, 9, dtype=np.float32) * i if privileged and i % 5 else None,
        cameras=cams,
        camera_times=times,
    )


def _write(store: FrameStore, episode_id: int, n: int, **kw) -> None:
    with store.open_writer(episode_id) as writer:
        for i in range(n):
            writer.append(make_frame(i, **kw))


def test_round_trip_keeps_every_field(tmp_path):
    store = FrameStore(tmp_path, chunk_size=16)
    _write(store, 7, 50)
    assert store.committed_frames(7) == 50
    reader = store.reader(7)
    assert len(reader) == 50
    for i in (0, 1, 15, 16, 17, 31, 32, 49):
        want, got = make_frame(i), reader.frame(i)
        assert got.frame_index == i
        assert got.t_wall == want.t_wall and got.t_sim == want.t_sim
        np.testing.assert_array_equal(got.state, want.state)
        assert got.state.dtype == np.float32
        np.testing.assert_array_equal(got.action, want.action)
        assert got.actor == want.actor and got.segment == want.segment
        assert got.proposed_segment == want.proposed_segment
        assert (got.subtask, got.progress, got.phase, got.clutch) == (
            want.subtask, want.progress, want.phase, want.clutch
        )
        assert got.late_ms == want.late_ms and got.safety == want.safety
        if want.privileged is None:
            assert got.privileged is None
        else:
            np.testing.assert_array_equal(got.privileged, want.privileged)
        assert set(got.cameras) == set(want.cameras)
        assert got.camera_times == want.camera_times
        for name, image in want.cameras.items():
            assert got.cameras[name].shape == (H, W, 3) and got.cameras[name].dtype == np.uint8
            # JPEG is lossy; the colours (RGB order included) survive within a few levels.
            assert np.abs(got.cameras[name].astype(int) - image).mean() < 3


def test_columns_cover_all_frames_across_chunks(tmp_path):
    store = FrameStore(tmp_path, chunk_size=7)
    _write(store, 1, 30)
    reader = store.reader(1)
    np.testing.assert_array_equal(reader.column("frame_index"), np.arange(30))
    state = reader.column("state")
    assert state.shape == (30, STATE_DIM) and state.dtype == np.float32
    np.testing.assert_array_equal(state[:, 0], np.arange(30, dtype=np.float32))
    assert reader.column("action").shape == (30, ACTION_DIM)
    actor = reader.column("actor")
    assert list(actor[:12]) == ["policy"] * 10 + ["human"] * 2
    assert (reader.column("segment") == "recovery").sum() == 10
    assert list(reader.column("proposed_segment")[10:14]) == ["", "correction", "", "correction"]
    assert reader.column("clutch").dtype == bool and reader.column("clutch").sum() == 10
    np.testing.assert_array_equal(reader.column("subtask"), np.arange(30) // 25)
    priv = reader.column("privileged")
    assert priv.shape == (30, 9) and np.isnan(priv[0]).all() and not np.isnan(priv[1]).any()
    assert reader.column("safety")[7] == ("workspace",) and reader.column("safety")[8] == ()
    times = reader.camera_times("overhead")
    assert np.isnan(times[1]) and times[4] == pytest.approx(1000.0 + 4 / 60)
    with pytest.raises(UnknownColumn):
        reader.column("nope")


def test_random_access_in_any_order_matches_sequential(tmp_path):
    store = FrameStore(tmp_path, chunk_size=5)
    _write(store, 3, 41, cameras_every=1)
    reader = store.reader(3)
    order = np.random.default_rng(0).permutation(41)
    for i in order:
        frame = reader.frame(int(i))
        assert frame.frame_index == i and frame.state[0] == i
        jpeg = reader.camera_jpeg("left_wrist", int(i))
        assert jpeg is not None and jpeg[:2] == b"\xff\xd8"
        img = reader.camera("left_wrist", int(i))
        assert abs(float(img[..., 1].mean()) - 90) < 3  # camera 1 was drawn with green 90
        assert abs(float(img[..., 0].mean()) - (40 + 3 * (i % 50))) < 3
    assert reader.camera("overhead", 0) is not None


def test_missing_camera_frames_read_as_none(tmp_path):
    store = FrameStore(tmp_path, chunk_size=8)
    _write(store, 2, 9, cameras_every=4)
    reader = store.reader(2)
    assert reader.camera("overhead", 1) is None and reader.camera_jpeg("right_wrist", 3) is None
    assert reader.frame(2).cameras == {} and reader.frame(2).camera_times == {}
    assert set(reader.frame(8).cameras) == set(CAMERA_NAMES)
    assert reader.cameras == {name: (H, W) for name in CAMERA_NAMES}


@pytest.mark.parametrize("n", [1, 11, 12, 13, 24])
def test_chunk_boundaries(tmp_path, n):
    store = FrameStore(tmp_path, chunk_size=12)
    _write(store, 5, n)
    reader = store.reader(5)
    assert len(reader) == n
    np.testing.assert_array_equal(reader.column("frame_index"), np.arange(n))
    assert reader.frame(n - 1).frame_index == n - 1
    with pytest.raises(FrameIndexOutOfRange):
        reader.frame(n)
    with pytest.raises(FrameIndexOutOfRange):
        reader.frame(-1)
    assert [c["count"] for c in store.manifest(5)["chunks"]] == [12] * (n // 12) + ([n % 12] if n % 12 else [])


def test_commits_happen_per_chunk_and_on_flush(tmp_path):
    store = FrameStore(tmp_path, chunk_size=10)
    seen: list[int] = []
    writer = store.open_writer(9, on_commit=seen.append)
    for i in range(25):
        writer.append(make_frame(i))
    assert writer.flush() == 25
    assert store.committed_frames(9) == 25
    for i in range(25, 28):
        writer.append(make_frame(i))
    assert writer.close() == 28
    assert seen == [10, 20, 25, 28]
    assert len(store.reader(9)) == 28


def _bad_frames():
    good = make_frame(0)

    def variant(**changes):
        fields = {k: getattr(good, k) for k in good.__dataclass_fields__}
        fields.update(changes)
        return Frame(**fields)

    nan_state = good.state.copy()
    nan_state[3] = np.nan
    return {
        "float64 state": variant(state=good.state.astype(np.float64)),
        "NaN state": variant(state=nan_state),
        "action 13-D": variant(action=np.zeros(13, np.float32)),
        "inf action": variant(action=np.full(ACTION_DIM, np.inf, np.float32)),
        "list state": variant(state=[0.0] * STATE_DIM),
        "2-D state": variant(state=np.zeros((2, 20), np.float32)),
        "NaN t_wall": variant(t_wall=float("nan")),
        "NaN privileged": variant(privileged=np.full(9, np.nan, np.float32)),
        "bad actor": variant(actor="robot"),
        "bad segment": variant(segment="recoverish"),
        "negative subtask": variant(subtask=-1),
        "safety as one string": variant(safety="workspace"),
        "safety as a bitmask": variant(safety=3),
        "float camera": variant(cameras={"overhead": np.zeros((H, W, 3), np.float32)}),
        "grey camera": variant(cameras={"overhead": np.zeros((H, W), np.uint8)}),
        "unknown camera": variant(cameras={"top": np.zeros((H, W, 3), np.uint8)}),
        "time without image": variant(cameras={}, camera_times={"overhead": 1.0}),
        "index 1 first": variant(frame_index=1),
        "float index": variant(frame_index=0.0),
    }


@pytest.mark.parametrize("case", list(_bad_frames()))
def test_bad_input_is_refused_and_nothing_written(tmp_path, case):
    store = FrameStore(tmp_path, chunk_size=2)
    bad = _bad_frames()[case]
    with store.open_writer(4) as writer:
        with pytest.raises(InvalidInput) as info:
            writer.append(bad)
        assert isinstance(info.value, (InvalidFrame, UnknownCamera))
        assert writer.appended_frames == 0
    assert store.committed_frames(4) == 0
    with pytest.raises(NotFound):
        store.reader(4)


def test_shape_changes_and_gaps_are_refused_midway(tmp_path):
    store = FrameStore(tmp_path, chunk_size=4)
    with store.open_writer(6) as writer:
        for i in range(5):
            writer.append(make_frame(i, cameras_every=1))
        with pytest.raises(InvalidFrame, match="contiguous"):
            writer.append(make_frame(6))
        wrong = make_frame(5, cameras_every=1)
        wrong.cameras["overhead"] = np.zeros((H + 1, W, 3), np.uint8)
        with pytest.raises(InvalidFrame, match="overhead"):
            writer.append(wrong)
        shorter = make_frame(5)
        shorter.state = shorter.state[:-1]
        with pytest.raises(InvalidFrame, match="state"):
            writer.append(shorter)
        writer.append(make_frame(5))
    reader = store.reader(6)
    np.testing.assert_array_equal(reader.column("frame_index"), np.arange(6))


def test_one_writer_per_episode_and_no_rewrites(tmp_path):
    store = FrameStore(tmp_path, chunk_size=4)
    writer = store.open_writer(8)
    with pytest.raises(WriterAlive):
        store.open_writer(8)
    with pytest.raises(WriterAlive):
        store.recover(8)
    writer.append(make_frame(0))
    writer.close()
    with pytest.raises(Conflict, match="already has 1 committed"):
        store.open_writer(8)
    with pytest.raises(Conflict):
        writer.append(make_frame(1))
    assert store.recover(8) == 1


def test_unknown_episode(tmp_path):
    store = FrameStore(tmp_path)
    assert store.committed_frames(123) == 0
    assert store.recover(123) == 0
    with pytest.raises(NotFound):
        store.reader(123)
    reader_store = FrameStore(tmp_path, chunk_size=3)
    _write(reader_store, 1, 3)
    with pytest.raises(UnknownCamera):
        reader_store.reader(1).camera("top", 0)


def test_recover_drops_leftovers_but_keeps_committed_frames(tmp_path):
    store = FrameStore(tmp_path, chunk_size=4)
    _write(store, 11, 10)
    directory = store.episode_dir(11)
    # What a crash can leave: a half-written temp chunk, a renamed chunk and its journal line whose
    # manifest never landed, then a torn journal line (the writer runs one commit at a time, so a
    # real crash leaves one of the two; readers skip both alike).
    (directory / ".tmp-chunk_00000010.arrow").write_bytes(b"partial")
    (directory / "chunk_00000010.arrow").write_bytes((directory / "chunk_00000000.arrow").read_bytes())
    with open(directory / "chunks.jsonl", "ab") as journal:
        journal.write(b'{"file":"chunk_00000010.arrow","first":10,"count":4,"bytes":1}\n{"file":"chu')
    (directory / ".tmp-manifest.json").write_text("{")
    assert len(store.reader(11)) == 10  # as a reader sees a live episode between a chunk and its commit
    assert store.recover(11) == 10
    names = sorted(p.name for p in directory.iterdir())
    assert names == [".lock", "chunk_00000000.arrow", "chunk_00000004.arrow", "chunk_00000008.arrow", "chunks.jsonl",
                     "manifest.json"]
    reader = store.reader(11)
    assert len(reader) == 10
    np.testing.assert_array_equal(reader.column("frame_index"), np.arange(10))


def test_a_commit_writes_as_much_at_the_200th_chunk_as_at_the_10th(tmp_path):
    """The commit record does not grow with the episode: the manifest holds no chunk list, and
    each chunk adds one line to the journal; the bytes each commit writes besides its chunk stay
    flat (the manifest that listed every chunk grew by some 100 bytes a chunk)."""
    store = FrameStore(tmp_path, chunk_size=1)
    written: list[int] = []  # bytes the commit wrote besides its chunk
    manifest_sizes: list[int] = []  # manifest.json on disk after the commit
    manifest = store.episode_dir(15) / "manifest.json"

    def committed(_count: int) -> None:
        written.append(writer.last_commit_bytes)
        manifest_sizes.append(manifest.stat().st_size)

    writer = store.open_writer(15, on_commit=committed)
    with writer:
        for i in range(200):
            writer.append(make_frame(i, cameras_every=1000, privileged=False))
    assert len(written) == 200
    assert max(written[10:]) - written[9] <= 4  # a digit more in the frame count and the chunk's place
    assert max(manifest_sizes[10:]) - manifest_sizes[9] <= 2
    assert len(store.manifest(15)["chunks"]) == 200 and len(store.reader(15)) == 200


def _as_format_1(store: FrameStore, episode_id: int) -> None:
    """Rewrite an episode as the store wrote it before the chunk journal: format 1, its chunk list
    in the manifest (``indent=1``), no ``chunks.jsonl``."""
    directory = store.episode_dir(episode_id)
    manifest = {**store.manifest(episode_id), "format_version": 1}
    (directory / "manifest.json").write_text(json.dumps(manifest, indent=1))
    (directory / "chunks.jsonl").unlink()


def test_episodes_written_before_the_chunk_journal_still_read(tmp_path):
    store = FrameStore(tmp_path, chunk_size=4)
    _write(store, 16, 10)
    _as_format_1(store, 16)
    assert store.committed_frames(16) == 10
    assert store.recover(16) == 10
    assert sorted(p.name for p in store.episode_dir(16).iterdir()) == [
        ".lock", "chunk_00000000.arrow", "chunk_00000004.arrow", "chunk_00000008.arrow", "manifest.json"]
    reader = store.reader(16)
    assert len(reader) == 10 and reader.form == "jpeg"
    np.testing.assert_array_equal(reader.column("frame_index"), np.arange(10))
    assert reader.frame(9).state[0] == make_frame(9).state[0]


def test_a_chunk_journal_short_of_the_committed_frames_is_an_error_naming_the_episode(tmp_path):
    from storage.framestore import CorruptEpisode

    store = FrameStore(tmp_path, chunk_size=4)
    _write(store, 17, 10)
    journal = store.episode_dir(17) / "chunks.jsonl"
    journal.write_bytes(b"".join(journal.read_bytes().splitlines(keepends=True)[:2]))
    with pytest.raises(CorruptEpisode, match="episode 17: its chunk journal covers 8 of its 10 committed frames"):
        store.reader(17)


def test_readers_share_across_threads(tmp_path):
    store = FrameStore(tmp_path, chunk_size=6)
    _write(store, 12, 60, cameras_every=1)
    reader = store.reader(12)
    errors: list[Exception] = []

    def work(seed: int) -> None:
        rng = np.random.default_rng(seed)
        try:
            for i in rng.integers(0, 60, 40):
                assert reader.frame(int(i)).state[0] == i
        except Exception as exc:  # noqa: BLE001
            errors.append(exc)

    threads = [threading.Thread(target=work, args=(s,)) for s in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert errors == []


def test_export_zip_has_parquet_cameras_and_manifest(tmp_path):
    store = FrameStore(tmp_path, chunk_size=5)
    _write(store, 13, 12, cameras_every=4)
    buf = io.BytesIO()
    store.write_export(13, buf)
    with zipfile.ZipFile(io.BytesIO(buf.getvalue())) as zf:
        names = set(zf.namelist())
        assert {"manifest.json", "frames.parquet"} <= names
        cams = sorted(n for n in names if n.startswith("cameras/"))
        assert cams == sorted(f"cameras/{c}/{i}.jpg" for c in CAMERA_NAMES for i in (0, 4, 8))
        manifest = json.loads(zf.read("manifest.json"))
        assert manifest["num_frames"] == 12 and manifest["state_dim"] == STATE_DIM
        table = pq.read_table(io.BytesIO(zf.read("frames.parquet")))
        assert table.num_rows == 12
        assert table.column("frame_index").to_pylist() == list(range(12))
        assert table.column("segment").to_pylist()[10] == "recovery"
        assert zf.read("cameras/overhead/4.jpg") == store.reader(13).camera_jpeg("overhead", 4)
    with pytest.raises(NotFound):
        store.write_export(99, io.BytesIO())


def test_disk_failure_surfaces_on_the_callers_thread(tmp_path):
    import shutil

    from storage.framestore import WriterFailed

    store = FrameStore(tmp_path, chunk_size=3)
    writer = store.open_writer(14)
    for i in range(3):
        writer.append(make_frame(i))
    assert writer.flush() == 3
    shutil.rmtree(store.episode_dir(14))  # the disk goes away under the writer
    writer.append(make_frame(3))
    with pytest.raises(WriterFailed, match="after 3 committed frames"):
        writer.flush()
    with pytest.raises(WriterFailed):
        writer.append(make_frame(4))
    with pytest.raises(WriterFailed):
        writer.close()


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    chunk_size=st.integers(1, 9),
    plan=st.lists(
        st.tuples(st.sets(st.sampled_from(CAMERA_NAMES)), st.booleans(), st.booleans()), min_size=1, max_size=30
    ),
)
def test_any_mix_of_cameras_flushes_and_chunk_sizes_reads_back(tmp_path_factory, chunk_size, plan):
    """Property: whatever cameras each frame carries and wherever flushes fall, every frame reads back."""
    store = FrameStore(tmp_path_factory.mktemp("prop"), chunk_size=chunk_size)
    written = []
    with store.open_writer(1) as writer:
        for i, (cams, with_privileged, flush_after) in enumerate(plan):
            frame = make_frame(i, cameras_every=1, privileged=False)
            frame.cameras = {name: frame.cameras[name] for name in cams}
            frame.camera_times = {name: frame.camera_times[name] for name in cams}
            frame.privileged = np.full(3, i, np.float32) if with_privileged else None
            writer.append(frame)
            written.append(frame)
            if flush_after:
                assert writer.flush() == i + 1
    reader = store.reader(1)
    assert len(reader) == len(plan)
    for want in written:
        got = reader.frame(want.frame_index)
        assert set(got.cameras) == set(want.cameras) and got.camera_times == want.camera_times
        if want.privileged is None:
            assert got.privileged is None
        else:
            np.testing.assert_array_equal(got.privileged, want.privileged)
        np.testing.assert_array_equal(got.state, want.state)
