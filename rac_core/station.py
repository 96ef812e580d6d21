"""The station's control loop: every tick decide who drives, filter the action, apply it, publish it.

One :class:`StationLoop` owns one backend. Each tick (60 Hz by default):

    observe -> arbitration (consume requested events) -> action from the policy runner or the
    human input -> safety filter -> backend.act -> publish the frame to subscribers

The loop never waits on the database, rendering, the UI or inference: subscribers receive a
:class:`TickRecord` and must only enqueue it (the recorder hands it to the frame store's
background writer), the policy runner infers on its own thread, cameras render in their own
process, and input threads only *request* arbitration events (see ``rac_core.arbitration``).

Time: in real-time mode the loop sleeps to nominal tick times ``t0 + k / hz``; a tick that starts
late is counted, and when the loop falls more than one period behind it drops the missed slots
(counted as dropped) instead of bursting to catch up. In headless mode (scripted studies, tests)
ticks run back to back, faster than real time, and inference is waited for (a virtual clock):
runs are deterministic for a seed.

CPU priority: in real-time mode the loop's thread asks the OS for the nice level
``StationConfig.control_nice`` (-10 by default: ahead of the console's publisher threads, the
render process and a browser on the same machine). Without the right to raise its priority
(``CAP_SYS_NICE`` or a ``RLIMIT_NICE`` that allows it) it logs that once and runs at the process's
level; ``StationLoop.control_nice`` says which level it got.
"""

from __future__ import annotations

import threading
import time
from abc import ABC, abstractmethod
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from rac_core.arbitration import Arbiter, ArbitrationMode, Event, Phase, TickDecision
from rac_core.backend import CAMERA_NAMES, Backend, Observation, RobotView, TaskState, ToolPose
from rac_core.clutch import BimanualClutch, ClutchConfig
from rac_core.errors import Conflict, RacError
from rac_core.frame import Frame
from rac_core.realtime import raise_thread_priority
from rac_core.runtime import ChunkRunner, ChunkRunnerConfig, InvalidChunk, Policy, RunnerStep
from rac_core.safety import SafetyConfig, SafetyFilter
from rac_core.tally import INFERENCE_BOUNDS_S, LATENESS_BOUNDS_MS, TELEOP_BOUNDS_S, Tally
from rac_core.teleop import ButtonPresses, StaleInputGuard, TeleopDevice, TeleopSample, held
from rac_core.vocabulary import Actor, Outcome, SegmentKind


# The episode time limit's defaults, the one home of both: a setting (Settings.max_episode_s, a
# CollectPlan's, a rollout's) passes its value down to StationConfig.max_episode_s and the sim.
EPISODE_LIMIT_S = 60.0  # default time limit of an episode (s): scripted collection, rollouts, the simulator
LIVE_EPISODE_LIMIT_S = 120.0  # default on a live station, where a person drives (s)


@dataclass(frozen=True)
class StationConfig:
    """How the loop runs."""

    control_hz: float = 60.0  # tick rate (Hz); must match the backend's control rate
    camera_hz: float = 15.0  # rate at which camera frames are recorded and published (Hz)
    max_episode_s: float = EPISODE_LIMIT_S  # an episode that runs this long ends as a failure (s)
    realtime: bool = True  # sleep to nominal tick times; False: back-to-back ticks, virtual clock
    chunk_wait_s: float = 10.0  # headless mode: longest wait for a chunk before counting a stall (s)
    runner: ChunkRunnerConfig = field(default_factory=ChunkRunnerConfig)  # chunk request point
    control_nice: int | None = -10  # nice level the loop thread asks for in real-time mode (None: leave it)


@dataclass(frozen=True)
class EpisodeSpec:
    """What to run: mode, seed and the identity the recorder files it under."""

    mode: ArbitrationMode
    seed: int | None = None
    episode_id: int | None = None  # the DB episode this run records into (None: not recorded)
    max_episode_s: float | None = None  # overrides StationConfig.max_episode_s
    metadata: dict[str, Any] = field(default_factory=dict)  # free-form, passed to subscribers


