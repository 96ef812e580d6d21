"""Per-feature normalisation statistics: exact, streaming, mask-aware, safe on constant features."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from rac_core.errors import InvalidInput
from rac_core.policy.normalize import Normalizer, compute_stats


def _samples(rng, n=50, chunk=5, pad_every=3):
    out = []
    for i in range(n):
        actions = rng.normal(loc=[2.0, -1.0, 7.0], scale=[0.5, 3.0, 1e-9], size=(chunk, 3))
        actions[:, 2] = 7.0  # a gripper that never moves
        mask = np.ones(chunk, dtype=bool)
        if i % pad_every == 0:
            mask[-2:] = False
            actions[-2:] = 1e6  # padding content must not reach the statistics
        out.append(
            {
                "state": rng.normal(loc=10.0, scale=2.0, size=4),
                "privileged": np.array([rng.uniform(-1, 3), 0.25]),
                "actions": actions,
                "action_mask": mask,
            }
        )
    return out


def test_statistics_match_numpy_over_real_steps_only():
    rng = np.random.default_rng(0)
    samples = _samples(rng)
    norm = compute_stats(samples)
    states = np.stack([s["state"] for s in samples])
    real = np.concatenate([s["actions"][s["action_mask"]] for s in samples])
    np.testing.assert_allclose(norm.stats["state"].mean, states.mean(0), rtol=1e-12)
    np.testing.assert_allclose(norm.stats["state"].std, states.std(0), rtol=1e-10)
    np.testing.assert_allclose(norm.stats["actions"].mean, real.mean(0), rtol=1e-12)
    np.testing.assert_allclose(norm.stats["actions"].max, real.max(0))
    assert norm.stats["actions"].count == len(real)
    assert norm.stats["actions"].max.max() < 100  # no padded 1e6 leaked in


@pytest.mark.parametrize("mode", ["mean_std", "min_max"])
def test_round_trip_and_constant_features(mode):
    rng = np.random.default_rng(1)
    samples = _samples(rng)
    norm = compute_stats(samples, mode=mode)
    actions = np.concatenate([s["actions"][s["action_mask"]] for s in samples]).astype(np.float32)
    z = norm.normalize("actions", actions)
    assert np.isfinite(z).all()
    np.testing.assert_allclose(z[:, 2], 0.0, atol=1e-6)  # the constant gripper maps to 0, no division by 0
    np.testing.assert_allclose(norm.unnormalize("actions", z), actions, rtol=1e-5, atol=1e-4)
    noisy = z + np.random.default_rng(5).normal(scale=0.1, size=z.shape).astype(np.float32)
    back = norm.unnormalize("actions", torch.from_numpy(noisy))
    assert torch.all(back[:, 2] == 7.0)  # a sampled chunk keeps the constant feature exactly
    if mode == "min_max":
        assert z[:, :2].min() >= -1 - 1e-6 and z[:, :2].max() <= 1 + 1e-6
    else:
        np.testing.assert_allclose(z[:, :2].mean(0), 0.0, atol=1e-5)
        np.testing.assert_allclose(z[:, :2].std(0), 1.0, atol=1e-4)
    priv = torch.tensor([[0.5, 0.25]], dtype=torch.float32)
    assert norm.normalize("privileged", priv)[0, 1].item() == pytest.approx(0.0, abs=1e-6)
    again = Normalizer.from_dict(norm.to_dict())
    np.testing.assert_allclose(again.normalize("actions", actions), z)


def test_bad_training_data_is_refused():
    rng = np.random.default_rng(2)
    samples = _samples(rng, n=3)
    samples[1]["state"] = np.array([1.0, np.nan, 0.0, 0.0])
    with pytest.raises(InvalidInput, match="non-finite"):
        compute_stats(samples)
    with pytest.raises(InvalidInput, match="state"):
        compute_stats([{"actions": np.zeros((2, 3))}])
    with pytest.raises(InvalidInput, match="no normalisation statistics"):
        compute_stats(_samples(rng, n=3)).normalize("velocity", np.zeros(3))


def _tool_down_with_a_few_tilts(rng, n=4_000, tilted=8):
    """Rotation-axis actions as an on-policy round gives them: exactly 0 (tool down) but in a few
    corrections that tilt the tool by up to 0.3 rad; beside them a bell-curved position."""
    rx = np.zeros(n)
    rx[rng.choice(n, tilted, replace=False)] = rng.uniform(0.1, 0.3, tilted)
    position = rng.normal(0.4, 0.05, n)
    return [{"state": np.array([p]), "actions": np.array([[p, r]])} for p, r in zip(position, rx, strict=True)]


def test_a_bound_keeps_a_rarely_moved_feature_from_dwarfing_the_others():
    samples = _tool_down_with_a_few_tilts(np.random.default_rng(3))
    actions = np.concatenate([s["actions"] for s in samples]).astype(np.float32)
    plain = compute_stats(samples).normalize("actions", actions)
    assert np.abs(plain[:, 1]).max() > 20  # the few tilts lie tens of units out: they dominate a squared loss

    bounded = compute_stats(samples, bound=10.0)
    z = bounded.normalize("actions", actions)
    assert np.abs(z[:, 1]).max() <= 10.0 + 1e-5
    np.testing.assert_allclose(z[:, 0], plain[:, 0])  # the bell-curved position keeps its std
    np.testing.assert_allclose(bounded.unnormalize("actions", z), actions, rtol=1e-5, atol=1e-6)
    again = Normalizer.from_dict(bounded.to_dict())  # the checkpoint's normaliser applies the same bound
    np.testing.assert_allclose(again.normalize("actions", actions), z)
    old = bounded.to_dict()
    del old["bound"]  # a checkpoint written before the bound existed
    np.testing.assert_allclose(Normalizer.from_dict(old).normalize("actions", actions), plain)
    with pytest.raises(InvalidInput, match="bound must be positive"):
        compute_stats(samples, bound=0.0)
