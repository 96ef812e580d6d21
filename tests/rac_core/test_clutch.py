"""The clutch mapping's axioms (DESIGN.md "Clutch mapping") as hypothesis properties."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rac_core.arbitration import Arbiter, ArbitrationMode
from rac_core.clutch import ArmClutch, BimanualClutch, ClutchConfig, arm_gripper, arm_pose, make_action
from rac_core.errors import Conflict, InvalidInput
from rac_core.safety import SafetyConfig, SafetyFilter, SafetyLimit
from rac_core.se3 import SE3, SO3
from rac_core.sim.env import SimBackend
from rac_core.sim.expert import ScriptedExpert
from rac_core.station import TeleopInput
from rac_core.teleop import ControllerState, Hand, TeleopSample
from rac_core.vocabulary import Actor
from tests.teleop_fakes import HeldSample

coord = st.floats(min_value=-1.0, max_value=1.0, allow_nan=False, allow_infinity=False)
small = st.floats(min_value=-0.05, max_value=0.05, allow_nan=False, allow_infinity=False)
vec3 = st.lists(coord, min_size=3, max_size=3).map(np.array)
small3 = st.lists(small, min_size=3, max_size=3).map(np.array)
rotations = st.lists(st.floats(-1.5, 1.5), min_size=3, max_size=3).map(lambda w: SO3.exp(np.array(w)))
poses = st.builds(SE3, rotations, vec3)
scales = st.floats(min_value=0.2, max_value=3.0)
configs = st.builds(lambda s, r: ClutchConfig(translation_scale=s, headset_to_base=r), scales, rotations)
# a controller path: a start pose and per-tick small motions (translation + rotation increments)
steps = st.lists(st.tuples(small3, small3), min_size=1, max_size=25)

PROFILE = settings(max_examples=60, deadline=None)


def walk(start: SE3, path: list[tuple[np.ndarray, np.ndarray]]) -> list[SE3]:
    poses_out, current = [], start
    for dp, dw in path:
        current = SE3(SO3.exp(dw) @ current.rotation, current.translation + dp)
        poses_out.append(current)
    return poses_out


@PROFILE
@given(configs, poses, poses)
def test_engaging_produces_no_jump(config: ClutchConfig, controller: SE3, ee: SE3) -> None:
    clutch = ArmClutch(config)
    assert clutch.engage(controller, ee).allclose(ee, atol=1e-12)
    # an update with the controller where it was latched changes nothing either
    assert clutch.update(controller).allclose(ee, atol=1e-9)


@PROFILE
@given(configs, poses, poses, steps, steps)
def test_moving_while_released_then_reengaging_produces_no_jump(
    config: ClutchConfig, controller: SE3, ee: SE3, engaged_path, released_path
) -> None:
    clutch = ArmClutch(config)
    clutch.engage(controller, ee)
    for pose in walk(controller, engaged_path):
        target = clutch.update(pose)
    clutch.release()
    moved = walk(pose, released_path)[-1]  # the operator repositions the hand while released
    assert clutch.engage(moved, target).allclose(target, atol=1e-12)
    assert clutch.update(moved).allclose(target, atol=1e-9)


@PROFILE
@given(configs, poses, poses, steps)
def test_increments_compose_to_the_total_relative_motion(
    config: ClutchConfig, controller: SE3, ee: SE3, path
) -> None:
    clutch = ArmClutch(config)
    clutch.engage(controller, ee)
    trajectory = walk(controller, path)
    for pose in trajectory:
        target = clutch.update(pose)
    final = trajectory[-1]
    r_b_v = config.headset_to_base
    expected_rotation = r_b_v @ final.rotation @ controller.rotation.inverse() @ r_b_v.inverse() @ ee.rotation
    expected_position = ee.translation + config.translation_scale * (
        r_b_v @ (final.translation - controller.translation)
    )
    assert target.rotation.allclose(expected_rotation, atol=1e-8)
    np.testing.assert_allclose(target.translation, expected_position, atol=1e-9)
    # the closed form only depends on the end pose: a one-step jump there gives the same target
    direct = ArmClutch(config)
    direct.engage(controller, ee)
    assert direct.update(final).allclose(target, atol=1e-8)


@PROFILE
@given(scales, poses, poses, vec3)
def test_pure_translation_maps_to_the_same_translation_times_the_scale(
    scale: float, controller: SE3, ee: SE3, shift: np.ndarray
) -> None:
    clutch = ArmClutch(ClutchConfig(translation_scale=scale))  # headset axes == base axes
    clutch.engage(controller, ee)
    moved = SE3(controller.rotation, controller.translation + shift)  # translated, not rotated
    target = clutch.update(moved)
    np.testing.assert_allclose(target.translation - ee.translation, scale * shift, atol=1e-9)
    assert target.rotation.allclose(ee.rotation, atol=1e-9)


@PROFILE
@given(scales, rotations, poses, poses, vec3)
def test_translation_is_rotated_by_the_headset_to_base_rotation(
    scale: float, r_b_v: SO3, controller: SE3, ee: SE3, shift: np.ndarray
) -> None:
    clutch = ArmClutch(ClutchConfig(translation_scale=scale, headset_to_base=r_b_v))
    clutch.engage(controller, ee)
    target = clutch.update(SE3(controller.rotation, controller.translation + shift))
    np.testing.assert_allclose(target.translation - ee.translation, scale * (r_b_v @ shift), atol=1e-9)


@PROFILE
@given(rotations, poses, poses, st.floats(-1.0, 1.0))
def test_rotating_the_controller_in_place_turns_the_gripper_in_place(
    r_b_v: SO3, controller: SE3, ee: SE3, angle: float
) -> None:
    """A twist of the wrist about the headset's vertical turns the tool about the base's vertical
    by the same angle, whatever the controller's own orientation, and does not move it."""
    clutch = ArmClutch(ClutchConfig(translation_scale=1.7, headset_to_base=r_b_v))
    clutch.engage(controller, ee)
    twist = SO3.exp([0.0, angle, 0.0])  # about the headset's y axis (WebXR's up)
    target = clutch.update(SE3(twist @ controller.rotation, controller.translation))
    np.testing.assert_allclose(target.translation, ee.translation, atol=1e-9)
    turned = target.rotation @ ee.rotation.inverse()
    assert turned.angle() == pytest.approx(abs(angle), abs=1e-8)
    if abs(angle) > 1e-3:
        axis = turned.log() / turned.angle()
        np.testing.assert_allclose(np.abs(axis @ (r_b_v @ np.array([0.0, 1.0, 0.0]))), 1.0, atol=1e-6)


