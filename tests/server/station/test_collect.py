"""End to end: headless scripted collection into SQL and the frame store, per protocol."""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys

import numpy as np
import pytest

from rac_core.labeller import DemoTrajectory, SegmentLabeller, feature_indices
from rac_core.sim.env import PRIVILEGED_NAMES, STATE_NAMES
from rac_core.vocabulary import EpisodeStatus, LabeledBy, Protocol
from server.station.collect import CollectPlan, run_collection
from server.station.recorder import EpisodeRecorder
from storage.db import Database
from storage.framestore import FrameStore
from storage.models import BudgetEntry, Episode, Segment
from storage.repositories import budget, experiments, tasks

pytestmark = pytest.mark.slow


def _experiment(db: Database, protocol: Protocol, round_budget: int) -> int:
    with db.session() as s:
        task = tasks.create_task(s, name=f"bimanual-assembly-{protocol.value}", subtasks=["insert", "seat", "place"])
        exp = experiments.create_experiment(
            s, name=f"exp-{protocol.value}", task_id=task.id, protocol=protocol, round_budget=round_budget, num_rounds=2
        )
        rnd = budget.open_round(s, exp.id)
        budget.close_round(s, rnd.id)
        budget.open_round(s, exp.id)
        return exp.id


def _segments(db, episode_id, by=LabeledBy.OPERATOR):
    with db.session() as s:
        rows = s.query(Segment).filter_by(episode_id=episode_id, labeled_by=by).order_by(Segment.first_frame).all()
        return [(r.kind.value, r.first_frame, r.last_frame) for r in rows]


def test_rac_collection_records_recovery_then_correction_and_charges_exactly(tmp_path, sqlite_url):
    db = Database(sqlite_url)
    store = FrameStore(tmp_path / "frames")
    exp_id = _experiment(db, Protocol.RAC, round_budget=100_000)
    # seeds 105..109: every episode intervened, for each of the three reasons (an object falling, no
    # milestone for 6 s, the socket tipping), two of them ending in success and three in failure
    report = run_collection(db, store, CollectPlan(experiment_id=exp_id, round_index=1, episodes=5, failure_rate=0.7,
                                                   seed=105, max_episode_s=40))
    assert len(report.episodes) == 5
    charged = 0
    intervened = 0
    for result in report.episodes:
        ep_id = result.episode_id
        with db.session() as s:
            ep = s.get(Episode, ep_id)
            assert ep.status == EpisodeStatus.COMPLETE
            length, is_intervened = ep.length, ep.intervened
        reader = store.reader(ep_id)
        assert len(reader) == length == result.summary.length
        segs = _segments(db, ep_id)
        kinds = [k for k, _, _ in segs]
        if is_intervened:
            intervened += 1
            # rule 1: the human part is one recovery followed by one correction
            assert kinds[-2:] == ["recovery", "correction"], segs
            assert kinds.count("recovery") == 1 and kinds.count("correction") == 1
            # rule 2: the episode ends where the intervention ends
            assert segs[-1][2] == length - 1
            assert reader.column("actor")[-1] == "human"
            assert result.charged == length
            charged += length
        else:
            assert kinds == ["policy"]
            assert result.charged == 0
    assert intervened >= 3, "the weak policy should need interventions"
    assert report.ledger_total == report.charged == charged
    with db.session() as s:
        assert sum(e.frames for e in s.query(BudgetEntry).all()) == charged


def test_hg_dagger_episodes_continue_after_hand_back(tmp_path, sqlite_url):
    db = Database(sqlite_url)
    store = FrameStore(tmp_path / "frames")
    exp_id = _experiment(db, Protocol.HG_DAGGER, round_budget=100_000)
    # 20 s: each of the three episodes has handed back by then (its first correction ends by 16 s)
    report = run_collection(db, store, CollectPlan(experiment_id=exp_id, round_index=1, episodes=3, failure_rate=1.0,
                                                   seed=200, max_episode_s=20))
    continued = 0
    for result in report.episodes:
        kinds = [k for k, _, _ in _segments(db, result.episode_id)]
        assert "recovery" not in kinds
        if "correction" in kinds and kinds.index("correction") < len(kinds) - 1:
            assert kinds[kinds.index("correction") + 1] == "policy"
            continued += 1
    assert continued >= 1


def test_round_closes_when_budget_is_spent_and_collection_stops(tmp_path, sqlite_url):
    db = Database(sqlite_url)
    store = FrameStore(tmp_path / "frames")
    with db.session() as s:
        task = tasks.create_task(s, name="t", subtasks=["insert", "seat", "place"])
        exp = experiments.create_experiment(s, name="demos", task_id=task.id, protocol=Protocol.RAC,
                                            round_budget=2000, num_rounds=1)
        budget.open_round(s, exp.id)
        exp_id = exp.id
    report = run_collection(db, store, CollectPlan(experiment_id=exp_id, round_index=0, episodes=5, seed=1))
    assert report.round_status == "closed"
    assert "round closed" in report.stopped_because
    assert report.charged >= 2000 and report.charged == report.ledger_total
    assert all(r.summary.human_frames == r.summary.length for r in report.episodes)


