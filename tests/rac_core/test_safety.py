"""The safety filter: workspace, rates, hand-over, non-finite rejection, per-tick flags and counters."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rac_core.backend import InvalidAction
from rac_core.clutch import arm_gripper, arm_pose, make_action
from rac_core.errors import Conflict, InvalidInput
from rac_core.safety import SafetyConfig, SafetyFilter, SafetyLimit
from rac_core.se3 import SE3, SO3
from rac_core.vocabulary import Actor

CFG = SafetyConfig(
    workspace_low=((0.1, -0.5, 0.0), (0.1, -0.5, 0.0)),
    workspace_high=((0.7, 0.5, 0.6), (0.7, 0.5, 0.6)),
    max_translation=0.01,
    max_rotation=0.05,
    max_gripper=0.1,
)


def action(left=(0.4, 0.2, 0.3), right=(0.4, -0.2, 0.3), rl=(0.0, 0.0, 0.0), rr=(0.0, 0.0, 0.0), gl=0.0, gr=0.0):
    return make_action(
        {"left": SE3(SO3.exp(np.array(rl, float)), left), "right": SE3(SO3.exp(np.array(rr, float)), right)},
        {"left": gl, "right": gr},
    )


def fresh(start=None) -> SafetyFilter:
    f = SafetyFilter(CFG)
    f.reset(action() if start is None else start)
    return f


def test_small_steps_pass_unchanged_with_no_flags() -> None:
    f = fresh()
    target = action(left=(0.405, 0.2, 0.3), rl=(0.0, 0.0, 0.03), gl=0.05)
    result = f.filter(target, Actor.POLICY)
    np.testing.assert_array_equal(result.action, target)
    assert result.limits == frozenset() and not result.intervened
    assert f.counters.as_dict()["intervened_ticks"] == 0 and f.counters.ticks == 1


def test_translation_rate_limit_keeps_direction_and_converges() -> None:
    f = fresh()
    goal = action(left=(0.5, 0.2, 0.3))
    positions = []
    for _ in range(12):
        result = f.filter(goal, Actor.POLICY)
        positions.append(arm_pose(result.action, "left").translation[0])
    steps = np.diff([0.4, *positions])
    assert np.all(steps <= CFG.max_translation + 1e-12)
    assert positions[9] == pytest.approx(0.5) and positions[-1] == pytest.approx(0.5)
    assert f.counters.by_limit[SafetyLimit.TRANSLATION_RATE] == 9  # 10 cm at 1 cm per tick, last step exact


def test_rotation_rate_limit_is_geodesic() -> None:
    f = fresh()
    result = f.filter(action(rl=(0.0, 0.0, 0.5)), Actor.HUMAN)
    assert SafetyLimit.ROTATION_RATE in result.limits
    turned = arm_pose(result.action, "left").rotation
    assert turned.angle() == pytest.approx(CFG.max_rotation, abs=1e-9)
    np.testing.assert_allclose(turned.log() / turned.angle(), [0.0, 0.0, 1.0], atol=1e-9)


def test_workspace_box_clips_and_reports() -> None:
    f = fresh(action(left=(0.695, 0.2, 0.3)))
    result = f.filter(action(left=(0.9, 0.2, 0.3)), Actor.POLICY)
    assert arm_pose(result.action, "left").translation[0] == pytest.approx(0.7)
    assert SafetyLimit.WORKSPACE in result.limits and SafetyLimit.TRANSLATION_RATE not in result.limits


def test_gripper_rate_and_range() -> None:
    f = fresh()
    result = f.filter(action(gl=1.0, gr=0.05), Actor.HUMAN)
    assert arm_gripper(result.action, "left") == pytest.approx(0.1)
    assert arm_gripper(result.action, "right") == pytest.approx(0.05)
    assert result.limits == {SafetyLimit.GRIPPER_RATE}
    f = fresh(action(gl=0.95))
    result = f.filter(action(gl=1.05), Actor.HUMAN)
    assert arm_gripper(result.action, "left") == 1.0 and SafetyLimit.GRIPPER_RANGE in result.limits


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_actions_hold_the_last_safe_action(bad) -> None:
    f = fresh()
    f.filter(action(left=(0.405, 0.2, 0.3)), Actor.POLICY)
    safe = f.last_action
    broken = action(left=(0.41, 0.2, 0.3))
    broken[9] = bad
    result = f.filter(broken, Actor.POLICY)
    np.testing.assert_array_equal(result.action, safe)
    assert result.limits == {SafetyLimit.NON_FINITE}
    assert f.counters.as_dict()["non_finite"] == 1


def test_handover_jump_is_refused_and_the_new_source_starts_at_the_commanded_target() -> None:
    f = fresh()
    for _ in range(3):
        f.filter(action(left=(0.4, 0.2, 0.3)), Actor.POLICY)
    commanded = f.last_action
    # the human's first target is 5 cm away (e.g. a clutch latched to a stale pose): refused
    result = f.filter(action(left=(0.45, 0.2, 0.3), gl=0.1), Actor.HUMAN)
    assert SafetyLimit.HANDOVER in result.limits
    np.testing.assert_allclose(result.action[:7], commanded[:7], atol=1e-12)
    # the next human tick is not a hand-over: ordinary rate limits apply
    result = f.filter(action(left=(0.45, 0.2, 0.3)), Actor.HUMAN)
    assert SafetyLimit.HANDOVER not in result.limits and SafetyLimit.TRANSLATION_RATE in result.limits
    # a hand-back within tolerance passes
    result = f.filter(action(left=(0.415, 0.2, 0.3)), Actor.POLICY)
    assert SafetyLimit.HANDOVER not in result.limits


def test_counters_are_per_episode() -> None:
    f = fresh()
    f.filter(action(left=(0.9, 0.2, 0.3)), Actor.POLICY)
    assert f.counters.as_dict()["translation_rate"] == 1
    f.reset(action())
    assert f.counters.as_dict() == {**{limit.value: 0 for limit in SafetyLimit}, "ticks": 0, "intervened_ticks": 0}


def test_misuse_is_refused_with_a_reason() -> None:
    with pytest.raises(Conflict, match="reset"):
        SafetyFilter(CFG).filter(action(), Actor.POLICY)
    with pytest.raises(InvalidAction, match=r"\(14,\)"):
        fresh().filter(np.zeros(7), Actor.POLICY)
    with pytest.raises(InvalidInput, match="max_translation"):
        SafetyConfig(max_translation=0.0)
    with pytest.raises(InvalidInput, match="workspace"):
        SafetyConfig(workspace_low=((1.0, 0.0, 0.0), (0.0, 0.0, 0.0)))


def test_bounds_from_an_action_spec() -> None:
    low, high = np.full(14, -1.0), np.full(14, 1.0)
    low[7:10], high[7:10] = [0.0, 0.1, 0.2], [0.3, 0.4, 0.5]
    cfg = SafetyConfig.from_bounds(low, high, max_translation=0.02)
    assert cfg.workspace_low == ((-1.0, -1.0, -1.0), (0.0, 0.1, 0.2)) and cfg.max_translation == 0.02


finite = st.floats(-2.0, 2.0, allow_nan=False)
wild = st.one_of(finite, st.just(float("nan")), st.just(float("inf")))


@settings(max_examples=80, deadline=None)
@given(
    st.lists(st.lists(wild, min_size=14, max_size=14), min_size=1, max_size=20),
    st.lists(st.booleans(), min_size=20, max_size=20),
)
def test_any_sequence_of_inputs_yields_safe_actions(inputs, humans) -> None:
    """Whatever the sources send, every output is finite, in the box and within the per-tick rates."""
    f = fresh()
    low, high = np.array(CFG.workspace_low), np.array(CFG.workspace_high)
    previous = f.last_action
    for raw, human in zip(inputs, humans[: len(inputs)], strict=True):
        out = f.filter(np.array(raw), Actor.HUMAN if human else Actor.POLICY).action
        assert np.all(np.isfinite(out))
        for a, arm in enumerate(("left", "right")):
            p, q = arm_pose(out, arm), arm_pose(previous, arm)
            assert np.all(p.translation >= low[a] - 1e-12) and np.all(p.translation <= high[a] + 1e-12)
            assert np.linalg.norm(p.translation - q.translation) <= CFG.max_translation + 1e-9
            assert (q.rotation.inverse() @ p.rotation).angle() <= CFG.max_rotation + 1e-9
            assert 0.0 <= arm_gripper(out, arm) <= 1.0
            assert abs(arm_gripper(out, arm) - arm_gripper(previous, arm)) <= CFG.max_gripper + 1e-12
        previous = out


nudge = st.one_of(st.floats(-0.04, 0.04), wild)  # mostly steps within the rates, some past them or broken


@settings(max_examples=30, deadline=None)
@given(
    st.lists(st.lists(nudge, min_size=14, max_size=14), min_size=1, max_size=20),
    st.lists(st.booleans(), min_size=20, max_size=20),
)
def test_the_remembered_last_rotation_gives_the_same_actions_bit_for_bit(nudges, humans) -> None:
    """The filter reuses last tick's rotation instead of recomputing it: a filter that forgets it
    every tick (recomputes it from the last action) sends exactly the same actions and flags."""
    cached, forgetful = fresh(), fresh()
    for nudge_, human in zip(nudges, humans[: len(nudges)], strict=True):
        raw = cached.last_action + np.array(nudge_)
        actor = Actor.HUMAN if human else Actor.POLICY
        forgetful._last_rotations = [None, None]
        a, b = cached.filter(raw, actor), forgetful.filter(raw, actor)
        assert a.action.tobytes() == b.action.tobytes() and a.limits == b.limits
