"""The simulator for headless collection: its cameras rendered in step with the simulated time.

A live station runs in real time and the render process keeps up: each recorded image is at most
a tick old. A headless collection runs the same loop on a virtual clock, many times faster than
the renderer, so ``observe()``'s newest frames (``SimBackend``'s asynchronous default) fell behind:
about 7 recorded images a second instead of 15, a median 0.18 s older than their frame.

:class:`SteppedCameraSim` waits instead: on the ticks whose cameras the station records (every
``camera_every``-th tick from the episode's start, as ``rac_core.station.loop`` counts them) its
observation renders the current state and waits for it; on the others it renders nothing (those
frames carry no image). Simulated time does not move while it waits, so every recorded image
shows the state of its own frame.
"""

from __future__ import annotations

from dataclasses import replace

from rac_core.backend import Observation
from rac_core.sim.env import SimBackend, SimConfig


def camera_every(control_hz: float, camera_hz: float) -> int:
    """Ticks between recorded camera frames: the rule ``rac_core.station.loop`` records them by."""
    return max(1, int(round(control_hz / camera_hz)))


class SteppedCameraSim(SimBackend):
    """``SimBackend`` whose observation on every ``every``-th tick of an episode carries images of that tick."""

    def __init__(self, config: SimConfig, every: int) -> None:
        super().__init__(replace(config, sync_images=True))
        self.every = every  # ticks between rendered (and recorded) camera frames
        self._t0 = 0.0  # simulated time of the episode's first tick (s)

    def reset(self, seed: int | None = None) -> Observation:
        """New episode; its first observation carries images of its first tick."""
        self._t0 = float("-inf")  # the observation reset takes renders
        obs = super().reset(seed)
        self._t0 = obs.t_sim
        return obs

    def observe(self, images: bool = True) -> Observation:
        """The current state; images of it on a recorded tick, none rendered on the others."""
        tick = round((self.physics.time - self._t0) * self.control_hz) if self._t0 > float("-inf") else 0
        return super().observe(images=images and tick % self.every == 0)
