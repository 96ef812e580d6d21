"""Batched evaluation in the simulator: many seeded trials stepped in lock-step, one policy call per re-plan.

``run_trials`` of ``server.training.evaluate`` rolls trials out one at a time through the station loop.
This module runs ``N`` simulators side by side in one process: every tick each live trial takes
one action; when the trials' chunks are due (all at the same ticks, since they start together)
the policy is asked ONCE for all of them (``FlowPolicy.infer_batch``), and ``run_parallel``
splits the seeds over worker processes, one per core.

Each trial follows exactly the station loop's ``eval`` semantics (``StationLoop.run_episode`` on
the virtual clock with ``VirtualTimeRunner``): the success / failure / time-limit check at the
start of a tick, the chunk schedule (a new chunk at ``rac_core.runtime.request_point``: the
policy's own request point unless ``request_at`` says otherwise, ``H // 2`` by default), the safety filter of the backend's bounds, the recovery count of
``rac_core.evaluation.RecoveryCounter``, and the task's furthest milestone. Its noise comes from
its own generator, and ``FlowPolicy`` computes in float64 here (rounded to float32 chunks), so a
seed gives the same trial whatever ``N`` is and whichever process runs it.
"""

from __future__ import annotations

import inspect
import multiprocessing as mp
import os
import queue
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from rac_core.backend import ARMS, Observation
from rac_core.errors import InvalidInput
from rac_core.evaluation import RecoveryCounter
from rac_core.runtime import ChunkRunnerConfig, InvalidChunk, Policy, PolicyMetadata, request_point
from rac_core.safety import SafetyConfig, SafetyFilter
from rac_core.sim.env import SimBackend, SimConfig
from rac_core.se3 import vector_norm
from rac_core.sim import scene
from rac_core.sim.expert import HOME_TCP, S, ScriptedExpert
from rac_core.sim.milestones import MilestoneTracker
from rac_core.station import EPISODE_LIMIT_S
from rac_core.vocabulary import Actor


@dataclass(frozen=True)
class TrialResult:
    """One evaluation rollout."""

    seed: int
    success: bool
    progress: int  # sub-tasks completed, in order
    length: int  # frames (control ticks) the policy ran
    recoveries: int  # the policy's own returns to the sub-task's start region
    failure_reason: str | None
    milestone: int = -1  # furthest milestone reached (index into rac_core.sim.milestones.MILESTONES), -1 none


@dataclass(frozen=True)
class RolloutSettings:
    """How every trial of an evaluation is rolled out."""

    max_episode_s: float = EPISODE_LIMIT_S  # a trial that runs this long ends as a failure ("time limit")
    request_at: int | None = None  # actions run from each chunk before the next is inferred; None: the policy's

    def __post_init__(self) -> None:
        ChunkRunnerConfig(request_at=self.request_at)  # refuses request_at < 1
        if not self.max_episode_s > 0:
            raise InvalidInput(f"max_episode_s must be positive, got {self.max_episode_s}", field="max_episode_s")


class PolicySource(Protocol):
    """A picklable recipe for the policy of one trial (or of a whole batch), built inside a worker."""

    def build(self, backend: SimBackend) -> Policy:
        """The policy for rollouts on ``backend``."""


@dataclass(frozen=True)
class CheckpointSource:
    """A ``FlowPolicy`` checkpoint, loaded once per process and batched across its trials."""

    checkpoint: str
    seed: int = 0
    noise_scale: float = 1.0
    device: str = "cpu"
    precision: str = "float64"  # batch-size independent chunks (see the module docstring)

    def build(self, backend: SimBackend) -> Policy:
        from rac_core.policy.inference import FlowPolicy
        from rac_core.policy.mlp_head import FlowMLP

        policy = FlowPolicy(self.checkpoint, seed=self.seed, noise_scale=self.noise_scale, device=self.device,
                            precision=self.precision)
        if isinstance(policy.model, FlowMLP):
            policy.model.memoize_time_features()  # weights loaded for an evaluation never change
        return policy


