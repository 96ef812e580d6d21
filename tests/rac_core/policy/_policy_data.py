"""Synthetic action-chunk datasets for the policy tests (also imported by the DDP worker script)."""

from __future__ import annotations

import numpy as np
from torch.utils.data import Dataset

from rac_core.policy.config import PolicyConfig


class SyntheticChunks(Dataset):
    """Samples in the trainer's format whose actions are a fixed function of the observation.

    ``padded`` samples have their last ``pad`` steps marked as padding; those steps hold
    ``pad_value`` so a test can check they never influence training.
    """

    def __init__(
        self,
        config: PolicyConfig,
        size: int = 16,
        *,
        seed: int = 0,
        pad: int = 0,
        pad_value: float | None = None,
        offset: float = 0.0,
        scale: float = 1.0,
    ):
        rng = np.random.default_rng(seed)
        h, a = config.chunk, config.action_dim
        self.config = config
        self.state = rng.normal(size=(size, config.state_dim)).astype(np.float32)
        self.privileged = rng.normal(size=(size, config.privileged_dim)).astype(np.float32)
        mix = rng.normal(size=(config.state_dim, a)).astype(np.float32) / np.sqrt(config.state_dim)
        ramp = np.linspace(0.0, 1.0, h, dtype=np.float32)[:, None]
        base = self.state @ mix
        self.actions = (offset + scale * (base[:, None, :] * (1.0 + ramp))).astype(np.float32)
        self.mask = np.ones((size, h), dtype=bool)
        if pad:
            self.mask[1::2, h - pad :] = False
            fill = self.actions[1::2, h - pad - 1 : h - pad] if pad_value is None else pad_value
            self.actions[1::2, h - pad :] = fill
        self.images = {
            cam: rng.integers(0, 256, size=(size, *config.image_size, 3), dtype=np.uint8)
            for cam in config.cameras
        }
        self.reads: list[int] = []

    def __len__(self) -> int:
        return len(self.state)

    def lowdim(self, i: int) -> dict:
        """The sample without images (read by the normalisation statistics; not recorded)."""
        sample = self._sample(i)
        sample.pop("images")
        return sample

    def __getitem__(self, i: int) -> dict:
        self.reads.append(i)
        return self._sample(i)

    def _sample(self, i: int) -> dict:
        sample = {
            "state": self.state[i],
            "actions": self.actions[i],
            "action_mask": self.mask[i],
            "images": {cam: imgs[i] for cam, imgs in self.images.items()},
        }
        if self.config.privileged_dim:
            sample["privileged"] = self.privileged[i]
        return sample


class Crash(RuntimeError):
    """What ``crash_at`` raises: a training process dying mid-run."""


def crash_at(step: int):
    """A progress callback that raises ``Crash`` when training reports ``step``."""

    def progress(p) -> None:
        if p.step == step:
            raise Crash(f"crashed at step {step}")

    return progress
