"""Arbitration: who drives each tick, as an explicit state machine with one transition table per mode.

Input threads (websocket, UI, scripted operators, the task's success detector) only *request*
events; the control loop consumes the requests once per tick (lerobot's human-in-the-loop
pattern), so a phase never changes half-way through a tick. Every legal move is one entry of
``TRANSITIONS[mode][(phase, event)]``; anything else is illegal, returns a reason and changes
nothing.

The modes and the method's rules they encode:

- ``rac``: the policy drives; engaging the clutch starts an intervention in ``recovery``
  (rule 1: recovery first), the operator's mark ("recovered, now correcting", A/X) moves it to
  ``correction``, and ending the intervention (B/Y) ends the episode (rule 2). Releasing the
  clutch during an intervention only pauses it (the arm holds; the operator can re-clutch to
  reposition the hand); the policy never resumes. Ending an intervention before marking the
  correction is refused (rule 1).
- ``hg_dagger``: every human frame is a correction; releasing the clutch (or ending the
  intervention) hands back to the policy, which resumes; there may be many interventions.
- ``demo``: every frame is human and labelled ``demo``; the clutch only pauses/resumes the arms.
- ``eval``: no human input at all.
- ``dagger`` (the simulator's oracle arm): the policy drives every tick and no human input is
  taken, as in ``eval``; the scripted expert drives only in forks of the simulator from the
  states the policy visits (``rac_core.operators.DaggerOperator``), so the table is eval's under
  its own name.

Task success, task failure and operator abort end the episode from any live phase.
"""

from __future__ import annotations

import threading
from collections import deque
from concurrent.futures import Future
from dataclasses import dataclass, field
from enum import StrEnum

from rac_core.vocabulary import Actor, SegmentKind


class Phase(StrEnum):
    """Where an episode stands."""

    POLICY = "policy"  # the policy drives
    RECOVERY = "recovery"  # a human drives, returning to a familiar state (rac)
    CORRECTION = "correction"  # a human drives, finishing the current sub-task
    DEMO = "demo"  # a human drives a full demonstration
    ENDED = "ended"  # no more frames


class Event(StrEnum):
    """Something that may change the phase."""

    CLUTCH_ENGAGE = "clutch_engage"  # grip pressed: the human takes over
    CLUTCH_RELEASE = "clutch_release"  # grip released
    MARK_CORRECTING = "mark_correcting"  # A/X: "recovered, now correcting"
    END_INTERVENTION = "end_intervention"  # B/Y: the intervention is over
    TASK_SUCCESS = "task_success"  # the task's detector saw every sub-task done
    TASK_FAILURE = "task_failure"  # irrecoverable failure (or time limit)
    OPERATOR_ABORT = "operator_abort"  # discard the episode


OPERATOR_EVENTS = frozenset({Event.CLUTCH_ENGAGE, Event.CLUTCH_RELEASE, Event.MARK_CORRECTING, Event.END_INTERVENTION})
"""The events an operator may send to a live station; the others come from the task and the loop."""


class ArbitrationMode(StrEnum):
    """Which rules an episode follows (protocol ``batched_demos`` records ``demo`` episodes)."""

    RAC = "rac"
    HG_DAGGER = "hg_dagger"
    DEMO = "demo"
    EVAL = "eval"
    DAGGER = "dagger"


_P, _E = Phase, Event
_ENDINGS = (_E.TASK_SUCCESS, _E.TASK_FAILURE, _E.OPERATOR_ABORT)


def _endings(*phases: Phase) -> dict[tuple[Phase, Event], Phase]:
    return {(phase, event): _P.ENDED for phase in phases for event in _ENDINGS}


TRANSITIONS: dict[ArbitrationMode, dict[tuple[Phase, Event], Phase]] = {
    ArbitrationMode.RAC: {
        (_P.POLICY, _E.CLUTCH_ENGAGE): _P.RECOVERY,  # rule 1: every intervention starts as recovery
        (_P.RECOVERY, _E.CLUTCH_RELEASE): _P.RECOVERY,  # pause (re-clutch), the policy does not resume
        (_P.RECOVERY, _E.CLUTCH_ENGAGE): _P.RECOVERY,
        (_P.RECOVERY, _E.MARK_CORRECTING): _P.CORRECTION,
        (_P.CORRECTION, _E.CLUTCH_RELEASE): _P.CORRECTION,
        (_P.CORRECTION, _E.CLUTCH_ENGAGE): _P.CORRECTION,
        (_P.CORRECTION, _E.END_INTERVENTION): _P.ENDED,  # rule 2: the episode ends with the intervention
        **_endings(_P.POLICY, _P.RECOVERY, _P.CORRECTION),
    },
    ArbitrationMode.HG_DAGGER: {
        (_P.POLICY, _E.CLUTCH_ENGAGE): _P.CORRECTION,  # human frames are corrections
        (_P.CORRECTION, _E.CLUTCH_RELEASE): _P.POLICY,  # hand-back: the policy resumes
        (_P.CORRECTION, _E.END_INTERVENTION): _P.POLICY,
        **_endings(_P.POLICY, _P.CORRECTION),
    },
    ArbitrationMode.DEMO: {
        (_P.DEMO, _E.CLUTCH_ENGAGE): _P.DEMO,
        (_P.DEMO, _E.CLUTCH_RELEASE): _P.DEMO,
        **_endings(_P.DEMO),
    },
    ArbitrationMode.EVAL: {
        **_endings(_P.POLICY),
    },
    ArbitrationMode.DAGGER: {  # the oracle never takes over: only the task and the time limit end it
        **_endings(_P.POLICY),
    },
}

