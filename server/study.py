"""A simulation study (``rac study run``): protocols side by side at equal human effort.

A study is a named set of arms, each a protocol of collection after round 0:

- ``batched``: full scripted demonstrations (``batched_demos``: its one round 1 spends K*B frames);
- ``hg_dagger``: corrections from the current state, the policy resumes after hand-back;
- ``rac_rule2_only``: RaC without rule 1: correct from the current state, the episode ends;
- ``rac``: recover, then correct, the episode ends.

**One round 0, one pi_0.** The study records the N demos in an experiment of its own
(``<name>/round-0``), trains pi_0 on them once and evaluates it once. Every arm is an experiment
(``<name>/<arm>``) whose config names that experiment as its round 0 (``ROUND0_FROM``): its
snapshots take D_0 from there and its round-0 checkpoint row names pi_0's artifact. So the demos are
charged to one ledger once, and each arm's round 1 rolls out the very same pi_0. Then every arm runs
its rounds through ``server.learning_loop.LearningLoop`` (the product's collection, ledger, job
queue, worker, checkpoints and evaluations), each checkpoint evaluated on the same seeds.

**Resumable.** After every finished step (round 0; one arm's round) the study writes its state to
``DIR/study-state.json`` atomically (write a temporary file, then rename). ``resume`` skips the
finished steps; a step that was under way is taken up from the DB where it stopped (the learning
loop goes on collecting a round still open and keeps a checkpoint already trained), so no training
is redone and no budget charged twice.
"""

from __future__ import annotations

import json
import os
import tomllib
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from rac_core.errors import Conflict, InvalidInput
from rac_core.evaluation import wilson_interval
from rac_core.vocabulary import Protocol
from server.learning_loop import CheckpointReport, LearningLoop, LoopPlan
from storage.db import Database
from storage.framestore import FrameStore
from storage.repositories.snapshots import ROUND0_FROM

ARMS: dict[str, tuple[Protocol, bool]] = {  # arm -> (the experiment's protocol, rule 1: recover first)
    "batched": (Protocol.BATCHED_DEMOS, True),
    "hg_dagger": (Protocol.HG_DAGGER, True),
    "rac_rule2_only": (Protocol.RAC, False),
    "rac": (Protocol.RAC, True),
}
STATE_FILE = "study-state.json"
REPORT_FILE = "report.md"


@dataclass(frozen=True)
class StudyConfig:
    """What a study runs (a TOML or JSON file)."""

    name: str  # names the study's experiments: <name>/round-0, <name>/<arm>
    arms: tuple[str, ...]  # protocols compared, among ARMS
    demos: int = 10  # round-0 scripted demonstrations, shared by every arm
    rounds: int = 2  # rounds K after round 0 (batched: one round of K*B frames)
    round_budget: int = 12_000  # human frames B charged per round (Algorithm 1's ledger)
    max_round_episodes: int = 200  # a round also stops after this many episodes
    trials: int = 20  # evaluation trials M per checkpoint
    eval_seed: int = 10_000  # trial i uses eval_seed + i (collection never uses these seeds)
    eval_episode_s: float = 40.0  # evaluation time limit (s)
    collect_episode_s: float = 60.0  # collection episode time limit (s)
    training: dict[str, Any] = field(default_factory=dict)  # as LoopPlan.training (the worker's settings)
    workers: int | None = None  # evaluation processes (default: one per core)

    @classmethod
    def from_mapping(cls, raw: dict[str, Any]) -> StudyConfig:
        """Validate a parsed config; an error names the field."""
        if not isinstance(raw, dict):
            raise InvalidInput("a study config is a table of fields", field="config")
        known = set(cls.__dataclass_fields__)
        unknown = sorted(set(raw) - known)
        if unknown:
            raise InvalidInput(f"unknown study config field {unknown[0]!r} (known: {sorted(known)})", field=unknown[0])
        for name in ("name", "arms"):
            if name not in raw:
                raise InvalidInput(f"study config needs {name!r}", field=name)
        if not isinstance(raw["name"], str) or not raw["name"].strip() or "/" in raw["name"]:
            raise InvalidInput("name must be a non-empty string without '/'", field="name")
        arms = raw["arms"]
        if not isinstance(arms, list) or not arms or not all(isinstance(a, str) for a in arms):
            raise InvalidInput(f"arms must be a non-empty list among {sorted(ARMS)}", field="arms")
        bad = [a for a in arms if a not in ARMS]
        if bad:
            raise InvalidInput(f"arms: unknown protocol {bad[0]!r} (known: {sorted(ARMS)})", field="arms")
        if len(set(arms)) != len(arms):
            raise InvalidInput("arms must not repeat a protocol", field="arms")
        ints = {"demos": 1, "rounds": 1, "round_budget": 1, "max_round_episodes": 1, "trials": 1, "eval_seed": 0}
        for name, least in ints.items():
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
        return cls(**{**raw, "arms": tuple(arms)})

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

    def as_dict(self) -> dict[str, Any]:
        return {**asdict(self), "arms": list(self.arms)}

    def plan(self, arm: str | None = None) -> LoopPlan:
        """The learning loop's plan of round 0 (``arm=None``) or of one arm."""
        return LoopPlan(demos=self.demos, rounds=self.rounds, round_budget=self.round_budget,
                        max_round_episodes=self.max_round_episodes, trials=self.trials, eval_seed=self.eval_seed,
                        eval_episode_s=self.eval_episode_s, collect_episode_s=self.collect_episode_s,
                        training=dict(self.training), workers=self.workers,
                        rule1=True if arm is None else ARMS[arm][1])