@dataclass
class _Trial:
    """The live state of one rollout."""

    seed: int
    backend: SimBackend
    safety: SafetyFilter
    recoveries: RecoveryCounter
    milestones: MilestoneTracker
    policy: Policy
    metadata: PolicyMetadata | None = None  # the policy's, read once at the start
    stream: Any = None  # the rollout's noise generator when the policy batches
    obs: Any = None
    chunk: np.ndarray | None = None
    index: int = 0
    frames: int = 0
    result: TrialResult | None = None
    task: Any = field(default=None, repr=False)


class StartRegionTest:
    """``judge.in_start_region(min(subtask, 2), obs)`` (a ``ScriptedExpert``'s), with the same answer
    on every tick but without building the expert's ``WorldView`` on most of them.

    The expert's test asks both tools to be within ``pos_tol`` of their start positions. The right
    tool starts every sub-task at home, the left one sub-task 0; those homes are constants. When
    such a tool is further than ``pos_tol`` from home (nearly every tick of a rollout), the answer
    is ``False``: the distance is computed from the observation exactly as the expert computes it
    (float64 state plus base, minus home, Euclidean norm), so the two tests never disagree.
    """

    def __init__(self, judge: ScriptedExpert) -> None:
        self.judge = judge
        self.pos_tol = inspect.signature(judge.in_start_region).parameters["pos_tol"].default  # the expert's own
        self._home = {arm: HOME_TCP + scene.ARM_BASES[arm] for arm in ARMS}  # = ScriptedExpert.start_poses
        self._pos_index = {arm: S[f"{arm}.ee_pos.x"] for arm in ARMS}

    def __call__(self, subtask: int, obs: Observation) -> bool:
        k = min(subtask, 2)
        state = obs.state
        for arm in ARMS if k == 0 else ("right",):
            i = self._pos_index[arm]
            tool = np.asarray(state[i : i + 3], dtype=float) + scene.ARM_BASES[arm]
            if vector_norm(tool - self._home[arm]) > self.pos_tol:
                return False
        return self.judge.in_start_region(k, obs)


def _batches(policy: Policy) -> bool:
    return hasattr(policy, "infer_batch") and hasattr(policy, "new_noise_stream")


