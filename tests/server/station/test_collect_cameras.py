"""Headless `rac collect` records the three cameras unless told `--cameras none`, and says which."""

from __future__ import annotations

import json

import numpy as np
import pytest

from rac_core.vocabulary import Protocol
from storage.db import Database
from storage.framestore import FrameStore
from storage.repositories import budget, experiments, tasks

pytestmark = pytest.mark.slow


def _round_zero(sqlite_url) -> int:
    db = Database(sqlite_url)
    try:
        with db.session() as s:
            task = tasks.create_task(s, name="assembly", subtasks=["a", "b", "c"])
            exp = experiments.create_experiment(s, name="cams", task_id=task.id, protocol=Protocol.RAC,
                                                round_budget=100_000, num_rounds=1)
            budget.open_round(s, exp.id)
            return exp.id
    finally:
        db.dispose()


def test_collect_records_every_camera_by_default(rac_cli, sqlite_url, tmp_path, monkeypatch):
    monkeypatch.setenv("RAC_CAMERA_WIDTH", "48")
    monkeypatch.setenv("RAC_CAMERA_HEIGHT", "32")
    exp_id = _round_zero(sqlite_url)
    shown = rac_cli(["collect", "--experiment", exp_id, "--round", 0, "--episodes", 1, "--max-seconds", 2])
    assert shown.exit_code == 0, shown.output
    assert "cameras: recorded overhead " in shown.output and "frames (32x48)" in shown.output, shown.output
    reader = FrameStore(tmp_path / "data" / "frames").reader(1)
    assert set(reader.cameras) == {"overhead", "left_wrist", "right_wrist"}
    recorded = np.isfinite(reader.camera_times("left_wrist")).sum()
    assert recorded > 0 and reader.camera("left_wrist", int(np.argmax(np.isfinite(reader.camera_times("left_wrist"))))).shape == (32, 48, 3)
    assert f"left_wrist {recorded}" in shown.output


def test_cameras_none_records_no_images_and_says_so(rac_cli, sqlite_url, tmp_path):
    exp_id = _round_zero(sqlite_url)
    shown = rac_cli(["collect", "--experiment", exp_id, "--round", 0, "--episodes", 1, "--max-seconds", 1,
                     "--cameras", "none"])
    assert shown.exit_code == 0, shown.output
    assert "cameras: none recorded (--cameras none)" in shown.output
    assert FrameStore(tmp_path / "data" / "frames").reader(1).cameras == {}
    doc = json.loads(rac_cli(["collect", "--experiment", exp_id, "--round", 0, "--episodes", 1, "--max-seconds", 1,
                              "--cameras", "overhead", "--json"]).stdout)
    assert doc["cameras"] == ["overhead"] and doc["episodes"][0]["camera_frames"]["overhead"] > 0


def test_an_unknown_camera_is_refused_by_name(rac_cli, sqlite_url):
    exp_id = _round_zero(sqlite_url)
    shown = rac_cli(["collect", "--experiment", exp_id, "--round", 0, "--cameras", "overhead,top"])
    assert shown.exit_code == 2 and "--cameras: unknown camera top" in shown.output


def test_headless_cameras_are_recorded_at_their_rate_in_step_with_the_frames(tmp_path, sqlite_url):
    """15 Hz images over 60 Hz frames, each showing its own frame's state: the virtual clock waits
    for the renderer instead of running ahead of it."""
    from server.station.collect import CollectPlan, run_collection

    exp_id = _round_zero(sqlite_url)
    db = Database(sqlite_url)
    store = FrameStore(tmp_path / "frames")
    report = run_collection(db, store, CollectPlan(experiment_id=exp_id, round_index=0, episodes=1, max_episode_s=4,
                                                   cameras=("overhead", "left_wrist"), image_size=(32, 48)))
    db.dispose()
    reader = store.reader(report.episodes[0].episode_id)
    frames, t_sim = len(reader), reader.column("t_sim")
    assert frames >= 200
    for cam in ("overhead", "left_wrist"):
        times = reader.camera_times(cam)
        have = np.flatnonzero(np.isfinite(times))
        assert abs(len(have) - frames * 15 / 60) <= 1, (cam, len(have), frames)
        lag = t_sim[have] - times[have]
        assert np.all(np.abs(lag) <= 1 / 60 + 1e-9), (cam, float(np.abs(lag).max()))
