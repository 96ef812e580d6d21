"""Deploying policies: hot swap between episodes, remote serving over websockets, seeded evaluation."""

from __future__ import annotations

import socket
import urllib.request

import numpy as np
import pytest
import torch

from rac_core.arbitration import ArbitrationMode
from rac_core.errors import InvalidInput
from rac_core.evaluation import wilson_interval
from rac_core.scripted_policies import WeakExpertPolicy
from rac_core.policy.config import named_config
from rac_core.policy.inference import FlowPolicy
from rac_core.policy.model import FlowMMDiT
from rac_core.policy.normalize import compute_stats
from rac_core.policy.trainer import save_checkpoint
from rac_core.sim.env import PRIVILEGED_NAMES, STATE_NAMES, SimBackend, SimConfig
from rac_core.sim.milestones import MILESTONES
from rac_core.station import EpisodeSpec, StationConfig, StationLoop, Subscriber
from rac_core.vocabulary import EpisodeMode, EvaluationStatus, Protocol
from server.station.remote_policy import PolicyServer, RemotePolicy, RemotePolicyError
from server.station.bootstrap import CheckpointPolicies
from server.station.service import StationService
from storage.db import Database
from storage.framestore import FrameStore
from storage.models import Evaluation
from storage.repositories import budget, checkpoints, experiments, tasks
from tests.waiting import wait_until

pytestmark = pytest.mark.slow


def _sim_policy_checkpoint(path, seed=0):
    """An untrained sim-sized flow policy written as a checkpoint (dims of the sim's state)."""
    config = named_config("tiny", state_dim=len(STATE_NAMES), privileged_dim=len(PRIVILEGED_NAMES), chunk=8)
    torch.manual_seed(seed)
    model = FlowMMDiT(config)
    rng = np.random.default_rng(seed)
    samples = [{"state": rng.normal(size=config.state_dim).astype(np.float32),
                "privileged": rng.normal(size=config.privileged_dim).astype(np.float32),
                "actions": (0.3 + 0.01 * rng.normal(size=(8, 14))).astype(np.float32),
                "action_mask": np.ones(8, bool)} for _ in range(32)]
    normalizer = compute_stats(samples)
    payload = {"format": "rac-flow-policy/1", "policy_config": config.to_dict(), "normalizer": normalizer.to_dict(),
               "model": model.state_dict(), "optimizer": {}, "step": 0, "loss": None, "train_config": {}}
    save_checkpoint(path, payload)
    return path


class Actions(Subscriber):
    def __init__(self):
        self.actions = []

    def on_episode_start(self, spec, first):
        self.actions = []

    def on_step(self, record):
        self.actions.append(record.frame.action.copy())


def _rollout(backend, policy, ticks=40, seed=5):
    sub = Actions()
    loop = StationLoop(backend, policy=policy, config=StationConfig(control_hz=backend.control_hz, realtime=False,
                                                                    max_episode_s=ticks / backend.control_hz),
                       subscribers=[sub])
    loop.run_episode(EpisodeSpec(mode=ArbitrationMode.EVAL, seed=seed))
    loop.stop()
    return np.stack(sub.actions)


def test_remote_policy_drives_the_station_exactly_like_in_process(tmp_path):
    ckpt = _sim_policy_checkpoint(tmp_path / "p.pt")
    backend = SimBackend(SimConfig())
    backend.connect()
    local = _rollout(backend, FlowPolicy(ckpt, seed=3))
    server = PolicyServer(FlowPolicy(ckpt, seed=3), port=0).start()
    try:
        with urllib.request.urlopen(f"http://127.0.0.1:{server.port}/healthz", timeout=5) as r:
            assert r.status == 200
        remote = RemotePolicy(f"ws://127.0.0.1:{server.port}")
        assert remote.metadata.chunk_size == 8 and remote.metadata.name.startswith("remote:flow-mmdit")
        through_ws = _rollout(backend, remote)
        np.testing.assert_allclose(through_ws, local, rtol=0, atol=1e-6)
        # a bad request gets an error frame, and the connection keeps serving
        with pytest.raises(RemotePolicyError, match="state"):
            remote.infer({"state": np.zeros(3, np.float32)})
        assert remote.infer({"state": np.zeros(len(STATE_NAMES), np.float32),
                             "privileged": np.zeros(len(PRIVILEGED_NAMES), np.float32)}).shape == (8, 14)
        remote.close()
    finally:
        server.stop()
        backend.close()


def test_unreachable_policy_server_is_a_typed_error():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    with pytest.raises(RemotePolicyError, match="cannot reach"):
        RemotePolicy(f"ws://127.0.0.1:{port}", timeout_s=2)


