"""``rac collect``'s demonstrations are the learning loop's: the same expert variation per seed."""

from __future__ import annotations

import numpy as np
import pytest

from rac_core.operators import DEMO_NOISE, OperatorConfig
from server.training.learning_loop import LearningLoop, LoopPlan
from server.station.collect import CollectPlan, run_collection
from storage.db import Database
from storage.framestore import FrameStore
from storage.repositories import budget

pytestmark = pytest.mark.slow


def _demo_states(db, store, plan_operator, tmp_path, name) -> np.ndarray:
    loop = LearningLoop(db, store, tmp_path / "artifacts", LoopPlan(demos=1, training={"policy": "tiny"}),
                        say=lambda _m: None)
    loop.create_experiment(name)
    with db.session() as s:
        budget.open_round(s, loop.experiment_id, budget=10**6)
    report = run_collection(db, store, CollectPlan(experiment_id=loop.experiment_id, round_index=0, episodes=1,
                                                   seed=3, max_episode_s=4.0, operator=plan_operator))
    return store.reader(report.episodes[0].episode_id).column("state")


def test_demos_vary_by_default_as_the_learning_loop_records_them(sqlite_url, tmp_path):
    assert LoopPlan().demo_noise == DEMO_NOISE > 0
    db, store = Database(sqlite_url), FrameStore(tmp_path / "frames")
    try:
        default = _demo_states(db, store, None, tmp_path, "default")
        loop_like = _demo_states(db, store, OperatorConfig(noise=DEMO_NOISE), tmp_path, "loop")
        plain = _demo_states(db, store, OperatorConfig(noise=0.0), tmp_path, "plain")
    finally:
        db.dispose()
    np.testing.assert_array_equal(default, loop_like)  # the CLI's default demo is the loop's
    assert default.shape != plain.shape or not np.array_equal(default, plain)  # and not the noiseless expert's
