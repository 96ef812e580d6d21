"""Baseline policies that need no training: the scripted expert with injected errors ("weak policy").

Until a learned policy exists, interventions must still happen for real. ``WeakExpertPolicy``
serves action chunks from the simulator's scripted expert and, with probability
``failure_rate`` per sub-task, commits one mistake during that sub-task: it starts a few seconds
into the sub-task and lasts until the sub-task is done (by anyone):

- ``offset``: the right or left tool target is shifted sideways by 1.5-3 cm, so grasps and
  insertions (a few millimetres of clearance) miss, and the policy gets stuck or knocks parts;
- ``drop``: the gripper of the arm holding something opens for half a second.

The expert is reactive (it re-plans from the state every call) but stateful (its commanded
targets move with speed and acceleration limits). A chunk is an open-loop roll-out of ``H``
expert steps from one observation; afterwards the expert keeps the state it had after
``advance`` steps (``H // 2``, the chunk runner's default request point), which is where the next
chunk starts. Chunks are short (8 actions by default) because the roll-out cannot see the world
move.
"""

from __future__ import annotations

import copy
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from rac_core.backend import ACTION_DIM, ARM_ACTION_DIM, ARMS, Observation
from rac_core.errors import InvalidInput
from rac_core.runtime import Policy, PolicyMetadata
from rac_core.sim.env import STATE_NAMES, SimBackend
from rac_core.sim.expert import ScriptedExpert

ERROR_KINDS = ("offset", "drop")


@dataclass(frozen=True)
class InjectedError:
    """A mistake scheduled for one sub-task."""

    subtask: int  # the sub-task it belongs to
    kind: str  # "offset" or "drop"
    arm: str  # "left" or "right"
    onset_tick: int  # policy ticks after the sub-task started
    offset: tuple[float, float, float] = (0.0, 0.0, 0.0)  # metres, base frame ("offset")
    duration_ticks: int = 0  # ticks the gripper stays open ("drop")


class WeakExpertPolicy(Policy):
    """The scripted expert with a tunable rate of injected mistakes."""

    def __init__(
        self,
        backend: SimBackend,
        failure_rate: float = 0.3,
        chunk_size: int = 8,
        noise: float = 0.0,
        seed: int = 0,
    ) -> None:
        if not 0.0 <= failure_rate <= 1.0:
            raise InvalidInput(f"failure_rate must lie in [0, 1], got {failure_rate}")
        if chunk_size < 2:
            raise InvalidInput(f"chunk_size must be at least 2, got {chunk_size}")
        self.backend = backend
        self.failure_rate = failure_rate  # probability per sub-task of one injected mistake
        self.chunk_size = chunk_size  # actions per chunk
        self.advance = chunk_size // 2  # expert steps kept per chunk (the runner's request point)
        self.seed = seed
        self.noise = noise
        self._episode = 0
        self.expert = ScriptedExpert(backend, noise=noise, seed=seed)
        self.reset()

    @property
    def metadata(self) -> PolicyMetadata:
        """Chunk size and identity."""
        return PolicyMetadata(
            name=f"weak-expert(failure_rate={self.failure_rate:g})",
            chunk_size=self.chunk_size,
            control_hz=self.backend.control_hz,
            extra={"failure_rate": self.failure_rate, "noise": self.noise, "seed": self.seed},
        )

    def reset(self) -> None:
        """New episode: fresh expert state and a fresh draw of mistakes."""
        self._episode += 1
        episode_seed = self.seed * 1_000_003 + self._episode
        self.expert.reset(episode_seed)
        self.rng = np.random.default_rng(episode_seed)
        self._subtask: int | None = None
        self._subtask_tick = 0  # policy ticks since the current sub-task started
        self.error: InjectedError | None = None
        self.errors_injected = 0  # mistakes that actually started in this episode

    def infer(self, observation: Mapping[str, Any]) -> np.ndarray:
        """Roll the expert out ``chunk_size`` steps from ``observation``, with the mistake applied."""
        obs = Observation(
            state=np.asarray(observation["state"]),
            privileged=np.asarray(observation["privileged"]),
            t_sim=float(observation.get("t_sim", 0.0)),
        )
        subtask = observation.get("subtask")
        if subtask is None:
            ts = self.backend.task_state()
            subtask = min(ts.subtask, ts.n_subtasks - 1)
        self._enter_subtask(int(subtask))
        chunk = np.empty((self.chunk_size, ACTION_DIM))
        kept = None
        for k in range(self.chunk_size):
            chunk[k] = self.expert.act(obs, subtask=self._subtask)
            if k + 1 == self.advance:
                kept = copy.deepcopy(self.expert.arms)
        self.expert.arms = kept
        for k in range(self.chunk_size):
            self._inject(chunk[k], self._subtask_tick + k)
        e = self.error
        if e is not None and self._subtask_tick <= e.onset_tick < self._subtask_tick + self.advance:
            self.errors_injected += 1
        self._subtask_tick += self.advance
        return chunk

    def _enter_subtask(self, subtask: int) -> None:
        if subtask == self._subtask:
            return
        self._subtask, self._subtask_tick, self.error = subtask, 0, None
        if self.rng.random() < self.failure_rate:
            hz = self.backend.control_hz
            kind = ERROR_KINDS[int(self.rng.integers(len(ERROR_KINDS)))]
            if subtask >= 2:
                arm = "left"  # the left arm carries the workpiece in the last sub-task
            elif kind == "drop":
                arm = "right"  # the right arm carries the block and the cap
            else:
                arm = ARMS[int(self.rng.integers(len(ARMS)))]
            direction = self.rng.normal(size=2)
            offset = np.zeros(3)
            offset[:2] = direction / np.linalg.norm(direction) * self.rng.uniform(0.015, 0.03)
            self.error = InjectedError(
                subtask=subtask,
                kind=kind,
                arm=arm,
                onset_tick=int(self.rng.uniform(1.0, 7.0) * hz),
                offset=tuple(float(v) for v in offset),
                duration_ticks=int(0.5 * hz),
            )

    def _inject(self, action: np.ndarray, tick: int) -> None:
        e = self.error
        if e is None or tick < e.onset_tick:
            return
        i = ARMS.index(e.arm) * ARM_ACTION_DIM
        if e.kind == "offset":
            action[i : i + 3] += e.offset
        elif tick < e.onset_tick + e.duration_ticks:
            action[i + 6] = 0.0


class HoldPose(Policy):
    """Holds the tools and grippers where the episode's first observation saw them.

    What a real station deploys before its first checkpoint: nothing moves unless the operator
    takes over, so a RaC or HG-DAgger episode there is all the operator's doing.
    """

    _STATE = tuple(f"{arm}.{name}" for arm in ARMS for name in
                   ("ee_pos.x", "ee_pos.y", "ee_pos.z", "ee_rotvec.x", "ee_rotvec.y", "ee_rotvec.z", "gripper_cmd"))

    def __init__(self, chunk_size: int = 10) -> None:
        self._index = [STATE_NAMES.index(n) for n in self._STATE]
        self._chunk_size = chunk_size
        self._goal: np.ndarray | None = None

    @property
    def metadata(self) -> PolicyMetadata:
        return PolicyMetadata(name="hold-pose", chunk_size=self._chunk_size)

    def reset(self) -> None:
        self._goal = None

    def infer(self, observation: Mapping[str, Any]) -> np.ndarray:
        if self._goal is None:
            self._goal = np.asarray(observation["state"], dtype=np.float64)[self._index]
        return np.tile(self._goal, (self._chunk_size, 1))
