"""The desktop gizmo device through the station's relative clutch mapping."""

from __future__ import annotations

import numpy as np
import pytest

from rac_core.clutch import BimanualClutch, ClutchConfig, arm_pose
from rac_core.errors import InvalidInput
from rac_core.se3 import SO3
from rac_core.teleop import Hand
from rac_core.gizmo import GizmoTeleopDevice, InvalidGizmoPose

# WebXR local-floor axes (x right, y up, z back) in the robot base (x forward, y left, z up)
WEBXR_TO_BASE = SO3.from_matrix(np.array([[0.0, 0.0, -1.0], [-1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]))
COMMANDED = np.array([0.40, 0.10, 0.25, 0.0, 0.0, 0.3, 0.2, 0.35, -0.05, 0.20, 0.0, 0.0, -0.2, 0.8])


class Clock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def rot_z(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def wxyz_z(angle: float) -> tuple[float, float, float, float]:
    return (np.cos(angle / 2), 0.0, 0.0, np.sin(angle / 2))


def ready_device(r_b_v: SO3 | None = None, clock: Clock | None = None) -> GizmoTeleopDevice:
    device = GizmoTeleopDevice(headset_to_base=r_b_v, clock=clock or Clock())
    device.connect()
    # the gizmos sit somewhere unrelated to the robot's targets: engaging must not care
    device.set_pose(Hand.LEFT, (1.0, 2.0, 3.0), wxyz_z(0.7))
    device.set_pose(Hand.RIGHT, (-1.0, 0.5, 0.2), (1.0, 0.0, 0.0, 0.0))
    return device


def test_no_sample_until_both_gizmos_have_a_pose():
    device = GizmoTeleopDevice()
    device.connect()
    device.set_pose(Hand.LEFT, (0, 0, 0), (1, 0, 0, 0))
    assert device.latest() is None
    device.set_pose(Hand.RIGHT, (0, 0, 0), (1, 0, 0, 0))
    sample = device.latest()
    assert sample is not None and not sample.clutch_held(Hand.LEFT) and not sample.clutch_held(Hand.RIGHT)
    device.set_clutch(True)
    assert device.latest().clutch_held(Hand.LEFT) and device.latest().clutch_held(Hand.RIGHT)


@pytest.mark.parametrize("r_b_v", [None, WEBXR_TO_BASE], ids=["identity", "webxr-axes"])
def test_dragging_a_gizmo_moves_its_target_by_the_same_world_motion(r_b_v):
    device = ready_device(r_b_v)
    clutch = BimanualClutch(ClutchConfig(headset_to_base=r_b_v or SO3.identity()))
    device.set_clutch(True)
    first = clutch.command(device.latest(), COMMANDED)
    assert np.allclose(first, COMMANDED)  # engaging makes no jump, wherever the gizmos are

    # drag the left gizmo by d (world) and turn it 0.4 rad about the world vertical
    d = np.array([0.03, -0.02, 0.05])
    device.set_pose(Hand.LEFT, np.array([1.0, 2.0, 3.0]) + d, wxyz_z(0.7 + 0.4))
    second = clutch.command(device.latest(), first)
    assert np.allclose(second[0:3], COMMANDED[0:3] + d, atol=1e-9)
    turned = arm_pose(second, "left").rotation.as_matrix()
    assert np.allclose(turned, rot_z(0.4) @ arm_pose(COMMANDED, "left").rotation.as_matrix(), atol=1e-9)
    assert np.allclose(second[7:14], COMMANDED[7:14])  # the right gizmo did not move: nor did its arm


def test_released_motion_is_ignored_and_reengaging_makes_no_jump():
    device = ready_device()
    clutch = BimanualClutch()
    device.set_clutch(True)
    held = clutch.command(device.latest(), COMMANDED)
    device.set_clutch(False)
    released = clutch.command(device.latest(), held)
    device.set_pose(Hand.LEFT, (5.0, 5.0, 5.0), wxyz_z(2.0))  # moved while released
    assert np.allclose(clutch.command(device.latest(), released), held)
    device.set_clutch(True)
    assert np.allclose(clutch.command(device.latest(), released), held)


def test_engaged_gizmo_stays_fresh_only_while_the_console_heartbeats():
    clock = Clock()
    device = ready_device(clock=clock)
    device.set_clutch(True)
    stamped = device.latest().t_received
    clock.t += 0.5
    assert device.latest().t_received == stamped  # no heartbeat: the sample ages (the station holds)
    device.heartbeat()
    assert device.latest().t_received == clock.t
    device.set_clutch(False)
    released_at = device.latest().t_received
    clock.t += 0.5
    device.heartbeat()
    assert device.latest().t_received == released_at  # released: an idle gizmo never looks fresh


def test_disconnecting_releases_the_clutch():
    device = ready_device()
    device.set_clutch(True)
    device.disconnect()
    assert not device.is_connected
    assert not device.latest().clutch_held(Hand.LEFT)


@pytest.mark.parametrize(
    "position, wxyz",
    [((0, 0, float("nan")), (1, 0, 0, 0)), ((0, 0, 0), (2, 0, 0, 0)), ((0, 0), (1, 0, 0, 0))],
    ids=["nan", "non-unit", "short"],
)
def test_bad_gizmo_poses_are_refused_and_change_nothing(position, wxyz):
    device = ready_device()
    before = device.latest()
    with pytest.raises(InvalidGizmoPose):
        device.set_pose(Hand.LEFT, position, wxyz)
    assert device.latest() is before


def test_gripper_commands_outside_zero_one_are_refused():
    device = ready_device()
    device.set_gripper(Hand.RIGHT, 0.75)
    assert device.latest().controllers[Hand.RIGHT].trigger == 0.75
    with pytest.raises(InvalidInput, match="gripper"):
        device.set_gripper(Hand.RIGHT, 1.5)
    assert device.latest().controllers[Hand.RIGHT].trigger == 0.75


def test_a_released_gizmo_moved_by_a_watcher_never_takes_over_from_a_headset():
    # the station follows the freshest sample of its devices (headset, gizmo): a released gizmo
    # that somebody drags must not look fresher than the headset that drives
    from types import SimpleNamespace

    from rac_core.teleop import TeleopSample
    from server.station.service import _AnyDevice

    clock = Clock()
    device = ready_device(clock=clock)
    released_at = device.latest().t_received
    clock.t += 0.3
    heard = TeleopSample({}, seq=9, t_client=0.0, t_received=clock.t - 0.01, source="webxr#1")  # 10 ms ago
    both = _AnyDevice({"webxr": SimpleNamespace(latest=lambda: heard), "gizmo": device})
    device.set_pose(Hand.LEFT, (0.5, 0.5, 0.5), wxyz_z(1.0))
    device.set_gripper(Hand.LEFT, 0.6)
    sample = device.latest()
    assert sample.t_received == released_at  # updated, but no fresher
    assert sample.controllers[Hand.LEFT].trigger == 0.6
    assert both.latest().source == "webxr#1"  # the headset still drives

    device.set_clutch(True)  # engaging is news: the gizmo drives from now on
    assert device.latest().t_received == clock.t and both.latest().source == "gizmo"
    clock.t += 0.01
    device.set_pose(Hand.LEFT, (0.6, 0.5, 0.5), wxyz_z(1.0))
    assert device.latest().t_received == clock.t  # an engaged drag is fresh
