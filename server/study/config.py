"""What a study runs: its arms, sizes and training (a TOML or JSON file, or a built-in profile).

Profiles (``rac study run --profile NAME``):

- ``quick``: for the suite and a first look. Two demos, two rounds of a small budget, two short
  evaluation trials, a few training steps: it shows that every arm, step, table column and
  figure works, in minutes, and says nothing about which protocol is better.
- ``paper``: sized for statistical power at the scale this 2-core CPU allows (see ``PAPER``).
"""

from __future__ import annotations

import json
import tomllib
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from rac_core.errors import InvalidInput
from rac_core.station import EPISODE_LIMIT_S
from rac_core.strict_config import refuse_unknown_keys
from rac_core.text import check_name
from rac_core.vocabulary import Protocol

if TYPE_CHECKING:  # the learning loop imports torch: a config (read by the API's study routes) must not
    from server.training.learning_loop import LoopPlan

ARMS: dict[str, tuple[Protocol, bool]] = {  # arm -> (the experiment's protocol, rule 1: recover first)
    "batched": (Protocol.BATCHED_DEMOS, True),
    "hg_dagger": (Protocol.HG_DAGGER, True),
    "rac_rule2_only": (Protocol.RAC, False),
    "rac": (Protocol.RAC, True),
    # the oracle: from the states the policy visits the expert drives its own segments in forks of the
    # simulator (each a human frame); the upper bound of on-policy data: does the learner or the operator limit RaC
    "dagger": (Protocol.DAGGER, True),
}

_TINY_TRAINING = {"policy": "sim-cpu", "policy_overrides": {"hidden": 64, "depth": 2}, "steps": 20,
                  "batch_size": 32, "lr": 1e-3, "log_every": 10, "checkpoint_every": 1000, "device": "cpu"}

QUICK: dict[str, Any] = {
    "name": "quick", "arms": list(ARMS), "demos": 2, "rounds": 2, "round_budget": 600,
    "max_round_episodes": 2, "trials": 2, "eval_episode_s": 3.0, "collect_episode_s": 10.0,
    "workers": 1, "training": _TINY_TRAINING,
}

# The paper profile, and why these sizes.
# - N = 100 demos, fixed in advance as the paper fixes its round 0: with fewer, pi_0 is too weak for
#   any protocol to show a difference (20 demos: 0 of 50 trials anywhere, issue 16's run); with 100
#   the default policy finishes the whole task on about a third of unseen seeds (issue 26).
# - K = 2 rounds, each charging what round 0's demos charged (round_budget None, the paper's
#   sizing); batched spends the same K x B on 100 more full demos in its one round.
# - M = 100 trials per checkpoint: the last rounds' two-proportion test then has 80% power at
#   alpha = 0.05 for a success difference of about 0.2 around 0.4, and Wilson intervals of about
#   +-0.09; smaller differences are reported as not significant, not hidden.
# - The recoveries-vs-success fit pools every checkpoint and its trials; r is reported with its p.
# - training: sim-cpu with its recipe (64 epochs of each round's aggregate, batch 256, lr 1e-3
#   cosine), the policy and training the learning loop and bench use.
PAPER: dict[str, Any] = {
    "name": "paper", "arms": list(ARMS), "demos": 100, "rounds": 2, "round_budget": None,
    "max_round_episodes": 200, "trials": 100, "eval_episode_s": 40.0, "collect_episode_s": EPISODE_LIMIT_S,
    "training": {"policy": "sim-cpu", "log_every": 100, "device": "cpu"},
}

PROFILES: dict[str, dict[str, Any]] = {"quick": QUICK, "paper": PAPER}