def test_rotation_scale_halves_the_turn() -> None:
    clutch = ArmClutch(ClutchConfig(rotation_scale=0.5))
    clutch.engage(SE3.identity(), SE3.identity())
    for k in range(1, 11):
        target = clutch.update(SE3.from_rotation(SO3.exp([0.0, 0.0, 0.1 * k])))
    assert target.rotation.angle() == pytest.approx(0.5, abs=1e-9)


def test_rebase_continues_from_a_clipped_target_without_windup() -> None:
    clutch = ArmClutch()
    clutch.engage(SE3.identity(), SE3.identity())
    clutch.update(SE3.from_translation([0.3, 0.0, 0.0]))
    clutch.rebase(SE3.from_translation([0.1, 0.0, 0.0]))  # the safety filter stopped the arm at 0.1
    target = clutch.update(SE3.from_translation([0.25, 0.0, 0.0]))  # the hand comes back by 5 cm
    np.testing.assert_allclose(target.translation, [0.05, 0.0, 0.0], atol=1e-12)


def test_released_clutch_refuses_updates_and_bad_configs_are_refused() -> None:
    clutch = ArmClutch()
    with pytest.raises(Conflict):
        clutch.update(SE3.identity())
    with pytest.raises(Conflict):
        _ = clutch.target
    with pytest.raises(InvalidInput, match="translation_scale"):
        ClutchConfig(translation_scale=0.0)
    with pytest.raises(InvalidInput, match="rotation_scale"):
        ClutchConfig(rotation_scale=float("nan"))


def _sample(left: SE3 | None, grip: bool, trigger: float = 0.0, seq: int = 0) -> TeleopSample:
    controllers = {} if left is None else {Hand.LEFT: ControllerState(left, grip, trigger, False, False)}
    return TeleopSample(controllers, seq=seq, t_client=0.0, t_received=0.0)


