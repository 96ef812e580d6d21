"""Scripted operators for headless simulation studies, built from the sim's scripted expert.

They stand in for a teleoperator behind the same :class:`~rac_core.station.HumanInput` interface
the VR clutch uses, and follow the protocols' rules the way a trained operator would:

- :class:`RacOperator` watches the privileged state; when failure looks imminent (the current
  sub-task stagnates, no milestone of it has been reached for a while, a gripper closed on
  nothing, an object falls, the socket tips in the policy's hand, the policy stalls) it engages the clutch, *recovers* to the
  start region of the current sub-task with the expert's ``recover_action`` (letting go of what
  the arms hold first), marks "recovered, now correcting", *corrects* with the expert's "correct
  from here" until the sub-task is done (standing up parts that fell over, grasping again parts
  held tilted), then ends the intervention (rule 2 ends the episode). With ``OperatorConfig(recover=False)``
  it skips the recovery and corrects from the current state, still ending the episode after the
  intervention: the paper's "RaC without rule 1" ablation (``rac_rule2_only`` in ``rac study``).
- :class:`HgDaggerOperator` engages on the same signals, corrects from the current state and
  releases the clutch when the sub-task is done: the policy resumes.
- :class:`DemoOperator` drives the whole episode with the expert (round-0 demonstrations).
- :class:`DaggerOperator` never takes over: it is the oracle of protocol ``dagger`` (simulator
  only), which drives short segments of the expert's own trajectory in a fork of the simulator
  from the states the policy visits; :class:`OracleLabels` records them beside the policy's
  frames (each of theirs a human frame).

Each takeover (the clutch engaging, and the mark from recovering to correcting) starts the expert
with ``ScriptedExpert.take_over``: its targets continue the robot's motion, as a teleoperator's
hand picks up a moving arm, rather than stopping the arm where it is and starting again (issue 26:
with it, round 1 on pi_0 completed 76 of 80 interventions, against 93.4% before).

Every operator records where it marked correcting (``marks``) so the automatic labeller's
proposals can be scored against the operator's true split.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from rac_core.arbitration import Event, Phase
from rac_core.backend import ARM_ACTION_DIM, ARMS, Backend, Observation, TaskState
from rac_core.errors import InvalidInput
from rac_core.frame import Frame
from rac_core.safety import SafetyConfig, SafetyFilter
from rac_core.se3 import SO3
from rac_core.station import EpisodeSpec, EpisodeSummary, HumanInput, Subscriber, TickRecord
from rac_core.vocabulary import Actor, SegmentKind


# The scripted expert's per-episode variation (grasp offsets, hover, speed) when it records
# demonstrations: round-0 demos that all looked alike would teach a policy one path and nothing
# about the states around it. Interventions are the expert acting from the policy's states, so
# they need none (OperatorConfig.noise).
DEMO_NOISE = 1.0


@dataclass(frozen=True)
class OperatorConfig:
    """When a scripted operator steps in and how long it tries."""

    patience_s: float = 12.0  # a sub-task taking longer than this under the policy is failing (s)
    milestone_patience_s: float = 6.0  # no new milestone for this long is failing (s; the expert's longest gap is about 3 s)
    empty_grasp_s: float = 0.25  # a gripper commanded closed with nothing between its pads this long has missed (s)
    fall_speed: float = 0.35  # an object falling faster than this is being dropped (m/s)
    # the block, once seated, rising this far off the socket's floor is being pulled out (m): the
    # policy lifting before it lets go, or the cap jammed on it; a moment later it tips and falls
    pull_out: float = 0.006
    stall_s: float = 0.5  # the policy holding the robot this long counts as stalled (s)
    socket_tilt_deg: float = 15.0  # the socket lifted and tilted further than this is tipping (degrees)
    socket_off_table: float = 0.005  # the socket's origin this high is off the table (m)
    recover_timeout_s: float = 8.0  # give up reaching the start region after this long (s)
    correct_timeout_s: float = 25.0  # give up correcting after this long (s)
    noise: float = 0.0  # expert noise of the operator's own motions
    recover: bool = True  # RaC rule 1: recover to the sub-task's start region first (False: "rule 2 only")
    seed: int = 0  # seeds the expert's noise
    # dagger's oracle: a segment of the expert's own ticks from the state the policy reached, every
    # this many policy ticks, this long: twice the policy's 16-action chunk, so each of its first 17
    # frames carries a whole chunk of the expert's
    label_every: int = 32
    label_horizon: int = 32

    def __post_init__(self) -> None:
        for name in ("label_every", "label_horizon"):
            if int(getattr(self, name)) < 1:
                raise InvalidInput(f"{name} must be >= 1 ticks, got {getattr(self, name)}", field=name)


@dataclass
class Intervention:
    """One intervention of a scripted operator, in frame indices of the episode."""

    start: int  # first human frame
    mark: int | None = None  # first correction frame (the operator's true recovery/correction split)
    end: int | None = None  # one past the last human frame
    reason: str = ""  # why the operator stepped in
    # the intervention finished the sub-task (False: its correction timed out); None while running, or
    # when the episode ended otherwise (a failure) before it did
    completed: bool | None = None


class _ExpertOperator(HumanInput):
    """Shared machinery: the expert, the tick counter and the failure watch."""

    def __init__(self, backend: Backend, config: OperatorConfig | None = None) -> None:
        from rac_core.sim.env import SimBackend
        from rac_core.sim.expert import ScriptedExpert

        if not isinstance(backend, SimBackend):
            raise InvalidInput("scripted operators read privileged state: they need the simulator backend")
        self.backend = backend
        self.config = config or OperatorConfig()
        self.expert = ScriptedExpert(backend, noise=self.config.noise, seed=self.config.seed)
        self.dt = 1.0 / backend.control_hz
        self.interventions: list[Intervention] = []
        self._tick = 0
        from rac_core.sim.milestones import MilestoneTracker

        self._milestones = MilestoneTracker()
        names = backend.observation_spec.state_names
        self._grip_index = {arm: (names.index(f"{arm}.gripper_cmd"), names.index(f"{arm}.gripper_opening"))
                            for arm in ("left", "right")}

    def begin_episode(self, spec: EpisodeSpec, backend: Backend) -> None:
        self.expert.reset(None if spec.seed is None else spec.seed + 7_919 + self.config.seed)
        self.interventions = []
        self._tick = 0
        self._subtask = -1
        self._subtask_since = 0
        self._held_since: int | None = None
        self._last_action: np.ndarray | None = None
        self._engaged_progress = 0
        self._phase_since = 0
        self._milestones.reset()
        self._milestone_since = 0
        self._empty_since = {arm: None for arm in self._grip_index}
        self._block_seated = False

    @property
    def current(self) -> Intervention | None:
        """The intervention in progress, if any."""
        if self.interventions and self.interventions[-1].end is None:
            return self.interventions[-1]
        return None

    def _failing(self, obs: Observation, task: TaskState, commanded_still: bool) -> str | None:
        if task.subtask != self._subtask:
            self._subtask, self._subtask_since = task.subtask, self._tick
        if (self._tick - self._subtask_since) * self.dt > self.config.patience_s:
            return f"sub-task {task.subtask} stagnates"
        reason = self._milestone_stalled(task) or self._empty_grasp(obs)
        if reason is not None:
            return reason
        if self._pulled_out():
            return "the seated block is pulled out"
        if self._socket_tipping():
            return "the socket tips"
        speeds = self._object_fall_speeds(obs)
        if speeds.size and float(speeds.max()) > self.config.fall_speed:
            return "an object is falling"
        if commanded_still:
            self._held_since = self._tick if self._held_since is None else self._held_since
            if (self._tick - self._held_since) * self.dt > self.config.stall_s:
                return "the policy stalls"
        else:
            self._held_since = None
        return None

    def _milestone_stalled(self, task: TaskState) -> str | None:
        before = self._milestones.furthest
        if self._milestones.update(self.backend.physics, task.progress) != before:
            self._milestone_since = self._tick
        if (self._tick - self._milestone_since) * self.dt > self.config.milestone_patience_s:
            return f"no milestone for {self.config.milestone_patience_s:g} s"
        return None

    def _empty_grasp(self, obs: Observation) -> str | None:
        """A gripper commanded closed whose pads met nothing: closed narrower than the thinnest part."""
        from rac_core.sim import scene

        thinnest = 2 * min(scene.HANDLE_HALF[0], scene.BLOCK_HALF[0]) - 0.012  # the expert's in_gripper slack
        for arm, (cmd, opening) in self._grip_index.items():
            if obs.state[cmd] > 0.5 and obs.state[opening] < thinnest:
                since = self._empty_since[arm] = self._tick if self._empty_since[arm] is None else self._empty_since[arm]
                if (self._tick - since) * self.dt > self.config.empty_grasp_s:
                    return f"the {arm} gripper closed on nothing"
            else:
                self._empty_since[arm] = None
        return None

    def _pulled_out(self) -> bool:
        """The block stood on the socket's floor earlier in the episode and is rising out of it now."""
        from rac_core.sim import scene
        from rac_core.sim.task import block_inserted

        phys = self.backend.physics
        if block_inserted(phys):
            self._block_seated = True
            return False
        if not self._block_seated:
            return False
        ps, rs = phys.object_pose("blue_socket")
        rel = rs.T @ (phys.object_pose("white_block")[0] - ps)
        inside = abs(rel[0]) < scene.SOCKET_INNER and abs(rel[1]) < scene.SOCKET_INNER
        risen = rel[2] - (scene.SOCKET_FLOOR + scene.BLOCK_HALF[2])
        if not inside or risen > scene.SOCKET_DEPTH:
            self._block_seated = False  # out of the socket: watched again only once it is seated again
            return False
        return bool(risen > self.config.pull_out)

    def _socket_tipping(self) -> bool:
        """The socket is off the table and tilted past ``socket_tilt_deg``: carried like that, it tips
        over a moment later (with what is in it), and a socket on its side is beyond the operator's
        skills, so it steps in before."""
        p, r = self.backend.physics.object_pose("blue_socket")
        return bool(p[2] > self.config.socket_off_table and r[2, 2] < np.cos(np.radians(self.config.socket_tilt_deg)))

    def _object_fall_speeds(self, obs: Observation) -> np.ndarray:
        names = self.backend.observation_spec.privileged_names
        idx = [i for i, n in enumerate(names) if n.endswith(".linvel.z")]
        return -obs.privileged[idx] if idx else np.zeros(0)

    def _still(self, obs: Observation) -> bool:
        names = self.backend.observation_spec.state_names
        idx = [i for i, n in enumerate(names) if ".ee_linvel." in n]
        return bool(np.linalg.norm(obs.state[idx]) < 1e-3)

    def events(self, phase: Phase, observation: Observation, task: TaskState, now: float) -> list[Event]:
        # called once per tick, before the frame of this tick is recorded: self._tick is its index
        try:
            return self._decide(phase, observation, task)
        finally:
            self._tick += 1

    def _decide(self, phase: Phase, observation: Observation, task: TaskState) -> list[Event]:
        return []

    def end_episode(self) -> None:
        cur = self.current
        if cur is not None:
            cur.end = self._tick - 1 if self._tick else 0
            if cur.completed is None and self.backend.task_state().progress > self._engaged_progress:
                cur.completed = True  # the episode ended on the sub-task it was finishing (the task's success)