INITIAL_PHASE: dict[ArbitrationMode, Phase] = {
    ArbitrationMode.RAC: Phase.POLICY,
    ArbitrationMode.HG_DAGGER: Phase.POLICY,
    ArbitrationMode.DEMO: Phase.DEMO,
    ArbitrationMode.EVAL: Phase.POLICY,
    ArbitrationMode.DAGGER: Phase.POLICY,
}

_SEGMENT = {
    Phase.POLICY: SegmentKind.POLICY,
    Phase.RECOVERY: SegmentKind.RECOVERY,
    Phase.CORRECTION: SegmentKind.CORRECTION,
    Phase.DEMO: SegmentKind.DEMO,
}

# Why an event is refused, by (mode, event), for the phases where the table has no entry.
_REASONS: dict[tuple[ArbitrationMode | None, Event], str] = {
    (ArbitrationMode.EVAL, Event.CLUTCH_ENGAGE): "eval episodes take no human input",
    (ArbitrationMode.EVAL, Event.CLUTCH_RELEASE): "eval episodes take no human input",
    (ArbitrationMode.EVAL, Event.MARK_CORRECTING): "eval episodes take no human input",
    (ArbitrationMode.EVAL, Event.END_INTERVENTION): "eval episodes take no human input",
    **{(ArbitrationMode.DAGGER, event): "dagger episodes take no human input: the oracle drives its segments in "
       "forks of the simulator and never takes over" for event in OPERATOR_EVENTS},
    (ArbitrationMode.HG_DAGGER, Event.MARK_CORRECTING): (
        "hg_dagger has no recovery segment: every human frame is a correction"
    ),
    (ArbitrationMode.DEMO, Event.MARK_CORRECTING): "demonstrations have no recovery or correction segments",
    (ArbitrationMode.DEMO, Event.END_INTERVENTION): (
        "a demonstration is not an intervention; finish it with success, failure or abort"
    ),
}


def _reason(mode: ArbitrationMode, phase: Phase, event: Event) -> str:
    if phase == Phase.ENDED:
        return "the episode has ended"
    specific = _REASONS.get((mode, event))
    if specific:
        return specific
    if mode == ArbitrationMode.RAC:
        if event == Event.END_INTERVENTION and phase == Phase.RECOVERY:
            return "rule 1: mark the correction (recovered, now correcting) before ending the intervention"
        if event == Event.END_INTERVENTION and phase == Phase.POLICY:
            return "no intervention in progress"
        if event == Event.MARK_CORRECTING and phase == Phase.POLICY:
            return "no intervention in progress: engage the clutch first"
        if event == Event.MARK_CORRECTING and phase == Phase.CORRECTION:
            return "the intervention is already correcting"
        if event == Event.CLUTCH_RELEASE and phase == Phase.POLICY:
            return "the clutch is not engaged"
    if mode == ArbitrationMode.HG_DAGGER:
        if event in (Event.CLUTCH_RELEASE, Event.END_INTERVENTION) and phase == Phase.POLICY:
            return "no intervention in progress"
        if event == Event.CLUTCH_ENGAGE and phase == Phase.CORRECTION:
            return "the clutch is already engaged"
    return f"{event.value} is not allowed in phase {phase.value} of a {mode.value} episode"


@dataclass(frozen=True)
class TransitionResult:
    """The outcome of one event: applied (with the phase before and after) or refused with a reason."""

    event: Event
    accepted: bool
    phase_before: Phase
    phase_after: Phase
    reason: str | None = None  # why it was refused; None when accepted


def transition(mode: ArbitrationMode, phase: Phase, event: Event, *, clutch_engaged: bool) -> TransitionResult:
    """Look up one event in ``mode``'s table; the clutch state refuses double engage / release."""
    if event == Event.CLUTCH_ENGAGE and clutch_engaged:
        return TransitionResult(event, False, phase, phase, "the clutch is already engaged")
    if event == Event.CLUTCH_RELEASE and not clutch_engaged and phase != Phase.ENDED:
        if mode not in (ArbitrationMode.EVAL, ArbitrationMode.DAGGER):
            return TransitionResult(event, False, phase, phase, "the clutch is not engaged")
    nxt = TRANSITIONS[mode].get((phase, event))
    if nxt is None:
        return TransitionResult(event, False, phase, phase, _reason(mode, phase, event))
    return TransitionResult(event, True, phase, nxt)


