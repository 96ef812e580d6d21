"""Policy runtime: the ``Policy`` interface and an asynchronous action-chunk runner.

A policy maps one observation to an action chunk of shape ``(H, 14)``: the next ``H`` actions,
the first one for the tick on which the observation was taken. The :class:`ChunkRunner` serves
one action per control tick and never waits for inference:

- at ``request_at`` actions into the current chunk (``H // 2`` by default) it hands the current
  observation to a worker thread that calls ``policy.infer``; meanwhile the rest of the current
  chunk keeps the robot moving, so in steady state the first half of each chunk is executed;
- when the new chunk arrives it replaces the current one; its first actions belong to ticks that
  already passed during inference and are skipped (``latency_compensation``);
- if the current chunk runs out before the next one arrives, the runner returns a *hold* action
  (the last action served) and counts the tick as a stall.

``swap_policy`` takes effect at the next :meth:`ChunkRunner.reset` (between episodes), so an
episode is always driven by one policy.
"""

from __future__ import annotations

import threading
import time
from abc import ABC, abstractmethod
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from rac_core.backend import ACTION_DIM
from rac_core.errors import Conflict, InvalidInput
from rac_core.realtime import priority_as_process
from rac_core.tally import INFERENCE_BOUNDS_S, Tally


@dataclass(frozen=True)
class PolicyMetadata:
    """What a policy needs and produces (sent first by a policy server, openpi-style)."""

    name: str  # human-readable name, e.g. "weak-expert(failure_rate=0.3)" or a checkpoint id
    chunk_size: int  # H: actions per chunk
    action_dim: int = ACTION_DIM  # entries per action
    control_hz: float = 60.0  # rate the actions are meant for (Hz)
    extra: Mapping[str, Any] = field(default_factory=dict)  # free-form details (checkpoint, config)
    # actions run from each chunk before the next is inferred, as the policy was tuned for; None: H // 2
    # (a runner's own ``request_at`` overrides it; see ``request_point``)
    request_at: int | None = None


class Policy(ABC):
    """A policy: one observation in, one action chunk out."""

    @property
    @abstractmethod
    def metadata(self) -> PolicyMetadata:
        """Chunk size, action size and identity of the policy."""

    @abstractmethod
    def infer(self, observation: Mapping[str, Any]) -> np.ndarray:
        """Return an action chunk of shape ``(chunk_size, action_dim)`` for ``observation``.

        ``observation`` has at least ``state`` (float32 proprioception) and may have
        ``privileged`` and ``images``; it is the runner's private copy. Called from a worker
        thread; may take many control ticks.
        """

    def reset(self) -> None:  # noqa: B027 - optional hook, most policies are memoryless
        """Forget per-episode memory (called by the runner between episodes)."""


class InvalidChunk(InvalidInput):
    """A policy returned something that is not a finite ``(H, action_dim)`` chunk."""


@dataclass(frozen=True)
class ChunkRunnerConfig:
    """When to ask for the next chunk and how to splice it in."""

    request_at: int | None = None  # actions into a chunk at which the next is requested; None: H // 2
    latency_compensation: bool = True  # skip the actions of a new chunk for ticks that passed during inference

    def __post_init__(self) -> None:
        if self.request_at is not None and self.request_at < 1:
            raise InvalidInput(f"request_at must be at least 1, got {self.request_at}", field="request_at")


def request_point(override: int | None, metadata: PolicyMetadata, horizon: int) -> int:
    """Actions into a chunk of ``horizon`` actions at which the next chunk is due.

    The one rule every runner follows (the threaded ``ChunkRunner``, the lock-step evaluator and
    the virtual-time runner): a runner's ``override`` if set, else the policy's own
    ``metadata.request_at``, else half the chunk; never past the chunk's end.
    """
    at = override if override is not None else metadata.request_at
    return horizon // 2 if at is None else min(at, horizon)


@dataclass(frozen=True)
class RunnerStep:
    """The action for one tick and where it came from."""

    action: np.ndarray  # float64 (action_dim,)
    held: bool  # True: no chunk action was available, the last action is repeated
    stalled: bool  # True: held because the next chunk was late (counted as a stall)
    chunk: int  # index of the chunk served in this episode (-1 before the first)
    index: int  # index of the action within that chunk (-1 when held)


@dataclass
class RunnerStats:
    """Per-episode counters of the runner."""

    ticks: int = 0  # actions served
    chunks: int = 0  # chunks received and used
    requests: int = 0  # inference requests sent to the worker
    stall_ticks: int = 0  # ticks held because the next chunk was late
    stalls: int = 0  # distinct stall episodes (a run of stalled ticks counts once)
    waiting_ticks: int = 0  # ticks held waiting for the first chunk (start of episode, after flush)
    failures: int = 0  # inferences that raised or returned an invalid chunk
    last_latency_s: float | None = None  # wall time of the latest inference (seconds)
    latencies_s: list[float] = field(default_factory=list)  # every inference's wall time (seconds)
    last_error: str | None = None  # message of the latest failure