class RacOperator(_ExpertOperator):
    """Recover to the current sub-task's start region, then correct it, then end (rule 1 and 2)."""

    def _decide(self, phase: Phase, observation: Observation, task: TaskState) -> list[Event]:
        out: list[Event] = []
        if phase == Phase.POLICY:
            reason = self._failing(observation, task, self._still(observation) and self._tick > 30)
            if reason is not None:
                self.interventions.append(Intervention(start=self._tick, reason=reason))
                self._engaged_progress = task.progress
                self._phase_since = self._tick
                out.append(Event.CLUTCH_ENGAGE)
                self.expert.take_over(observation)
                if not self.config.recover:
                    # rule 2 only: both events apply in this tick, so no frame is labelled recovery
                    self.current.mark = self._tick
                    out.append(Event.MARK_CORRECTING)
        elif phase == Phase.RECOVERY:
            timed_out = (self._tick - self._phase_since) * self.dt > self.config.recover_timeout_s
            # letting go of a part can finish the sub-task (a block released into the socket drops
            # in): then there is nothing to recover to, and the correction ends on its first tick
            done = task.progress > self._engaged_progress
            if done or self.expert.in_start_region(task.subtask, observation) or timed_out:
                self.current.mark = self._tick
                self._phase_since = self._tick
                self.expert.take_over(observation)
                out.append(Event.MARK_CORRECTING)
        elif phase == Phase.CORRECTION:
            timed_out = (self._tick - self._phase_since) * self.dt > self.config.correct_timeout_s
            if task.progress > self._engaged_progress or timed_out:
                self.current.completed = task.progress > self._engaged_progress
                out.append(Event.END_INTERVENTION)
        return out

    def action(self, phase: Phase, observation: Observation, commanded: np.ndarray, now: float) -> np.ndarray | None:
        if phase == Phase.RECOVERY:
            return self.expert.recover_action(observation)
        if phase == Phase.CORRECTION:
            return self.expert.act(observation)
        return None