def actor_of(phase: Phase) -> Actor | None:
    """Who produces the action in ``phase`` (None once ended: no frame is recorded)."""
    if phase == Phase.ENDED:
        return None
    return Actor.POLICY if phase == Phase.POLICY else Actor.HUMAN


def segment_of(phase: Phase) -> SegmentKind | None:
    """The segment label of a frame recorded in ``phase`` (None once ended)."""
    return _SEGMENT.get(phase)


@dataclass(frozen=True)
class TickDecision:
    """What the control loop must do this tick, after consuming the requested events."""

    tick: int  # index of this tick in the episode (== frame index while not ended)
    phase: Phase
    actor: Actor | None  # policy | human; None when the episode has ended
    segment: SegmentKind | None  # label of this tick's frame (operator's decision)
    clutch_engaged: bool  # the human's grip is held (in pause phases the arm holds while released)
    handover: bool  # the actor differs from the previous tick's: the safety filter checks the gap
    ended: bool
    end_event: Event | None  # what ended the episode (success / failure / abort / end_intervention)
    results: tuple[TransitionResult, ...] = field(default=())  # events consumed this tick, in order


class Arbiter:
    """Per-episode arbitration shared by input threads and the control loop.

    Input threads call :meth:`request` (thread-safe, never blocks on the loop); it returns a
    ``Future`` resolved with the :class:`TransitionResult` when the loop consumes the event in its
    next :meth:`tick`. :meth:`check` answers at once whether an event would be legal now.
    """

    def __init__(self, mode: ArbitrationMode) -> None:
        self._lock = threading.Lock()
        self._pending: deque[tuple[Event, Future[TransitionResult]]] = deque()
        self.start_episode(mode)

    def start_episode(self, mode: ArbitrationMode) -> None:
        """Begin a new episode in ``mode``; requests still pending are refused."""
        with self._lock:
            stale = list(self._pending)
            self._pending.clear()
            self.mode = ArbitrationMode(mode)
            self._phase = INITIAL_PHASE[self.mode]
            self._clutch = False
            self._tick = 0
            self._last_actor: Actor | None = None
            self._end_event: Event | None = None
            self.interventions = 0  # human takeovers from the policy in this episode
            self.refused = 0  # events refused in this episode
        for event, future in stale:
            future.set_result(TransitionResult(event, False, Phase.ENDED, Phase.ENDED, "a new episode started"))

    @property
    def phase(self) -> Phase:
        """The phase after the last tick."""
        with self._lock:
            return self._phase

    @property
    def clutch_engaged(self) -> bool:
        """Whether the clutch is held, after the last tick."""
        with self._lock:
            return self._clutch

    def request(self, event: Event) -> Future[TransitionResult]:
        """Ask for ``event`` to be applied at the start of the next tick (from any thread)."""
        future: Future[TransitionResult] = Future()
        with self._lock:
            self._pending.append((Event(event), future))
        return future

    def check(self, event: Event) -> TransitionResult:
        """Whether ``event`` would be legal in the current phase; changes nothing."""
        with self._lock:
            return transition(self.mode, self._phase, Event(event), clutch_engaged=self._clutch)

    def tick(self) -> TickDecision:
        """Consume every pending request in order, then decide who drives this tick (loop thread)."""
        with self._lock:
            pending = list(self._pending)
            self._pending.clear()
            results = []
            for event, future in pending:
                result = transition(self.mode, self._phase, event, clutch_engaged=self._clutch)
                if result.accepted:
                    self._apply(result)
                else:
                    self.refused += 1
                results.append((result, future))
            decision = self._decide(tuple(r for r, _ in results))
        for result, future in results:
            future.set_result(result)
        return decision

    def _apply(self, result: TransitionResult) -> None:
        event = result.event
        if event == Event.CLUTCH_ENGAGE:
            self._clutch = True
            if result.phase_before == Phase.POLICY:
                self.interventions += 1
        elif event == Event.CLUTCH_RELEASE or result.phase_after in (Phase.POLICY, Phase.ENDED):
            self._clutch = False
        if result.phase_after == Phase.ENDED:
            self._end_event = event
        self._phase = result.phase_after

    def _decide(self, results: tuple[TransitionResult, ...]) -> TickDecision:
        actor = actor_of(self._phase)
        handover = actor is not None and self._last_actor is not None and actor != self._last_actor
        decision = TickDecision(
            tick=self._tick,
            phase=self._phase,
            actor=actor,
            segment=segment_of(self._phase),
            clutch_engaged=self._clutch,
            handover=handover,
            ended=self._phase == Phase.ENDED,
            end_event=self._end_event,
            results=results,
        )
        if actor is not None:
            self._last_actor = actor
            self._tick += 1
        return decision