def _row(arm: str, report: CheckpointReport, split: dict[str, int]) -> dict[str, Any]:
    """One line of the report table (arm x round)."""
    s = report.summary
    wins = round(report.success * report.trials)
    success = wilson_interval(wins, report.trials)
    return {
        "arm": arm, "round": report.round, "checkpoint_id": report.checkpoint_id,
        "human_frames": report.human_frames, "trials": report.trials,
        "success": success.estimate, "success_low": success.low, "success_high": success.high,
        # the evaluator's summary: rac_core.evaluation.mean_interval over the trials' progress
        "progress": s["progress_mean"], "progress_low": s["progress_low"], "progress_high": s["progress_high"],
        "subtask_success": list(report.subtask_success),
        "recovery_frames": split["recovery"], "correction_frames": split["correction"],
        "interventions": split["interventions"],
    }


def _ratio(row: dict[str, Any]) -> str:
    rec, cor = row["recovery_frames"], row["correction_frames"]
    if rec == cor == 0:
        return "-"
    if rec == 0:
        return f"0:{cor}"
    return f"1:{cor / rec:.2f}"


def render_report(config: StudyConfig, rows: list[dict[str, Any]]) -> str:
    """``report.md``: one table, arm x round."""
    lines = [
        f"# Study {config.name}",
        "",
        f"{config.demos} shared round-0 demos and one pi_0; {config.rounds} round(s) per arm of "
        f"{config.round_budget} human frames each (batched: one round of {config.rounds * config.round_budget}); "
        f"every checkpoint evaluated on the same {config.trials} seeds from {config.eval_seed}. "
        "Intervals are 95% (success: Wilson; progress: Student t).",
        "",
        "| arm | round | human frames | success [95%] | progress [95%] | sub-task success | "
        "recovery:correction | interventions |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        sub = " / ".join(f"{v:.2f}" for v in r["subtask_success"])
        lines.append(
            f"| {r['arm']} | {r['round']} | {r['human_frames']} | {r['success']:.2f} "
            f"[{r['success_low']:.2f}, {r['success_high']:.2f}] | {r['progress']:.2f} "
            f"[{r['progress_low']:.2f}, {r['progress_high']:.2f}] | {sub} | {_ratio(r)} | {r['interventions']} |")
    return "\n".join(lines) + "\n"


def _write_atomically(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


NO_SPLIT = {"recovery": 0, "correction": 0, "interventions": 0}


class Study:
    """Runs a study's steps on one database, frame store and artifacts folder, writing into ``out``."""

    def __init__(self, db: Database, store: FrameStore, artifacts: Path, config: StudyConfig, out: Path, *,
                 resume: bool = False, say: Callable[[str], None] = print,
                 on_step: Callable[[str, int], None] | None = None, **loop_callbacks: Any) -> None:
        """``on_step(arm, round)`` is told after each step is committed (``"round-0"``, 0 first);
        ``loop_callbacks`` go to every ``LearningLoop`` (``on_stage``, ``on_episode``, ...)."""
        self.db, self.store, self.artifacts, self.config = db, store, Path(artifacts), config
        self.out = Path(out)
        self.say = say
        self.on_step = on_step or (lambda _arm, _round: None)
        self.loop_callbacks = loop_callbacks
        self.state_path = self.out / STATE_FILE
        self.out.mkdir(parents=True, exist_ok=True)
        if self.state_path.exists():
            if not resume:
                raise Conflict(f"{self.out} already holds a study; pass --resume to continue it", field="out")
            self.state = json.loads(self.state_path.read_text())
            if self.state["config"] != config.as_dict():
                raise Conflict(f"the study in {self.out} was started with another config", field="config")
        else:
            self.state = {"config": config.as_dict(), "round0": None, "arms": {}}

    def _save(self) -> None:
        _write_atomically(self.state_path, json.dumps(self.state, indent=1))

    def _loop(self, arm: str | None, experiment_id: int | None) -> LearningLoop:
        loop = LearningLoop(self.db, self.store, self.artifacts, self.config.plan(arm), say=self.say,
                            **self.loop_callbacks)
        loop.experiment_id = experiment_id
        return loop

    def _round0(self) -> dict[str, Any]:
        state = self.state
        if state["round0"] is not None and "report" in state["round0"]:
            return state["round0"]
        loop = self._loop(None, (state["round0"] or {}).get("experiment_id"))
        if loop.experiment_id is None:
            loop.create_experiment(f"{self.config.name}/round-0", protocol=Protocol.RAC,
                                   config={"study": self.config.name, "arm": "round-0"})
            state["round0"] = {"experiment_id": loop.experiment_id}
            self._save()
        report = loop.run_round(0, None)
        state["round0"] = {"experiment_id": loop.experiment_id, "report": _jsonable(report.as_dict())}
        self._save()
        self.on_step("round-0", 0)
        return state["round0"]

    def _arm(self, arm: str, round0: dict[str, Any]) -> None:
        base, pi0 = round0["experiment_id"], round0["report"]["checkpoint_id"]
        arm_state = self.state["arms"].get(arm) or {}
        loop = self._loop(arm, arm_state.get("experiment_id"))
        protocol, _ = ARMS[arm]
        if loop.experiment_id is None:
            loop.create_experiment(f"{self.config.name}/{arm}", protocol=protocol,
                                   config={"study": self.config.name, "arm": arm, ROUND0_FROM: base})
            arm_state = self.state["arms"][arm] = {"experiment_id": loop.experiment_id, "rows": []}
            self._save()
        rows = arm_state["rows"]
        if not rows:
            shared = loop.share_round0(base, pi0)
            rows.append({**_row(arm, CheckpointReport(**round0["report"]), NO_SPLIT), "checkpoint_id": shared})
            self._save()
        last = 1 if protocol == Protocol.BATCHED_DEMOS else self.config.rounds
        for index in range(len(rows), last + 1):
            report = loop.run_round(index, rows[-1]["checkpoint_id"])
            rows.append(_row(arm, report, loop.intervention_split(index)))
            self._save()
            self.on_step(arm, index)

    def run(self) -> dict[str, Any]:
        """Every step not done yet; writes ``report.md`` and returns the report as one JSON-able dict."""
        round0 = self._round0()
        for arm in self.config.arms:
            self._arm(arm, round0)
        rows = [row for arm in self.config.arms for row in self.state["arms"][arm]["rows"]]
        report_md = self.out / REPORT_FILE
        _write_atomically(report_md, render_report(self.config, rows))
        return {
            "study": self.config.name, "report": str(report_md),
            "experiments": {"round-0": round0["experiment_id"],
                            **{arm: self.state["arms"][arm]["experiment_id"] for arm in self.config.arms}},
            "rows": rows,
        }


def _jsonable(value: Any) -> Any:
    return json.loads(json.dumps(value, default=float))
