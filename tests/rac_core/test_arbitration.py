"""The arbitration state machine: transition tables, rules 1 and 2 per mode, illegal events, threads."""

from __future__ import annotations

import itertools
import threading

import pytest

from rac_core.arbitration import (
    INITIAL_PHASE,
    TRANSITIONS,
    Arbiter,
    ArbitrationMode,
    Event,
    Phase,
    transition,
)
from rac_core.vocabulary import Actor, SegmentKind

M, P, E = ArbitrationMode, Phase, Event


def run(arbiter: Arbiter, *events: Event, ticks_between: int = 1) -> list:
    """Request each event, then tick; return the decisions."""
    decisions = []
    for event in events:
        arbiter.request(event)
        decisions.append(arbiter.tick())
        for _ in range(ticks_between - 1):
            decisions.append(arbiter.tick())
    return decisions


def labels(decisions) -> list[SegmentKind | None]:
    return [d.segment for d in decisions]


# -- the tables ------------------------------------------------------------------------------


def test_every_table_entry_is_a_known_phase_and_ended_is_absorbing() -> None:
    for mode, table in TRANSITIONS.items():
        for (phase, event), nxt in table.items():
            assert phase != P.ENDED, f"{mode}: ENDED must have no way out"
            assert isinstance(event, Event) and isinstance(nxt, Phase)
        for event in Event:
            assert not transition(mode, P.ENDED, event, clutch_engaged=False).accepted


def test_rac_table_has_rule_1_and_rule_2_shape() -> None:
    table = TRANSITIONS[M.RAC]
    # rule 1: the only way into an intervention is recovery, correction only after recovery
    assert {nxt for (ph, _), nxt in table.items() if ph == P.POLICY} == {P.RECOVERY, P.ENDED}
    assert {ph for (ph, _), nxt in table.items() if nxt == P.CORRECTION} == {P.RECOVERY, P.CORRECTION}
    # rule 2: nothing ever returns to the policy
    assert P.POLICY not in {nxt for (ph, _), nxt in table.items() if ph != P.POLICY}
    assert table[(P.CORRECTION, E.END_INTERVENTION)] == P.ENDED


def test_every_success_failure_abort_ends_every_live_phase() -> None:
    for mode, table in TRANSITIONS.items():
        live = {ph for (ph, _) in table}
        assert INITIAL_PHASE[mode] in live
        for phase, event in itertools.product(live, (E.TASK_SUCCESS, E.TASK_FAILURE, E.OPERATOR_ABORT)):
            assert table[(phase, event)] == P.ENDED


# -- rules per mode --------------------------------------------------------------------------


def test_rac_intervention_is_recovery_then_correction_and_ends_the_episode() -> None:
    arbiter = Arbiter(M.RAC)
    decisions = [arbiter.tick(), arbiter.tick()]
    decisions += run(arbiter, E.CLUTCH_ENGAGE, ticks_between=3)
    decisions += run(arbiter, E.MARK_CORRECTING, ticks_between=4)
    decisions += run(arbiter, E.END_INTERVENTION)
    frames = [d for d in decisions if not d.ended]
    assert labels(frames) == [SegmentKind.POLICY] * 2 + [SegmentKind.RECOVERY] * 3 + [SegmentKind.CORRECTION] * 4
    assert [d.actor for d in frames] == [Actor.POLICY] * 2 + [Actor.HUMAN] * 7
    assert [d.tick for d in frames] == list(range(9))
    assert decisions[-1].ended and decisions[-1].end_event == E.END_INTERVENTION
    assert decisions[2].handover and not decisions[3].handover
    assert arbiter.interventions == 1
    # rule 2: after the end nothing brings the policy back
    assert not arbiter.check(E.CLUTCH_ENGAGE).accepted
    assert arbiter.tick().ended


def test_rac_refuses_to_end_an_intervention_without_a_correction() -> None:
    arbiter = Arbiter(M.RAC)
    run(arbiter, E.CLUTCH_ENGAGE)
    future = arbiter.request(E.END_INTERVENTION)
    decision = arbiter.tick()
    result = future.result(timeout=1)
    assert not result.accepted and "rule 1" in result.reason
    assert decision.phase == P.RECOVERY and decision.segment == SegmentKind.RECOVERY


