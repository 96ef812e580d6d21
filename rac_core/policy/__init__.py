"""Flow-matching MM-DiT action-chunk policy: configuration, network, objective, training, inference.

- ``config``: ``PolicyConfig``, the named presets (``paper``, ``sim-small``, ``tiny``) and the
  per-part parameter breakdown;
- ``model``: ``FlowMMDiT``, the velocity network;
- ``flow``: the conditional flow-matching loss and the 10-step Euler sampler;
- ``normalize``: per-feature statistics stored with every checkpoint;
- ``trainer``: AdamW training with resume and DDP, on ``train_config`` (``TrainConfig``),
  ``checkpoint`` (atomic checkpoint files), ``training_data`` (sample order, action frame,
  collate) and ``distributed`` (the process group);
- ``inference``: ``FlowPolicy``, a checkpoint behind the runtime's ``Policy`` interface.
"""

from rac_core.policy.config import (
    PRESET_NAMES,
    PolicyConfig,
    format_parameter_breakdown,
    named_config,
    parameter_breakdown,
)
from rac_core.policy.flow import flow_matching_loss, sample_chunk
from rac_core.policy.inference import FlowPolicy
from rac_core.policy.model import FlowMMDiT, build_model
from rac_core.policy.normalize import Normalizer, compute_stats, compute_stats_from_dataset
from rac_core.policy.trainer import (
    TrainConfig,
    Trainer,
    TrainProgress,
    TrainResult,
    load_checkpoint,
    save_checkpoint,
)

__all__ = [
    "PRESET_NAMES",
    "FlowMMDiT",
    "FlowPolicy",
    "Normalizer",
    "PolicyConfig",
    "TrainConfig",
    "TrainProgress",
    "TrainResult",
    "Trainer",
    "build_model",
    "compute_stats",
    "compute_stats_from_dataset",
    "flow_matching_loss",
    "format_parameter_breakdown",
    "load_checkpoint",
    "named_config",
    "parameter_breakdown",
    "sample_chunk",
    "save_checkpoint",
]