@dataclass
class TickRecord:
    """One tick as subscribers see it: the frame to record and the station's live state.

    ``frame`` is the record the recorder stores as it is (its cameras filled on the ticks whose
    camera frames are recorded); the other fields are the live state only the station's
    subscribers see.
    """

    frame: Frame
    episode_id: int | None
    observation: Observation  # the observation the action was chosen from
    record_cameras: bool  # True on ticks whose camera frames are recorded (record_camera_hz)
    stalled: bool  # the policy's next chunk was late: the robot held


LATE_WINDOW_TICKS = 36_000  # ticks whose lateness LoopStats.late_ms keeps (10 min at 60 Hz), for benchmarks


@dataclass
class LoopStats:
    """Timing counters of the loop over the whole run of the station, kept up to date every tick
    (a metrics scrape reads them from another thread; the loop only increments them)."""

    ticks: int = 0
    late_ticks: int = 0  # ticks that started more than LATE_TOLERANCE_S after their nominal time
    dropped_ticks: int = 0  # nominal tick slots skipped because the loop fell behind
    stall_ticks: int = 0  # policy ticks held because the next chunk was late
    # lateness of the newest LATE_WINDOW_TICKS ticks (ms), real-time mode: bounded, as the service
    # runs for days; the whole run's lateness is in the tally below
    late_ms: deque[float] = field(default_factory=lambda: deque(maxlen=LATE_WINDOW_TICKS))
    lateness: Tally = field(default_factory=lambda: Tally(LATENESS_BOUNDS_MS))  # late_ms bucketed (ms)


LATE_TOLERANCE_S = 0.002  # a tick starting this much after its nominal time counts as late (s)


@dataclass(frozen=True)
class EpisodeSummary:
    """How an episode ended, as the recorder and the API report it."""

    spec: EpisodeSpec
    outcome: Outcome
    aborted: bool
    end_event: Event | None
    progress: int
    length: int  # frames recorded
    human_frames: int
    intervened: bool
    interventions: int
    stall_ticks: int
    late_ticks: int
    dropped_ticks: int
    safety: dict[str, int]  # per safety limit, ticks it acted
    failure_reason: str | None
    policy_name: str | None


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


class Subscriber:
    """Receives the loop's episodes and ticks; every method must return quickly (enqueue only)."""

    def on_episode_start(self, spec: EpisodeSpec, first: Observation) -> None:
        """A new episode began from observation ``first``."""

    def on_step(self, record: TickRecord) -> None:
        """One tick happened."""

    def on_episode_end(self, summary: EpisodeSummary) -> None:
        """The episode ended; no more ticks of it follow."""


class HumanInput(ABC):
    """Where human actions and button presses come from: a teleop device, or a scripted operator.

    Each tick the loop first calls :meth:`events` (the events the human asks for, requested from
    the arbiter and applied this tick), then, when a human drives, :meth:`action`. An input that
    reads a device reads it once per tick, in :meth:`events`, and computes the action of that
    tick from the same sample.
    """

    def begin_episode(self, spec: EpisodeSpec, backend: Backend) -> None:
        """A new episode starts on ``backend``."""

    @abstractmethod
    def events(self, phase: Phase, observation: Observation, task: TaskState, now: float) -> list[Event]:
        """Arbitration events the human triggers this tick (clutch, marks)."""

    @abstractmethod
    def action(self, phase: Phase, observation: Observation, commanded: np.ndarray, now: float) -> np.ndarray | None:
        """The human's 14-D action this tick, or None to hold the commanded pose."""

    def end_episode(self) -> None:
        """The episode ended."""