def test_bimanual_clutch_drives_only_the_engaged_arm_and_holds_the_other() -> None:
    commanded = make_action(
        {"left": SE3.from_translation([0.3, 0.2, 0.2]), "right": SE3.from_translation([0.3, -0.2, 0.2])},
        {"left": 0.0, "right": 0.7},
    )
    clutch = BimanualClutch(ClutchConfig(translation_scale=2.0))
    hand = SE3(SO3.exp([0.3, -0.2, 0.1]), [0.1, 1.2, -0.3])
    action = clutch.command(_sample(hand, grip=True, trigger=0.05), commanded)
    np.testing.assert_allclose(action[:6], commanded[:6], atol=1e-12)  # engage: no jump
    assert arm_gripper(action, "left") == 0.05
    moved = SE3(hand.rotation, hand.translation + [0.01, 0.0, 0.0])
    action = clutch.command(_sample(moved, grip=True, trigger=0.4, seq=1), action)
    np.testing.assert_allclose(arm_pose(action, "left").translation, [0.32, 0.2, 0.2], atol=1e-9)
    assert arm_gripper(action, "left") == 0.4
    np.testing.assert_allclose(action[7:], commanded[7:], atol=1e-12)  # right arm untouched
    # grip released: the arm holds and the trigger no longer moves the gripper
    held = clutch.command(_sample(moved, grip=False, trigger=1.0, seq=2), action)
    np.testing.assert_allclose(held, action, atol=1e-12)
    assert not clutch.engaged
    # controller lost (untracked): hold as well
    np.testing.assert_allclose(clutch.command(_sample(None, grip=False), action), action, atol=1e-12)


def test_taking_over_an_arm_that_holds_an_object_does_not_open_its_gripper() -> None:
    pose = SE3.from_translation([0.3, 0.2, 0.2])
    commanded = make_action({"left": pose, "right": pose}, {"left": 1.0, "right": 0.0})  # left holds the block
    clutch = BimanualClutch()
    openings = []
    for k, trigger in enumerate([0.0, 0.3, 0.6, 0.95, 0.7]):
        commanded = clutch.command(_sample(SE3.identity(), grip=True, trigger=trigger, seq=k), commanded)
        openings.append(arm_gripper(commanded, "left"))
    # the trigger only takes over once it reaches the closed command, then it follows
    assert openings == [1.0, 1.0, 1.0, 0.95, 0.7]


def test_taking_over_a_moving_sim_robot_with_an_unaligned_controller_does_not_jump() -> None:
    """Policy -> human on the simulator, through arbitration, clutch and safety filter."""
    backend = SimBackend()
    backend.connect()
    try:
        obs = backend.reset(0)
        spec = backend.action_spec
        safety = SafetyFilter(SafetyConfig.from_bounds(spec.low, spec.high))
        safety.reset(backend.current_action())
        expert = ScriptedExpert(backend)  # drives the arms before the takeover, like a policy
        device = HeldSample()
        arbiter, human = Arbiter(ArbitrationMode.RAC), TeleopInput(device)  # the station's human input
        human.begin_episode(None, backend)
        hand0 = SE3(SO3.exp([0.2, 1.0, -0.3]), [0.3, 1.1, -0.4])  # arbitrary: no alignment with the robot
        tcp, flags, actors = [], [], []
        for t in range(130):
            shift = np.clip((t - 80) / 30, 0.0, 1.0) * 0.05  # after the takeover: +5 cm along headset x
            hand = SE3(hand0.rotation, hand0.translation + [shift, 0.0, 0.0])
            device.sample = TeleopSample({Hand.RIGHT: ControllerState(hand, t >= 60, 0.0, False, False)}, t, 0.0, 0.0)
            for event in human.events(arbiter.phase, obs, None, now=0.0):
                arbiter.request(event)
            decision = arbiter.tick()
            if decision.actor == Actor.POLICY:
                proposed = expert.act(obs)
            else:
                proposed = human.action(decision.phase, obs, safety.last_action, now=0.0)
                assert proposed is not None  # fresh input, clutch engaged: the human drives
            result = safety.filter(proposed, decision.actor)
            backend.act(result.action)
            obs = backend.observe()
            tcp.append(obs.state[16:19].astype(float))  # right.ee_pos, base frame
            flags.append(result.limits)
            actors.append(decision.actor)
        assert actors[59] == Actor.POLICY and actors[60] == Actor.HUMAN
        assert SafetyLimit.HANDOVER not in flags[60]
        assert not any(flags[60:]), "the human's commands never needed the safety filter"
        steps = np.linalg.norm(np.diff(np.array(tcp), axis=0), axis=1)
        assert steps[59:].max() <= max(steps[:59].max(), 0.002)  # no jump at or after the takeover
        moved = tcp[-1] - tcp[79]
        np.testing.assert_allclose(moved, [0.05, 0.0, 0.0], atol=0.01)  # same translation (scale 1)
    finally:
        backend.close()