class HgDaggerOperator(_ExpertOperator):
    """Correct from the current state until the sub-task is done, then hand back to the policy."""

    def _decide(self, phase: Phase, observation: Observation, task: TaskState) -> list[Event]:
        out: list[Event] = []
        if phase == Phase.POLICY:
            reason = self._failing(observation, task, self._still(observation) and self._tick > 30)
            if reason is not None:
                self.interventions.append(Intervention(start=self._tick, mark=self._tick, reason=reason))
                self._engaged_progress = task.progress
                self._phase_since = self._tick
                self.expert.take_over(observation)
                out.append(Event.CLUTCH_ENGAGE)
        elif phase == Phase.CORRECTION:
            timed_out = (self._tick - self._phase_since) * self.dt > self.config.correct_timeout_s
            if task.progress > self._engaged_progress or timed_out:
                self.current.completed = task.progress > self._engaged_progress
                self.current.end = self._tick
                self._subtask, self._subtask_since = task.subtask, self._tick
                self._milestone_since = self._tick
                out.append(Event.CLUTCH_RELEASE)
        return out

    def action(self, phase: Phase, observation: Observation, commanded: np.ndarray, now: float) -> np.ndarray | None:
        return self.expert.act(observation) if phase == Phase.CORRECTION else None


class DemoOperator(_ExpertOperator):
    """Drives a whole demonstration with the scripted expert."""

    def action(self, phase: Phase, observation: Observation, commanded: np.ndarray, now: float) -> np.ndarray | None:
        return self.expert.act(observation)


