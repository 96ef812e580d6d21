"""``TrainConfig``: the optimisation settings of one training run, and its learning-rate schedule."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from rac_core.errors import InvalidInput
from rac_core.strict_config import refuse_unknown_keys

LR_SCHEDULES = ("constant", "cosine")


@dataclass(frozen=True)
class TrainConfig:
    """Optimisation settings of one training run (the paper: AdamW, lr 1e-4 constant, batch 512)."""

    steps: int = 10_000  # optimizer steps in total; a resumed run continues up to this count
    epochs: float = 0.0  # > 0: the run's length in passes over its dataset, which then sets steps (for_dataset); 0: steps as given
    batch_size: int = 64  # samples per optimizer step, summed over all DDP processes
    lr: float = 1e-4  # AdamW peak learning rate
    lr_schedule: str = "constant"  # "constant" (the paper) or "cosine": linear warm-up, then cosine decay to lr_min_ratio x lr at the last step
    warmup_steps: int = 0  # steps of linear warm-up from 0 to lr (both schedules)
    lr_min_ratio: float = 0.05  # final lr of the cosine schedule as a fraction of lr
    weight_decay: float = 0.01  # AdamW decoupled weight decay (torch's default)
    betas: tuple[float, float] = (0.9, 0.999)  # AdamW moment decay rates
    grad_clip: float = 0.0  # max global gradient norm; 0 disables clipping (the paper's default AdamW)
    num_workers: int = 0  # data-loader worker processes per training process (image decoding)
    log_every: int = 10  # steps between progress reports
    checkpoint_every: int = 500  # steps between checkpoints (one is always written at the end)
    seed: int = 0  # seeds the initial weights, the sample order and the flow noise
    device: str = "auto"  # "auto" (CUDA if available), "cpu", "cuda" or "cuda:N"
    bf16: bool = False  # bfloat16 autocast of the network's matmuls (CUDA, and CPUs: oneDNN's bf16 kernels); weights, loss and optimiser stay float32
    observation_noise: float = 0.0  # std of Gaussian noise added to the normalised state and privileged inputs of each training sample (targets unchanged); 0: none (the paper)
    ema_decay: float = 0.0  # > 0: the checkpoint deploys a moving average of the weights (rac_core.policy.ema); 0: the last weights (the paper)
    in_memory: bool = True  # a camera-free dataset trained by one process is read once and batched from memory

    def __post_init__(self) -> None:
        for name in ("steps", "batch_size", "log_every", "checkpoint_every"):
            if getattr(self, name) < 1:
                raise InvalidInput(f"{name} must be at least 1, got {getattr(self, name)}", field=name)
        if self.lr <= 0:
            raise InvalidInput(f"lr must be positive, got {self.lr}", field="lr")
        if self.lr_schedule not in LR_SCHEDULES:
            raise InvalidInput(
                f"lr_schedule must be one of {LR_SCHEDULES}, got {self.lr_schedule!r}", field="lr_schedule"
            )
        if self.warmup_steps < 0 or not 0.0 <= self.lr_min_ratio <= 1.0:
            raise InvalidInput("warmup_steps must be >= 0 and lr_min_ratio in [0, 1]", field="warmup_steps")
        if not self.observation_noise >= 0.0:
            raise InvalidInput(f"observation_noise must be >= 0, got {self.observation_noise}", field="observation_noise")
        if not (math.isfinite(self.epochs) and 0.0 <= self.epochs <= 1e6):
            raise InvalidInput(f"epochs must be a number in [0, 1e6], got {self.epochs}", field="epochs")
        if not 0.0 <= self.ema_decay < 1.0:
            raise InvalidInput(f"ema_decay must be in [0, 1), got {self.ema_decay}", field="ema_decay")

    def for_dataset(self, size: int) -> TrainConfig:
        """This config for a dataset of ``size`` samples: with ``epochs`` > 0, ``steps`` becomes
        ``ceil(epochs x size / batch_size)`` (at least 1), so a run is sized to its data, not to a
        fixed count that over-trains a small snapshot and under-trains a large one."""
        if self.epochs <= 0:
            return self
        return dataclasses.replace(self, steps=max(1, math.ceil(self.epochs * size / self.batch_size)))

    def lr_at(self, step: int) -> float:
        """Learning rate of optimizer step ``step`` (0-based): a pure function of the step, so a
        resumed run continues the same schedule."""
        if self.warmup_steps and step < self.warmup_steps:
            return self.lr * (step + 1) / self.warmup_steps
        if self.lr_schedule == "constant":
            return self.lr
        span = max(1, self.steps - self.warmup_steps - 1)
        frac = min(1.0, (step - self.warmup_steps) / span)
        return self.lr * (self.lr_min_ratio + (1.0 - self.lr_min_ratio) * 0.5 * (1.0 + math.cos(math.pi * frac)))

    def to_dict(self) -> dict[str, Any]:
        out = dataclasses.asdict(self)
        out["betas"] = list(self.betas)
        return out

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> TrainConfig:
        """Inverse of ``to_dict``; unknown keys are refused, so a misspelt setting fails loudly."""
        refuse_unknown_keys(cls, data, "training config")
        values = dict(data)
        if "betas" in values:
            values["betas"] = tuple(values["betas"])
        return cls(**values)
