"""FlowPolicy: a trained checkpoint serves chunks in the robot's units, seeded and validated."""

from __future__ import annotations

import numpy as np
import pytest
from _policy_data import SyntheticChunks

from rac_core.policy.config import named_config
from rac_core.policy.inference import FlowPolicy
from rac_core.policy.model import BadObservation
from rac_core.policy.trainer import CheckpointNotFound, TrainConfig, Trainer
from rac_core.runtime import ChunkRunner, Policy

CFG = named_config("tiny")


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """A tiny policy fitted to 6 chunks whose actions live far from zero (raw units ~ 50 +- 2)."""
    data = SyntheticChunks(CFG, 6, seed=4, offset=50.0, scale=2.0)
    tc = TrainConfig(steps=500, batch_size=12, lr=2e-3, log_every=500, checkpoint_every=500)
    result = Trainer(CFG, tc, data, tmp_path_factory.mktemp("ckpt")).fit()
    return result.checkpoint, data


def _obs(data, i):
    return {"state": data.state[i], "privileged": data.privileged[i]}


def test_chunks_come_back_in_raw_units_and_match_the_training_chunks(trained):
    checkpoint, data = trained
    policy = FlowPolicy(checkpoint, seed=0)
    errors = []
    for i in range(len(data)):
        chunk = policy.infer(_obs(data, i))
        assert chunk.shape == (CFG.chunk, CFG.action_dim) and chunk.dtype == np.float32
        errors.append(np.abs(chunk - data.actions[i]).mean())
    spread = np.abs(data.actions - data.actions.mean(axis=0)).mean()
    print(f"\nmean abs error {np.mean(errors):.3f} vs spread of the training chunks {spread:.3f}")
    assert np.mean(errors) < 0.25 * spread
    assert abs(policy.infer(_obs(data, 0)).mean() - 50.0) < 5.0  # un-normalised, not around 0


def test_same_seed_same_chunks_and_metadata(trained):
    checkpoint, data = trained
    a, b = FlowPolicy(checkpoint, seed=3), FlowPolicy(checkpoint, seed=3)
    first = [a.infer(_obs(data, 0)) for _ in range(2)]
    assert all(np.array_equal(x, b.infer(_obs(data, 0))) for x in first)
    assert not np.array_equal(first[0], first[1])  # fresh noise per chunk
    a.reset()
    assert np.array_equal(a.infer(_obs(data, 0)), first[0])
    a.reset(seed=4)
    assert not np.array_equal(a.infer(_obs(data, 0)), first[0])
    meta = a.metadata
    assert isinstance(a, Policy)
    assert (meta.chunk_size, meta.action_dim, meta.control_hz) == (CFG.chunk, 14, 60.0)
    assert meta.extra["flow_steps"] == 10 and meta.extra["seed"] == 4 and meta.extra["train_step"] == 500
    assert meta.extra["cameras"] == [] and "last.pt@500" in meta.name
    assert FlowPolicy(checkpoint, steps=2).metadata.extra["flow_steps"] == 2


def test_chunk_runner_drives_the_trained_policy(trained):
    checkpoint, data = trained
    policy = FlowPolicy(checkpoint, seed=5)
    expected = FlowPolicy(checkpoint, seed=5).infer(_obs(data, 1))
    runner = ChunkRunner(policy)
    try:
        runner.reset(hold_action=np.zeros(14))
        assert runner.prime(_obs(data, 1), timeout_s=30.0)
        steps = [runner.step(_obs(data, 1)) for _ in range(CFG.chunk // 2)]
    finally:
        runner.close()
    assert not any(s.held for s in steps)
    np.testing.assert_allclose([s.action for s in steps], expected[: CFG.chunk // 2], rtol=1e-6)
    assert runner.stats.failures == 0


def test_bad_observations_get_a_reason(trained):
    checkpoint, data = trained
    policy = FlowPolicy(checkpoint)
    with pytest.raises(BadObservation, match="state"):
        policy.infer({"privileged": data.privileged[0]})
    with pytest.raises(BadObservation, match="shape"):
        policy.infer({"state": data.state[0][:3], "privileged": data.privileged[0]})
    nan_state = data.state[0].copy()
    nan_state[1] = np.nan
    with pytest.raises(BadObservation, match="non-finite"):
        policy.infer({"state": nan_state, "privileged": data.privileged[0]})
    with pytest.raises(CheckpointNotFound):
        FlowPolicy(checkpoint.parent / "missing.pt")


def test_camera_policy_takes_images_under_either_key(tmp_path):
    cfg = named_config("tiny", cameras=("overhead",))
    data = SyntheticChunks(cfg, 4)
    ckpt = Trainer(cfg, TrainConfig(steps=1, batch_size=2), data, tmp_path).fit().checkpoint
    policy = FlowPolicy(ckpt, seed=1)
    image = np.zeros((48, 64, 3), dtype=np.uint8)  # another size than training: resized by the encoder
    obs = {"state": data.state[0], "privileged": data.privileged[0]}
    a = policy.infer({**obs, "images": {"overhead": image}})
    policy.reset()
    b = policy.infer({**obs, "cameras": {"overhead": image}})
    assert a.shape == (cfg.chunk, 14) and np.array_equal(a, b)
    with pytest.raises(BadObservation, match="overhead"):
        policy.infer({**obs, "images": {"left_wrist": image}})
    with pytest.raises(BadObservation, match="uint8"):
        policy.infer({**obs, "images": {"overhead": image.astype(np.float32)}})


def test_noise_scale_zero_samples_the_same_chunk_whatever_the_seed(trained):
    path, data = trained
    a = FlowPolicy(path, seed=1, noise_scale=0.0).infer(_obs(data, 0))
    b = FlowPolicy(path, seed=2, noise_scale=0.0).infer(_obs(data, 0))
    np.testing.assert_array_equal(a, b)
    c = FlowPolicy(path, seed=1).infer(_obs(data, 0))
    d = FlowPolicy(path, seed=2).infer(_obs(data, 0))
    assert not np.array_equal(c, d)  # the default draws Gaussian noise from the seed
    assert FlowPolicy(path, noise_scale=0.0).metadata.extra["noise_scale"] == 0.0
    with pytest.raises(Exception, match="noise_scale"):
        FlowPolicy(path, noise_scale=-1.0)
