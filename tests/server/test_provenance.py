"""Every episode says which checkpoint drove it: `rac collect`, the live station, the learning loop.

The checkpoint comes from a real round 0 (scripted demos, trained by the worker); the id is read
back where a researcher reads it: ``GET /api/v1/episodes/{id}`` and the LeRobot export.
"""

from __future__ import annotations

import json

import pyarrow.parquet as pq
import pytest

from rac_core.scripted_policies import WeakExpertPolicy
from rac_core.sim.env import SimBackend, SimConfig
from rac_core.vocabulary import EpisodeMode
from server.interop.lerobot_export import LeRobotExporter
from server.station.bootstrap import CheckpointPolicies
from server.station.collect import CollectPlan, run_collection
from server.station.service import StationService
from storage.db import Database
from storage.framestore import FrameStore
from storage.models import Episode
from storage.repositories import budget, stations
from tests.server.sim_round import trained_round0
from tests.waiting import wait_until

pytestmark = pytest.mark.slow


def _episodes(db: Database, experiment_id: int, index: int) -> list[Episode]:
    with db.session() as s:
        rnd = budget.round_by_index(s, experiment_id, index)
        rows = s.query(Episode).filter_by(round_id=rnd.id).order_by(Episode.id).all()
        s.expunge_all()
        return rows


def test_rac_collect_with_a_checkpoint_records_it_on_every_episode_the_api_and_the_export(
        tmp_path, rac_cli, app, supervisor):
    db, store = app.state.db, FrameStore(tmp_path / "data" / "frames")
    artifacts = tmp_path / "data" / "artifacts"
    r0 = trained_round0(db, store, artifacts)
    demos = _episodes(db, r0.experiment_id, 0)
    assert demos and all(e.policy_checkpoint_id is None for e in demos)  # nobody's policy drove a demo
    with db.session() as s:
        budget.open_round(s, r0.experiment_id)

    done = rac_cli(["collect", "--experiment", r0.experiment_id, "--round", 1, "--episodes", 2,
                    "--checkpoint", r0.checkpoint_id, "--max-seconds", 2, "--cameras", "none", "--json"])
    assert done.exit_code == 0, done.output
    ran = [e["episode_id"] for e in json.loads(done.stdout)["episodes"]]
    assert len(ran) == 2
    for episode_id in ran:
        got = supervisor.get(f"/episodes/{episode_id}")  # the Api client prefixes /api/v1
        assert got.status_code == 200, got.text
        shown = got.json()
        assert shown["policy_checkpoint_id"] == r0.checkpoint_id
        # the label names the network the preset builds (sim-cpu is an MLP head) and the checkpoint's id
        assert shown["initial_config"]["policy"] == f"flow-mlp[sim-cpu] checkpoint {r0.checkpoint_id}, step 4"

    summary = LeRobotExporter(db, store, control_hz=60.0).export(r0.experiment_id, tmp_path / "ds", all_frames=True)
    rows = pq.read_table(next((summary.out / "meta" / "episodes").rglob("*.parquet"))).to_pylist()
    by_episode = {r["rac/episode_id"]: r["rac/policy_checkpoint_id"] for r in rows}
    assert {by_episode[e] for e in ran} == {r0.checkpoint_id}
    assert {by_episode[e.id] for e in demos} == {None}


def test_the_live_station_records_the_checkpoint_it_serves(tmp_path, sqlite_url):
    db = Database(sqlite_url)
    store = FrameStore(tmp_path / "frames")
    artifacts = tmp_path / "artifacts"
    r0 = trained_round0(db, store, artifacts)
    with db.session() as s:
        round_id = budget.open_round(s, r0.experiment_id).id
        station_id = stations.create_station(s, name="sim-1", backend="sim").id
    backend = SimBackend(SimConfig())
    policies = CheckpointPolicies(db, artifacts, fallback=lambda: WeakExpertPolicy(backend))
    service = StationService(station_id, db, store, backend, policy_for=policies, max_episode_s=0.5)
    service.start()
    try:
        episode_id = service.start_episode(round_id, mode=EpisodeMode.INTERVENTION, operator_id=None, seed=1)
        wait_until(lambda: service.last_finished is not None and service.last_finished.episode_id == episode_id,
                   60, f"episode {episode_id} never finished", 0.05)
    finally:
        service.stop()
        db.dispose()
    db = Database(sqlite_url)
    with db.session() as s:
        episode = s.get(Episode, episode_id)
        assert episode.policy_checkpoint_id == r0.checkpoint_id
        assert episode.initial_config["policy"].startswith(f"flow-mlp[sim-cpu] checkpoint {r0.checkpoint_id}")


def test_the_learning_loop_collects_round_1_on_pi0_and_its_episodes_say_so(tmp_path, sqlite_url):
    """What a study runs for round k >= 1: ``LearningLoop`` collects on the previous round's checkpoint."""
    from server.training.learning_loop import LearningLoop, LoopPlan

    db = Database(sqlite_url)
    store = FrameStore(tmp_path / "frames")
    artifacts = tmp_path / "artifacts"
    r0 = trained_round0(db, store, artifacts)
    loop = LearningLoop(db, store, artifacts, LoopPlan(max_round_episodes=2, collect_episode_s=1.0),
                        say=lambda _m: None)
    loop.experiment_id = r0.experiment_id
    loop._collect(1, loop._policy(r0.checkpoint_id))
    episodes = _episodes(db, r0.experiment_id, 1)
    assert len(episodes) == 2 and {e.policy_checkpoint_id for e in episodes} == {r0.checkpoint_id}
    # the scripted baseline is no checkpoint: an episode it drives says none
    with db.session() as s:
        budget.open_round(s, r0.experiment_id)
    scripted = run_collection(db, store, CollectPlan(experiment_id=r0.experiment_id, round_index=2, episodes=1,
                                                     max_episode_s=1.0))
    assert scripted.episodes and [e.policy_checkpoint_id for e in _episodes(db, r0.experiment_id, 2)] == [None]
