"""The policy's chunk schedule on a virtual clock, for headless (faster than real time) runs."""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from rac_core.runtime import ChunkRunnerConfig, InvalidChunk, Policy, RunnerStep, request_point
from rac_core.tally import INFERENCE_BOUNDS_S, Tally


class VirtualTimeRunner:
    """The chunk schedule of :class:`ChunkRunner` on a virtual clock, for headless runs.

    Inference takes no virtual time: at the request point (``rac_core.runtime.request_point``:
    the policy's own, ``H // 2`` by default) the next chunk is inferred synchronously from the
    current observation and replaces the current one, so the actions before that point of every
    chunk are executed, exactly as in real time when inference is on time.
    Runs are deterministic for a seeded policy. Nothing is ever late, so nothing stalls.
    """

    def __init__(self, policy: Policy, config: ChunkRunnerConfig | None = None) -> None:
        self.config = config or ChunkRunnerConfig()
        self._policy = policy
        self._metadata = policy.metadata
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
        self._metadata = self._policy.metadata  # read once per episode, not per tick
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
            due = request_point(self.config.request_at, self._metadata, len(self._chunk))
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