class ChunkRunner:
    """Serves one action per tick from asynchronously inferred chunks; never blocks the caller.

    Per episode: ``reset(hold_action)`` with the robot's current command, optionally
    ``prime(observation, timeout_s)`` before the loop starts, then ``step(observation)`` once per
    tick from the control loop. After a human-to-policy hand-back (``hg_dagger``) call ``flush``
    so that the policy restarts from the current observation instead of a chunk inferred before
    the intervention.
    """

    def __init__(self, policy: Policy, config: ChunkRunnerConfig | None = None) -> None:
        self.config = config or ChunkRunnerConfig()
        self._lock = threading.Lock()
        self._wake = threading.Condition(self._lock)
        self._job: tuple[int, int, dict[str, Any]] | None = None  # (epoch, request tick, observation)
        self._result: tuple[int, int, np.ndarray | None, float, str | None] | None = None
        self._busy = False
        self._closed = False
        self._epoch = 0
        self._policy = policy
        self._pending_policy: Policy | None = None
        self._check_config(policy)
        self._metadata = policy.metadata
        # every inference's wall time over the runner's life, all episodes (s); read by /metrics
        self.inference_latency = Tally(INFERENCE_BOUNDS_S)
        self._worker = threading.Thread(target=self._work, name="chunk-runner", daemon=True)
        self._worker.start()
        self._start_episode(None)

    # -- episode lifecycle ------------------------------------------------------------------
    @property
    def policy(self) -> Policy:
        """The policy driving the current episode."""
        return self._policy

    def swap_policy(self, policy: Policy) -> None:
        """Use ``policy`` from the next :meth:`reset` on (never in the middle of an episode)."""
        self._check_config(policy)
        with self._lock:
            self._pending_policy = policy

    def reset(self, hold_action: np.ndarray | None = None) -> None:
        """Start an episode: drop chunks, install a swapped policy, hold ``hold_action`` until the first chunk."""
        with self._lock:
            if self._pending_policy is not None:
                self._policy, self._pending_policy = self._pending_policy, None
        self._policy.reset()
        self._metadata = self._policy.metadata  # read once per episode, not per tick
        self._start_episode(hold_action)

    def flush(self, hold_action: np.ndarray | None = None) -> None:
        """Drop the current chunk and any inference in flight (e.g. at a human-to-policy hand-back).

        The next :meth:`step` requests a chunk from its observation; until it arrives the robot
        holds ``hold_action`` (or the last action served). Counters are kept.
        """
        with self._lock:
            self._epoch += 1
            self._result = None
        self._chunk = None
        self._chunk_start_tick = 0
        self._request_tick: int | None = None
        if hold_action is not None:
            self._hold = self._as_action(hold_action)

    def close(self) -> None:
        """Stop the worker thread (an inference in progress finishes in the background)."""
        with self._lock:
            self._closed = True
            self._wake.notify_all()

    # -- the tick ---------------------------------------------------------------------------
    def step(self, observation: Mapping[str, Any]) -> RunnerStep:
        """The action for this tick. Requests the next chunk when due; returns at once."""
        self._collect()
        tick = self._tick
        self._tick += 1
        self.stats.ticks += 1
        if self._chunk is None:
            self._ensure_request(observation, tick)
            return self._held(stalled=False)
        index = tick - self._chunk_start_tick
        horizon = len(self._chunk)
        if index >= self._request_at(horizon):
            self._ensure_request(observation, tick)
        if index >= horizon:
            return self._held(stalled=True)
        self._in_stall = False
        action = self._chunk[index]
        self._hold = action
        return RunnerStep(action.copy(), held=False, stalled=False, chunk=self._chunk_id, index=index)

    def prime(self, observation: Mapping[str, Any], timeout_s: float) -> bool:
        """Request the episode's first chunk and wait for it (before the loop starts, never in a tick).

        Returns whether it arrived in time; if not, the first ticks hold until it does.
        """
        self._ensure_request(observation, self._tick)
        return self.wait_for_chunk(timeout_s)

    def wait_for_chunk(self, timeout_s: float) -> bool:
        """Block until a requested chunk has arrived (for episode starts and tests, never in a tick)."""
        deadline = time.monotonic() + timeout_s
        with self._lock:
            while self._result is None or self._result[0] != self._epoch:
                if self._request_tick is None:
                    return self._chunk is not None
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    return False
                self._wake.wait(remaining)
        return True

    # -- internals --------------------------------------------------------------------------
    def _start_episode(self, hold_action: np.ndarray | None) -> None:
        with self._lock:
            self._epoch += 1
            self._result = None
        self.stats = RunnerStats()
        self._tick = 0
        self._chunk: np.ndarray | None = None
        self._chunk_id = -1
        self._chunk_start_tick = 0
        self._request_tick = None
        self._in_stall = False
        self._hold = self._as_action(hold_action) if hold_action is not None else None

    def _request_at(self, horizon: int) -> int:
        # a policy that runs its whole chunk is asked while the chunk's last action is served, so that
        # the next chunk can land before this one runs out (asked after it, every chunk would stall)
        return min(request_point(self.config.request_at, self._metadata, horizon), max(horizon - 1, 1))

    def _ensure_request(self, observation: Mapping[str, Any], tick: int) -> None:
        if self._request_tick is not None:
            return  # one request in flight at a time
        copied = {k: (np.array(v, copy=True) if isinstance(v, np.ndarray) else v) for k, v in observation.items()}
        if isinstance(observation.get("images"), Mapping):
            copied["images"] = {k: np.array(v, copy=True) for k, v in observation["images"].items()}
        with self._lock:
            self._job = (self._epoch, tick, copied)
            self._wake.notify_all()
        self._request_tick = tick
        self.stats.requests += 1

    def _collect(self) -> None:
        with self._lock:
            result, self._result = self._result, None
        if result is None:
            return
        epoch, request_tick, chunk, latency, error = result
        if epoch != self._epoch:
            return  # an answer for an episode (or a flushed chunk) that is gone
        self._request_tick = None
        self.stats.last_latency_s = latency
        self.stats.latencies_s.append(latency)
        self.inference_latency.observe(latency)
        if chunk is None:
            self.stats.failures += 1
            self.stats.last_error = error
            return
        self._chunk = chunk
        self._chunk_id += 1
        # compensated: action k of the chunk belongs to tick request_tick + k, the ticks that
        # passed during inference are skipped; uncompensated: the chunk starts now
        self._chunk_start_tick = request_tick if self.config.latency_compensation else self._tick
        self.stats.chunks += 1

    def _held(self, *, stalled: bool) -> RunnerStep:
        if stalled:
            self.stats.stall_ticks += 1
            if not self._in_stall:
                self.stats.stalls += 1
            self._in_stall = True
        else:
            self.stats.waiting_ticks += 1
        if self._hold is None:
            raise Conflict("no action to hold: call reset(hold_action) with the robot's current command")
        return RunnerStep(self._hold.copy(), held=True, stalled=stalled, chunk=self._chunk_id, index=-1)

    def _work(self) -> None:
        priority_as_process()  # a runner the control thread starts (a hot swap) must not inherit its priority
        while True:
            with self._lock:
                while self._job is None and not self._closed:
                    self._wake.wait()
                if self._closed:
                    return
                epoch, tick, observation = self._job
                self._job = None
                policy = self._policy
            started = time.perf_counter()
            chunk: np.ndarray | None
            try:
                chunk = self._validate(policy.infer(observation), policy.metadata)
                error = None
            except Exception as exc:  # a policy bug must not kill the runner; it is counted and reported
                chunk, error = None, f"{type(exc).__name__}: {exc}"
            latency = time.perf_counter() - started
            with self._lock:
                self._result = (epoch, tick, chunk, latency, error)
                self._wake.notify_all()

    @staticmethod
    def _validate(chunk: Any, metadata: PolicyMetadata) -> np.ndarray:
        arr = np.asarray(chunk, dtype=np.float64)
        if arr.ndim != 2 or arr.shape[1] != metadata.action_dim or arr.shape[0] < 1:
            raise InvalidChunk(f"chunk must have shape (H, {metadata.action_dim}), got {arr.shape}")
        if not np.all(np.isfinite(arr)):
            raise InvalidChunk("chunk has non-finite entries")
        return arr

    @staticmethod
    def _check_config(policy: Policy) -> None:
        meta = policy.metadata
        if meta.chunk_size < 1 or meta.action_dim != ACTION_DIM:
            raise InvalidInput(
                f"policy must produce chunks of (H >= 1, {ACTION_DIM}) actions, got H={meta.chunk_size}, "
                f"action_dim={meta.action_dim}"
            )

    @staticmethod
    def _as_action(action: np.ndarray) -> np.ndarray:
        arr = np.asarray(action, dtype=np.float64)
        if arr.shape != (ACTION_DIM,) or not np.all(np.isfinite(arr)):
            raise InvalidInput(f"hold action must be a finite ({ACTION_DIM},) array, got shape {arr.shape}")
        return arr.copy()