def test_rac_clutch_release_pauses_the_intervention_and_the_policy_never_resumes() -> None:
    arbiter = Arbiter(M.RAC)
    run(arbiter, E.CLUTCH_ENGAGE)
    (released,) = run(arbiter, E.CLUTCH_RELEASE)
    assert released.phase == P.RECOVERY and released.actor == Actor.HUMAN and not released.clutch_engaged
    (again,) = run(arbiter, E.CLUTCH_ENGAGE)
    assert again.phase == P.RECOVERY and again.clutch_engaged and arbiter.interventions == 1
    run(arbiter, E.MARK_CORRECTING, E.CLUTCH_RELEASE)
    assert arbiter.phase == P.CORRECTION
    (end,) = run(arbiter, E.END_INTERVENTION)
    assert end.ended


def test_hg_dagger_human_frames_are_corrections_and_the_policy_resumes() -> None:
    arbiter = Arbiter(M.HG_DAGGER)
    decisions = run(arbiter, E.CLUTCH_ENGAGE, ticks_between=3)
    decisions += run(arbiter, E.CLUTCH_RELEASE, ticks_between=2)
    decisions += run(arbiter, E.CLUTCH_ENGAGE, ticks_between=2)
    decisions += run(arbiter, E.END_INTERVENTION, ticks_between=2)
    decisions += run(arbiter, E.TASK_SUCCESS)
    c, p = SegmentKind.CORRECTION, SegmentKind.POLICY
    assert labels(decisions[:-1]) == [c] * 3 + [p] * 2 + [c] * 2 + [p] * 2
    assert SegmentKind.RECOVERY not in labels(decisions)
    assert decisions[-1].ended and decisions[-1].end_event == E.TASK_SUCCESS
    assert arbiter.interventions == 2
    # switches after the first frame: human->policy, policy->human, human->policy
    assert [i for i, d in enumerate(decisions[:-1]) if d.handover] == [3, 5, 7]


def test_hg_dagger_refuses_the_recovery_mark() -> None:
    arbiter = Arbiter(M.HG_DAGGER)
    run(arbiter, E.CLUTCH_ENGAGE)
    result = arbiter.check(E.MARK_CORRECTING)
    assert not result.accepted and "every human frame is a correction" in result.reason


def test_demo_every_frame_is_human_and_labelled_demo() -> None:
    arbiter = Arbiter(M.DEMO)
    decisions = [arbiter.tick()]
    decisions += run(arbiter, E.CLUTCH_ENGAGE, E.CLUTCH_RELEASE, E.CLUTCH_ENGAGE, ticks_between=2)
    assert all(d.actor == Actor.HUMAN and d.segment == SegmentKind.DEMO for d in decisions)
    assert not any(d.handover for d in decisions)
    for event in (E.MARK_CORRECTING, E.END_INTERVENTION):
        assert not arbiter.check(event).accepted
    (end,) = run(arbiter, E.TASK_SUCCESS)
    assert end.ended and end.end_event == E.TASK_SUCCESS


def test_eval_takes_no_human_input() -> None:
    arbiter = Arbiter(M.EVAL)
    futures = [arbiter.request(e) for e in (E.CLUTCH_ENGAGE, E.MARK_CORRECTING, E.END_INTERVENTION)]
    decision = arbiter.tick()
    for future in futures:
        result = future.result(timeout=1)
        assert not result.accepted and "no human input" in result.reason
    assert decision.actor == Actor.POLICY and decision.phase == P.POLICY and arbiter.refused == 3
    (end,) = run(arbiter, E.TASK_FAILURE)
    assert end.ended and end.end_event == E.TASK_FAILURE


def test_dagger_policy_drives_every_tick_and_no_operator_event_takes_over() -> None:
    arbiter = Arbiter(M.DAGGER)
    futures = [arbiter.request(e) for e in (E.CLUTCH_ENGAGE, E.CLUTCH_RELEASE, E.MARK_CORRECTING,
                                             E.END_INTERVENTION)]
    decision = arbiter.tick()
    for future in futures:
        result = future.result(timeout=1)
        assert not result.accepted and "the oracle drives its segments" in result.reason
    assert decision.actor == Actor.POLICY and decision.phase == P.POLICY and arbiter.interventions == 0
    (end,) = run(arbiter, E.TASK_SUCCESS)
    assert end.ended and end.end_event == E.TASK_SUCCESS


