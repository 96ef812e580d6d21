"""Checkpoint files of the flow-matching policy: atomic writes and a safe, checked read.

A checkpoint holds everything needed to resume training or to serve: the format tag
(``CHECKPOINT_FORMAT``), policy and training configs, normalisation statistics, model and
optimizer state, step. The trainer keeps the newest one of a run in ``LAST_CHECKPOINT``.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch

from rac_core.errors import InvalidInput, NotFound

CHECKPOINT_FORMAT = "rac-flow-policy/1"
LAST_CHECKPOINT = "last.pt"


class CheckpointNotFound(NotFound):
    """No checkpoint file at the given path."""


class BadCheckpoint(InvalidInput):
    """A file that is not a checkpoint of this policy format."""


def save_checkpoint(path: str | os.PathLike[str], payload: Mapping[str, Any]) -> Path:
    """Write ``payload`` atomically: a temporary file in the same folder, fsync, then rename.

    A crash at any point leaves either the previous checkpoint or the new one, never a torn file.
    """
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = target.with_name(f".{target.name}.{os.getpid()}.tmp")
    try:
        with open(tmp, "wb") as f:
            torch.save(dict(payload), f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, target)
    finally:
        if tmp.exists():
            tmp.unlink()
    try:
        dir_fd = os.open(target.parent, os.O_RDONLY)
    except OSError:  # pragma: no cover - platforms without directory fds
        return target
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)
    return target


def load_checkpoint(path: str | os.PathLike[str], map_location: Any = "cpu") -> dict[str, Any]:
    """Read a checkpoint (tensors and plain Python only; never unpickles arbitrary objects)."""
    file = Path(path)
    if not file.is_file():
        raise CheckpointNotFound(f"checkpoint not found: {file}", path=str(file))
    try:
        payload = torch.load(file, map_location=map_location, weights_only=True)
    except Exception as exc:  # torch raises several types for corrupt or foreign files
        raise BadCheckpoint(f"cannot read checkpoint {file}: {exc}", path=str(file)) from exc
    if not isinstance(payload, dict) or payload.get("format") != CHECKPOINT_FORMAT:
        raise BadCheckpoint(f"{file} is not a {CHECKPOINT_FORMAT} checkpoint", path=str(file))
    return payload