# The policy's executed action "differs" from the expert's at the same offset from the same state
# past these gaps (m on a tool position, rad on a tool rotation, gripper units): well above float32
# rounding, well below a grasp's clearance.
LABEL_DIFF_M = 0.001
LABEL_DIFF_RAD = 0.01
LABEL_DIFF_GRIP = 0.05


@dataclass
class LabelStats:
    """What the oracle recorded in one dagger episode, and how far the policy's actions were from its own."""

    frames: int = 0  # oracle frames recorded (the expert's segments)
    segments: int = 0  # oracle segments driven
    compared: int = 0  # policy ticks compared with the expert's action at the same offset from the same state
    differing: int = 0  # of those, ticks whose executed action differs from the expert's (LABEL_DIFF_*)
    gap_mm_sum: float = 0.0  # sum over compared ticks of the larger tool-position gap of the two arms (mm)

    @property
    def mean_gap_mm(self) -> float:
        """Mean tool-position gap between the policy's and the expert's actions (mm; 0 with none compared)."""
        return self.gap_mm_sum / self.compared if self.compared else 0.0

    def as_dict(self) -> dict[str, float | int]:
        """``{"frames", "segments", "compared", "differing", "mean_gap_mm"}`` (JSON types)."""
        return {"frames": self.frames, "segments": self.segments, "compared": self.compared,
                "differing": self.differing, "mean_gap_mm": round(self.mean_gap_mm, 3)}