@pytest.mark.parametrize("mode", list(M))
def test_abort_ends_any_mode_and_an_ended_episode_refuses_everything(mode) -> None:
    arbiter = Arbiter(mode)
    arbiter.tick()
    (end,) = run(arbiter, E.OPERATOR_ABORT)
    assert end.ended and end.actor is None and end.segment is None
    for event in Event:
        result = arbiter.check(event)
        assert not result.accepted and result.reason == "the episode has ended"


# -- illegal events change nothing -----------------------------------------------------------


@pytest.mark.parametrize("mode", list(M))
def test_illegal_events_return_a_reason_and_change_nothing(mode) -> None:
    """Drive every reachable (phase, clutch) state and try every event there."""
    seen = 0
    for prefix in itertools.product(list(Event), repeat=2):
        arbiter = Arbiter(mode)
        run(arbiter, *prefix)
        if arbiter.phase == P.ENDED:
            continue
        phase, clutch, interventions = arbiter.phase, arbiter.clutch_engaged, arbiter.interventions
        for event in Event:
            result = transition(mode, phase, event, clutch_engaged=clutch)
            if result.accepted:
                continue
            seen += 1
            probe = Arbiter(mode)
            run(probe, *prefix)
            future = probe.request(event)
            decision = probe.tick()
            assert future.result(timeout=1).reason
            assert (decision.phase, decision.clutch_engaged) == (phase, clutch)
            assert probe.interventions == interventions
    assert seen > 0


def test_double_engage_and_release_without_engage_are_refused() -> None:
    arbiter = Arbiter(M.RAC)
    assert arbiter.check(E.CLUTCH_RELEASE).reason == "the clutch is not engaged"
    run(arbiter, E.CLUTCH_ENGAGE)
    assert arbiter.check(E.CLUTCH_ENGAGE).reason == "the clutch is already engaged"


def test_events_requested_in_one_tick_apply_in_order() -> None:
    arbiter = Arbiter(M.RAC)
    for event in (E.CLUTCH_ENGAGE, E.MARK_CORRECTING):
        arbiter.request(event)
    decision = arbiter.tick()
    assert decision.phase == P.CORRECTION and [r.accepted for r in decision.results] == [True, True]
    # the same two in the other order: the mark comes before any intervention and is refused
    arbiter = Arbiter(M.RAC)
    arbiter.request(E.MARK_CORRECTING)
    arbiter.request(E.CLUTCH_ENGAGE)
    decision = arbiter.tick()
    assert decision.phase == P.RECOVERY and [r.accepted for r in decision.results] == [False, True]


def test_a_new_episode_refuses_requests_left_from_the_previous_one() -> None:
    arbiter = Arbiter(M.RAC)
    future = arbiter.request(E.CLUTCH_ENGAGE)
    arbiter.start_episode(M.HG_DAGGER)
    assert not future.result(timeout=1).accepted
    assert arbiter.tick().phase == P.POLICY


# -- threads ---------------------------------------------------------------------------------


def test_requests_from_many_threads_are_each_consumed_exactly_once_at_a_tick() -> None:
    arbiter = Arbiter(M.HG_DAGGER)
    n_threads, per_thread = 8, 200
    futures: list = []
    futures_lock = threading.Lock()
    start = threading.Barrier(n_threads + 1)

    def operator(k: int) -> None:
        start.wait()
        for i in range(per_thread):
            f = arbiter.request(E.CLUTCH_ENGAGE if (i + k) % 2 == 0 else E.CLUTCH_RELEASE)
            with futures_lock:
                futures.append(f)

    threads = [threading.Thread(target=operator, args=(k,)) for k in range(n_threads)]
    for t in threads:
        t.start()
    start.wait()
    decisions = []
    while any(t.is_alive() for t in threads):
        decisions.append(arbiter.tick())
    for t in threads:
        t.join()
    decisions.append(arbiter.tick())
    consumed = [r for d in decisions for r in d.results]
    assert len(consumed) == n_threads * per_thread
    assert all(f.done() for f in futures)
    # phase and clutch stay consistent with the accepted events: each accepted engage is a takeover
    accepted = [r.event for r in consumed if r.accepted]
    assert arbiter.interventions == accepted.count(E.CLUTCH_ENGAGE)
    for d in decisions:
        assert (d.phase == P.CORRECTION) == d.clutch_engaged
    # accepted events strictly alternate engage / release
    assert all(a != b for a, b in zip(accepted, accepted[1:], strict=False))
