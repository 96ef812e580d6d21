"""The method's vocabulary as enums, shared by every package (see DESIGN.md), and the one integer bound."""

from __future__ import annotations

from enum import StrEnum

# the largest signed 32-bit integer: an INTEGER column's maximum on PostgreSQL (ids, frames,
# budgets) and the largest episode seed, so a seed drawn anywhere can be sent back to the API
MAX_INT32 = 2**31 - 1


class Protocol(StrEnum):
    """How an experiment collects data after round 0."""

    RAC = "rac"  # recovery then correction, episode ends with the intervention
    HG_DAGGER = "hg_dagger"  # corrections only, the policy resumes after hand-back
    BATCHED_DEMOS = "batched_demos"  # only full demonstrations, (K+1)*B frames
    # simulator only: the policy drives every tick; from the states it reaches the scripted expert drives
    # short segments in forks of the simulator (each a human frame): the upper bound of on-policy data
    DAGGER = "dagger"


class ExperimentStatus(StrEnum):
    """Lifecycle of an experiment."""

    ACTIVE = "active"
    FINISHED = "finished"
    ARCHIVED = "archived"


class RoundStatus(StrEnum):
    """Lifecycle of a round: collect until the budget is spent, then train."""

    COLLECTING = "collecting"
    CLOSED = "closed"
    TRAINING = "training"
    TRAINED = "trained"


class Role(StrEnum):
    """What a user may do: operators record, supervisors manage, admins manage users."""

    OPERATOR = "operator"
    SUPERVISOR = "supervisor"
    ADMIN = "admin"


ROLE_RANK = {Role.OPERATOR: 0, Role.SUPERVISOR: 1, Role.ADMIN: 2}


class EpisodeMode(StrEnum):
    """Who may drive during an episode."""

    DEMO = "demo"  # every frame human
    INTERVENTION = "intervention"  # policy drives, a human may take over
    EVAL = "eval"  # no human


class EpisodeStatus(StrEnum):
    """Lifecycle of a recorded episode."""

    RECORDING = "recording"
    COMPLETE = "complete"
    INCOMPLETE = "incomplete"  # left recording by a crash; committed frames kept
    ABORTED = "aborted"


class Outcome(StrEnum):
    """How an episode ended."""

    SUCCESS = "success"
    FAILURE = "failure"


class Actor(StrEnum):
    """Who produced a frame's action."""

    POLICY = "policy"
    HUMAN = "human"


class SegmentKind(StrEnum):
    """The label of a run of frames."""

    POLICY = "policy"
    RECOVERY = "recovery"
    CORRECTION = "correction"
    DEMO = "demo"


class LabeledBy(StrEnum):
    """Who decided a segment label."""

    OPERATOR = "operator"
    AUTO = "auto"


class JobStatus(StrEnum):
    """Lifecycle of a training job."""

    QUEUED = "queued"
    RUNNING = "running"
    SUCCEEDED = "succeeded"
    FAILED = "failed"


class EvaluationStatus(StrEnum):
    """Lifecycle of an evaluation."""

    RUNNING = "running"
    COMPLETE = "complete"
    FAILED = "failed"


class HeatmapTracker(StrEnum):
    """Which tracker found the gripper positions a heatmap is built from."""

    SIM = "sim"  # exact projection of the recorded tool positions through the sim camera
    SAM2 = "sam2"  # SAM2 video tracking on the stored overhead images