@dataclass(frozen=True)
class StudyConfig:
    """What a study runs (a TOML or JSON file)."""

    name: str  # names the study's experiments: <name>/round-0, <name>/<arm>
    arms: tuple[str, ...]  # protocols compared, among ARMS
    demos: int = 10  # round-0 scripted demonstrations, shared by every arm
    rounds: int = 2  # rounds K after round 0 (batched: one round of K*B frames)
    round_budget: int | None = None  # frames B charged per round (Algorithm 1's ledger); None: what round 0's demos charged
    max_round_episodes: int = 200  # a round also stops after this many episodes
    trials: int = 20  # evaluation trials M per checkpoint
    eval_seed: int = 10_000  # trial i uses eval_seed + i (collection never uses these seeds)
    eval_episode_s: float = 40.0  # evaluation time limit (s)
    collect_episode_s: float = EPISODE_LIMIT_S  # collection episode time limit (s)
    training: dict[str, Any] = field(default_factory=dict)  # as LoopPlan.training (the worker's settings)
    workers: int | None = None  # evaluation processes per arm (default: the cores shared among the jobs)

    @classmethod
    def from_mapping(cls, raw: dict[str, Any]) -> StudyConfig:
        """Validate a parsed config; an error names the field."""
        if not isinstance(raw, dict):
            raise InvalidInput("a study config is a table of fields", field="config")
        refuse_unknown_keys(cls, raw, "study config")
        for name in ("name", "arms"):
            if name not in raw:
                raise InvalidInput(f"study config needs {name!r}", field=name)
        if not isinstance(raw["name"], str) or "/" in raw["name"]:
            raise InvalidInput("name must be a string without '/'", field="name")
        check_name(raw["name"])  # as the API's /studies/{name} and the repository take it
        _check_arms(raw["arms"])
        ints = {"demos": 1, "rounds": 1, "round_budget": 1, "max_round_episodes": 1, "trials": 1, "eval_seed": 0}
        for name, least in ints.items():
            if name == "round_budget" and raw.get(name, 0) is None:
                continue  # the paper's sizing: what round 0's demos charged
            if name in raw and (isinstance(raw[name], bool) or not isinstance(raw[name], int) or raw[name] < least):
                raise InvalidInput(f"{name} must be an integer >= {least}, got {raw[name]!r}", field=name)
        for name in ("eval_episode_s", "collect_episode_s"):
            if name in raw and (isinstance(raw[name], bool) or not isinstance(raw[name], int | float)
                                or raw[name] <= 0):
                raise InvalidInput(f"{name} must be a positive number of seconds, got {raw[name]!r}", field=name)
        if "training" in raw and not isinstance(raw["training"], dict):
            raise InvalidInput("training must be a table of the worker's training settings", field="training")
        workers = raw.get("workers")
        if workers is not None and (isinstance(workers, bool) or not isinstance(workers, int) or workers < 1):
            raise InvalidInput(f"workers must be an integer >= 1, got {workers!r}", field="workers")
        return cls(**{**raw, "arms": tuple(raw["arms"])})

    @classmethod
    def load(cls, path: Path) -> StudyConfig:
        """Read a ``.toml`` or ``.json`` study config."""
        path = Path(path)
        try:
            text = path.read_text()
        except OSError as exc:
            raise InvalidInput(f"cannot read study config {path}: {exc}", field="config") from None
        try:
            raw = json.loads(text) if path.suffix == ".json" else tomllib.loads(text)
        except (ValueError, tomllib.TOMLDecodeError) as exc:
            raise InvalidInput(f"study config {path.name} does not parse: {exc}", field="config") from None
        return cls.from_mapping(raw)

    @classmethod
    def profile(cls, name: str) -> StudyConfig:
        """A built-in profile (``quick``, ``paper``)."""
        if name not in PROFILES:
            raise InvalidInput(f"unknown study profile {name!r} (known: {sorted(PROFILES)})", field="profile")
        return cls.from_mapping(json.loads(json.dumps(PROFILES[name])))

    def as_dict(self) -> dict[str, Any]:
        """The config as stored in the study's state (JSON types)."""
        return {**asdict(self), "arms": list(self.arms)}

    def plan(self, arm: str | None = None, *, workers: int | None = None) -> LoopPlan:
        """The learning loop's plan of round 0 (``arm=None``) or of one arm."""
        from server.training.learning_loop import LoopPlan

        return LoopPlan(demos=self.demos, rounds=self.rounds, round_budget=self.round_budget,
                        max_round_episodes=self.max_round_episodes, trials=self.trials, eval_seed=self.eval_seed,
                        eval_episode_s=self.eval_episode_s, collect_episode_s=self.collect_episode_s,
                        training=dict(self.training), workers=self.workers or workers,
                        rule1=True if arm is None else ARMS[arm][1])

    def last_round(self, arm: str) -> int:
        """The arm's last round: batched spends its K*B frames in round 1."""
        return 1 if ARMS[arm][0] == Protocol.BATCHED_DEMOS else self.rounds


def _check_arms(arms: Any) -> None:
    if not isinstance(arms, list) or not arms or not all(isinstance(a, str) for a in arms):
        raise InvalidInput(f"arms must be a non-empty list among {sorted(ARMS)}", field="arms")
    bad = [a for a in arms if a not in ARMS]
    if bad:
        raise InvalidInput(f"arms: unknown protocol {bad[0]!r} (known: {sorted(ARMS)})", field="arms")
    if len(set(arms)) != len(arms):
        raise InvalidInput("arms must not repeat a protocol", field="arms")
