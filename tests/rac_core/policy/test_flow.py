"""Conditional flow matching: the loss, masking, the Euler sampler, overfitting a few chunks."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from rac_core.errors import InvalidInput
from rac_core.policy.config import named_config
from rac_core.policy.flow import flow_matching_loss, sample_chunk
from rac_core.policy.model import FlowMMDiT


def _obs(cfg, b: int, seed: int = 0) -> dict:
    g = torch.Generator().manual_seed(seed)
    return {
        "state": torch.randn(b, cfg.state_dim, generator=g),
        "privileged": torch.randn(b, cfg.privileged_dim, generator=g),
    }


class _StraightToTarget(nn.Module):
    """A known velocity field: v = (A - x) / (1 - tau) carries any x_tau exactly to A at tau = 1."""

    def __init__(self, config, target: torch.Tensor):
        super().__init__()
        self.config = config
        self.target = target

    def encode_observation(self, observation):
        return observation["state"][:, None, :]

    def velocity(self, obs_tokens, x, tau):
        return (self.target - x) / (1.0 - tau)[:, None, None]


def test_tiny_model_overfits_a_handful_of_chunks():
    torch.manual_seed(0)
    cfg = named_config("tiny")
    model = FlowMMDiT(cfg)
    obs = _obs(cfg, 4)
    chunks = torch.randn(4, cfg.chunk, cfg.action_dim, generator=torch.Generator().manual_seed(5))
    reps = 4  # a batch of 16 = each chunk four times, with different noise and tau
    big_obs = {k: v.repeat(reps, 1) for k, v in obs.items()}
    big_chunks = chunks.repeat(reps, 1, 1)
    untrained = sample_chunk(model, obs, generator=torch.Generator().manual_seed(1))
    optimizer = torch.optim.AdamW(model.parameters(), lr=2e-3)
    gen = torch.Generator().manual_seed(0)
    losses = []
    for _ in range(900):
        loss = flow_matching_loss(model, big_obs, big_chunks, generator=gen)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        losses.append(loss.item())
    first, last = sum(losses[:20]) / 20, sum(losses[-100:]) / 100
    print(f"\nflow-matching loss: first 20 steps {first:.3f}, last 100 steps {last:.4f}")
    assert last < 0.08 * first
    model.eval()
    sampled = sample_chunk(model, obs, generator=torch.Generator().manual_seed(1))
    err_trained = (sampled - chunks).pow(2).mean().item()
    err_untrained = (untrained - chunks).pow(2).mean().item()
    print(f"chunk MSE after sampling: untrained {err_untrained:.3f}, trained {err_trained:.4f}")
    assert err_untrained > 1.0  # noise plus the chunk's own variance
    assert err_trained < 0.02  # the 10-step sampler reproduces each memorised chunk


def test_sampler_shapes_and_seeded_determinism():
    cfg = named_config("tiny")
    model = FlowMMDiT(cfg).eval()
    for p in model.final.parameters():  # give the fresh model a non-zero field
        nn.init.normal_(p, std=0.3)
    obs = _obs(cfg, 5)
    a = sample_chunk(model, obs, generator=torch.Generator().manual_seed(7))
    b = sample_chunk(model, obs, generator=torch.Generator().manual_seed(7))
    c = sample_chunk(model, obs, generator=torch.Generator().manual_seed(8))
    assert a.shape == (5, cfg.chunk, cfg.action_dim)
    assert torch.equal(a, b)
    assert not torch.allclose(a, c)
    # One generator drawn twice gives two different chunks, reproducible as a sequence.
    g1, g2 = torch.Generator().manual_seed(3), torch.Generator().manual_seed(3)
    first = [sample_chunk(model, obs, generator=g1) for _ in range(2)]
    second = [sample_chunk(model, obs, generator=g2) for _ in range(2)]
    assert not torch.equal(first[0], first[1])
    assert all(torch.equal(x, y) for x, y in zip(first, second, strict=True))
    with pytest.raises(InvalidInput):
        sample_chunk(model, obs, steps=0)


def test_euler_sampler_integrates_from_tau_zero_to_one_in_the_given_number_of_steps():
    cfg = named_config("tiny")
    target = torch.randn(2, cfg.chunk, cfg.action_dim)
    field = _StraightToTarget(cfg, target)
    noise = torch.randn(2, cfg.chunk, cfg.action_dim)
    for steps in (1, 3, 10):
        out = sample_chunk(field, _obs(cfg, 2), steps=steps, noise=noise)
        torch.testing.assert_close(out, target, atol=1e-5, rtol=1e-5)

    class Constant(_StraightToTarget):
        def velocity(self, obs_tokens, x, tau):
            return torch.ones_like(x) * (1.0 + tau[:, None, None])  # dx/dtau = 1 + tau

    # Explicit Euler on dx/dtau = 1 + tau over [0, 1] with n steps adds 1 + (n - 1) / (2n).
    out = sample_chunk(Constant(cfg, target), _obs(cfg, 2), steps=4, noise=noise)
    torch.testing.assert_close(out, noise + 1.0 + 3 / 8)


def test_loss_is_the_flow_matching_regression_and_ignores_masked_steps():
    cfg = named_config("tiny")
    model = FlowMMDiT(cfg)
    for p in model.final.parameters():
        nn.init.normal_(p, std=0.3)
    obs = _obs(cfg, 3)
    actions = torch.randn(3, cfg.chunk, cfg.action_dim)
    noise = torch.randn(3, cfg.chunk, cfg.action_dim)
    tau = torch.tensor([0.1, 0.5, 0.9])
    loss = flow_matching_loss(model, obs, actions, noise=noise, tau=tau)
    x_tau = (1 - tau[:, None, None]) * noise + tau[:, None, None] * actions
    expected = (model(obs, x_tau, tau) - (actions - noise)).pow(2).mean()
    torch.testing.assert_close(loss, expected)

    mask = torch.ones(3, cfg.chunk, dtype=torch.bool)
    mask[1, -3:] = False
    mask[2, -1:] = False
    masked = flow_matching_loss(model, obs, actions, mask, noise=noise, tau=tau)
    per_step = (model(obs, x_tau, tau) - (actions - noise)).pow(2).mean(dim=-1)
    torch.testing.assert_close(masked, per_step[mask].mean())
    assert not torch.allclose(masked, loss)
    # A padded step's target error counts for nothing, however large it is.
    target_shift = torch.zeros_like(actions)
    target_shift[~mask] = 100.0
    shifted = flow_matching_loss(
        lambda o, x, t: model(o, x, t) + target_shift, obs, actions, mask, noise=noise, tau=tau
    )
    torch.testing.assert_close(shifted, masked)
