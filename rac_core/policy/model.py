"""The multimodal diffusion transformer (MM-DiT) that predicts the flow velocity of an action chunk.

Two token streams, each with its own weights in every block (Esser et al. 2024, "Scaling
rectified flow transformers"; the paper's appendix A):

- the **observation stream**: one token per camera (a torchvision ResNet trunk per camera,
  global-average-pooled, projected to ``hidden``), one proprioceptive token (MLP of the
  normalised state q_t) and, when configured, one privileged-state token (MLP of the object
  state the simulator knows);
- the **action stream**: one token per chunk step, a linear embedding of the noised chunk
  x_tau plus a learned position embedding.

Every block normalises each stream, modulates it with shift/scale from the flow time's
embedding (adaptive layer norm, zero-initialised as in DiT's adaLN-Zero), computes per-stream
q/k/v, runs *one* attention over the two sequences joined, and then applies per-stream output
projections and MLPs with gated residuals. In the last block the observation stream only
contributes keys and values (its outputs would never be read), as in SD3. A final adaLN +
linear head maps each action token to its 14-D velocity.

Inputs are already normalised (see ``normalize.py``) except images, which arrive as uint8
``(B, H, W, 3)`` exactly as cameras deliver them; the encoder resizes and applies the ImageNet
normalisation itself so training and inference share one path.
"""

from __future__ import annotations

from collections.abc import Mapping

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from rac_core.policy.config import PolicyConfig
from rac_core.policy.inputs import (  # noqa: F401  (BadObservation, MissingVisionWeights: re-exported)
    BadObservation,
    MissingVisionWeights,
    camera_encoders,
    check_noised_chunk,
    observation_inputs,
    timestep_embedding,
)
from rac_core.policy.mlp_head import FlowMLP


def _modulate(x: Tensor, shift: Tensor, scale: Tensor) -> Tensor:
    return x * (1.0 + scale[:, None, :]) + shift[:, None, :]


def _mlp2(inputs: int, hidden: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(inputs, hidden), nn.SiLU(), nn.Linear(hidden, hidden))


class _GeGLU(nn.Module):
    def __init__(self, hidden: int, inner: int):
        super().__init__()
        self.gate_up = nn.Linear(hidden, 2 * inner)
        self.down = nn.Linear(inner, hidden)

    def forward(self, x: Tensor) -> Tensor:
        gate, up = self.gate_up(x).chunk(2, dim=-1)
        return self.down(F.gelu(gate, approximate="tanh") * up)


def _mlp(kind: str, hidden: int, ratio: float) -> nn.Module:
    inner = int(round(hidden * ratio))
    if kind == "geglu":
        return _GeGLU(hidden, inner)
    return nn.Sequential(nn.Linear(hidden, inner), nn.GELU(approximate="tanh"), nn.Linear(inner, hidden))


