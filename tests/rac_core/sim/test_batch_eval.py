"""Batched lock-step evaluation: the same per-seed trials as the one-at-a-time station loop."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest
import torch

from rac_core.errors import InvalidInput
from rac_core.scripted_policies import WeakExpertPolicy
from rac_core.policy.config import named_config
from rac_core.policy.inference import FlowPolicy
from rac_core.policy.model import build_model
from rac_core.policy.normalize import compute_stats
from rac_core.policy.trainer import save_checkpoint
from rac_core.sim.batch_eval import (
    CheckpointSource,
    LockstepEvaluator,
    RolloutSettings,
    StartRegionTest,
    run_parallel,
)
from rac_core.sim.env import PRIVILEGED_NAMES, STATE_NAMES, SimBackend
from rac_core.sim.expert import ScriptedExpert
from server.training.evaluate import run_trials

pytestmark = pytest.mark.slow


def _checkpoint(path, seed=0):
    """An untrained sim-sized ``sim-cpu`` policy whose chunks move the tools around (random weights,
    statistics of actions near the home pose), so rollouts differ from seed to seed."""
    config = named_config("sim-cpu", hidden=64, depth=2)
    torch.manual_seed(seed)
    model = build_model(config)
    for p in model.out.parameters():  # the head starts at zero velocity: give it some
        torch.nn.init.normal_(p, std=0.3)
    rng = np.random.default_rng(seed)
    samples = [{"state": rng.normal(size=len(STATE_NAMES)).astype(np.float32),
                "privileged": rng.normal(size=len(PRIVILEGED_NAMES)).astype(np.float32),
                "actions": (0.02 * rng.normal(size=(config.chunk, 14))).astype(np.float32),
                "action_mask": np.ones(config.chunk, bool)} for _ in range(64)]
    payload = {"format": "rac-flow-policy/1", "policy_config": config.to_dict(),
               "normalizer": compute_stats(samples).to_dict(), "model": model.state_dict(), "optimizer": {},
               "step": 0, "loss": None, "train_config": {}}
    return str(save_checkpoint(path, payload))


@dataclass(frozen=True)
class WeakExpertSource:
    """The scripted expert with injected mistakes: outcomes vary from seed to seed (no batching)."""

    failure_rate: float = 0.5

    def build(self, backend: SimBackend):
        return WeakExpertPolicy(backend, failure_rate=self.failure_rate, seed=3)


SEEDS = [11, 12, 13, 14]


def test_lockstep_trials_equal_the_station_loop_seed_for_seed():
    settings = RolloutSettings(max_episode_s=12.0)
    alone = []
    for seed in SEEDS:  # a fresh policy per trial, as each lock-step trial gets
        backend = SimBackend()
        policy = WeakExpertSource().build(backend)
        alone += run_trials(policy, trials=1, seed=seed, max_episode_s=12.0, backend=backend)
    together = LockstepEvaluator(WeakExpertSource(), settings).run(SEEDS)
    assert together == alone
    assert {r.milestone for r in alone} != {-1}, "the expert reaches milestones within 12 s"
    assert len({(r.length, r.progress, r.milestone) for r in alone}) > 1, "trials differ from seed to seed"


def test_batched_flow_policy_gives_the_same_trials_whatever_the_batch(tmp_path):
    ckpt = _checkpoint(tmp_path / "p.pt")
    settings = RolloutSettings(max_episode_s=2.0, request_at=4)
    alone = [run_trials(FlowPolicy(ckpt, seed=5, precision="float64"), trials=1, seed=s, max_episode_s=2.0,
                        request_at=4)[0] for s in SEEDS]
    source = CheckpointSource(ckpt, seed=5)
    batched = LockstepEvaluator(source, settings).run(SEEDS)
    assert batched == alone
    finished = []
    parallel = run_parallel(source, SEEDS, settings, workers=2, on_trial=finished.append)
    assert parallel == alone
    assert sorted(r.seed for r in finished) == SEEDS


def test_float64_chunks_do_not_depend_on_the_batch(tmp_path):
    policy = FlowPolicy(_checkpoint(tmp_path / "p.pt"), seed=1, precision="float64")
    rng = np.random.default_rng(0)
    observations = [{"state": rng.normal(size=len(STATE_NAMES)).astype(np.float32),
                     "privileged": rng.normal(size=len(PRIVILEGED_NAMES)).astype(np.float32)} for _ in range(9)]
    together = policy.infer_batch(observations, [policy.new_noise_stream() for _ in observations])
    for i, obs in enumerate(observations):
        alone = policy.infer_batch([obs], [policy.new_noise_stream()])[0]
        assert np.array_equal(alone, together[i])


def test_bad_settings_are_refused_before_anything_runs():
    with pytest.raises(InvalidInput):
        RolloutSettings(request_at=0)
    with pytest.raises(InvalidInput):
        run_parallel(WeakExpertSource(), [], RolloutSettings())


def test_the_start_region_precheck_answers_as_the_expert_over_a_rollout():
    """The recovery count's start-region test skips the expert's view when a tool is far from home:
    on every tick of an expert rollout that leaves home, works and retreats, for every sub-task,
    it answers exactly as ``ScriptedExpert.in_start_region``."""
    backend = SimBackend()
    backend.connect()
    obs = backend.reset(11)
    expert, judge = ScriptedExpert(backend), ScriptedExpert(backend)
    fast = StartRegionTest(judge)
    answers = []
    for tick in range(540):
        retreat = 300 <= tick < 420  # back towards the start poses for a while
        backend.act(expert.recover_action(obs) if retreat else expert.act(obs))
        obs = backend.observe()
        for k in range(4):
            answer = fast(k, obs)
            assert answer == judge.in_start_region(min(k, 2), obs), (tick, k)
            answers.append(answer)
    backend.close()
    # The comparison above only means something if the rollout met both answers: the tools were
    # in a start region on some ticks (home at the start, the retreat) and out of it on others.
    inside = sum(answers)
    assert 0 < inside < len(answers), f"{inside} of {len(answers)} answers were 'inside'"
