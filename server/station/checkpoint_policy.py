"""A registered checkpoint as a station's policy, known by its checkpoint id.

Every episode a policy drives records the checkpoint it came from (``Episode.policy_checkpoint_id``).
The id travels with the policy in its metadata (``extra["checkpoint_id"]``), so whoever starts an
episode (``rac collect``, the live station, the learning loop) reads it from the policy it runs,
never from a label: two files named ``last.pt`` at the same step are still two checkpoints.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from rac_core.runtime import Policy, PolicyMetadata

CHECKPOINT_ID_KEY = "checkpoint_id"  # the metadata.extra entry that names the registered checkpoint


def artifact_path(artifacts_dir: Path, stored: str | Path) -> Path:
    """Where a path stored with a checkpoint row points: a relative one lies in the artifacts
    folder (the worker stores them so), an absolute one (an imported file) is kept."""
    path = Path(stored)
    return path if path.is_absolute() else Path(artifacts_dir) / path


def checkpoint_file(db: Any, artifacts_dir: Path, checkpoint_id: int) -> Path:
    """The file of registered checkpoint ``checkpoint_id`` (NotFound for an unknown id)."""
    from storage.repositories import checkpoints

    with db.session() as session:
        return artifact_path(artifacts_dir, checkpoints.get_checkpoint(session, checkpoint_id).path)


def flow_policy(file: Path, checkpoint_id: int, **options: Any) -> Any:
    """``FlowPolicy(file, **options)`` for registered checkpoint ``checkpoint_id``.

    A row's path is any text of up to 4096 characters, so the OS may refuse even to look it up
    (a name longer than the file system's 255 bytes: ENAMETOOLONG): that is a CheckpointNotFound
    naming the checkpoint and the reason, as a missing file is, not an OSError (an API's 500).
    """
    from rac_core.policy.checkpoint import CheckpointNotFound
    from rac_core.policy.inference import FlowPolicy

    try:
        return FlowPolicy(file, **options)
    except OSError as exc:
        raise CheckpointNotFound(f"checkpoint {checkpoint_id}: its file cannot be opened ({exc.strerror or exc})",
                                 path=str(file)) from exc


def network_name(action_head: str) -> str:
    """What people call a policy network with this action head (``PolicyConfig.action_head``)."""
    return "flow-mlp" if action_head == "mlp" else "flow-mmdit"


class CheckpointPolicy(Policy):
    """The flow policy of registered checkpoint ``checkpoint_id``, with the same interface.

    ``metadata.name`` is for people (``flow-mlp[sim-cpu] checkpoint 3, step 300``);
    ``metadata.extra["checkpoint_id"]`` is its identity.
    """

    def __init__(self, policy: Any, checkpoint_id: int) -> None:
        self.policy = policy  # a rac_core.policy.inference.FlowPolicy
        self.checkpoint_id = int(checkpoint_id)
        inner = policy.metadata
        step = inner.extra.get("train_step")
        label = f"{network_name(policy.config.action_head)}[{policy.config.name}] checkpoint {self.checkpoint_id}"
        self.name = label + (f", step {step}" if step is not None else "")

    @classmethod
    def load(cls, db: Any, artifacts_dir: Path, checkpoint_id: int, *, device: str = "cpu",
             seed: int = 0) -> CheckpointPolicy:
        """The policy of a registered checkpoint (NotFound for an unknown id)."""
        return cls(flow_policy(checkpoint_file(db, artifacts_dir, checkpoint_id), checkpoint_id,
                               device=device, seed=seed), checkpoint_id)

    @property
    def metadata(self) -> PolicyMetadata:
        """The inner policy's metadata, named for people and carrying the checkpoint id."""
        inner = self.policy.metadata
        return replace(inner, name=self.name, extra={**inner.extra, CHECKPOINT_ID_KEY: self.checkpoint_id})

    def infer(self, observation: Mapping[str, Any]) -> np.ndarray:
        """The inner policy's chunk."""
        return self.policy.infer(observation)

    def reset(self) -> None:
        """Restart the inner policy's noise sequence."""
        self.policy.reset()


def checkpoint_id_of(policy: Policy | None) -> int | None:
    """The registered checkpoint a policy comes from (None: a scripted or unregistered policy)."""
    if policy is None:
        return None
    value = policy.metadata.extra.get(CHECKPOINT_ID_KEY)
    return int(value) if value is not None else None
