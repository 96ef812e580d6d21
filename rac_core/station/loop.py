"""The station loop: :class:`StationLoop` runs episodes on one backend, tick by tick (see
``rac_core.station`` for what a tick does and how time is kept)."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Sequence
from concurrent.futures import Future
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from rac_core.arbitration import Arbiter, ArbitrationMode, Event, Phase, TickDecision, TransitionResult
from rac_core.backend import CAMERA_NAMES, Backend, Observation, RobotView, TaskState
from rac_core.errors import Conflict, RacError
from rac_core.frame import Frame
from rac_core.realtime import raise_thread_priority
from rac_core.runtime import ChunkRunner, Policy
from rac_core.safety import SafetyConfig, SafetyFilter
from rac_core.station.config import EpisodeSpec, StationConfig
from rac_core.station.human import HumanInput, NoHuman
from rac_core.station.pacing import Pacer
from rac_core.station.records import EpisodeSummary, LoopStats, StationSnapshot, Subscriber, TickRecord
from rac_core.station.virtual_time import VirtualTimeRunner
from rac_core.vocabulary import Actor, Outcome


@dataclass
class _Episode:
    """The running episode's state on the loop thread, from one tick to the next."""

    spec: EpisodeSpec
    mode: ArbitrationMode
    policy_name: str | None  # the policy that drives (None in a demo)
    max_ticks: int  # the time limit in ticks
    camera_every: int  # record camera frames every this many ticks
    pacer: Pacer
    obs: Observation  # the newest observation
    commanded: np.ndarray  # the action applied last (float64)
    task: TaskState  # the task as it stood at this tick's arbitration
    frames: int = 0
    human_frames: int = 0
    stall_ticks: int = 0
    last_camera_time: float = -np.inf  # capture time of the newest recorded camera frame
    end_event: Event | None = None
    time_up: bool = False  # failed by the time limit

    def cameras_due(self) -> bool:
        """Whether this tick records camera frames: on every ``camera_every``-th tick, when a camera
        delivered an image newer than the last one recorded."""
        due = self.frames % self.camera_every == 0
        if due and self.obs.image_times:
            newest = max(self.obs.image_times.values())
            due = newest > self.last_camera_time
            if due:
                self.last_camera_time = newest
        return due


def _recorded_cameras(obs: Observation, record_cameras: bool) -> dict[str, dict[str, Any]]:
    """The frame's ``cameras`` and ``camera_times``: the images of the recorded cameras on a
    recording tick, none on the others."""
    cameras: dict[str, np.ndarray] = {}
    times: dict[str, float] = {}
    if record_cameras:
        for name, image in obs.images.items():
            if name in CAMERA_NAMES:
                cameras[name] = image
                times[name] = obs.image_times.get(name, obs.t_sim)
    return {"cameras": cameras, "camera_times": times}


