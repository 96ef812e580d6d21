"""Cumulative human frames: the dashboard's curve, the learning loop and the study report agree.

A tiny study (round 0, then one ``rac`` arm sharing it) runs in this process through the study's
own step runner, so the database is built by the learning loop, the collection and the budget
repositories. Then a supervisor excludes episodes. The number each reader shows must be the one
``storage.repositories.episodes.cumulative_human_frames`` gives: frames the operator spent,
excluded episodes and the shared round 0 included.
"""

from __future__ import annotations

import json

import pytest

from server.training.curves import learning_curve
from server.training.learning_loop import LearningLoop
from server.study import StudyConfig, StudyPaths
from server.study.report import build_rows
from server.study.runner import ARMS_DIR, ROUND0, STATE_FILE, StepRunner
from storage.repositories import budget, episodes

pytestmark = pytest.mark.slow

CONFIG = StudyConfig.from_mapping({
    "name": "frames", "arms": ["rac"], "demos": 2, "rounds": 1, "round_budget": 400, "max_round_episodes": 2,
    "trials": 1, "eval_episode_s": 2.0, "collect_episode_s": 20.0, "workers": 1,
    "training": {"policy": "sim-cpu", "policy_overrides": {"hidden": 32, "depth": 1}, "steps": 5,
                 "batch_size": 16, "lr": 1e-3, "log_every": 5, "checkpoint_every": 1000, "device": "cpu"}})


def _readers(runner: StepRunner, steps: list[dict], loop: LearningLoop, experiment_of: dict[str, int]):
    """(curve, study, loop) human frames per (arm, round) that each reader shows."""
    rows = build_rows(runner.db, CONFIG, steps)
    study = {(r["arm"], r["round"]): r["human_frames"] for r in rows}
    curve = {}
    with runner.db.session() as s:
        for arm, exp_id in experiment_of.items():
            for p in learning_curve(s, exp_id):
                curve[(arm, p.round_index)] = p.human_frames
    mine = {}
    for arm, exp_id in experiment_of.items():
        loop.experiment_id = exp_id
        with runner.db.session() as s:
            rounds = sorted(episodes.cumulative_human_frames(s, exp_id))
        for index in rounds:
            mine[(arm, index)] = loop.human_frames(index)[0]
    return curve, study, mine


def test_the_curve_the_loop_and_the_study_report_count_the_same_human_frames(sqlite_url, tmp_path):
    paths = StudyPaths(sqlite_url, tmp_path / "frames", tmp_path / "artifacts")
    out = tmp_path / "out"
    (out / ARMS_DIR).mkdir(parents=True)
    (out / STATE_FILE).write_text(json.dumps({"config": CONFIG.as_dict(), "round0": None}))
    runner = StepRunner(paths, CONFIG, out, lambda _event: None)
    try:
        round0 = runner.round0()
        runner.arm("rac", round0)
        arm = json.loads((out / ARMS_DIR / "rac.json").read_text())
        steps = [round0["row"], *arm["rows"]]
        experiment_of = {ROUND0: round0["experiment_id"], "rac": arm["experiment_id"]}
        loop = LearningLoop(runner.db, runner.store, paths.artifacts_dir, CONFIG.plan("rac"))

        with runner.db.session() as s:
            demos = episodes.list_episodes(s, experiment_id=round0["experiment_id"]).items
            d0 = sum(e.human_frames for e in demos)
            own = episodes.list_episodes(s, experiment_id=arm["experiment_id"]).items
        assert len(demos) == 2 and d0 > 0
        assert [r["round"] for r in arm["rows"]] == [0, 1] and any(e.human_frames > 0 for e in own)
        # the arm's round 1 stands on the shared demos: its count starts from D_0's human frames
        assert arm["rows"][1]["human_frames"] == d0 + sum(e.human_frames for e in own)

        curve, study, mine = _readers(runner, steps, loop, experiment_of)
        assert curve[(ROUND0, 0)] == study[(ROUND0, 0)] == mine[(ROUND0, 0)] == d0
        assert curve[("rac", 1)] == study[("rac", 1)] == mine[("rac", 1)]
        assert study[("rac", 0)] == mine[("rac", 0)] == d0

        # a supervisor leaves a demo (and the arm's episodes) out of training: the frames were spent all the same
        with runner.db.session() as s:
            episodes.exclude_episode(s, demos[0].id, reason="gripper slipped")
            for e in own:
                episodes.exclude_episode(s, e.id, reason="camera froze")
        after = _readers(runner, steps, loop, experiment_of)
        assert after == (curve, study, mine)
        with runner.db.session() as s:
            assert budget.round_by_index(s, arm["experiment_id"], 1).charged > 0  # the round did spend budget
    finally:
        runner.db.dispose()
