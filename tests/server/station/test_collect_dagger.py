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


def test_a_dagger_round_charges_every_labelled_frame_and_trains_on_the_labels(tmp_path, sqlite_url):
    db = Database(sqlite_url)
    store = FrameStore(tmp_path / "frames")
    exp_id = _dagger_experiment(db, round_budget=1500)
    # the weak scripted policy (a mistake in every sub-task) drives 10 s episodes: 600 frames each
    report = run_collection(db, store, CollectPlan(experiment_id=exp_id, round_index=1, episodes=5, failure_rate=1.0,
                                                   seed=300, max_episode_s=10))

    # the round stops once its budget is charged: 3 x 600 >= 1500
    assert len(report.episodes) == 3 and "round closed" in report.stopped_because
    assert report.round_status == "closed"
    lengths = [r.summary.length for r in report.episodes]
    assert report.ledger_total == report.charged == sum(lengths) == sum(r.charged for r in report.episodes)
    with db.session() as s:
        assert sum(e.frames for e in s.query(BudgetEntry).all()) == sum(lengths)
        for result in report.episodes:
            ep = s.get(Episode, result.episode_id)
            assert ep.mode == EpisodeMode.INTERVENTION and ep.status == EpisodeStatus.COMPLETE
            assert ep.intervened and ep.human_frames == ep.length == result.charged
            assert ep.initial_config["protocol"] == "dagger"
            rows = s.query(Segment).filter_by(episode_id=ep.id, labeled_by=LabeledBy.OPERATOR).all()
            assert [(r.kind.value, r.first_frame, r.last_frame) for r in rows] == [("correction", 0, ep.length - 1)]
        split = segments.human_frames_by_kind(s, budget.round_by_index(s, exp_id, 1).id)
        assert split["recovery"] == 0 and split["correction"] == sum(lengths)
        assert report.interventions == [[], [], []]  # the oracle never took over

    # every frame: the policy drove (phase), the stored action is the oracle's (actor human)
    for result in report.episodes:
        reader = store.reader(result.episode_id)
        assert set(reader.column("phase")) == {"policy"} and not reader.column("clutch").any()
        assert set(reader.column("actor")) == {"human"} and set(reader.column("segment")) == {"correction"}
    # where the policy erred the label is not what it executed
    assert [label["frames"] for label in report.labels] == lengths
    assert sum(label["differing"] for label in report.labels) >= 20

    # the dataset: every labelled frame of round 1 enters, its training target the stored label
    with db.session() as s:
        snap = snapshots.create_snapshot(s, budget.round_by_index(s, exp_id, 1).id)
        ranges = {e["episode_id"]: e["ranges"] for e in snap.episodes}
        assert snap.num_frames == sum(lengths)
        assert ranges == {r.episode_id: [[0, r.summary.length - 1]] for r in report.episodes}
        entries = snap.episodes
    windows = SnapshotWindows(store, entries, horizon=4, with_privileged=False)
    assert len(windows) == sum(lengths)
    first = report.episodes[0].episode_id
    stored = store.reader(first).column("action")
    for i in (0, 123, lengths[0] - 1):
        sample = windows[i]
        assert np.array_equal(sample["actions"][0], stored[i])
    db.dispose()
