"""Runs a study's steps (round 0, then every arm's rounds), in processes, resumably.

**One round 0, one pi_0.** The study records the N demos in an experiment of its own
(``<name>/round-0``), trains pi_0 on them once and evaluates it once. Every arm is an experiment
(``<name>/<arm>``) whose config names that experiment as its round 0 (``ROUND0_FROM``): its
snapshots take D_0 from there and its round-0 checkpoint row names pi_0's artifact. So the demos are
charged to one ledger once, and each arm's round 1 rolls out the very same pi_0. Then every arm runs
its rounds through ``server.training.learning_loop.LearningLoop`` (the product's collection, ledger, job
queue, worker, checkpoints and evaluations), each checkpoint evaluated on the same seeds.

**Processes.** Round 0 runs first; then the arms run in up to ``jobs`` processes at once. Every
step runs in a child process with one torch thread, whatever ``jobs`` is, so a parallel study
computes exactly what a serial one does. A child dies with the study's process (Linux
``PR_SET_PDEATHSIG``), so a killed study leaves no arm running behind it.

**Resumable.** After every finished step the process that ran it writes the step's state
atomically (a temporary file, then rename): ``DIR/study-state.json`` (config, round 0) and
``DIR/arms/<arm>.json``. ``--resume`` first runs the product's crash recovery (episodes left
``recording`` become ``incomplete``, uncharged, out of every snapshot), then skips the finished
steps; a step that was under way is taken up from the DB where it stopped (the learning loop
goes on collecting a round still open, from the seed of the first episode that did not finish,
and keeps a checkpoint already trained), so no finished work is redone and no budget charged twice.
"""

from __future__ import annotations

import json
import logging
import os
import queue
import threading
import time
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor, wait
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from rac_core.errors import Conflict
from rac_core.vocabulary import Protocol
from storage.db import Database
from storage.framestore import FrameStore
from storage.repositories.snapshots import ROUND0_FROM

from server.study.config import ARMS, StudyConfig
from server.study.state import HEARTBEAT_S

if TYPE_CHECKING:  # the study's own process only hands steps out: torch loads in the step processes
    from server.training.learning_loop import CheckpointReport, LearningLoop

STATE_FILE = "study-state.json"
ARMS_DIR = "arms"
ROUND0 = "round-0"
NO_SPLIT = {"recovery": 0, "correction": 0, "interventions": 0}
# For kill tests only: where this names a file, the first step to start recording the second (or a
# later) episode of a round after round 0 writes that file and stops there until it is killed, so
# a test kills the study at a point it knows instead of racing its episodes.
HOLD_FILE_ENV = "RAC_STUDY_HOLD_FILE"

Event = dict[str, Any]  # {"arm", "kind": stage|advance|train|say|step, ...}; see Study


@dataclass(frozen=True)
class StudyPaths:
    """Where a study's data lives (what a child process needs to open the same DB and stores)."""

    database_url: str
    frames_dir: Path
    artifacts_dir: Path
    chunk_size: int | None = None

    def open(self) -> tuple[Database, FrameStore]:
        """A database and frame store of these paths (one pair per process)."""
        kw = {} if self.chunk_size is None else {"chunk_size": self.chunk_size}
        return Database(self.database_url), FrameStore(self.frames_dir, **kw)


def hold_mid_round(round_index: int, position: int) -> None:
    """Stop here for good (until killed) at the point ``HOLD_FILE_ENV`` asks for, once per file."""
    hold = os.environ.get(HOLD_FILE_ENV)
    if not hold or round_index < 1 or position < 1:
        return
    try:
        with open(hold, "x") as f:  # the first step to get here holds; a later one (or run) goes on
            f.write(f"round {round_index}, episode {position}\n")
    except FileExistsError:
        return
    threading.Event().wait()