class TeleopInput(HumanInput):
    """A teleop device through the relative clutch mapping, with button edges as events.

    Grip pressed on either controller -> clutch engage; both released -> clutch release;
    A/X pressed -> mark correcting; B/Y pressed -> end intervention. With no input for the
    stale-input timeout while engaged, the arms hold and the clutch is released: the operator
    must re-engage, which re-latches the mapping (no jump). The device is read once per tick, in
    :meth:`events`; :meth:`action` drives from that same sample.
    """

    def __init__(self, device: TeleopDevice, clutch: ClutchConfig | None = None, stale_after_s: float = 0.1) -> None:
        self.device = device
        self.clutch = BimanualClutch(clutch)
        self.guard = StaleInputGuard(stale_after_s)
        self._grip = False
        self._presses = ButtonPresses()  # A/X and B/Y presses, the one detector
        self._need_regrip = False
        self._source = ""  # the input stream of the last sample (TeleopSample.source)
        self._sample: TeleopSample | None = None  # this tick's sample, read once by events()
        # age of the sample each human action was computed from, receipt to action (s)
        self.message_to_action = Tally(TELEOP_BOUNDS_S)

    def begin_episode(self, spec: EpisodeSpec, backend: Backend) -> None:
        self.clutch.release()
        self.guard.reset()
        sample = self._sample = self.device.latest()
        # buttons already held when the episode starts must be released first
        self._grip = held(sample, "grip")
        self._presses.begin(sample)  # presses before this episode belong to earlier ones
        self._need_regrip = self._grip
        self._source = sample.source if sample is not None else ""

    def events(self, phase: Phase, observation: Observation, task: TaskState, now: float) -> list[Event]:
        sample = self._sample = self.device.latest()  # the tick's one read of the device
        grip = held(sample, "grip")
        stale = self.guard.check(now, engaged=self._grip and not self._need_regrip,
                                 last_input_at=None if sample is None else sample.t_received,
                                 timeout_s=None if sample is None else sample.stale_after_s)
        out: list[Event] = []
        source = sample.source if sample is not None else self._source
        switched = source != self._source  # another device, or a new connection, took over
        self._source = source
        if (stale or switched) and self._grip and not self._need_regrip:
            self._need_regrip = True  # hold; re-engage needed (a new stream's poses are not increments)
            self.clutch.release()
            out.append(Event.CLUTCH_RELEASE)
        if self._need_regrip:
            if not grip:
                self._need_regrip = False
            self._grip = grip
        else:
            if grip and not self._grip:
                out.append(Event.CLUTCH_ENGAGE)
            elif not grip and self._grip:
                out.append(Event.CLUTCH_RELEASE)
            if grip != self._grip:
                # every engage latches afresh (and the gripper picks up again): where the policy
                # drives in between (HG-DAgger hands back on release), action() is not called and
                # the old latch would turn the controller's motion meanwhile into one increment
                self.clutch.release()
            self._grip = grip
        mark, end = self._presses.update(sample)
        if mark:
            out.append(Event.MARK_CORRECTING)
        if end:
            out.append(Event.END_INTERVENTION)
        return out

    def action(self, phase: Phase, observation: Observation, commanded: np.ndarray, now: float) -> np.ndarray | None:
        if self._need_regrip or self.guard.tripped:
            self.clutch.release()
            return None
        sample = self._sample  # the sample this tick's events() read
        if sample is not None:
            self.message_to_action.observe(now - sample.t_received)
        return self.clutch.command(sample, commanded)

    def end_episode(self) -> None:
        self.clutch.release()


class NoHuman(HumanInput):
    """No human at the station (evaluation, or a policy-only run)."""

    def events(self, phase: Phase, observation: Observation, task: TaskState, now: float) -> list[Event]:
        return []

    def action(self, phase: Phase, observation: Observation, commanded: np.ndarray, now: float) -> np.ndarray | None:
        return None


