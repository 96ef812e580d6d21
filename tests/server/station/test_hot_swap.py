"""The live station hot-swaps to a new checkpoint even when it looks like the old one.

Every training job writes ``last.pt`` and the tiny jobs here train the same number of steps, so
two checkpoints share a file name and a step: only their ids tell them apart. The station must
serve the second one in the episode after it is registered.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from rac_core.scripted_policies import WeakExpertPolicy
from rac_core.sim.env import SimBackend, SimConfig
from rac_core.vocabulary import EpisodeMode
from server.station.bootstrap import CheckpointPolicies
from server.station.service import StationService
from storage.db import Database
from storage.framestore import FrameStore
from storage.repositories import budget, checkpoints, episodes, stations
from tests.server.sim_round import train_queued, trained_round0
from tests.waiting import wait_until

pytestmark = pytest.mark.slow

STEPS = 4  # both checkpoints train this many steps


def _run_episode(service: StationService, round_id: int, seed: int) -> int:
    episode_id = service.start_episode(round_id, mode=EpisodeMode.INTERVENTION, operator_id=None, seed=seed)
    wait_until(lambda: service.last_finished is not None and service.last_finished.episode_id == episode_id,
               60, f"episode {episode_id} never finished", 0.05)
    return episode_id


def test_a_second_checkpoint_with_the_same_file_name_and_step_is_served(tmp_path, sqlite_url):
    db = Database(sqlite_url)
    store = FrameStore(tmp_path / "frames")
    artifacts = tmp_path / "artifacts"
    r0 = trained_round0(db, store, artifacts, steps=STEPS)
    with db.session() as s:
        round1 = budget.open_round(s, r0.experiment_id).id
        station_id = stations.create_station(s, name="sim-1", backend="sim").id
    backend = SimBackend(SimConfig())
    policies = CheckpointPolicies(db, artifacts, fallback=lambda: WeakExpertPolicy(backend))
    service = StationService(station_id, db, store, backend, policy_for=policies, max_episode_s=0.5)
    service.start()
    try:
        first_episode = _run_episode(service, round1, seed=1)
        with db.session() as s:
            budget.close_round(s, round1)  # queues round 1's job: the same training config, the same steps
        second, _job = train_queued(db, store, artifacts, r0.experiment_id)
        with db.session() as s:
            a, b = checkpoints.get_checkpoint(s, r0.checkpoint_id), checkpoints.get_checkpoint(s, second)
            assert second != r0.checkpoint_id
            assert Path(a.path).name == Path(b.path).name == "last.pt"
            assert a.metrics.get("steps") == b.metrics.get("steps") == STEPS
            round2 = budget.open_round(s, r0.experiment_id).id
        second_episode = _run_episode(service, round2, seed=2)
    finally:
        service.stop()
    try:
        with db.session() as s:
            served = [episodes.get_episode(s, e) for e in (first_episode, second_episode)]
            assert [e.policy_checkpoint_id for e in served] == [r0.checkpoint_id, second]
            assert served[1].initial_config["policy"].startswith(f"flow-mlp[sim-cpu] checkpoint {second}")
        assert [name for _, name in service.swaps][-1] == served[1].initial_config["policy"]
    finally:
        db.dispose()
