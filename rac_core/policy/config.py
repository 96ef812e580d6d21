"""Configuration of the flow-matching MM-DiT policy and its named presets.

Four presets are named:

- ``paper``: the paper's real-robot policy (Appendix A): hidden 768, depth 12, heads 12,
  chunk H=60, three cameras with separate ResNet-50 encoders, state 40-D, action 14-D.
- ``sim-small``: a low-dimensional policy for the simulator (proprio + privileged object
  state, no cameras), small enough to train on a laptop CPU in minutes.
- ``sim-cpu``: the same inputs as ``sim-small`` through ``FlowMLP`` (one residual MLP over a
  16-step chunk of absolute targets, velocities and the last gripper command hidden): the
  preset that learns the simulated task on one CPU core; it trains with its recipe
  (``rac_core.policy.recipes``).
- ``tiny``: about 0.25M parameters on low-dimensional input, for tests (add a camera with
  ``named_config("tiny", cameras=("overhead",))``: a ResNet-18 on 32x32 images).

``sim-small`` takes the simulator's observation sizes (39-D state, 60-D privileged state of
``rac_core.sim``); another task overrides them (``named_config("sim-small", state_dim=...)``).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

from rac_core.errors import InvalidInput
from rac_core.strict_config import refuse_unknown_keys

VISION_BACKBONES = ("resnet18", "resnet50")
NORMALIZATIONS = ("mean_std", "min_max")
ACTION_FRAMES = ("absolute", "relative", "relative_topdown")
ARM_ACTION_DIM = 7  # per arm: target position 3, rotation vector 3, gripper 1
MLP_KINDS = ("geglu", "gelu")
ACTION_HEADS = ("mmdit", "mlp")


class UnknownPolicyConfig(InvalidInput):
    """A named policy configuration that does not exist."""


@dataclass(frozen=True)
class PolicyConfig:
    """Architecture and sampling settings of one flow-matching action-chunk policy.

    Everything a checkpoint needs to rebuild the network lives here; the dataclass is
    stored in every checkpoint as a plain dict (``to_dict`` / ``from_dict``).
    """

    name: str = "custom"  # preset this configuration came from (informational)
    action_head: str = "mmdit"  # velocity network: "mmdit" (FlowMMDiT, one token per chunk step) or "mlp" (FlowMLP, one residual MLP over the flattened chunk)
    state_dim: int = 40  # proprioceptive state q_t, features per frame
    privileged_dim: int = 0  # privileged object state (sim only), features per frame; 0 = no token
    action_dim: int = 14  # action a_t, features per frame (per arm: target position 3, rotation vector 3, gripper 1)
    chunk: int = 60  # H, action steps predicted per chunk (frames; 1 s at 60 Hz)
    control_hz: float = 60.0  # rate of the frames the policy was trained on and its actions are for (Hz)
    cameras: tuple[str, ...] = ()  # camera names, one observation token each, in this order
    image_size: tuple[int, int] = (224, 224)  # (height, width) in pixels fed to the encoder; inputs are resized
    vision_backbone: str = "resnet18"  # torchvision architecture of each camera's encoder
    vision_weights: str | None = None  # local file with a torchvision ResNet state dict; None = random init
    hidden: int = 768  # transformer width (features per token)
    depth: int = 12  # number of joint MM-DiT blocks
    heads: int = 12  # attention heads (hidden must be divisible by heads)
    mlp_ratio: float = 4.0  # MLP inner width as a multiple of hidden
    mlp: str = "geglu"  # MLP kind: gated GELU (as in pi0's action expert) or plain GELU
    time_frequencies: int = 256  # sinusoidal features of the flow time tau before its MLP
    flow_steps: int = 10  # Euler integration steps from noise (tau = 0) to actions (tau = 1)
    # actions run from each chunk before the next is inferred (None: chunk // 2); a runner's own
    # request_at (``rac eval --request-at``) overrides it. Checkpoints written before the field
    # existed take their preset's value (``from_dict``)
    request_at: int | None = None
    normalization: str = "mean_std"  # per-feature normalisation of state, privileged and actions
    # no normalised training value farther than this from 0: a feature's scale is at least its range over this
    # (None: its std, or half its range; see rac_core.policy.normalize)
    normalization_bound: float | None = None
    action_frame: str = "absolute"  # "absolute": the network predicts the robot's targets; "relative": per arm, position and rotation vector as offsets from the tool pose in the chunk's state (rotation offsets wrapped to (-pi, pi]), gripper absolute; "relative_topdown": position offsets, the tool-down target yaw as (cos 2yaw, sin 2yaw) (a parallel gripper is symmetric under a half turn; tilt is not modelled), gripper absolute
    state_dropped: tuple[int, ...] = ()  # state features the network never sees (zero after normalisation), e.g. the last gripper command, which invites copying the policy's own past actions
    privileged_dropped: tuple[int, ...] = ()  # privileged features the network never sees (zero after normalisation)
    pose_index: tuple[int, ...] = ()  # per arm, index in the state of its tool position (3 features) followed by its rotation vector (3); needed by action_frame "relative"

    def __post_init__(self) -> None:
        # Sequences given as lists (JSON, job configs) are stored as tuples, so that a config built
        # from overrides equals the one read back from a checkpoint (resume compares them).
        for name in ("cameras", "image_size", "state_dropped", "privileged_dropped", "pose_index"):
            value = getattr(self, name)
            if not isinstance(value, tuple):
                object.__setattr__(self, name, tuple(value))
        if self.vision_backbone not in VISION_BACKBONES:
            raise InvalidInput(
                f"vision_backbone must be one of {VISION_BACKBONES}, got {self.vision_backbone!r}",
                field="vision_backbone",
            )
        if self.normalization not in NORMALIZATIONS:
            raise InvalidInput(
                f"normalization must be one of {NORMALIZATIONS}, got {self.normalization!r}",
                field="normalization",
            )
        if self.normalization_bound is not None and not self.normalization_bound > 0:
            raise InvalidInput(f"normalization_bound must be positive, got {self.normalization_bound!r}",
                               field="normalization_bound")
        if self.action_frame not in ACTION_FRAMES:
            raise InvalidInput(
                f"action_frame must be one of {ACTION_FRAMES}, got {self.action_frame!r}", field="action_frame"
            )
        if self.action_frame != "absolute":
            if not self.pose_index or self.action_dim != ARM_ACTION_DIM * len(self.pose_index):
                raise InvalidInput(
                    f"action_frame 'relative' needs pose_index with one state index per arm and action_dim = "
                    f"{ARM_ACTION_DIM} x arms; got pose_index {self.pose_index}, action_dim {self.action_dim}",
                    field="pose_index",
                )
            if any(i < 0 or i + 6 > self.state_dim for i in self.pose_index):
                raise InvalidInput(
                    f"pose_index {self.pose_index} points outside the {self.state_dim}-D state", field="pose_index"
                )
        if any(i < 0 or i >= self.state_dim for i in self.state_dropped):
            raise InvalidInput(
                f"state_dropped {self.state_dropped} points outside the {self.state_dim}-D state", field="state_dropped"
            )
        if self.action_head not in ACTION_HEADS:
            raise InvalidInput(f"action_head must be one of {ACTION_HEADS}, got {self.action_head!r}",
                               field="action_head")
        if any(i < 0 or i >= self.privileged_dim for i in self.privileged_dropped):
            raise InvalidInput(
                f"privileged_dropped {self.privileged_dropped} points outside the {self.privileged_dim}-D "
                "privileged state", field="privileged_dropped"
            )
        if self.mlp not in MLP_KINDS:
            raise InvalidInput(f"mlp must be one of {MLP_KINDS}, got {self.mlp!r}", field="mlp")
        if self.hidden % self.heads:
            raise InvalidInput(
                f"hidden ({self.hidden}) must be divisible by heads ({self.heads})", field="heads"
            )
        for name in ("state_dim", "action_dim", "chunk", "hidden", "depth", "heads", "flow_steps"):
            if getattr(self, name) < 1:
                raise InvalidInput(f"{name} must be at least 1, got {getattr(self, name)}", field=name)
        if self.request_at is not None and not 1 <= self.request_at <= self.chunk:
            raise InvalidInput(f"request_at must be between 1 and chunk ({self.chunk}), got {self.request_at}",
                               field="request_at")
        if self.privileged_dim < 0:
            raise InvalidInput("privileged_dim must be >= 0", field="privileged_dim")
        if len(set(self.cameras)) != len(self.cameras):
            raise InvalidInput(f"camera names must be unique, got {self.cameras}", field="cameras")
        if self.state_dim == 0 and self.privileged_dim == 0 and not self.cameras:
            raise InvalidInput("the policy needs at least one observation input", field="cameras")

    @property
    def observation_tokens(self) -> int:
        """Tokens in the observation stream: one per camera, one proprio, one privileged if any."""
        return len(self.cameras) + 1 + (1 if self.privileged_dim else 0)

    def to_dict(self) -> dict[str, Any]:
        """Plain-Python form (lists instead of tuples) for checkpoints and JSON."""
        out = dataclasses.asdict(self)
        out["cameras"] = list(self.cameras)
        out["image_size"] = list(self.image_size)
        out["pose_index"] = list(self.pose_index)
        out["state_dropped"] = list(self.state_dropped)
        out["privileged_dropped"] = list(self.privileged_dropped)
        return out

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> PolicyConfig:
        """Inverse of ``to_dict``; unknown keys are refused so a bad checkpoint fails loudly."""
        refuse_unknown_keys(cls, data, "policy config")
        preset = _PRESETS.get(data.get("name"))
        if "request_at" not in data and preset is not None and data.get("chunk") == preset.chunk:
            data = {**data, "request_at": preset.request_at}  # a checkpoint older than the field
        return cls(**data)  # lists become tuples in __post_init__

    def replace(self, **changes: Any) -> PolicyConfig:
        """A copy with some fields changed (validated again)."""
        return dataclasses.replace(self, **changes)


_PRESETS: dict[str, PolicyConfig] = {
    "paper": PolicyConfig(
        name="paper",
        state_dim=40,
        privileged_dim=0,
        action_dim=14,
        chunk=60,
        cameras=("overhead", "left_wrist", "right_wrist"),
        image_size=(224, 224),
        vision_backbone="resnet50",
        hidden=768,
        depth=12,
        heads=12,
    ),
    "sim-small": PolicyConfig(
        name="sim-small",
        state_dim=39,  # rac_core.sim STATE_NAMES
        privileged_dim=60,  # rac_core.sim PRIVILEGED_NAMES
        action_dim=14,
        chunk=60,
        cameras=(),
        hidden=96,
        depth=3,
        heads=4,
        mlp_ratio=2.0,
        time_frequencies=64,
        pose_index=(0, 16),  # left and right tool pose in STATE_NAMES (ee_pos xyz, ee_rotvec xyz)
    ),
    "sim-cpu": PolicyConfig(
        name="sim-cpu",
        action_head="mlp",
        state_dim=39,  # rac_core.sim STATE_NAMES
        privileged_dim=60,  # rac_core.sim PRIVILEGED_NAMES
        action_dim=14,
        chunk=16,
        cameras=(),
        hidden=256,
        depth=4,
        heads=8,  # unused by the MLP head
        mlp_ratio=1.0,
        time_frequencies=64,
        # Absolute targets: offsets from the tool pose ("relative") integrate the network's own bias
        # in closed loop; with the same data and training, absolute targets seated the block on 88%
        # of unseen seeds against 40% (issue 26's probes, 100 demos, 40,000 steps).
        action_frame="absolute",
        # Velocities and the last gripper command are hidden: in demos they predict the next action
        # (the commanded target leads the tool along its velocity), so a network that reads them
        # copies its own motion, and in closed loop a small drift feeds itself (the arms flew off).
        # Per arm: ee_linvel 6-8, ee_angvel 9-11, gripper_opening_vel 13, gripper_cmd 15 (+16 right);
        # per object (10 each): linvel 7-9.
        state_dropped=(6, 7, 8, 9, 10, 11, 13, 15, 22, 23, 24, 25, 26, 27, 29, 31),
        privileged_dropped=(7, 8, 9, 17, 18, 19, 27, 28, 29),
        pose_index=(0, 16),  # for a "relative" variant (policy_overrides); unused by absolute targets
        # The whole chunk runs before the next is inferred. On pi_0 (100 demos, 100 unseen seeds) the
        # request point alone moved the whole task from 0.01 (every 4 actions) to 0.38 (8, half the
        # chunk) to 0.55 (12) to 0.69 (16), mean progress 0.40 -> 1.63 -> 2.07 -> 2.34; the sampler's
        # noise made no difference (0.65 at 16 with none). Re-planning mid-chunk joins two samples of
        # the flow at a step where they disagree; at a release the gripper then opens and closes again.
        request_at=16,
    ),
    "tiny": PolicyConfig(
        name="tiny",
        state_dim=6,
        privileged_dim=4,
        action_dim=14,
        chunk=8,
        cameras=(),
        image_size=(32, 32),
        vision_backbone="resnet18",
        hidden=64,
        depth=2,
        heads=2,
        mlp_ratio=2.0,
        time_frequencies=32,
    ),
}

PRESET_NAMES = tuple(_PRESETS)


def named_config(name: str, **overrides: Any) -> PolicyConfig:
    """The preset ``name`` (``paper``, ``sim-small``, ``tiny``) with optional field overrides.

    A ``chunk`` shorter than the preset's ``request_at`` (and no ``request_at`` given) runs the
    whole shorter chunk.
    """
    try:
        base = _PRESETS[name]
    except KeyError:
        raise UnknownPolicyConfig(
            f"unknown policy config {name!r}; expected one of {PRESET_NAMES}", name=name
        ) from None
    if "chunk" in overrides and "request_at" not in overrides and base.request_at is not None:
        overrides = {**overrides, "request_at": min(base.request_at, int(overrides["chunk"]))}
    return base.replace(**overrides) if overrides else base


# Parameter groups of ``FlowMMDiT``, by the leading part of the parameter name.
_PARTS = (
    ("encoders.", ".trunk.", "vision encoders (ResNet trunks)"),
    ("encoders.", ".proj.", "camera token projections"),
    ("proprio.", "", "proprio MLP"),
    ("privileged.", "", "privileged-state MLP"),
    ("time_embed.", "", "flow-time embedding MLP"),
    ("action_in.", "", "action token embedding"),
    ("obs_pos", "", "position embeddings"),
    ("action_pos", "", "position embeddings"),
    ("blocks.", ".obs.", "MM-DiT observation stream"),
    ("blocks.", ".act.", "MM-DiT action stream"),
    ("final.", "", "velocity head"),
)


def parameter_breakdown(model: Any, *, echo: bool = False) -> dict[str, int]:
    """Parameter counts of a policy network per part, plus ``"total"``.

    Works on a model built on the ``meta`` device (no memory is allocated for weights).
    With ``echo=True`` the table is printed as well.
    """
    counts: dict[str, int] = {}
    for name, param in model.named_parameters():
        part = "other"
        for prefix, infix, label in _PARTS:
            if name.startswith(prefix) and (not infix or infix in name):
                part = label
                break
        counts[part] = counts.get(part, 0) + param.numel()
    order = [label for _, _, label in _PARTS] + ["other"]
    counts = {label: counts[label] for label in dict.fromkeys(order) if label in counts}
    counts["total"] = sum(counts.values())
    if echo:
        print(format_parameter_breakdown(counts))
    return counts


def format_parameter_breakdown(counts: dict[str, int]) -> str:
    """The breakdown as an aligned text table, in millions."""
    width = max(len(k) for k in counts)
    total = counts.get("total", 0) or 1
    lines = [
        f"{part:<{width}}  {n / 1e6:10.3f}M  {100 * n / total:5.1f}%" for part, n in counts.items()
    ]
    return "\n".join(lines)