def write_atomically(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` so a reader sees the old file or the new one, never half of one."""
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def _step_row(arm: str, report: CheckpointReport, split: dict[str, int]) -> dict[str, Any]:
    """What a finished step keeps: its checkpoint, human frames and segment split (the rest is in the DB)."""
    return {"arm": arm, "round": report.round, "checkpoint_id": report.checkpoint_id,
            "human_frames": report.human_frames, "subtask_success": list(report.subtask_success),
            "recovery_frames": split["recovery"], "correction_frames": split["correction"],
            "interventions": split["interventions"]}


class StepRunner:
    """One step (round 0, or one arm's rounds) in the current process, writing its own state file."""

    def __init__(self, paths: StudyPaths, config: StudyConfig, out: Path, emit: Callable[[Event], None]) -> None:
        self.paths, self.config, self.out, self.emit = paths, config, Path(out), emit
        self.db, self.store = paths.open()

    def _loop(self, arm: str) -> LearningLoop:
        from server.training.learning_loop import LearningLoop

        def event(kind: str, **fields: Any) -> Callable[..., None]:
            return lambda *a: self.emit({"arm": arm, "kind": kind, **{k: f(*a) for k, f in fields.items()}})

        return LearningLoop(
            self.db, self.store, self.paths.artifacts_dir, self.config.plan(None if arm == ROUND0 else arm),
            say=event("say", message=str), on_stage=event("stage", name=lambda n, _t: n, total=lambda _n, t: t),
            on_episode=event("advance"), on_trial=event("advance"), on_episode_start=hold_mid_round,
            on_train=event("train", step=lambda p: p.step, loss=lambda p: p.loss))

    def round0(self) -> dict[str, Any]:
        """Round 0 in ``study-state.json`` (already done: what it holds)."""
        path = self.out / STATE_FILE
        state = json.loads(path.read_text())
        if state["round0"] is not None and "row" in state["round0"]:
            return state["round0"]
        loop = self._loop(ROUND0)
        loop.experiment_id = (state["round0"] or {}).get("experiment_id")
        if loop.experiment_id is None:
            loop.create_experiment(f"{self.config.name}/{ROUND0}", protocol=Protocol.RAC,
                                   config={"study": self.config.name, "arm": ROUND0})
            state["round0"] = {"experiment_id": loop.experiment_id}
            write_atomically(path, json.dumps(state, indent=1))
        report = loop.run_round(0, None)
        state["round0"] = {"experiment_id": loop.experiment_id, "row": _step_row(ROUND0, report, NO_SPLIT)}
        write_atomically(path, json.dumps(state, indent=1))
        self.emit({"arm": ROUND0, "kind": "step", "round": 0})
        return state["round0"]

    def arm(self, arm: str, round0: dict[str, Any]) -> None:
        """Every round of ``arm`` not done yet, each committed to ``arms/<arm>.json``."""
        path = self.out / ARMS_DIR / f"{arm}.json"
        state = json.loads(path.read_text()) if path.exists() else {}
        loop = self._loop(arm)
        loop.experiment_id = state.get("experiment_id")
        if loop.experiment_id is None:
            loop.create_experiment(f"{self.config.name}/{arm}", protocol=ARMS[arm][0],
                                   config={"study": self.config.name, "arm": arm,
                                           ROUND0_FROM: round0["experiment_id"]})
            state = {"experiment_id": loop.experiment_id, "rows": []}
            write_atomically(path, json.dumps(state, indent=1))
        rows = state["rows"]
        if not rows:
            shared = loop.share_round0(round0["experiment_id"], round0["row"]["checkpoint_id"])
            rows.append({**round0["row"], "arm": arm, "checkpoint_id": shared})
            write_atomically(path, json.dumps(state, indent=1))
        for index in range(len(rows), self.config.last_round(arm) + 1):
            report = loop.run_round(index, rows[-1]["checkpoint_id"])
            rows.append(_step_row(arm, report, loop.intervention_split(index)))
            write_atomically(path, json.dumps(state, indent=1))
            self.emit({"arm": arm, "kind": "step", "round": index})


_EVENTS = None  # a step process's queue of events to the study's process


def _child_setup(events) -> None:
    """A step's process: one torch thread (results independent of --jobs), dies with its parent."""
    import ctypes
    import signal

    import torch

    global _EVENTS
    _EVENTS = events
    torch.set_num_threads(1)
    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    except OSError:  # not Linux: no parent-death signal; a killed study's steps run to their end
        import logging

        logging.getLogger(__name__).warning("no PR_SET_PDEATHSIG here: a step outlives a killed study")


def _run_step(paths: StudyPaths, config: StudyConfig, out: Path, arm: str,
              round0: dict[str, Any] | None) -> dict[str, Any] | None:
    runner = StepRunner(paths, config, out, _EVENTS.put)
    try:
        return runner.round0() if arm == ROUND0 else runner.arm(arm, round0)
    finally:
        runner.db.dispose()


def available_cores() -> int:
    """Cores this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:
        return os.cpu_count() or 1


class Study:
    """A study's steps on one database, frame store and artifacts folder, writing into ``out``.

    ``progress(event)`` is told, in this process, what every step does: ``{"arm", "kind"}`` with
    kind ``stage`` (``name``, ``total``), ``advance`` (an episode or a trial done), ``train``
    (``step``, ``loss``), ``say`` (``message``) and ``step`` (``round``: committed). After each
    ``step`` event, ``on_step(study)`` (``rac study run``: the report so far into the DB) runs there
    too, and every ``HEARTBEAT_S`` while it runs ``on_beat(study)`` (the study's heartbeat in the DB);
    their failures are logged and the study goes on (the final report is written all the same).
    """

    def __init__(self, paths: StudyPaths, config: StudyConfig, out: Path, *, resume: bool = False,
                 jobs: int | None = None, progress: Callable[[Event], None] | None = None,
                 on_step: Callable[[Study], None] | None = None,
                 on_beat: Callable[[Study], None] | None = None) -> None:
        self.paths, self.config, self.out, self.resume = paths, config, Path(out), resume
        self.on_step, self.on_beat = on_step, on_beat
        self.jobs = max(1, min(jobs or available_cores(), len(config.arms)))
        self.progress = progress or (lambda _e: None)
        self.state_path = self.out / STATE_FILE
        (self.out / ARMS_DIR).mkdir(parents=True, exist_ok=True)
        if self.state_path.exists():
            if not resume:
                raise Conflict(f"{self.out} already holds a study; pass --resume to continue it", field="out")
            if json.loads(self.state_path.read_text())["config"] != config.as_dict():
                raise Conflict(f"the study in {self.out} was started with another config", field="config")
        else:
            write_atomically(self.state_path, json.dumps({"config": config.as_dict(), "round0": None}, indent=1))

    def _recover(self) -> None:
        """The product's crash recovery: episodes a killed run left recording become incomplete."""
        from storage.recovery import recover

        db, store = self.paths.open()
        try:
            recover(db, store)
        finally:
            db.dispose()

    def _relay(self, events, stop: threading.Event) -> None:
        next_beat = 0.0
        while not stop.is_set() or not events.empty():
            if self.on_beat is not None and time.monotonic() >= next_beat:
                next_beat = time.monotonic() + HEARTBEAT_S
                self._call(self.on_beat, "the study's heartbeat")
            try:
                event = events.get(timeout=0.2)
            except queue.Empty:
                continue
            self.progress(event)
            if event["kind"] == "step" and self.on_step is not None:
                self._call(self.on_step, "the report after a step")

    def _call(self, hook: Callable[[Study], None], what: str) -> None:
        try:
            hook(self)
        except Exception:  # the DB's view of a study must never stop the study's own work
            logging.getLogger(__name__).exception("%s could not be written", what)

    def run(self) -> list[dict[str, Any]]:
        """Run every step not done yet; returns every step's record (round 0 first, then arm by arm)."""
        import multiprocessing as mp

        if self.resume:
            self._recover()
        context = mp.get_context("spawn")
        events, stop = context.Queue(), threading.Event()
        relay = threading.Thread(target=self._relay, args=(events, stop), daemon=True)
        relay.start()
        with ProcessPoolExecutor(self.jobs, mp_context=context, initializer=_child_setup,
                                 initargs=(events,)) as pool:
            try:
                round0 = pool.submit(_run_step, self.paths, self.config, self.out, ROUND0, None).result()
                futures = [pool.submit(_run_step, self.paths, self.config, self.out, arm, round0)
                           for arm in self.config.arms]
                wait(futures)
                for f in futures:
                    f.result()  # the first arm that failed raises here
            finally:
                stop.set()
                relay.join()
        return self.steps()

    def _arm_states(self, so_far: bool) -> dict[str, dict[str, Any]]:
        paths = {arm: self.out / ARMS_DIR / f"{arm}.json" for arm in self.config.arms}
        return {arm: json.loads(p.read_text()) for arm, p in paths.items() if not so_far or p.exists()}

    def steps(self, *, so_far: bool = False) -> list[dict[str, Any]]:
        """Every committed step's record, arm by arm in the config's order (``so_far``: of the arms
        started yet; else every arm must have its state file)."""
        return [row for state in self._arm_states(so_far).values() for row in state["rows"]]

    def experiments(self, *, so_far: bool = False) -> dict[str, int]:
        """Experiment id of round 0 and of every arm (``so_far``: of those created yet)."""
        round0 = json.loads(self.state_path.read_text())["round0"]
        ids = {} if so_far and round0 is None else {ROUND0: round0["experiment_id"]}
        return {**ids, **{arm: state["experiment_id"] for arm, state in self._arm_states(so_far).items()}}
