"""``rac store status`` and ``rac store compact``; ``rac db recover`` reporting a half-written video."""

from __future__ import annotations

import json

from storage.framestore import FrameStore
from tests.storage.test_framestore import make_frame

FRAMES = 40  # frames per episode, images on every other one


def _store(tmp_path) -> FrameStore:
    store = FrameStore(tmp_path / "data" / "frames", chunk_size=16)  # where `rac` (rac_cli) looks
    for episode_id in (1, 2):
        with store.open_writer(episode_id) as writer:
            for i in range(FRAMES):
                writer.append(make_frame(i, cameras_every=2))
    return store


def test_status_then_compact_then_status(tmp_path, rac_cli):
    store = _store(tmp_path)
    before = rac_cli(["store", "status", "--json"])
    assert before.exit_code == 0, before.output
    body = json.loads(before.stdout)
    assert {k: body[k] for k in ("episodes_jpeg", "episodes_video", "images", "bytes_video")} == {
        "episodes_jpeg": 2, "episodes_video": 0, "images": 2 * 3 * FRAMES // 2, "bytes_video": 0}
    assert body["bytes_jpeg"] > 0
    text = rac_cli(["store", "status"])
    assert text.exit_code == 0 and "pending: 2 episodes in JPEG" in text.stdout

    compacted = rac_cli(["store", "compact"], terminal=True)
    assert compacted.exit_code == 0, compacted.output
    assert "compacted 2 episodes, 120 images" in compacted.stdout
    assert store.reader(1).form == "video" and store.reader(2).form == "video"
    after = json.loads(rac_cli(["store", "status", "--json"]).stdout)
    assert (after["episodes_jpeg"], after["episodes_video"], after["images"]) == (0, 2, 120)
    assert 0 < after["bytes_video"] < body["bytes_jpeg"] == after["bytes_video_before"]
    again = rac_cli(["store", "compact", "--json"])
    assert again.exit_code == 0 and json.loads(again.stdout)["episodes"] == 0


def test_one_line_errors(tmp_path, rac_cli):
    missing = rac_cli(["store", "status", "--frames-dir", tmp_path / "nowhere"])
    assert missing.exit_code == 1 and missing.output.strip().splitlines() == [
        f"error: no frame store at {tmp_path / 'nowhere'}"]
    _store(tmp_path)
    unknown = rac_cli(["store", "compact", "--episode", 77])
    assert unknown.exit_code == 1 and len(unknown.output.strip().splitlines()) == 1
    assert "episode 77 has no committed frames" in unknown.output


def test_db_recover_reports_a_half_written_video(tmp_path, rac_cli):
    store = _store(tmp_path)
    (store.episode_dir(2) / ".tmp-camera_overhead.mp4").write_bytes(b"\x00" * 64)  # a kill in mid-encode
    result = rac_cli(["db", "recover"])
    assert result.exit_code == 0, result.output
    assert "episode 2: removed a half-written video, compacted again later (.tmp-camera_overhead.mp4)" in result.stdout
    assert not (store.episode_dir(2) / ".tmp-camera_overhead.mp4").exists()
