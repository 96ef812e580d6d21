"""Relative action frame: actions as offsets from the current tool pose, converted back at inference."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch.utils.data import Dataset

from rac_core.errors import InvalidInput
from rac_core.policy.config import PolicyConfig, named_config
from rac_core.policy.inference import FlowPolicy
from rac_core.policy.normalize import actions_from_policy_frame, actions_to_policy_frame
from rac_core.policy.trainer import TrainConfig, Trainer, load_checkpoint


REL = named_config("tiny", state_dim=12, privileged_dim=0, pose_index=(0, 6), action_frame="relative", chunk=4)


def test_relative_frame_round_trips_and_wraps_the_wrist_angle():
    rng = np.random.default_rng(0)
    state = rng.normal(size=(5, 12)).astype(np.float32)
    state[0, 5] = 3.0  # left wrist yaw near +pi
    actions = rng.normal(size=(5, 4, 14)).astype(np.float32)
    actions[0, :, 5] = -3.0  # the same wrist turned a little past pi: 0.28 rad away, not 6 rad
    rel = actions_to_policy_frame(actions, state, REL)
    assert rel[0, 0, 5] == pytest.approx(2 * np.pi - 6.0, abs=1e-5)
    assert np.all(np.abs(rel[..., [3, 4, 5, 10, 11, 12]]) <= np.pi + 1e-6)
    np.testing.assert_allclose(rel[..., [6, 13]], actions[..., [6, 13]])  # grippers stay absolute
    np.testing.assert_allclose(rel[1, :, 0:3], actions[1, :, 0:3] - state[1, None, 0:3], rtol=1e-6)
    np.testing.assert_allclose(rel[1, :, 7:10], actions[1, :, 7:10] - state[1, None, 6:9], rtol=1e-6)
    back = actions_from_policy_frame(rel, state, REL)
    # the same rotations: equal modulo 2 pi per component, positions and grippers exactly
    diff = back - actions
    np.testing.assert_allclose(np.mod(diff + np.pi, 2 * np.pi) - np.pi, 0.0, atol=1e-5)
    np.testing.assert_allclose(back[..., [0, 1, 2, 6, 7, 8, 9, 13]], actions[..., [0, 1, 2, 6, 7, 8, 9, 13]], atol=1e-5)
    absolute = named_config("tiny")
    assert actions_to_policy_frame(actions, state, absolute) is actions


def test_relative_frame_needs_a_pose_index_inside_the_state():
    with pytest.raises(InvalidInput, match="pose_index"):
        named_config("tiny", action_frame="relative")
    with pytest.raises(InvalidInput, match="outside"):
        named_config("tiny", state_dim=12, pose_index=(0, 8), action_frame="relative")
    with pytest.raises(InvalidInput, match="action_frame"):
        named_config("tiny", action_frame="sideways")
    assert PolicyConfig.from_dict(REL.to_dict()) == REL
    assert named_config("sim-small").action_frame == "absolute"


class _FollowTheTool(Dataset):
    """Actions are the tool pose of the state plus a fixed offset that grows over the chunk."""

    def __init__(self, size: int = 32):
        rng = np.random.default_rng(1)
        self.state = rng.uniform(-1, 1, size=(size, 12)).astype(np.float32)
        self.offset = np.zeros((4, 14), np.float32)
        self.offset[:, 0] = np.linspace(0.1, 0.4, 4)  # left arm moves along x
        self.offset[:, 12] = 0.2  # right wrist turns
        self.offset[:, [6, 13]] = 0.7  # grippers
        poses = np.zeros((size, 14), np.float32)
        poses[:, 0:6], poses[:, 7:13] = self.state[:, 0:6], self.state[:, 6:12]
        self.actions = poses[:, None, :] + self.offset[None]
        self.actions[:, :, [6, 13]] = 0.7

    def __len__(self) -> int:
        return len(self.state)

    def __getitem__(self, i: int) -> dict:
        return {"state": self.state[i], "actions": self.actions[i], "action_mask": np.ones(4, np.float32)}


def test_a_relative_policy_learns_offsets_and_returns_absolute_targets(tmp_path):
    torch.manual_seed(0)
    data = _FollowTheTool()
    result = Trainer(REL, TrainConfig(steps=200, batch_size=16, lr=3e-3, log_every=50), data, tmp_path).fit()
    payload = load_checkpoint(result.checkpoint)
    assert payload["policy_config"]["action_frame"] == "relative"
    # the statistics describe the offsets the network predicts, not the absolute targets
    assert abs(payload["normalizer"]["stats"]["actions"]["mean"][0] - 0.25) < 0.05
    policy = FlowPolicy(result.checkpoint, seed=0)
    assert policy.metadata.extra["action_frame"] == "relative"
    for state in (np.zeros(12, np.float32), np.full(12, 0.8, np.float32)):
        chunk = policy.infer({"state": state})
        assert chunk.shape == (4, 14)
        np.testing.assert_allclose(chunk[:, 0], state[0] + data.offset[:, 0], atol=0.08)
        np.testing.assert_allclose(chunk[:, 12], state[11] + 0.2, atol=0.08)
        np.testing.assert_allclose(chunk[:, [6, 13]], 0.7, atol=0.08)


def test_dropped_state_features_never_reach_the_network(tmp_path):
    from rac_core.policy.model import FlowMMDiT
    from rac_core.policy.normalize import compute_stats

    config = named_config("tiny", state_dropped=(2, 5))
    data = [{"state": np.random.default_rng(i).normal(size=6).astype(np.float32),
             "privileged": np.zeros(4, np.float32),
             "actions": np.random.default_rng(i).normal(size=(8, 14)).astype(np.float32)} for i in range(8)]
    torch.manual_seed(0)
    model = FlowMMDiT(config)
    with torch.no_grad():  # random weights everywhere (the zero-initialised output layers too)
        for param in model.parameters():
            param.normal_(0.0, 0.2)
    policy = FlowPolicy.from_model(model, compute_stats(data), seed=3)
    obs = {"state": np.zeros(6, np.float32), "privileged": np.zeros(4, np.float32)}
    first = policy.infer(obs)
    policy.reset()
    changed = dict(obs, state=np.array([0, 0, 5, 0, 0, -5], np.float32))
    np.testing.assert_array_equal(policy.infer(changed), first)  # dropped features: no effect
    policy.reset()
    seen = dict(obs, state=np.array([5, 0, 0, 0, 0, 0], np.float32))
    assert not np.allclose(policy.infer(seen), first)  # a kept feature changes the chunk
    with pytest.raises(InvalidInput, match="state_dropped"):
        named_config("tiny", state_dropped=(6,))
    assert PolicyConfig.from_dict(config.to_dict()) == config


def test_topdown_frame_treats_half_turned_grasps_alike_and_turns_the_short_way():
    config = named_config("sim-small", action_frame="relative_topdown")
    state = np.zeros(39, np.float32)
    state[0:3] = (0.3, 0.1, 0.2)
    state[5], state[21] = 0.3, -1.4  # current wrist yaws of the left and right tool
    actions = np.zeros((3, 14), np.float32)
    actions[:, 0:3] = (0.35, 0.1, 0.1)
    actions[:, 5] = (1.34, 1.34 - np.pi, 0.2)  # two equivalent grasps of one handle, then a small turn
    actions[:, 12] = 1.5
    actions[:, 6] = 1.0
    encoded = actions_to_policy_frame(actions, state, config)
    np.testing.assert_allclose(encoded[0, 3:6], encoded[1, 3:6], atol=1e-5)  # one target, not two modes
    np.testing.assert_allclose(encoded[:, 0:3], [[0.05, 0.0, -0.1]] * 3, atol=1e-6)
    back = actions_from_policy_frame(encoded, state, config)
    np.testing.assert_allclose(back[:, 0:3], actions[:, 0:3], atol=1e-6)
    # the yaw returned is the equivalent nearest to the current one: never more than a quarter turn away
    np.testing.assert_allclose(back[:, 5], [1.34, 1.34, 0.2], atol=1e-5)
    np.testing.assert_allclose(back[:, 12], 1.5 - np.pi, atol=1e-5)  # -1.64: 0.24 rad from -1.4, not 2.9
    np.testing.assert_allclose(back[:, [3, 4, 10, 11]], 0.0)  # tool pointing down
    np.testing.assert_allclose(back[:, 6], 1.0)
