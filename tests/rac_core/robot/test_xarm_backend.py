"""XArmBackend on the MuJoCo stand-in for XArmAPI: it moves where told, and every fault holds."""

from __future__ import annotations

import time

import numpy as np
import pytest

from rac_core.robot.config import parse_robot_config
from rac_core.robot.stand_in import E_EMERGENCY_STOP, E_JOINT_LIMIT, W_CACHE_FULL, stand_in_factory
from rac_core.robot.xarm import ControllerFault, XArmBackend
from rac_core.sim.env import STATE_NAMES

CONFIG = {
    "arms": {
        "left": {"ip": "10.0.0.1", "base_position": [0.0, 0.40, 0.0], "collision_sensitivity": 4},
        "right": {"ip": "10.0.0.2", "base_position": [0.0, -0.40, 0.0]},
    },
    "stand_in": True,
    # the stand-in's controller thread shares this process's cores: on a loaded test machine a
    # call can take tens of ms without any jitter injected (on a station the link takes ~1 ms)
    "max_command_latency": 0.25,
}


def wait_until(condition, timeout: float = 10.0, interval: float = 0.01):
    """Poll ``condition`` until it is truthy or ``timeout`` seconds pass; returns its last value."""
    deadline = time.monotonic() + timeout
    while True:
        value = condition()
        if value or time.monotonic() > deadline:
            return value
        time.sleep(interval)


@pytest.fixture
def station():
    config = parse_robot_config(CONFIG)
    rig, factory = stand_in_factory({arm: config.arm(arm).ip for arm in ("left", "right")}, noise=0.0)
    backend = XArmBackend(config, api_factory=factory)
    backend.connect()
    yield backend, rig
    backend.close()
    rig.close()


def tool_positions(backend: XArmBackend) -> np.ndarray:
    state = backend.observe().state
    idx = [STATE_NAMES.index(f"{arm}.ee_pos.{a}") for arm in ("left", "right") for a in "xyz"]
    return state[idx].reshape(2, 3)


def test_connect_sets_the_controller_limits_from_the_config(station):
    backend, _ = station
    left = backend.apis["left"]
    assert left.settings["set_collision_sensitivity"] == 4
    assert left.settings["set_reduced_max_tcp_speed"] == pytest.approx(250.0)  # 0.25 m/s in mm/s
    assert left.settings["set_tcp_maxacc"] == pytest.approx(2000.0)
    assert "clean_error" not in left.calls and "motion_enable" not in left.calls  # only when the operator says


def test_observations_have_the_simulators_state_names(station):
    backend, _ = station
    obs = backend.observe()
    assert backend.observation_spec.state_names == STATE_NAMES
    assert obs.state.shape == (len(STATE_NAMES),) and np.isfinite(obs.state).all()
    # the home pose points the tool down: rotation vector about R_DOWN near zero, as in the sim
    rot = obs.state[[STATE_NAMES.index(f"left.ee_rotvec.{a}") for a in "xyz"]]
    assert np.linalg.norm(rot) < 0.05


def test_nothing_moves_before_resume(station):
    backend, _ = station
    start = tool_positions(backend)
    target = backend.current_action()
    target[0] += 0.05
    applied = backend.act(target)
    assert "set_servo_cartesian_aa" not in backend.apis["left"].calls
    assert applied.action[0] == pytest.approx(start[0, 0], abs=2e-3)  # what it holds, not what was asked
    assert "press Resume" in backend.hold_reason() and backend.task_state().failed
    time.sleep(0.2)  # give a wrongly sent command time to show; the assertion is about absence
    assert np.allclose(tool_positions(backend), start, atol=1e-3)