class VirtualTimeRunner:
    """The chunk schedule of :class:`ChunkRunner` on a virtual clock, for headless runs.

    Inference takes no virtual time: at the request point (``H // 2`` by default) the next chunk
    is inferred synchronously from the current observation and replaces the current one, so the
    first half of every chunk is executed, exactly as in real time when inference is on time.
    Runs are deterministic for a seeded policy. Nothing is ever late, so nothing stalls.
    """

    def __init__(self, policy: Policy, config: ChunkRunnerConfig | None = None) -> None:
        self.config = config or ChunkRunnerConfig()
        self._policy = policy
        self._pending: Policy | None = None
        self._chunk: np.ndarray | None = None
        self._index = 0
        self.chunks = 0
        self.inference_latency = Tally(INFERENCE_BOUNDS_S)  # wall time of every inference (s)

    @property
    def policy(self) -> Policy:
        """The policy driving the current episode."""
        return self._policy

    def swap_policy(self, policy: Policy) -> None:
        """Use ``policy`` from the next :meth:`reset` on."""
        self._pending = policy

    def reset(self, hold_action: np.ndarray | None = None) -> None:
        """Start an episode (installing a swapped policy)."""
        if self._pending is not None:
            self._policy, self._pending = self._pending, None
        self._policy.reset()
        self._chunk = None
        self.chunks = 0

    def flush(self, hold_action: np.ndarray | None = None) -> None:
        """Drop the current chunk: the next step infers from its observation."""
        self._chunk = None

    def close(self) -> None:
        """Nothing to stop: there is no worker thread."""

    def step(self, observation: dict[str, Any]) -> RunnerStep:
        """The action for this tick, inferring a new chunk when due."""
        if self._chunk is not None:
            at = self.config.request_at
            due = len(self._chunk) // 2 if at is None else min(at, len(self._chunk))
            if self._index >= max(1, due):
                self._chunk = None
        if self._chunk is None:
            started = time.perf_counter()
            chunk = np.asarray(self._policy.infer(observation), dtype=np.float64)
            self.inference_latency.observe(time.perf_counter() - started)
            if chunk.ndim != 2 or chunk.shape[1] != 14 or not np.all(np.isfinite(chunk)):
                raise InvalidChunk(f"policy returned a chunk of shape {chunk.shape} or with non-finite entries")
            self._chunk, self._index = chunk, 0
            self.chunks += 1
        action = self._chunk[self._index]
        self._index += 1
        return RunnerStep(action.copy(), held=False, stalled=False, chunk=self.chunks - 1, index=self._index - 1)


@dataclass(frozen=True)
class StationSnapshot:
    """The live state of the station, for the UI and the state stream (a copy; safe to keep)."""

    running: bool  # an episode is in progress
    episode_id: int | None
    mode: str | None
    phase: str | None
    clutch: bool
    subtask: int
    progress: int
    n_subtasks: int
    subtask_names: tuple[str, ...]
    frame: int  # frames of the current (or last) episode
    elapsed_s: float  # wall time since the episode started (s)
    late_ticks: int
    dropped_ticks: int
    stall_ticks: int
    interventions: int
    policy: str | None  # name of the policy that drives (or will drive the next episode)
    last_outcome: str | None  # outcome of the last finished episode
    last_error: str | None  # the last error the loop hit (an episode that crashed)
    # world poses of the tools' targets, per arm (the last applied action; before the first
    # episode, where the tools stand); empty when the loop has no RobotView
    tool_poses: tuple[ToolPose, ...] = ()
    # the robot model's qpos after the last tick (a read-only copy); None without a RobotView
    joint_positions: np.ndarray | None = None
    held: str | None = None  # why the robot waits for the operator's resume (Backend.hold_reason); None: it may move