@dataclass(frozen=True)
class OracleTick:
    """One tick of an oracle segment: what the expert saw, what it commanded (after the safety
    filter and the backend's clipping), the task then and the limits that acted."""

    observation: Observation
    action: np.ndarray  # float64, 14-D
    task: TaskState
    safety: tuple[str, ...]


class DaggerOperator(_ExpertOperator):
    """The oracle of protocol ``dagger``: never takes over; from the states the policy reaches it
    drives the expert's own next ``label_horizon`` ticks in a fork of the simulator.

    The policy drives every tick of a dagger episode (arbitration mode ``dagger`` takes no human
    input; the episode ends at task success, failure or the time limit, as an evaluation does).
    Every ``label_every`` ticks of the policy, :meth:`drive_segment` forks the simulator at the
    state the policy reached (``SimBackend.fork``), lets the expert take over there as if it had
    driven there (``ScriptedExpert.take_over``: its targets continue the tools' observed motion)
    and drive ``label_horizon`` ticks, and restores the state: the policy goes on as if nothing
    had run. :class:`OracleLabels` records those ticks as human correction frames beside the
    policy's own, which the dataset then leaves out (an intervened episode adds only its human
    frames).

    Why segments and not a label per tick (issue 26): the policy predicts a chunk of 16 absolute
    targets from one state, and trains on a frame's next 16 stored actions. Labels computed tick
    by tick on the states the policy went on to reach make that chunk the policy's own path with
    the expert's lead added, not what the expert would do from the first state: two versions did
    so (one continued the robot's command, one moved at the goal's planned speed) and one round of
    either left pi_0 far worse (0.28 -> 0.10, 0.58 -> 0.17). A segment is the expert's own
    trajectory from a state the policy reached, so each of its first ``label_horizon - chunk + 1``
    frames carries the expert's whole chunk from there, as a demonstration's frames do.

    The segment's actions pass a safety filter started from the command the robot holds, as a
    human's would; its observations carry no camera images (the fork renders nothing). ``stats``
    compares the policy's next executed actions with the segment's, offset by offset. All of it
    runs on the loop's thread (a headless simulation's: a live station has no oracle).
    """

    def begin_episode(self, spec: EpisodeSpec, backend: Backend) -> None:
        super().begin_episode(spec, backend)
        action_spec = backend.action_spec
        self._filter = SafetyFilter(SafetyConfig.from_bounds(action_spec.low, action_spec.high))
        self._last_subtask = backend.task_state().n_subtasks - 1
        self._policy_ticks = 0
        self._expected: list[np.ndarray] = []  # the last segment's actions the policy has not reached yet
        self.stats = LabelStats()

    def action(self, phase: Phase, observation: Observation, commanded: np.ndarray, now: float) -> np.ndarray | None:
        return None  # never asked: the policy drives every tick of a dagger episode

    def policy_tick(self, executed: np.ndarray) -> bool:
        """Count one tick the policy executed (``executed``, its action); True when a segment is due
        from the state it reached (after its first tick, then every ``label_every`` ticks)."""
        executed = np.asarray(executed, dtype=np.float64)
        if self._expected:
            self._compare(self._expected.pop(0), executed)
        due = self._policy_ticks % self.config.label_every == 0
        self._policy_ticks += 1
        return due

    def drive_segment(self, held: np.ndarray) -> list[OracleTick]:
        """The expert's own next ``label_horizon`` ticks from the simulator's current state (fewer if
        the task ends), in a fork: the simulator is left as it was. ``held`` is the command the
        robot holds (the policy's last action), where the safety filter starts."""
        backend = self.backend
        ticks: list[OracleTick] = []
        with backend.fork():
            obs = backend.observe(images=False)
            self.expert.take_over(obs)
            self._filter.reset(np.asarray(held, dtype=np.float64))
            for _ in range(self.config.label_horizon):
                task = backend.task_state()
                if task.done:
                    break
                proposed = self.expert.act(obs, subtask=min(task.subtask, self._last_subtask))
                safe = self._filter.filter(proposed, Actor.HUMAN)
                applied = backend.act(safe.action)
                ticks.append(OracleTick(obs, np.asarray(applied.action, dtype=np.float64), task,
                                        tuple(sorted(str(limit) for limit in safe.limits))))
                obs = backend.observe(images=False)
        self._expected = [t.action for t in ticks]
        self.stats.segments += 1
        self.stats.frames += len(ticks)
        return ticks

    def _compare(self, expert: np.ndarray, executed: np.ndarray) -> None:
        gaps_m, differs = [], False
        for a in range(len(ARMS)):
            i = a * ARM_ACTION_DIM
            gap_m = float(np.linalg.norm(expert[i : i + 3] - executed[i : i + 3]))
            gap_rad = (SO3.exp(executed[i + 3 : i + 6]).inverse() @ SO3.exp(expert[i + 3 : i + 6])).angle()
            gap_grip = abs(float(expert[i + 6] - executed[i + 6]))
            differs |= gap_m > LABEL_DIFF_M or gap_rad > LABEL_DIFF_RAD or gap_grip > LABEL_DIFF_GRIP
            gaps_m.append(gap_m)
        self.stats.compared += 1
        self.stats.differing += differs
        self.stats.gap_mm_sum += 1000.0 * max(gaps_m)

    def labelling(self, inner: Subscriber) -> OracleLabels:
        """``inner`` (the recorder) behind this oracle: it records the policy's frames and the oracle's."""
        return OracleLabels(self, inner)