class LockstepEvaluator:
    """Rolls out a group of seeded trials in lock-step in this process (see the module docstring)."""

    def __init__(self, source: PolicySource, settings: RolloutSettings, sim: SimConfig | None = None) -> None:
        self.source = source
        self.settings = settings
        self.sim = sim or SimConfig(episode_seconds=settings.max_episode_s)
        self._shared: Policy | None = None

    def _policy_for(self, backend: SimBackend) -> Policy:
        if self._shared is not None:
            return self._shared
        policy = self.source.build(backend)
        if _batches(policy):
            self._shared = policy  # one network for every trial of the batch
        return policy

    def _start(self, seed: int) -> _Trial:
        backend = SimBackend(self.sim)
        backend.connect()
        spec = backend.action_spec
        judge = ScriptedExpert(backend)  # only its start-region test is used, never its actions
        trial = _Trial(
            seed=seed,
            backend=backend,
            safety=SafetyFilter(SafetyConfig.from_bounds(spec.low, spec.high)),
            recoveries=RecoveryCounter(StartRegionTest(judge)),
            milestones=MilestoneTracker(),
            policy=self._policy_for(backend),
        )
        trial.obs = backend.reset(seed)
        trial.safety.reset(np.asarray(backend.current_action(), dtype=np.float64))
        trial.policy.reset()
        trial.metadata = trial.policy.metadata
        trial.stream = trial.policy.new_noise_stream() if _batches(trial.policy) else None
        trial.recoveries.reset()
        trial.milestones.reset()
        trial.milestones.update(backend.physics, backend.task_state().progress)
        return trial

    def _finish(self, trial: _Trial, time_up: bool) -> TrialResult:
        task = trial.task
        trial.milestones.update(trial.backend.physics, task.progress)
        reason = task.failure_reason or ("time limit" if time_up else None)
        trial.backend.close()
        return TrialResult(trial.seed, bool(task.success), int(task.progress), trial.frames,
                           trial.recoveries.recoveries, reason, trial.milestones.furthest)

    def _due(self, trial: _Trial) -> bool:
        if trial.chunk is None:
            return True
        due = request_point(self.settings.request_at, trial.metadata, len(trial.chunk))
        return trial.index >= max(1, due)

    def _infer(self, trials: list[_Trial]) -> None:
        if not trials:
            return
        observations = [t.obs.to_dict() for t in trials]
        if trials[0].stream is not None:
            chunks = trials[0].policy.infer_batch(observations, [t.stream for t in trials])
        else:
            chunks = [t.policy.infer(o) for t, o in zip(trials, observations)]
        for trial, chunk in zip(trials, chunks):
            chunk = np.asarray(chunk, dtype=np.float64)
            if chunk.ndim != 2 or chunk.shape[1] != 14 or not np.all(np.isfinite(chunk)):
                raise InvalidChunk(f"policy returned a chunk of shape {chunk.shape} or with non-finite entries")
            trial.chunk, trial.index = chunk, 0

    def _act(self, trial: _Trial) -> None:
        action = trial.chunk[trial.index]
        trial.index += 1
        filtered = trial.safety.filter(action, Actor.POLICY)
        trial.backend.act(filtered.action)
        trial.recoveries.update(trial.task.subtask, trial.task.progress, trial.obs)
        trial.frames += 1
        trial.milestones.update(trial.backend.physics, trial.backend.task_state().progress)
        trial.obs = trial.backend.observe()

    def run(self, seeds: Sequence[int], on_trial: Callable[[TrialResult], None] | None = None) -> list[TrialResult]:
        """Roll out one trial per seed; results in the order of ``seeds``."""
        trials = [self._start(int(s)) for s in seeds]
        max_ticks = int(round(self.settings.max_episode_s * self.sim.control_hz))
        live = list(trials)
        try:
            while live:
                still = []
                for trial in live:
                    trial.task = trial.backend.task_state()
                    if trial.task.success or trial.task.failed or trial.frames >= max_ticks:
                        trial.result = self._finish(trial, time_up=not trial.task.success and not trial.task.failed)
                        if on_trial is not None:
                            on_trial(trial.result)
                    else:
                        still.append(trial)
                live = still
                self._infer([t for t in live if self._due(t)])
                for trial in live:
                    self._act(trial)
        finally:
            for trial in trials:
                if trial.result is None:
                    trial.backend.close()
        return [t.result for t in trials]


def _run_group(args: tuple) -> list[TrialResult]:
    source, settings, seeds, threads, results = args
    import torch

    torch.set_num_threads(threads)
    return LockstepEvaluator(source, settings).run(seeds, on_trial=results.put if results is not None else None)


def default_workers() -> int:
    """Worker processes for an evaluation: one per core this process may use."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - platforms without affinity
        return max(1, os.cpu_count() or 1)


def run_parallel(source: PolicySource, seeds: Sequence[int], settings: RolloutSettings, *,
                 workers: int | None = None, on_trial: Callable[[TrialResult], None] | None = None
                 ) -> list[TrialResult]:
    """Roll out one trial per seed over ``workers`` processes (one lock-step group each).

    ``workers=1`` runs in this process. ``on_trial`` is called here, in this process, as trials
    finish (in finishing order); the returned list is in the order of ``seeds``.
    """
    seeds = [int(s) for s in seeds]
    if not seeds:
        raise InvalidInput("an evaluation needs at least one trial")
    workers = min(len(seeds), workers or default_workers())
    if workers == 1:
        return LockstepEvaluator(source, settings).run(seeds, on_trial=on_trial)
    groups = [seeds[i::workers] for i in range(workers)]
    context = mp.get_context("spawn")
    with context.Manager() as manager, ProcessPoolExecutor(max_workers=workers, mp_context=context) as pool:
        results = manager.Queue()
        futures = [pool.submit(_run_group, (source, settings, g, 1, results)) for g in groups]
        done = 0
        while done < len(seeds):
            try:
                result = results.get(timeout=0.5)
            except queue.Empty:
                for f in futures:
                    if f.done() and f.exception() is not None:
                        raise f.exception()
                continue
            done += 1
            if on_trial is not None:
                on_trial(result)
        by_seed = {r.seed: r for f in futures for r in f.result()}
    return [by_seed[s] for s in seeds]