def drive(backend: XArmBackend, target: np.ndarray, until, timeout: float = 15.0) -> bool:
    """Stream ``target`` at the control rate until ``until()`` holds or ``timeout`` passes."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        backend.act(target)
        if until():
            return True
        time.sleep(1.0 / backend.control_hz)
    return False


def test_the_tools_move_to_commanded_poses_after_resume(station):
    backend, _ = station
    backend.resume()
    start = tool_positions(backend)
    target = backend.current_action()
    target[0] += 0.08  # left tool 8 cm forward
    target[7 + 2] += 0.05  # right tool 5 cm up
    goal = start + np.array([[0.08, 0, 0], [0, 0, 0.05]])
    assert drive(backend, target, lambda: np.abs(tool_positions(backend) - goal).max() < 0.01)


def test_the_safety_filter_limits_each_step(station):
    backend, _ = station
    backend.resume()
    target = backend.current_action()
    far = target.copy()
    far[0] += 0.5
    applied = backend.act(far)
    step = applied.action[0] - target[0]
    assert 0 < step <= 0.25 / 60 + 1e-6  # max_tcp_speed / control_hz


@pytest.mark.parametrize(
    ("inject", "kind", "code"),
    [
        (lambda api: api.inject_error(31), "error", 31),
        (lambda api: api.inject_emergency_stop(), "emergency_stop", E_EMERGENCY_STOP),
        (lambda api: api.inject_joint_limit(), "error", E_JOINT_LIMIT),
        (lambda api: api.inject_cache_full(), "warning", W_CACHE_FULL),
        (lambda api: api.inject_connection_drop(), "connection", -1),
    ],
    ids=["error", "emergency_stop", "joint_limit", "cache_full", "connection_drop"],
)
def test_a_fault_holds_both_arms_with_the_sdk_code(station, inject, kind, code):
    backend, _ = station
    backend.resume()
    target = backend.current_action()
    target[0] += 0.2
    target[7] += 0.2
    drive(backend, target, lambda: True, timeout=0.2)
    inject(backend.apis["right"])
    assert wait_until(lambda: backend.held, timeout=0.1)  # held from the SDK's callback, before any tick
    sent = backend.apis["left"].calls.count("set_servo_cartesian_aa")
    backend.act(target)  # answers with the hold, sends nothing
    assert backend.apis["left"].calls.count("set_servo_cartesian_aa") == sent
    fault = backend.fault
    assert isinstance(fault, ControllerFault)
    assert (fault.arm, fault.kind, fault.code) == ("right", kind, code)
    assert fault.sdk_message and backend.hold_reason() == str(fault)
    assert backend.task_state().failed and str(code) in backend.task_state().failure_reason
    # the healthy left arm was stopped too, and neither arm creeps on towards the target
    assert backend.apis["left"].state == 4
    held_at = backend.apis["left"].get_position_aa()[1][:3]
    time.sleep(0.3)  # a held arm must stay put; nothing to wait for
    assert np.allclose(backend.apis["left"].get_position_aa()[1][:3], held_at, atol=2.0)  # mm
    assert backend.apis["left"].calls.count("set_servo_cartesian_aa") == sent
    assert np.isfinite(backend.observe().state).all()  # the last report, also with a connection down


def test_resume_after_a_cleared_fault_moves_again(station):
    backend, _ = station
    backend.resume()
    backend.apis["left"].inject_error(31)
    assert backend.fault is not None and backend.fault.code == 31
    backend.resume()  # operator presses the button: errors cleared, servo mode again
    assert not backend.held and backend.fault is None
    start = tool_positions(backend)
    target = backend.current_action()
    target[1] += 0.05
    assert drive(backend, target, lambda: tool_positions(backend)[0, 1] > start[0, 1] + 0.04)


def test_resume_is_refused_while_the_connection_is_down(station):
    backend, _ = station
    backend.apis["left"].inject_connection_drop()
    with pytest.raises(ControllerFault, match="connection"):
        backend.resume()
    assert backend.held


def test_tracking_survives_jitter_on_every_call(station):
    backend, _ = station
    for api in backend.apis.values():
        api.jitter = 0.004
    backend.resume()
    start = tool_positions(backend)
    target = backend.current_action()
    target[2] -= 0.05
    assert drive(backend, target, lambda: tool_positions(backend)[0, 2] < start[0, 2] - 0.04)
    assert not backend.held


def test_jitter_beyond_the_links_limit_holds_both_arms(station):
    backend, _ = station
    backend.resume()
    for api in backend.apis.values():
        api.jitter = 1.0  # up to 1 s on every call: the config allows 250 ms per servo command
    target = backend.current_action()
    assert wait_until(lambda: backend.act(target) and backend.held, timeout=10.0)
    assert backend.fault.kind == "latency"
    assert "servo command took" in backend.hold_reason() and "limit 250 ms" in backend.hold_reason()
    assert backend.apis["left"].state == 4 and backend.apis["right"].state == 4


@pytest.mark.parametrize("notify", [True, False], ids=["sdk_reports_it", "silent"])
def test_a_lost_connection_holds_the_other_arm_within_100_ms(station, notify):
    backend, rig = station
    backend.resume()
    target = backend.current_action()
    lost_at = time.monotonic()
    backend.apis["right"].inject_connection_drop(notify=notify)
    # the station's next tick finds a silent drop; 60 Hz ticks until it is held, within a deadline
    assert drive(backend, target, lambda: (rig.held_at["left"] or 0.0) >= lost_at, timeout=5.0)
    assert rig.held_at["left"] - lost_at < 0.1  # when the left controller was told to stop
    assert backend.fault.kind == "connection" and backend.fault.arm == "right"


def joints(backend: XArmBackend, arm: str) -> np.ndarray:
    return np.asarray(backend.apis[arm].get_servo_angle(is_radian=True)[1][:7])


def test_move_home_brings_both_arms_to_the_configs_pose_and_leaves_them_held(station):
    backend, _ = station
    backend.resume()
    target = backend.current_action()
    target[0] += 0.08
    target[7 + 2] += 0.06
    drive(backend, target, lambda: False, timeout=1.0)  # somewhere away from home
    home = np.asarray(backend.config.arm("left").home_joints)
    assert np.abs(joints(backend, "left") - home).max() > 0.05
    started = time.monotonic()
    backend.move_home()
    took = time.monotonic() - started
    for arm in ("left", "right"):
        assert np.abs(joints(backend, arm) - home).max() < 0.02
    assert backend.held and "press Resume" in backend.hold_reason()
    assert took > 0.05  # it moved at the config's joint speed, not in one jump
    assert backend.apis["left"].mode == 0 and "set_servo_angle" in backend.apis["right"].calls


def test_move_home_refuses_a_controller_error_unless_told_to_clear_it(station):
    backend, _ = station
    backend.apis["left"].inject_error(31)
    with pytest.raises(ControllerFault, match="error 31"):
        backend.move_home()
    assert "set_servo_angle" not in backend.apis["left"].calls
    backend.move_home(clear_errors=True)
    assert backend.fault is None and np.abs(joints(backend, "left") - backend.config.arm("left").home_joints).max() < 0.02
