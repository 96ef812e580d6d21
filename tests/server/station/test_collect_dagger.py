"""Protocol dagger end to end: the policy drives, the oracle's labels are recorded, charged and trained on."""

from __future__ import annotations

import numpy as np
import pytest

from rac_core.vocabulary import EpisodeMode, EpisodeStatus, LabeledBy, Protocol
from server.station.collect import CollectPlan, run_collection
from storage.db import Database
from storage.framestore import FrameStore
from storage.models import BudgetEntry, Episode, Segment
from storage.repositories import budget, experiments, segments, snapshots, tasks
from storage.training_data import SnapshotWindows

pytestmark = pytest.mark.slow


def _dagger_experiment(db: Database, round_budget: int) -> int:
    """A dagger experiment whose round 0 is closed and round 1 collects."""
    with db.session() as s:
        task = tasks.create_task(s, name="bimanual-assembly-dagger", subtasks=["insert", "seat", "place"])
        exp = experiments.create_experiment(s, name="exp-dagger", task_id=task.id, protocol=Protocol.DAGGER,
                                            round_budget=round_budget, num_rounds=2)
        budget.close_round(s, budget.open_round(s, exp.id).id)
        budget.open_round(s, exp.id)
        return exp.id


def test_a_dagger_round_charges_every_frame_and_trains_on_the_oracles_segments(tmp_path, sqlite_url):
    db = Database(sqlite_url)
    store = FrameStore(tmp_path / "frames")
    exp_id = _dagger_experiment(db, round_budget=2500)
    # the weak scripted policy (a mistake in every sub-task) drives 10 s episodes: 600 policy frames
    # each, after 19 of which (ticks 0, 32, ..., 576) the oracle drives 32 ticks: 600 + 19 x 32 = 1208
    report = run_collection(db, store, CollectPlan(experiment_id=exp_id, round_index=1, episodes=5, failure_rate=1.0,
                                                   seed=300, max_episode_s=10))

    # the round stops once its budget is charged: 3 x 1208 >= 2500
    assert len(report.episodes) == 3 and "round closed" in report.stopped_because
    assert report.round_status == "closed"
    lengths = [r.summary.length for r in report.episodes]
    oracle = [label["frames"] for label in report.labels]
    assert lengths == [1208] * 3 and oracle == [19 * 32] * 3
    assert report.ledger_total == report.charged == sum(lengths) == sum(r.charged for r in report.episodes)
    with db.session() as s:
        assert sum(e.frames for e in s.query(BudgetEntry).all()) == sum(lengths)
        for result, frames in zip(report.episodes, oracle, strict=True):
            ep = s.get(Episode, result.episode_id)
            assert ep.mode == EpisodeMode.INTERVENTION and ep.status == EpisodeStatus.COMPLETE
            assert ep.intervened and ep.length == result.charged and ep.human_frames == frames
            assert ep.initial_config["protocol"] == "dagger"
            rows = s.query(Segment).filter_by(episode_id=ep.id, labeled_by=LabeledBy.OPERATOR).all()
            runs = [(r.kind.value, r.first_frame, r.last_frame) for r in rows]
            # one policy frame, then the oracle's 32, then 32 policy frames and the next 32, ...
            assert runs[:3] == [("policy", 0, 0), ("correction", 1, 32), ("policy", 33, 64)]
            assert [k for k, _, _ in runs].count("correction") == 19
        split = segments.human_frames_by_kind(s, budget.round_by_index(s, exp_id, 1).id)
        assert split["recovery"] == 0 and split["correction"] == sum(oracle)
        assert report.interventions == [[], [], []]  # the oracle never took over

    # every frame ran in the policy's phase; the oracle's frames are human corrections
    for result in report.episodes:
        reader = store.reader(result.episode_id)
        assert set(reader.column("phase")) == {"policy"} and not reader.column("clutch").any()
        actors = reader.column("actor")
        assert (actors == "human").sum() == 19 * 32 and (actors == "policy").sum() == 600
        assert set(reader.column("segment")[actors == "human"]) == {"correction"}
    # where the policy erred its actions are not the expert's from the same state
    assert sum(label["differing"] for label in report.labels) >= 20

    # the dataset: the oracle's frames, one range per segment, so no chunk runs into the policy's ticks
    with db.session() as s:
        snap = snapshots.create_snapshot(s, budget.round_by_index(s, exp_id, 1).id)
        ranges = {e["episode_id"]: e["ranges"] for e in snap.episodes}
        assert snap.num_frames == sum(oracle)
        first = report.episodes[0].episode_id
        assert ranges[first][:2] == [[1, 32], [65, 96]] and len(ranges[first]) == 19
        entries = snap.episodes
    windows = SnapshotWindows(store, entries, horizon=16, with_privileged=False)
    assert len(windows) == sum(oracle)
    stored = store.reader(first).column("action")
    whole = windows[0]  # the first segment's first frame: the expert's next 16 actions
    assert np.array_equal(whole["actions"], stored[1:17]) and whole["action_mask"].all()
    last = windows[31]  # its last frame: one action of the expert's, the rest masked
    assert np.array_equal(last["actions"][0], stored[32]) and last["action_mask"].sum() == 1
    db.dispose()