class OracleLabels(Subscriber):
    """A subscriber in front of another (the recorder) that adds the oracle's segments to the episode.

    Design: each of the loop's ticks is passed on as it is (the policy's frame: its state, its
    executed action, actor and segment ``policy``), and after the ticks the operator names
    (:meth:`DaggerOperator.policy_tick`) the oracle's segment from the state that tick reached
    follows, one frame per tick of it:

    - ``state`` and ``privileged`` are the fork's, ``action`` the expert's command: a training
      sample whose chunk is the expert's own trajectory from there;
    - ``actor`` is ``human`` and ``segment`` ``correction`` (the expert's "correct from here"), a
      human kind, so dataset snapshots take the frame, and the policy frames around each segment
      end its range, so no chunk runs from one segment into the policy's ticks;
    - ``t_sim`` is the fork's clock, ``t_wall`` the policy tick's, ``phase`` the loop's
      (``policy``); no cameras;
    - frames are numbered in the order passed on.

    The episode's summary then counts the oracle's frames as its human frames and says it
    intervened, so Algorithm 1 (``rac_core.budget``) charges its full length (policy and oracle
    frames) to the round and adds only the oracle's frames to the dataset. ``interventions`` stays
    0: the oracle never took over. The record's ``observation`` stays the policy tick's, so what
    subscribers watching the episode's world see (milestones) is the policy's world.
    """

    def __init__(self, operator: DaggerOperator, inner: Subscriber) -> None:
        self.operator = operator
        self.inner = inner
        self._frames = 0
        self._oracle_frames = 0

    def on_episode_start(self, spec: EpisodeSpec, first: Observation) -> None:
        self._frames = self._oracle_frames = 0
        self.inner.on_episode_start(spec, first)

    def on_step(self, record: TickRecord) -> None:
        frame = record.frame
        self._pass(record, frame)
        if not self.operator.policy_tick(frame.action):
            return
        for tick in self.operator.drive_segment(held=frame.action):
            oracle = replace(
                frame, t_sim=tick.observation.t_sim, state=tick.observation.state,
                privileged=tick.observation.privileged if tick.observation.privileged.size else None,
                action=tick.action.astype(np.float32), actor=Actor.HUMAN, segment=SegmentKind.CORRECTION,
                proposed_segment=None, subtask=tick.task.subtask, progress=tick.task.progress, clutch=False,
                late_ms=0.0, safety=tick.safety, cameras={}, camera_times={},
            )
            self._oracle_frames += 1
            self._pass(replace(record, record_cameras=False, stalled=False), oracle)

    def _pass(self, record: TickRecord, frame: Frame) -> None:
        self.inner.on_step(replace(record, frame=replace(frame, frame_index=self._frames)))
        self._frames += 1

    def on_episode_end(self, summary: EpisodeSummary) -> None:
        self.inner.on_episode_end(replace(summary, length=self._frames, human_frames=self._oracle_frames,
                                          intervened=self._oracle_frames > 0))