class StationLoop:
    """Runs episodes on one backend; see ``rac_core.station`` for what a tick does.

    Use :meth:`run_episode` to run one episode on the calling thread (headless studies), or
    :meth:`start` to run a loop thread that takes :meth:`start_episode` commands from any thread.
    """

    def __init__(
        self,
        backend: Backend,
        *,
        policy: Policy | None = None,
        human: HumanInput | None = None,
        config: StationConfig | None = None,
        safety: SafetyConfig | None = None,
        subscribers: Sequence[Subscriber] = (),
        clock: Callable[[], float] = time.monotonic,
        wall_clock: Callable[[], float] = time.time,
        view: RobotView | None = None,
    ) -> None:
        self.backend = backend
        self.view = view  # the robot's model, joints and tool poses, for the snapshot (None: not shown)
        self.config = config or StationConfig(control_hz=backend.control_hz)
        if abs(self.config.control_hz - backend.control_hz) > 1e-9:
            raise Conflict(
                f"station runs at {self.config.control_hz} Hz but the backend at {backend.control_hz} Hz"
            )
        spec = backend.action_spec
        self.safety = SafetyFilter(safety or SafetyConfig.from_bounds(spec.low, spec.high))
        self.human = human or NoHuman()
        self.subscribers: list[Subscriber] = list(subscribers)
        self.arbiter = Arbiter(ArbitrationMode.EVAL)
        self._runner: ChunkRunner | VirtualTimeRunner | None = self._make_runner(policy) if policy is not None else None
        self._pending_policy: Policy | None = None
        self._clock = clock
        self._wall = wall_clock
        self._lock = threading.Lock()
        self._commands: list[EpisodeSpec] = []
        self._busy = False  # an episode is queued or running on the loop thread
        self._wake = threading.Condition(self._lock)
        self._thread: threading.Thread | None = None
        self.control_nice: int | None = None  # the loop thread's nice level once it asked (None: not asked)
        self._stop = False
        self.stats = LoopStats()
        try:  # show the task's sub-tasks before the first episode
            initial_task = backend.task_state()
        except RacError:
            initial_task = None
        try:  # and the robot as it stands
            robot = self._robot_state(backend.current_action())
        except RacError:
            robot = {}
        self._snapshot = replace(self._idle_snapshot(None, initial_task), **robot)
        self.on_policy_swap: list[Callable[[str], None]] = []  # told the new policy's name at each swap

    # -- policy --------------------------------------------------------------------------------
    def _make_runner(self, policy: Policy) -> ChunkRunner | VirtualTimeRunner:
        if self.config.realtime:
            return ChunkRunner(policy, self.config.runner)
        return VirtualTimeRunner(policy, self.config.runner)

    @property
    def runner(self) -> ChunkRunner | VirtualTimeRunner | None:
        """What serves the policy's actions (None before a policy is installed)."""
        return self._runner

    @property
    def policy_name(self) -> str | None:
        """Name of the policy the next (or current) episode runs."""
        pending = self._pending_policy
        if pending is not None:
            return pending.metadata.name
        return self._runner.policy.metadata.name if self._runner is not None else None

    def swap_policy(self, policy: Policy) -> None:
        """Run ``policy`` from the next episode on; never in the middle of one."""
        with self._lock:
            self._pending_policy = policy

    def _install_pending_policy(self) -> None:
        with self._lock:
            policy, self._pending_policy = self._pending_policy, None
        if policy is None:
            return
        if self._runner is None:
            self._runner = self._make_runner(policy)
        else:
            self._runner.swap_policy(policy)
        for callback in self.on_policy_swap:
            callback(policy.metadata.name)

    # -- commands from other threads -------------------------------------------------------------
    def request(self, event: Event) -> Future[TransitionResult]:
        """Ask for an arbitration event at the next tick (thread-safe)."""
        return self.arbiter.request(event)

    def start_episode(self, spec: EpisodeSpec) -> None:
        """Queue an episode for the loop thread. Conflict if one is running or queued."""
        with self._lock:
            if self._thread is None:
                raise Conflict("the station loop is not running: call start() first")
            # busy from the moment an episode is queued until it has ended (no window in between)
            if self._busy or self._snapshot.running or self._commands:
                raise Conflict("an episode is already running on this station")
            self._busy = True
            self._commands.append(spec)
            self._wake.notify_all()

    @property
    def busy(self) -> bool:
        """An episode is queued or running on the loop thread."""
        with self._lock:
            return self._busy

    def snapshot(self) -> StationSnapshot:
        """The live state (cheap; safe from any thread), with the backend's hold as it is now."""
        with self._lock:
            snap = self._snapshot
        held = self.backend.hold_reason()
        return snap if held == snap.held else replace(snap, held=held)

    def start(self) -> None:
        """Start the loop thread."""
        with self._lock:
            if self._thread is not None:
                return
            self._stop = False
            self._thread = threading.Thread(target=self._serve, name="station-loop", daemon=True)
            self._thread.start()

    def stop(self, timeout: float = 5.0) -> None:
        """Abort a running episode and stop the loop thread."""
        with self._lock:
            thread = self._thread
            self._stop = True
            self._wake.notify_all()
        if thread is not None:
            if self._snapshot.running:
                self.arbiter.request(Event.OPERATOR_ABORT)
            thread.join(timeout)
        with self._lock:
            self._thread = None
        if self._runner is not None:
            self._runner.close()

    def _serve(self) -> None:
        if self.config.realtime and self.config.control_nice is not None:
            self.control_nice = raise_thread_priority(self.config.control_nice)
        while True:
            with self._lock:
                while not self._commands and not self._stop:
                    self._wake.wait()
                if self._stop:
                    return
                spec = self._commands.pop(0)
            try:
                self.run_episode(spec)
            except RacError as exc:
                with self._lock:
                    self._snapshot = replace(self._snapshot, running=False, last_error=str(exc))
            except Exception as exc:  # keep the station alive; the error is shown to the operator
                with self._lock:
                    self._snapshot = replace(self._snapshot, running=False, last_error=f"{type(exc).__name__}: {exc}")
            finally:
                with self._lock:
                    self._busy = False

    # -- the episode -------------------------------------------------------------------------------
    def _idle_snapshot(self, spec: EpisodeSpec | None, task: TaskState | None) -> StationSnapshot:
        return StationSnapshot(
            running=False,
            episode_id=spec.episode_id if spec else None,
            mode=spec.mode.value if spec else None,
            phase=None,
            clutch=False,
            subtask=task.subtask if task else 0,
            progress=task.progress if task else 0,
            n_subtasks=task.n_subtasks if task else 0,
            subtask_names=task.subtask_names if task else (),
            frame=0,
            elapsed_s=0.0,
            late_ticks=0,
            dropped_ticks=0,
            stall_ticks=0,
            interventions=0,
            policy=self.policy_name if hasattr(self, "_runner") else None,
            last_outcome=None,
            last_error=None,
        )

    def _robot_state(self, action: np.ndarray) -> dict[str, Any]:
        """The snapshot's tool poses (targets of ``action``) and joint positions, read now."""
        if self.view is None:
            return {}
        joints = np.array(self.view.joint_positions(), dtype=np.float64)
        joints.flags.writeable = False  # the snapshot is shared with other threads
        return {"tool_poses": self.view.tool_poses(action), "joint_positions": joints}

    def _publish(self, method: str, *args: Any) -> None:
        for sub in self.subscribers:
            getattr(sub, method)(*args)

    def run_episode(self, spec: EpisodeSpec) -> EpisodeSummary:
        """Run one episode to its end on the calling thread and return its summary."""
        ep = self._begin_episode(spec)
        while True:
            now, late_s = ep.pacer.next_tick()
            decision = self._arbitrate(ep, now)
            if decision.ended:
                ep.end_event = decision.end_event
                break
            self._tick(ep, decision, now, late_s)
        return self._end_episode(ep)

    def _begin_episode(self, spec: EpisodeSpec) -> _Episode:
        """Reset the backend and everything that acts on it for ``spec``; tell the subscribers."""
        cfg = self.config
        mode = ArbitrationMode(spec.mode)
        self._install_pending_policy()
        if mode != ArbitrationMode.DEMO and self._runner is None:
            raise Conflict(f"a {mode.value} episode needs a policy, and the station has none")
        obs = self.backend.reset(spec.seed)
        commanded = np.asarray(self.backend.current_action(), dtype=np.float64)
        self.arbiter.start_episode(mode)
        self.safety.reset(commanded)
        if self._runner is not None:
            self._runner.reset(commanded)
        self.human.begin_episode(spec, self.backend)
        task = self.backend.task_state()
        self._publish("on_episode_start", spec, obs)
        ep = _Episode(
            spec=spec, mode=mode,
            policy_name=self._runner.policy.metadata.name if self._runner is not None and mode != ArbitrationMode.DEMO else None,
            max_ticks=int(round((spec.max_episode_s or cfg.max_episode_s) * cfg.control_hz)),
            camera_every=max(1, int(round(cfg.control_hz / cfg.record_camera_hz))),
            pacer=Pacer(cfg, self._clock, self.stats), obs=obs, commanded=commanded, task=task,
        )
        with self._lock:
            self._snapshot = replace(
                self._idle_snapshot(spec, task), running=True, phase=self.arbiter.phase.value, policy=ep.policy_name,
                **self._robot_state(commanded),
            )
        return ep

    def _arbitrate(self, ep: _Episode, now: float) -> TickDecision:
        """This tick's decision: the task's detectors, the time limit and the human's buttons request events."""
        ep.task = task = self.backend.task_state()
        for event in self.human.events(self.arbiter.phase, ep.obs, task, now):
            self.arbiter.request(event)
        if task.success:
            self.arbiter.request(Event.TASK_SUCCESS)
        elif task.failed or ep.frames >= ep.max_ticks:
            ep.time_up = not task.failed
            self.arbiter.request(Event.TASK_FAILURE)
        return self.arbiter.tick()

    def _tick(self, ep: _Episode, decision: TickDecision, now: float, late_s: float) -> None:
        """Act on ``decision``: the action through the safety filter to the backend, the frame to
        the subscribers, then the next observation and the snapshot."""
        action, stalled = self._action(ep, decision, now)
        filtered = self.safety.filter(action, decision.actor)
        applied = self.backend.act(filtered.action)
        ep.commanded = np.asarray(applied.action, dtype=np.float64)
        record_cameras = ep.cameras_due()
        frame = Frame(
            frame_index=ep.frames,
            t_wall=self._wall(),
            t_sim=ep.obs.t_sim,
            state=ep.obs.state,
            action=applied.action.astype(np.float32),
            actor=decision.actor,
            segment=decision.segment,
            subtask=ep.task.subtask,
            progress=ep.task.progress,
            phase=decision.phase.value,
            clutch=decision.clutch_engaged,
            late_ms=late_s * 1000.0,
            safety=tuple(sorted(str(limit) for limit in filtered.limits)),
            privileged=ep.obs.privileged if ep.obs.privileged.size else None,
            **_recorded_cameras(ep.obs, record_cameras),
        )
        self._publish("on_step", TickRecord(frame=frame, episode_id=ep.spec.episode_id, observation=ep.obs,
                                            record_cameras=record_cameras, stalled=stalled))
        ep.frames += 1
        ep.human_frames += decision.actor == Actor.HUMAN
        ep.stall_ticks += stalled
        self.stats.stall_ticks += stalled
        ep.obs = self.backend.observe()
        self._show_tick(ep, decision)

    def _action(self, ep: _Episode, decision: TickDecision, now: float) -> tuple[np.ndarray, bool]:
        """The proposed action of whoever drives this tick, and whether the policy's chunk was late."""
        if decision.actor == Actor.POLICY:
            assert self._runner is not None
            if decision.handover:
                self._runner.flush(ep.commanded)
            step = self._runner_step(ep.obs)
            return step.action, step.stalled
        human = self.human.action(decision.phase, ep.obs, ep.commanded, now)
        return (ep.commanded if human is None else human), False

    def _show_tick(self, ep: _Episode, decision: TickDecision) -> None:
        """The snapshot after a tick."""
        robot = self._robot_state(ep.commanded)
        with self._lock:
            self._snapshot = replace(
                self._snapshot,
                **robot,
                phase=decision.phase.value,
                clutch=decision.clutch_engaged,
                subtask=ep.task.subtask,
                progress=ep.task.progress,
                frame=ep.frames,
                elapsed_s=ep.pacer.elapsed(ep.frames),
                late_ticks=ep.pacer.late_ticks,
                dropped_ticks=ep.pacer.dropped_ticks,
                stall_ticks=ep.stall_ticks,
                interventions=self.arbiter.interventions,
            )

    def _end_episode(self, ep: _Episode) -> EpisodeSummary:
        """How the episode ended, in the snapshot and to the subscribers."""
        self.human.end_episode()
        task = self.backend.task_state()
        aborted = ep.end_event == Event.OPERATOR_ABORT
        # the detector requests task_success itself; an operator may also declare it (real robot)
        success = ep.end_event == Event.TASK_SUCCESS or (task.success and not aborted)
        summary = EpisodeSummary(
            spec=ep.spec,
            outcome=Outcome.SUCCESS if success else Outcome.FAILURE,
            aborted=aborted,
            end_event=ep.end_event,
            progress=task.progress,
            length=ep.frames,
            human_frames=ep.human_frames,
            intervened=self.arbiter.interventions > 0,
            interventions=self.arbiter.interventions,
            stall_ticks=ep.stall_ticks,
            late_ticks=ep.pacer.late_ticks,
            dropped_ticks=ep.pacer.dropped_ticks,
            safety=self.safety.counters.as_dict(),
            failure_reason=task.failure_reason or ("time limit" if ep.time_up else None),
            policy_name=ep.policy_name,
        )
        with self._lock:
            self._snapshot = replace(
                self._snapshot, running=False, phase=Phase.ENDED.value, clutch=False,
                progress=task.progress, last_outcome="aborted" if aborted else summary.outcome.value,
            )
        self._publish("on_episode_end", summary)
        return summary

    def _runner_step(self, obs: Observation):
        assert self._runner is not None
        return self._runner.step(obs.to_dict())