def test_labeller_agrees_with_the_scripted_operators_split(tmp_path, sqlite_url):
    db = Database(sqlite_url)
    store = FrameStore(tmp_path / "frames")
    with db.session() as s:
        task = tasks.create_task(s, name="t", subtasks=["insert", "seat", "place"])
        exp = experiments.create_experiment(s, name="lab", task_id=task.id, protocol=Protocol.RAC,
                                            round_budget=100_000, num_rounds=1)
        budget.open_round(s, exp.id)
        exp_id = exp.id
    demos = run_collection(db, store, CollectPlan(experiment_id=exp_id, round_index=0, episodes=4, seed=10))
    index = feature_indices(STATE_NAMES + PRIVILEGED_NAMES)

    def features(states, privileged):
        return np.concatenate([states, privileged], axis=1)[:, index]

    trajectories = []
    for r in demos.episodes:
        reader = store.reader(r.episode_id)
        feats = features(reader.column("state"), reader.column("privileged"))
        progress = reader.column("progress").astype(float) + np.linspace(0, 0.99, len(reader))
        trajectories.append(DemoTrajectory(feats, np.maximum.accumulate(progress)))
    labeller = SegmentLabeller(trajectories)
    with db.session() as s:
        budget.close_round(s, budget.round_by_index(s, exp_id, 0).id)
        budget.open_round(s, exp_id)
    recorder = EpisodeRecorder(db, store, labeller=labeller, labeller_features=features)
    report = run_collection(db, store, CollectPlan(experiment_id=exp_id, round_index=1, episodes=6, failure_rate=1.0,
                                                   seed=300, max_episode_s=40), recorder=recorder)
    errors = []
    for result, ivs in zip(report.episodes, report.interventions, strict=False):
        if not ivs or ivs[0]["mark"] is None:
            continue
        auto = _segments(db, result.episode_id, LabeledBy.AUTO)
        assert auto, "the labeller proposes a split for every intervention"
        proposed = next((a for k, a, _ in auto if k == "correction"), auto[-1][2] + 1)
        errors.append(abs(proposed - ivs[0]["mark"]) / max(1, ivs[0]["end"] - ivs[0]["start"]))
    assert errors, "no intervention to score"
    print(f"labeller split error, share of the intervention: mean {np.mean(errors):.3f}, per episode {np.round(errors, 3)}")
    assert np.mean(errors) < 0.35


def _migrated_data_dir(tmp_path, template) -> str:
    """``tmp_path/data`` holding the default database, migrated (a copy of the session's template:
    what `rac db upgrade` writes, without an interpreter started for it); its URL."""
    path = tmp_path / "data" / "rac.db"
    path.parent.mkdir(parents=True)
    shutil.copyfile(template, path)
    return f"sqlite:///{path.resolve()}"


def test_rac_collect_cli_prints_the_ledger(tmp_path, migrated_sqlite_template):
    env = {**os.environ, "RAC_DATA_DIR": str(tmp_path / "data")}
    rac = [sys.executable, "-m", "server.cli"]
    db = Database(_migrated_data_dir(tmp_path, migrated_sqlite_template))
    exp_id = _experiment(db, Protocol.RAC, round_budget=100_000)
    db.dispose()
    # seeds 100, 101 and 6 s: the first episode's intervention starts at 3.3 s (it is charged), the
    # second's not before 11 s (it is not)
    out = subprocess.run(rac + ["collect", "--experiment", str(exp_id), "--round", "1", "--episodes", "2",
                                "--seed", "100", "--failure-rate", "1.0", "--max-seconds", "6", "--baseline",
                                "--json"],
                         env=env, check=True, capture_output=True, text=True)
    doc = json.loads(out.stdout)
    assert len(doc["episodes"]) == 2
    assert any(e["charged"] > 0 for e in doc["episodes"])  # the ledger has something to add up
    assert doc["ledger"]["ledger_total"] == sum(e["charged"] for e in doc["episodes"])



