"""``FlowPolicy``: a trained checkpoint behind the station's ``Policy`` interface.

``infer(observation)`` normalises the observation with the checkpoint's statistics, samples
one chunk with ``flow_steps`` Euler steps from seeded Gaussian noise, and returns it
un-normalised as a float32 array ``(H, action_dim)`` of absolute targets (a checkpoint trained
with ``action_frame="relative"`` predicts offsets from the tool pose of ``state``; they are
added back here). The noise comes from the policy's own
generator, so a policy created (or ``reset``) with the same seed returns the same sequence of
chunks for the same observations, on any device.

Observation keys: ``state`` ``(S,)``, ``privileged`` ``(P,)`` when the model uses it, and
camera images ``uint8 (H, W, 3)`` under ``images`` (or ``cameras``, the frame record's name).
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import torch

from rac_core.errors import InvalidInput
from rac_core.policy.config import PolicyConfig
from rac_core.policy.flow import sample_chunk
from rac_core.policy.model import BadObservation, build_model
from rac_core.policy.normalize import Normalizer, actions_from_policy_frame, drop_state_features
from rac_core.policy.trainer import load_checkpoint
from rac_core.runtime import Policy, PolicyMetadata


def _vector(observation: Mapping[str, Any], key: str, size: int) -> np.ndarray:
    if key not in observation:
        raise BadObservation(f"observation lacks {key!r}", key=key)
    arr = np.asarray(observation[key], dtype=np.float32)
    if arr.shape != (size,):
        raise BadObservation(f"observation {key!r} must have shape ({size},), got {arr.shape}", key=key)
    if not np.isfinite(arr).all():
        raise BadObservation(f"observation {key!r} holds non-finite values", key=key)
    return arr


PRECISIONS = ("float32", "float64")


class FlowPolicy(Policy):
    """A flow-matching MM-DiT checkpoint that returns one action chunk per observation."""

    def __init__(
        self,
        checkpoint: str | os.PathLike[str],
        *,
        device: str | torch.device = "cpu",
        seed: int = 0,
        steps: int | None = None,
        noise_scale: float = 1.0,
        precision: str = "float32",
    ):
        payload = load_checkpoint(checkpoint, map_location="cpu")
        # The encoder weights are in the checkpoint; the original weights file is not needed.
        config = PolicyConfig.from_dict(payload["policy_config"]).replace(vision_weights=None)
        model = build_model(config)
        model.load_state_dict(payload["model"])
        self._setup(
            model,
            Normalizer.from_dict(payload["normalizer"]),
            device=device,
            seed=seed,
            steps=steps,
            provenance={"checkpoint": os.fspath(checkpoint), "train_step": int(payload["step"])},
            noise_scale=noise_scale,
            precision=precision,
        )

    @classmethod
    def from_model(
        cls,
        model: torch.nn.Module,
        normalizer: Normalizer,
        *,
        device: str | torch.device = "cpu",
        seed: int = 0,
        steps: int | None = None,
        noise_scale: float = 1.0,
        precision: str = "float32",
    ) -> FlowPolicy:
        """A policy around a network already in memory (e.g. straight after training)."""
        policy = cls.__new__(cls)
        policy._setup(model, normalizer, device=device, seed=seed, steps=steps, provenance={"checkpoint": None},
                      noise_scale=noise_scale, precision=precision)
        return policy

    def _setup(
        self,
        model: torch.nn.Module,
        normalizer: Normalizer,
        *,
        device: str | torch.device,
        seed: int,
        steps: int | None,
        provenance: dict[str, Any],
        noise_scale: float = 1.0,
        precision: str = "float32",
    ) -> None:
        if not noise_scale >= 0:
            raise InvalidInput(f"noise_scale must be >= 0, got {noise_scale}", field="noise_scale")
        if precision not in PRECISIONS:
            raise InvalidInput(f"precision must be one of {PRECISIONS}, got {precision!r}", field="precision")
        self.precision = precision
        self._dtype = torch.float64 if precision == "float64" else torch.float32
        self.noise_scale = float(noise_scale)
        self.config = model.config
        self.normalizer = normalizer
        self.device = torch.device(device)
        self.steps = self.config.flow_steps if steps is None else steps
        self.model = model.to(device=self.device, dtype=self._dtype).eval()
        self.seed = seed
        self._generator = torch.Generator().manual_seed(seed)
        self._provenance = provenance
        self._extra = {
            "policy": "flow-mmdit",
            **provenance,
            "config_name": self.config.name,
            "state_dim": self.config.state_dim,
            "privileged_dim": self.config.privileged_dim,
            "cameras": list(self.config.cameras),
            "image_size": list(self.config.image_size),
            "flow_steps": self.steps,
            "noise_scale": self.noise_scale,
            "precision": self.precision,
            "action_frame": self.config.action_frame,
            "device": str(self.device),
        }

    @property
    def metadata(self) -> PolicyMetadata:
        """Chunk size, action size, control rate; checkpoint, inputs and sampler in ``extra``."""
        checkpoint = self._provenance.get("checkpoint")
        step = self._provenance.get("train_step")
        name = f"flow-mmdit[{self.config.name}]"
        if checkpoint is not None:
            name += f" {os.path.basename(checkpoint)}@{step}"
        return PolicyMetadata(
            name=name,
            chunk_size=self.config.chunk,
            action_dim=self.config.action_dim,
            control_hz=self.config.control_hz,
            extra={**self._extra, "seed": self.seed},
            request_at=self.config.request_at,
        )

    def reset(self, seed: int | None = None) -> None:
        """Restart the noise sequence (from ``seed``, or the seed given at creation).

        The runner calls this between episodes, so every episode of a seeded policy draws the
        same noise sequence and is reproducible on its own, whatever ran before it.
        """
        self.seed = self.seed if seed is None else seed
        self._generator = torch.Generator().manual_seed(self.seed)

    def new_noise_stream(self) -> torch.Generator:
        """A fresh noise generator from the policy's seed: what ``reset`` gives one rollout.

        A batched evaluation keeps one per rollout, so each rollout draws the same noise as it
        would alone (``infer_batch``).
        """
        return torch.Generator().manual_seed(self.seed)

    def _images(self, observation: Mapping[str, Any]) -> dict[str, np.ndarray]:
        images = observation.get("images", observation.get("cameras"))
        if not isinstance(images, Mapping):
            raise BadObservation(f"observation lacks camera images for {list(self.config.cameras)}")
        out = {}
        for cam in self.config.cameras:
            if cam not in images:
                raise BadObservation(f"observation lacks camera {cam!r}", camera=cam)
            img = np.asarray(images[cam])
            if img.dtype != np.uint8 or img.ndim != 3 or img.shape[-1] != 3:
                raise BadObservation(
                    f"camera {cam!r} must be uint8 (H, W, 3), got {img.dtype} {img.shape}", camera=cam
                )
            out[cam] = np.ascontiguousarray(img)
        return out

    def _batch(self, observations: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
        cfg, norm = self.config, self.normalizer
        to = {"device": self.device, "dtype": self._dtype}
        state = torch.from_numpy(np.stack([_vector(o, "state", cfg.state_dim) for o in observations]))
        batch: dict[str, Any] = {"state": drop_state_features(norm.normalize("state", state), cfg).to(**to)}
        if cfg.privileged_dim:
            priv = torch.from_numpy(np.stack([_vector(o, "privileged", cfg.privileged_dim) for o in observations]))
            batch["privileged"] = drop_state_features(norm.normalize("privileged", priv), cfg, "privileged").to(**to)
        if cfg.cameras:
            images = [self._images(o) for o in observations]
            batch["images"] = {
                cam: torch.from_numpy(np.stack([im[cam] for im in images])).to(self.device) for cam in cfg.cameras
            }
        return batch

    @torch.inference_mode()
    def infer(self, observation: Mapping[str, Any]) -> np.ndarray:
        """One action chunk ``(H, action_dim)`` float32 in the robot's action units."""
        return self.infer_batch([observation], [self._generator])[0]

    @torch.inference_mode()
    def infer_batch(self, observations: Sequence[Mapping[str, Any]],
                    streams: Sequence[torch.Generator]) -> np.ndarray:
        """One chunk per observation, ``(N, H, action_dim)`` float32, in one network call.

        ``streams[i]`` is the noise generator of observation ``i``'s rollout (see
        ``new_noise_stream``). Under ``precision="float64"`` row ``i`` of the result does not
        depend on the other rows: float32 matrix products sum in an order that depends on the
        batch size, float64 ones round to the same float32 chunk, so a rollout gives the same
        chunks alone or in a batch of any size.
        """
        if len(observations) != len(streams) or not observations:
            raise InvalidInput(f"need one noise stream per observation, got {len(streams)} for {len(observations)}")
        batch = self._batch(observations)
        cfg = self.config
        noise = torch.cat([torch.randn((1, cfg.chunk, cfg.action_dim), generator=g, dtype=torch.float32)
                           for g in streams])
        chunk = sample_chunk(self.model, batch, steps=self.steps, noise=noise * self.noise_scale)
        actions = self.normalizer.unnormalize("actions", chunk.float().cpu()).numpy()
        if self.config.action_frame != "absolute":  # offsets from the current tool pose -> targets
            state = np.stack([_vector(o, "state", cfg.state_dim) for o in observations])
            actions = actions_from_policy_frame(actions, state, self.config)
        return actions.astype(np.float32, copy=False)
