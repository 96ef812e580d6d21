"""Human input at the station: the interface the loop asks each tick, the teleop device behind the
clutch mapping, and no human at all."""

from __future__ import annotations

from abc import ABC, abstractmethod

import numpy as np

from rac_core.arbitration import Event, Phase
from rac_core.backend import Backend, Observation, TaskState
from rac_core.clutch import BimanualClutch, ClutchConfig
from rac_core.station.config import EpisodeSpec
from rac_core.tally import TELEOP_BOUNDS_S, Tally
from rac_core.teleop import ButtonPresses, StaleInputGuard, TeleopDevice, TeleopSample, held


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
