"""Scripted operators for headless simulation studies, built from the sim's scripted expert.

They stand in for a teleoperator behind the same :class:`~rac_core.station.HumanInput` interface
the VR clutch uses, and follow the protocols' rules the way a trained operator would:

- :class:`RacOperator` watches the privileged state; when failure looks imminent (the current
  sub-task stagnates, no milestone of it has been reached for a while, a gripper closed on
  nothing, an object falls, the policy stalls) it engages the clutch, *recovers* to the
  start region of the current sub-task with the expert's ``recover_action``, marks "recovered,
  now correcting", *corrects* with the expert's "correct from here" until the sub-task is done,
  then ends the intervention (rule 2 ends the episode). With ``OperatorConfig(recover=False)``
  it skips the recovery and corrects from the current state, still ending the episode after the
  intervention: the paper's "RaC without rule 1" ablation (``rac_rule2_only`` in ``rac study``).
- :class:`HgDaggerOperator` engages on the same signals, corrects from the current state and
  releases the clutch when the sub-task is done: the policy resumes.
- :class:`DemoOperator` drives the whole episode with the expert (round-0 demonstrations).

Every operator records where it marked correcting (``marks``) so the automatic labeller's
proposals can be scored against the operator's true split.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from rac_core.arbitration import Event, Phase
from rac_core.backend import Backend, Observation, TaskState
from rac_core.errors import InvalidInput
from rac_core.station import EpisodeSpec, HumanInput


@dataclass(frozen=True)
class OperatorConfig:
    """When a scripted operator steps in and how long it tries."""

    patience_s: float = 12.0  # a sub-task taking longer than this under the policy is failing (s)
    milestone_patience_s: float = 6.0  # no new milestone for this long is failing (s; the expert's longest gap is about 3 s)
    empty_grasp_s: float = 0.25  # a gripper commanded closed with nothing between its pads this long has missed (s)
    fall_speed: float = 0.35  # an object falling faster than this is being dropped (m/s)
    stall_s: float = 0.5  # the policy holding the robot this long counts as stalled (s)
    recover_timeout_s: float = 8.0  # give up reaching the start region after this long (s)
    correct_timeout_s: float = 25.0  # give up correcting after this long (s)
    noise: float = 0.0  # expert noise of the operator's own motions
    recover: bool = True  # RaC rule 1: recover to the sub-task's start region first (False: "rule 2 only")
    seed: int = 0  # seeds the expert's noise


@dataclass
class Intervention:
    """One intervention of a scripted operator, in frame indices of the episode."""

    start: int  # first human frame
    mark: int | None = None  # first correction frame (the operator's true recovery/correction split)
    end: int | None = None  # one past the last human frame
    reason: str = ""  # why the operator stepped in
    completed: bool | None = None  # the correction finished the sub-task (False: it timed out); None while running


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
                if not self.config.recover:
                    # rule 2 only: both events apply in this tick, so no frame is labelled recovery
                    self.current.mark = self._tick
                    self.expert.correct_from_here()
                    out.append(Event.MARK_CORRECTING)
        elif phase == Phase.RECOVERY:
            timed_out = (self._tick - self._phase_since) * self.dt > self.config.recover_timeout_s
            if self.expert.in_start_region(task.subtask, observation) or timed_out:
                self.current.mark = self._tick
                self._phase_since = self._tick
                self.expert.correct_from_here()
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
                self.expert.correct_from_here()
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
