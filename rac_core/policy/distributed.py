"""DDP for the trainer: joining the ``torchrun`` process group and picking each rank's device.

Launched under ``torchrun`` (``WORLD_SIZE`` > 1) a training process joins the process group
(gloo on the CPU, NCCL on GPUs); one process alone needs no group at all.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import torch
import torch.distributed as dist


@dataclass(frozen=True)
class DistContext:
    """This process's place in the training job (world 1, rank 0 when not launched by torchrun)."""

    world: int
    rank: int
    local_rank: int
    owns_group: bool  # we initialised the process group and must destroy it

    @property
    def active(self) -> bool:
        return self.world > 1

    def barrier(self) -> None:
        if self.active:
            dist.barrier()


def join_process_group(device_kind: str) -> DistContext:
    """Join the job's process group (``WORLD_SIZE`` > 1), or a context of one process."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return DistContext(1, 0, 0, False)
    local_rank = int(os.environ.get("LOCAL_RANK", "0"))
    owns = False
    if not dist.is_initialized():
        dist.init_process_group(backend="nccl" if device_kind == "cuda" else "gloo")
        owns = True
    return DistContext(dist.get_world_size(), dist.get_rank(), local_rank, owns)


def resolve_device(spec: str, local_rank: int) -> torch.device:
    """The device of ``TrainConfig.device`` ``spec`` for this rank (``auto``: CUDA if there is one)."""
    if spec == "auto":
        spec = "cuda" if torch.cuda.is_available() else "cpu"
    if spec == "cuda":
        return torch.device("cuda", local_rank)
    return torch.device(spec)