def test_station_swaps_in_the_new_checkpoint_between_episodes(tmp_path, sqlite_url):
    db = Database(sqlite_url)
    store = FrameStore(tmp_path / "frames")
    artifacts = tmp_path / "artifacts"
    with db.session() as s:
        task = tasks.create_task(s, name="t", subtasks=["a", "b", "c"])
        exp = experiments.create_experiment(s, name="e", task_id=task.id, protocol=Protocol.RAC, round_budget=10**6,
                                            num_rounds=2)
        budget.close_round(s, budget.open_round(s, exp.id).id)
        round_id = budget.open_round(s, exp.id).id
        from storage.repositories import stations

        station_id = stations.create_station(s, name="sim").id
        exp_id = exp.id
    backend = SimBackend(SimConfig())
    policies = CheckpointPolicies(db, artifacts, fallback=lambda: WeakExpertPolicy(backend))
    service = StationService(station_id, db, store, backend, policy_for=policies, max_episode_s=0.5)
    service.start()
    try:
        def run_one():
            episode_id = service.start_episode(round_id, mode=EpisodeMode.INTERVENTION, operator_id=None, seed=1)
            wait_until(lambda: service.last_finished is not None and service.last_finished.episode_id == episode_id,
                       30, f"episode {episode_id} never finished", 0.05)
            return service.loop.snapshot().policy

        assert run_one().startswith("weak-expert")
        _sim_policy_checkpoint(artifacts / "ckpt-1.pt")
        with db.session() as s:
            checkpoints.create_checkpoint(s, experiment_id=exp_id, path="ckpt-1.pt")
        assert run_one().startswith("flow-mmdit")
        assert [name for _, name in service.swaps][-1].startswith("flow-mmdit")
    finally:
        service.stop()


def test_evaluation_writes_trials_and_a_wilson_summary(tmp_path, sqlite_url):
    from server.training.evaluate import evaluate_checkpoint

    db = Database(sqlite_url)
    artifacts = tmp_path / "artifacts"
    _sim_policy_checkpoint(artifacts / "c.pt")
    with db.session() as s:
        task = tasks.create_task(s, name="t", subtasks=["a", "b", "c"])
        exp = experiments.create_experiment(s, name="e", task_id=task.id, protocol=Protocol.RAC, round_budget=10,
                                            num_rounds=1)
        ckpt_id = checkpoints.create_checkpoint(s, experiment_id=exp.id, path="c.pt").id
    evaluation_id, summary, flat = evaluate_checkpoint(db, artifacts, ckpt_id, trials=3, seed=7, max_episode_s=1.0,
                                                       noise_scale=0.5, workers=2)
    assert summary.trials == 3 and summary.length_mean == 60
    assert set(flat["milestones"]) == set(MILESTONES)
    with db.session() as s:
        ev = s.get(Evaluation, evaluation_id)
        assert ev.status == EvaluationStatus.COMPLETE and sorted(t.seed for t in ev.trials) == [7, 8, 9]
        assert ev.summary["milestones"] == flat["milestones"]
        expected = wilson_interval(sum(t.success for t in ev.trials), 3)
        assert ev.summary["success_high"] == pytest.approx(expected.high)
        # the rollout settings are kept with the figures, so two evaluations can be compared; the
        # request point is the one the trials ran with (the policy's own: half its 8-action chunk)
        assert ev.summary["settings"] == {"max_episode_s": 1.0, "request_at": 4, "noise_scale": 0.5}


def test_evaluation_replans_after_request_at_actions_of_each_chunk():
    from rac_core.runtime import Policy, PolicyMetadata
    from server.training.evaluate import run_trials

    class HoldStill(Policy):
        """Keeps both tools where they are; counts its inferences."""

        def __init__(self) -> None:
            self.calls = 0

        @property
        def metadata(self) -> PolicyMetadata:
            return PolicyMetadata(name="hold-still", chunk_size=20)

        def infer(self, observation):
            self.calls += 1
            s = np.asarray(observation["state"], dtype=np.float32)
            action = np.concatenate([s[0:6], [0.0], s[16:22], [0.0]])
            return np.tile(action, (20, 1))

    default, every_5 = HoldStill(), HoldStill()
    run_trials(default, trials=1, max_episode_s=1.0)  # 60 ticks, a new chunk every H // 2 = 10
    run_trials(every_5, trials=1, max_episode_s=1.0, request_at=5)
    assert default.calls == 6 and every_5.calls == 12
    with pytest.raises(InvalidInput, match="request_at"):
        run_trials(HoldStill(), trials=1, max_episode_s=1.0, request_at=0)
