"""What both policy networks read: the checked observation inputs, the camera encoders and the
flow-time embedding.

The MM-DiT (``model.py``) and the MLP head (``mlp_head.py``) share these, so both refuse the same
bad batches with the same ``BadObservation`` and encode images the same way; they live here so
neither network module imports the other's file for them.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from rac_core.errors import InvalidInput, NotFound
from rac_core.policy.config import PolicyConfig

_IMAGENET_MEAN = (0.485, 0.456, 0.406)
_IMAGENET_STD = (0.229, 0.224, 0.225)
_FEATURES = {"resnet18": 512, "resnet50": 2048}


class MissingVisionWeights(NotFound):
    """The local ResNet weights file named in the config does not exist."""


class BadObservation(InvalidInput):
    """An observation batch is missing a field or has the wrong shape or type."""


def timestep_embedding(tau: Tensor, frequencies: int, max_period: float = 10_000.0) -> Tensor:
    """Sinusoidal features of the flow time tau in [0, 1], shape ``(B, frequencies)``.

    tau is scaled by 1000 first so the fastest frequencies resolve differences of about one
    Euler step of a 10-step sampler, as DiT does with integer diffusion steps.
    """
    half = frequencies // 2
    exponent = -math.log(max_period) * torch.arange(half, dtype=torch.float32, device=tau.device) / half
    args = (tau.float() * 1000.0)[:, None] * torch.exp(exponent)[None, :]
    emb = torch.cat([torch.cos(args), torch.sin(args)], dim=-1)
    if frequencies % 2:
        emb = F.pad(emb, (0, 1))
    return emb


def observation_inputs(config: PolicyConfig, observation: Mapping[str, object]) -> list[Tensor]:
    """The checked ``state`` ``(B, S)`` and, when configured, ``privileged`` ``(B, P)`` tensors of a
    normalised observation batch; also checks that every configured camera is there."""
    state = observation.get("state")
    if not isinstance(state, Tensor) or state.ndim != 2 or state.shape[1] != config.state_dim:
        raise BadObservation(
            f"observation 'state' must be a (B, {config.state_dim}) tensor, got "
            f"{getattr(state, 'shape', type(state).__name__)}"
        )
    out = [state]
    if config.privileged_dim:
        priv = observation.get("privileged")
        if not isinstance(priv, Tensor) or priv.ndim != 2 or priv.shape[1] != config.privileged_dim:
            raise BadObservation(
                f"observation 'privileged' must be a (B, {config.privileged_dim}) tensor, got "
                f"{getattr(priv, 'shape', type(priv).__name__)}"
            )
        out.append(priv)
    images = observation.get("images") or {}
    for cam in config.cameras:
        if cam not in images:
            raise BadObservation(f"observation lacks camera {cam!r}; has {sorted(images)}", camera=cam)
    return out


def check_noised_chunk(config: PolicyConfig, x_tau: Tensor) -> None:
    """Refuse a noised chunk that is not ``(B, chunk, action_dim)``."""
    if x_tau.ndim != 3 or tuple(x_tau.shape[1:]) != (config.chunk, config.action_dim):
        raise BadObservation(
            f"noised chunk must be (B, {config.chunk}, {config.action_dim}), got {tuple(x_tau.shape)}"
        )


def _load_resnet_weights(trunk: nn.Module, path: str) -> None:
    file = Path(path)
    if not file.is_file():
        raise MissingVisionWeights(f"vision weights file not found: {path}", path=path)
    state = torch.load(file, map_location="cpu", weights_only=True)
    if isinstance(state, Mapping) and "state_dict" in state:
        state = state["state_dict"]
    state = {k: v for k, v in state.items() if not k.startswith("fc.")}
    trunk.load_state_dict(state, strict=True)


class CameraEncoder(nn.Module):
    """One camera's ResNet trunk (classifier removed) and its projection to a single token."""

    def __init__(self, backbone: str, hidden: int, image_size: tuple[int, int], weights: str | None):
        super().__init__()
        # Imported here, not at module level: torchvision takes seconds to import (it pulls in
        # torch._dynamo), and camera-free presets (every evaluation worker) never build a trunk.
        from torchvision.models import resnet18, resnet50

        trunk = resnet50(weights=None) if backbone == "resnet50" else resnet18(weights=None)
        trunk.fc = nn.Identity()
        if weights is not None:
            _load_resnet_weights(trunk, weights)
        self.trunk = trunk
        self.proj = nn.Linear(_FEATURES[backbone], hidden)
        self.image_size = tuple(image_size)
        self.register_buffer("mean", torch.tensor(_IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(_IMAGENET_STD).view(1, 3, 1, 1), persistent=False)

    def forward(self, images: Tensor) -> Tensor:
        """uint8 ``(B, H, W, 3)`` -> token ``(B, hidden)``."""
        if images.dtype != torch.uint8 or images.ndim != 4 or images.shape[-1] != 3:
            raise BadObservation(
                f"camera images must be uint8 (B, H, W, 3), got {images.dtype} {tuple(images.shape)}"
            )
        x = images.permute(0, 3, 1, 2).float().div_(255.0)
        if tuple(x.shape[-2:]) != self.image_size:
            x = F.interpolate(x, size=self.image_size, mode="bilinear", align_corners=False, antialias=True)
        x = (x - self.mean) / self.std
        return self.proj(self.trunk(x))


def camera_encoders(config: PolicyConfig) -> nn.ModuleDict:
    """One ``CameraEncoder`` per configured camera, each giving a ``hidden``-wide feature."""
    return nn.ModuleDict(
        {
            cam: CameraEncoder(config.vision_backbone, config.hidden, config.image_size, config.vision_weights)
            for cam in config.cameras
        }
    )
