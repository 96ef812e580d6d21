"""Budget accounting of Algorithm 1: what an episode charges and what it adds to the dataset.

- an intervened episode charges its full length and adds only its human frames;
- an episode with no intervention that reaches full success charges nothing and is added whole;
- a policy-only failure charges nothing and adds nothing;
- a demonstration charges its length and is added whole;
- an evaluation episode charges nothing and adds nothing.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum

from rac_core.errors import InvalidInput
from rac_core.vocabulary import EpisodeMode, Protocol


@dataclass(frozen=True)
class Accounting:
    """Frames an episode charges to its round's budget and frames it contributes to the dataset."""

    charged: int  # frames charged to the round's budget
    contributed: int  # frames entering the training dataset
    contributes_human_only: bool  # only human frames enter (intervened episodes)


class Contribution(StrEnum):
    """What of a finished episode enters the training dataset under Algorithm 1."""

    WHOLE = "whole"  # every frame
    HUMAN_FRAMES = "human_frames"  # only its human frames (its recovery and correction segments)
    NOTHING = "nothing"


def contribution(mode: EpisodeMode, *, intervened: bool, success: bool) -> Contribution:
    """Algorithm 1's inclusion rule: what of one finished episode enters the dataset (the one home
    of the rule; budget accounting and dataset snapshots both ask it)."""
    if mode == EpisodeMode.DEMO:
        return Contribution.WHOLE
    if mode == EpisodeMode.EVAL:
        return Contribution.NOTHING
    if intervened:
        return Contribution.HUMAN_FRAMES
    return Contribution.WHOLE if success else Contribution.NOTHING


def episode_accounting(
    mode: EpisodeMode, *, length: int, human_frames: int, intervened: bool, success: bool
) -> Accounting:
    """Apply Algorithm 1's rules to one finished episode."""
    if length < 0 or human_frames < 0 or human_frames > length:
        raise InvalidInput(
            f"need 0 <= human_frames <= length, got human_frames={human_frames}, length={length}",
            length=length,
            human_frames=human_frames,
        )
    part = contribution(mode, intervened=intervened, success=success)
    # a demonstration and an intervened episode cost their full length; nothing else costs
    charged = length if mode == EpisodeMode.DEMO or (mode != EpisodeMode.EVAL and intervened) else 0
    contributed = {Contribution.WHOLE: length, Contribution.HUMAN_FRAMES: human_frames, Contribution.NOTHING: 0}[part]
    return Accounting(charged=charged, contributed=contributed,
                      contributes_human_only=part == Contribution.HUMAN_FRAMES)


def round_label(index: int, round_id: int, experiment_id: int | None = None) -> str:
    """How every message names a round: by its index k (what operators and the paper count) and its
    id (what the API takes), e.g. ``round 0 (id 3) of experiment 1``."""
    where = f" of experiment {experiment_id}" if experiment_id is not None else ""
    return f"round {index} (id {round_id}){where}"


def default_round_budget(protocol: Protocol, round_index: int, per_round_budget: int, num_rounds: int) -> int:
    """Frames a round may charge: B per round; ``batched_demos`` spends K*B in its single round 1."""
    if protocol == Protocol.BATCHED_DEMOS and round_index >= 1:
        return per_round_budget * num_rounds
    return per_round_budget


def max_round_index(protocol: Protocol, num_rounds: int) -> int:
    """The last round index an experiment may open (round 0 is the demonstration round)."""
    return 1 if protocol == Protocol.BATCHED_DEMOS else num_rounds


def allowed_modes(protocol: Protocol, round_index: int) -> frozenset[EpisodeMode]:
    """Episode modes a round accepts: demos in round 0 and in batched rounds, rollouts otherwise."""
    if round_index == 0 or protocol == Protocol.BATCHED_DEMOS:
        return frozenset({EpisodeMode.DEMO, EpisodeMode.EVAL})
    return frozenset({EpisodeMode.INTERVENTION, EpisodeMode.EVAL})