def test_rac_collect_json_stays_clean_while_the_progress_bar_draws_on_stderr(sqlite_url, rac_cli):
    db = Database(sqlite_url)
    exp_id = _experiment(db, Protocol.RAC, round_budget=100_000)
    db.dispose()
    result = rac_cli(["collect", "--experiment", exp_id, "--round", "1", "--episodes", "2",
                      "--failure-rate", "1.0", "--max-seconds", "1", "--baseline", "--json"], terminal=True)
    assert result.exit_code == 0, result.output
    doc = json.loads(result.stdout)
    assert len(doc["episodes"]) == 2 and doc["ledger"]["stopped_because"] == "ran 2 episodes"
    assert "collecting episodes" in result.stderr and "2/2" in result.stderr
    assert re.search(r"\d+\.\d (episodes/s|s/episode)", result.stderr), result.stderr  # the rate, once known


def test_sigkill_during_a_recording_episode_loses_nothing_committed(tmp_path, migrated_sqlite_template):
    """A collection killed mid-episode: the episode becomes incomplete, its frames stay, nothing is charged twice."""
    import signal

    from storage.recovery import recover
    from tests.waiting import wait_for

    env = {**os.environ, "RAC_DATA_DIR": str(tmp_path / "data"), "RAC_FRAME_CHUNK_SIZE": "30"}
    rac = [sys.executable, "-m", "server.cli"]
    url = _migrated_data_dir(tmp_path, migrated_sqlite_template)
    db = Database(url)
    exp_id = _experiment(db, Protocol.RAC, round_budget=100_000)
    store = FrameStore(tmp_path / "data" / "frames")
    proc = subprocess.Popen(rac + ["collect", "--experiment", str(exp_id), "--round", "1", "--episodes", "20",
                                   "--failure-rate", "1.0", "--max-seconds", "8", "--baseline", "--json"],
                            env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        # wait until one episode is filed and the next one has committed frames, then kill
        def progress() -> tuple[int, int | None]:
            with db.session() as s:
                done = s.query(Episode).filter(Episode.status == EpisodeStatus.COMPLETE).count()
                rec = s.query(Episode).filter(Episode.status == EpisodeStatus.RECORDING).first()
                return done, rec.id if rec is not None else None

        _, victim = wait_for(progress, lambda p: p[0] >= 1 and p[1] is not None and store.committed_frames(p[1]) >= 60,
                             240, "collection never got 60 frames into a second episode (episodes filed, recording)", 0.2)
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    with db.session() as s:
        ledger_before = sorted((e.episode_id, e.frames) for e in s.query(BudgetEntry).all())
        charged_before = budget.round_by_index(s, exp_id, 1).charged
    committed = store.committed_frames(victim)
    recovered = recover(db, store)
    assert [r.episode_id for r in recovered] == [victim]
    assert recovered[0].marked_incomplete and recovered[0].committed_frames == committed
    with db.session() as s:
        ep = s.get(Episode, victim)
        assert ep.status == EpisodeStatus.INCOMPLETE and ep.length == committed
        assert sorted((e.episode_id, e.frames) for e in s.query(BudgetEntry).all()) == ledger_before
        assert budget.round_by_index(s, exp_id, 1).charged == charged_before == budget.ledger_total(s, budget.round_by_index(s, exp_id, 1).id)
    reader = store.reader(victim)
    assert len(reader) == committed
    assert reader.column("frame_index").tolist() == list(range(committed))
    assert recover(db, store) == []  # a second recovery changes nothing
    db.dispose()


def test_an_episode_whose_correction_timed_out_is_charged_but_left_out_of_training(tmp_path, sqlite_url):
    from rac_core.operators import OperatorConfig
    from server.station.collect import FAILED_CORRECTION

    db = Database(sqlite_url)
    store = FrameStore(tmp_path / "frames")
    exp_id = _experiment(db, Protocol.RAC, round_budget=100_000)
    # A correction given half a second cannot finish a sub-task: every intervened episode fails it.
    hasty = OperatorConfig(patience_s=4.0, correct_timeout_s=0.5)
    report = run_collection(db, store, CollectPlan(experiment_id=exp_id, round_index=1, episodes=2, failure_rate=1.0,
                                                   seed=200, max_episode_s=30, operator=hasty))
    assert all(iv["completed"] is False for ivs in report.interventions for iv in ivs)
    with db.session() as s:
        eps = [s.get(Episode, r.episode_id) for r in report.episodes]
        assert [e.intervened for e in eps] == [True, True]
        assert all(e.excluded and e.exclude_reason == FAILED_CORRECTION for e in eps)
    assert report.charged == sum(r.summary.length for r in report.episodes)  # charged all the same
    # With time to finish, the same operator's corrections complete and stay in the dataset.
    patient = OperatorConfig(patience_s=4.0)
    report = run_collection(db, store, CollectPlan(experiment_id=exp_id, round_index=1, episodes=1, failure_rate=1.0,
                                                   seed=300, max_episode_s=40, operator=patient))
    (ivs,) = report.interventions
    assert ivs and ivs[0]["completed"] is True
    with db.session() as s:
        assert not s.get(Episode, report.episodes[0].episode_id).excluded
