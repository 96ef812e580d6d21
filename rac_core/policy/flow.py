"""Conditional flow matching: the training loss and the Euler sampler.

With noise x0 ~ N(0, I) and a ground-truth chunk A, the interpolant at flow time tau in [0, 1]
is ``x_tau = (1 - tau) x0 + tau A``; its velocity is ``A - x0``. The network learns
``v(tau, o, x_tau)`` by regressing that velocity (Lipman et al. 2022; the paper's eq. 1):

    L = E_{tau, x0} || v(tau, o, x_tau) - (A - x0) ||^2

averaged over the chunk steps the action mask marks as real (padded steps at episode and
segment ends carry no target). Sampling integrates dx/dtau = v from tau = 0 (noise) to
tau = 1 (actions) with ``steps`` explicit Euler steps (10 in the paper).
"""

from __future__ import annotations

from collections.abc import Mapping

import torch
from torch import Tensor, nn

from rac_core.errors import InvalidInput


def masked_mean(per_step: Tensor, mask: Tensor | None) -> Tensor:
    """Mean of ``per_step`` ``(B, H)`` over the steps where ``mask`` ``(B, H)`` is true."""
    if mask is None:
        return per_step.mean()
    weights = mask.to(per_step.dtype)
    return (per_step * weights).sum() / weights.sum().clamp_min(1.0)


def flow_matching_loss(
    model: nn.Module,
    observation: Mapping[str, object],
    actions: Tensor,
    action_mask: Tensor | None = None,
    *,
    generator: torch.Generator | None = None,
    noise: Tensor | None = None,
    tau: Tensor | None = None,
) -> Tensor:
    """The conditional flow-matching loss of one batch (a scalar tensor).

    ``actions`` is the normalised chunk ``(B, H, action_dim)``; ``action_mask`` ``(B, H)``
    is true for real steps. Noise and flow times are drawn from ``generator`` (on the CPU, so
    a seed gives the same draw on any device) unless given explicitly.
    """
    if actions.ndim != 3:
        raise InvalidInput(f"actions must be (B, H, action_dim), got {tuple(actions.shape)}")
    b = actions.shape[0]
    if noise is None:
        noise = torch.randn(actions.shape, generator=generator, dtype=torch.float32)
    if tau is None:
        tau = torch.rand((b,), generator=generator, dtype=torch.float32)
    noise = noise.to(device=actions.device, dtype=actions.dtype)
    tau = tau.to(device=actions.device, dtype=actions.dtype)
    t = tau[:, None, None]
    x_tau = (1.0 - t) * noise + t * actions
    target = actions - noise
    v = model(observation, x_tau, tau)
    per_step = (v.float() - target.float()).pow(2).mean(dim=-1)
    return masked_mean(per_step, action_mask)


@torch.no_grad()
def sample_chunk(
    model: nn.Module,
    observation: Mapping[str, object],
    *,
    steps: int | None = None,
    generator: torch.Generator | None = None,
    noise: Tensor | None = None,
) -> Tensor:
    """Integrate the learned flow from Gaussian noise: a normalised chunk ``(B, H, action_dim)``.

    ``model`` is a ``FlowMMDiT`` (the observation is encoded once, then ``steps`` Euler
    steps of ``velocity``). The starting noise comes from ``generator`` on the CPU, so the
    same seed gives the same chunk whatever the device.
    """
    cfg = model.config
    steps = cfg.flow_steps if steps is None else steps
    if steps < 1:
        raise InvalidInput(f"steps must be at least 1, got {steps}")
    obs_tokens = model.encode_observation(observation)
    b = obs_tokens.shape[0]
    if noise is None:
        noise = torch.randn((b, cfg.chunk, cfg.action_dim), generator=generator, dtype=torch.float32)
    x = noise.to(device=obs_tokens.device, dtype=obs_tokens.dtype)
    dt = 1.0 / steps
    for i in range(steps):
        tau = torch.full((b,), i * dt, device=x.device, dtype=x.dtype)
        x = x + dt * model.velocity(obs_tokens, x, tau)
    return x