class StreamLayer(nn.Module):
    """One stream's weights inside an MM-DiT block: adaLN, q/k/v, output projection, MLP.

    ``pre_only`` keeps only what produces keys and values (used for the observation stream
    of the last block, whose outputs nothing reads).
    """

    def __init__(self, hidden: int, heads: int, mlp_ratio: float, mlp: str, pre_only: bool = False):
        super().__init__()
        self.heads = heads
        self.pre_only = pre_only
        self.modulation = nn.Linear(hidden, (2 if pre_only else 6) * hidden)
        self.norm1 = nn.LayerNorm(hidden, elementwise_affine=False, eps=1e-6)
        # Only keys and values of a pre-only stream are read, so it has no query weights.
        self.qkv = nn.Linear(hidden, (2 if pre_only else 3) * hidden)
        head_dim = hidden // heads
        self.q_norm = None if pre_only else nn.RMSNorm(head_dim, eps=1e-6)
        self.k_norm = nn.RMSNorm(head_dim, eps=1e-6)
        if not pre_only:
            self.proj = nn.Linear(hidden, hidden)
            self.norm2 = nn.LayerNorm(hidden, elementwise_affine=False, eps=1e-6)
            self.mlp = _mlp(mlp, hidden, mlp_ratio)

    def pre_attention(self, x: Tensor, c: Tensor) -> tuple[Tensor | None, Tensor, Tensor, tuple[Tensor, ...]]:
        """Queries (None for a pre-only stream), keys, values ``(B, heads, N, head_dim)`` and the
        remaining modulation (gates, shift and scale of the MLP branch)."""
        mods = self.modulation(F.silu(c)).chunk(2 if self.pre_only else 6, dim=-1)
        h = _modulate(self.norm1(x), mods[0], mods[1])
        b, n, d = h.shape
        parts = self.qkv(h).view(b, n, -1, self.heads, d // self.heads).permute(2, 0, 3, 1, 4)
        # Under autocast the norms may return float32 while v stays bfloat16; attention wants one dtype.
        if self.pre_only:
            k, v = parts
            return None, self.k_norm(k).to(v.dtype), v, mods[2:]
        q, k, v = parts
        return self.q_norm(q).to(v.dtype), self.k_norm(k).to(v.dtype), v, mods[2:]

    def post_attention(self, x: Tensor, attended: Tensor, mods: tuple[Tensor, ...]) -> Tensor:
        gate1, shift2, scale2, gate2 = mods
        x = x + gate1[:, None, :] * self.proj(attended)
        return x + gate2[:, None, :] * self.mlp(_modulate(self.norm2(x), shift2, scale2))


class MMDiTBlock(nn.Module):
    """Observation and action streams with separate weights, joined for one attention."""

    def __init__(self, hidden: int, heads: int, mlp_ratio: float, mlp: str, last: bool):
        super().__init__()
        self.obs = StreamLayer(hidden, heads, mlp_ratio, mlp, pre_only=last)
        self.act = StreamLayer(hidden, heads, mlp_ratio, mlp)

    def forward(self, obs: Tensor, act: Tensor, c: Tensor) -> tuple[Tensor, Tensor]:
        qo, ko, vo, mo = self.obs.pre_attention(obs, c)
        qa, ka, va, ma = self.act.pre_attention(act, c)
        k = torch.cat([ko, ka], dim=2)
        v = torch.cat([vo, va], dim=2)
        b, n_act, d = act.shape
        if self.obs.pre_only:
            out_a = F.scaled_dot_product_attention(qa, k, v)
            out_a = out_a.transpose(1, 2).reshape(b, n_act, d)
            return obs, self.act.post_attention(act, out_a, ma)
        out = F.scaled_dot_product_attention(torch.cat([qo, qa], dim=2), k, v)
        out = out.transpose(1, 2).reshape(b, -1, d)
        n_obs = obs.shape[1]
        obs = self.obs.post_attention(obs, out[:, :n_obs], mo)
        act = self.act.post_attention(act, out[:, n_obs:], ma)
        return obs, act


class FinalLayer(nn.Module):
    """adaLN + linear head from action tokens to per-step velocity."""

    def __init__(self, hidden: int, action_dim: int):
        super().__init__()
        self.modulation = nn.Linear(hidden, 2 * hidden)
        self.norm = nn.LayerNorm(hidden, elementwise_affine=False, eps=1e-6)
        self.out = nn.Linear(hidden, action_dim)

    def forward(self, x: Tensor, c: Tensor) -> Tensor:
        shift, scale = self.modulation(F.silu(c)).chunk(2, dim=-1)
        return self.out(_modulate(self.norm(x), shift, scale))


class FlowMMDiT(nn.Module):
    """Velocity field v(tau, o, x_tau) of the flow-matching action-chunk policy.

    ``forward(observation, x_tau, tau)`` takes a batch of normalised observations
    (``{"state": (B, S), "privileged": (B, P), "images": {camera: uint8 (B, H, W, 3)}}``),
    noised chunks ``(B, H, action_dim)`` and flow times ``(B,)`` in [0, 1], and returns the
    velocity ``(B, H, action_dim)``. For sampling, ``encode_observation`` runs the encoders
    once and ``velocity`` is called once per Euler step.
    """

    def __init__(self, config: PolicyConfig):
        super().__init__()
        self.config = config
        h = config.hidden
        self.encoders = camera_encoders(config)
        self.proprio = _mlp2(config.state_dim, h)
        self.privileged = _mlp2(config.privileged_dim, h) if config.privileged_dim else None
        self.time_embed = _mlp2(config.time_frequencies, h)
        self.action_in = nn.Linear(config.action_dim, h)
        self.obs_pos = nn.Parameter(torch.zeros(1, config.observation_tokens, h))
        self.action_pos = nn.Parameter(torch.zeros(1, config.chunk, h))
        self.blocks = nn.ModuleList(
            MMDiTBlock(h, config.heads, config.mlp_ratio, config.mlp, last=(i == config.depth - 1))
            for i in range(config.depth)
        )
        self.final = FinalLayer(h, config.action_dim)
        self._init_weights()

    def _init_weights(self) -> None:
        def transformer_linear(module: nn.Module) -> None:
            if isinstance(module, nn.Linear):
                nn.init.xavier_uniform_(module.weight)
                nn.init.zeros_(module.bias)

        for part in (self.proprio, self.privileged, self.action_in, self.blocks, self.final):
            if part is not None:
                part.apply(transformer_linear)
        for enc in self.encoders.values():
            transformer_linear(enc.proj)
        nn.init.normal_(self.time_embed[0].weight, std=0.02)
        nn.init.normal_(self.time_embed[2].weight, std=0.02)
        nn.init.normal_(self.obs_pos, std=0.02)
        nn.init.normal_(self.action_pos, std=0.02)
        # adaLN-Zero: every block starts as the identity, the head outputs zero velocity.
        for block in self.blocks:
            for stream in (block.obs, block.act):
                nn.init.zeros_(stream.modulation.weight)
                nn.init.zeros_(stream.modulation.bias)
        nn.init.zeros_(self.final.modulation.weight)
        nn.init.zeros_(self.final.modulation.bias)
        nn.init.zeros_(self.final.out.weight)
        nn.init.zeros_(self.final.out.bias)

    def encode_observation(self, observation: Mapping[str, object]) -> Tensor:
        """Observation tokens ``(B, observation_tokens, hidden)`` before the transformer."""
        vectors = observation_inputs(self.config, observation)
        images = observation.get("images") or {}
        tokens = [encoder(images[cam]) for cam, encoder in self.encoders.items()]
        tokens.append(self.proprio(vectors[0]))
        if self.privileged is not None:
            tokens.append(self.privileged(vectors[1]))
        return torch.stack(tokens, dim=1) + self.obs_pos

    def velocity(self, obs_tokens: Tensor, x_tau: Tensor, tau: Tensor) -> Tensor:
        """Velocity ``(B, H, action_dim)`` at the noised chunk ``x_tau`` and flow time ``tau``."""
        cfg = self.config
        check_noised_chunk(cfg, x_tau)
        c = self.time_embed(timestep_embedding(tau, cfg.time_frequencies).to(x_tau.dtype))
        obs = obs_tokens
        act = self.action_in(x_tau) + self.action_pos
        for block in self.blocks:
            obs, act = block(obs, act, c)
        return self.final(act, c)

    def forward(self, observation: Mapping[str, object], x_tau: Tensor, tau: Tensor) -> Tensor:
        return self.velocity(self.encode_observation(observation), x_tau, tau)


def build_model(config: PolicyConfig) -> nn.Module:
    """The network of ``config`` (``FlowMMDiT``, or ``FlowMLP`` for ``action_head="mlp"``) with
    fresh (or locally loaded encoder) weights."""
    if config.action_head == "mlp":
        return FlowMLP(config)
    return FlowMMDiT(config)