class StationLoop:
    """Runs episodes on one backend; see the module docstring for what a tick does.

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
    def request(self, event: Event):  # -> Future[TransitionResult]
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

        dt = 1.0 / cfg.control_hz
        camera_every = max(1, int(round(cfg.control_hz / cfg.camera_hz)))
        max_ticks = int(round((spec.max_episode_s or cfg.max_episode_s) * cfg.control_hz))
        started = self._clock()
        slot = 0  # nominal tick slot (advances past dropped slots)
        frames = human_frames = stall_ticks = late_ticks = dropped = 0
        last_camera_time = -np.inf
        end_event: Event | None = None
        policy_name = self._runner.policy.metadata.name if self._runner is not None and mode != ArbitrationMode.DEMO else None
        with self._lock:
            self._snapshot = replace(
                self._idle_snapshot(spec, task), running=True, phase=self.arbiter.phase.value, policy=policy_name,
                **self._robot_state(commanded),
            )
        time_up = False
        while True:
            # --- timing
            late_s = 0.0
            if cfg.realtime:
                nominal = started + slot * dt
                now = self._clock()
                if now < nominal:
                    time.sleep(nominal - now)
                    now = self._clock()
                late_s = now - nominal
                if late_s > dt:  # fell behind: drop the missed slots instead of bursting
                    missed = int(late_s // dt)
                    dropped += missed
                    self.stats.dropped_ticks += missed
                    slot += missed
                    late_s -= missed * dt
                if late_s > LATE_TOLERANCE_S:
                    late_ticks += 1
                    self.stats.late_ticks += 1
                self.stats.late_ms.append(late_s * 1000.0)
                self.stats.lateness.observe(late_s * 1000.0)
            else:
                now = started + slot * dt  # virtual clock
            slot += 1
            self.stats.ticks += 1

            # --- arbitration: the task's detectors and the human's buttons request events
            task = self.backend.task_state()
            phase_now = self.arbiter.phase
            for event in self.human.events(phase_now, obs, task, now):
                self.arbiter.request(event)
            if task.success:
                self.arbiter.request(Event.TASK_SUCCESS)
            elif task.failed or frames >= max_ticks:
                time_up = not task.failed
                self.arbiter.request(Event.TASK_FAILURE)
            decision: TickDecision = self.arbiter.tick()
            if decision.ended:
                end_event = decision.end_event
                break

            # --- the action
            stalled = False
            if decision.actor == Actor.POLICY:
                assert self._runner is not None
                if decision.handover:
                    self._runner.flush(commanded)
                step = self._runner_step(obs)
                action, stalled = step.action, step.stalled
            else:
                human = self.human.action(decision.phase, obs, commanded, now)
                action = commanded if human is None else human
            filtered = self.safety.filter(action, decision.actor)
            applied = self.backend.act(filtered.action)
            commanded = np.asarray(applied.action, dtype=np.float64)

            record_cameras = frames % camera_every == 0
            if record_cameras and obs.image_times:
                newest = max(obs.image_times.values())
                record_cameras = newest > last_camera_time
                if record_cameras:
                    last_camera_time = newest
            frame = Frame(
                frame_index=frames,
                t_wall=self._wall(),
                t_sim=obs.t_sim,
                state=obs.state,
                action=applied.action.astype(np.float32),
                actor=decision.actor,
                segment=decision.segment,
                subtask=task.subtask,
                progress=task.progress,
                phase=decision.phase.value,
                clutch=decision.clutch_engaged,
                late_ms=late_s * 1000.0,
                safety=tuple(sorted(str(limit) for limit in filtered.limits)),
                privileged=obs.privileged if obs.privileged.size else None,
                **_recorded_cameras(obs, record_cameras),
            )
            record = TickRecord(frame=frame, episode_id=spec.episode_id, observation=obs,
                                record_cameras=record_cameras, stalled=stalled)
            self._publish("on_step", record)
            frames += 1
            human_frames += decision.actor == Actor.HUMAN
            stall_ticks += stalled
            self.stats.stall_ticks += stalled
            obs = self.backend.observe()
            robot = self._robot_state(commanded)
            with self._lock:
                self._snapshot = replace(
                    self._snapshot,
                    **robot,
                    phase=decision.phase.value,
                    clutch=decision.clutch_engaged,
                    subtask=task.subtask,
                    progress=task.progress,
                    frame=frames,
                    elapsed_s=self._clock() - started if cfg.realtime else frames * dt,
                    late_ticks=late_ticks,
                    dropped_ticks=dropped,
                    stall_ticks=stall_ticks,
                    interventions=self.arbiter.interventions,
                )

        self.human.end_episode()
        task = self.backend.task_state()
        aborted = end_event == Event.OPERATOR_ABORT
        failure_reason = task.failure_reason or ("time limit" if time_up else None)
        summary = EpisodeSummary(
            spec=spec,
            # the detector requests task_success itself; an operator may also declare it (real robot)
            outcome=Outcome.SUCCESS if end_event == Event.TASK_SUCCESS or (task.success and not aborted) else Outcome.FAILURE,
            aborted=aborted,
            end_event=end_event,
            progress=task.progress,
            length=frames,
            human_frames=human_frames,
            intervened=self.arbiter.interventions > 0,
            interventions=self.arbiter.interventions,
            stall_ticks=stall_ticks,
            late_ticks=late_ticks,
            dropped_ticks=dropped,
            safety=self.safety.counters.as_dict(),
            failure_reason=failure_reason,
            policy_name=policy_name,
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
