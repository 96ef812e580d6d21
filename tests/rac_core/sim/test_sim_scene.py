"""Scene geometry: the cavities keep their clearance, and the lead-in on the rims guides a part in."""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pinocchio as pin
import pytest

from rac_core.sim import scene
from rac_core.sim.env import SimBackend, mat_to_rotvec, rotvec_to_mat
from rac_core.sim.expert import ScriptedExpert
from rac_core.sim.physics import Physics, yaw_quat
from rac_core.sim.task import BimanualAssemblyTask, block_inserted

RIM = scene.SOCKET_FLOOR + scene.SOCKET_DEPTH  # socket rim above its base (m)
DIRECTIONS = {"+x": (1, 0), "-x": (-1, 0), "+y": (0, 1), "-y": (0, -1), "diagonal": (1, 1)}


def _wall_distance(phys: Physics, origin: np.ndarray, direction) -> float:
    """Distance (m) from ``origin`` to the first geom along the horizontal ``direction``."""
    d = np.array([direction[0], direction[1], 0.0], dtype=float)
    d /= np.linalg.norm(d)
    geom = np.array([-1], dtype=np.int32)
    return float(mujoco.mj_ray(phys.model, phys.data, origin, d, None, 1, -1, geom))


def _mouth_half_width(depth_below_mouth: float) -> float:
    """Half width (m) of a cavity at ``depth_below_mouth`` into it: the lead-in's slope, then SOCKET_INNER."""
    cut = max(scene.LEAD_IN_DEPTH - depth_below_mouth, 0.0)
    return scene.SOCKET_INNER + cut * math.tan(scene.LEAD_IN_ANGLE)


@pytest.fixture(scope="module")
def phys() -> Physics:
    p = Physics()
    BimanualAssemblyTask().initialize_episode(p, np.random.default_rng(0))
    return p


@pytest.mark.parametrize("part", ["blue_socket", "pink_cap"])
def test_the_cavity_keeps_its_clearance_and_widens_only_in_the_lead_in(phys: Physics, part: str) -> None:
    """Rays from the cavity's axis: 3 mm of clearance per side below the chamfer, the 45-degree
    funnel in it (its corners too), and the mouth SOCKET_INNER + LEAD_IN_WIDTH wide."""
    centre = np.array([0.42, 0.0, 0.0])
    phys.set_object_pose(part, centre, yaw_quat(0.0))
    phys.forward()
    if part == "blue_socket":
        mouth, into, bottom = RIM, -1.0, scene.SOCKET_FLOOR
    else:  # the cap stands on its rim: the mouth faces down
        mouth, into, bottom = 0.0, 1.0, scene.CAP_DEPTH
    depth = abs(bottom - mouth)
    for below in np.linspace(0.0005, depth - 0.0005, 23):
        origin = centre + [0.0, 0.0, mouth + into * below]
        want = _mouth_half_width(below)
        for name, d in DIRECTIONS.items():
            got = _wall_distance(phys, origin, d)
            scale = math.sqrt(2) if name == "diagonal" else 1.0
            assert got == pytest.approx(want * scale, abs=2e-5), (part, name, below)
    assert _mouth_half_width(0.0) == pytest.approx(scene.SOCKET_INNER + scene.LEAD_IN_WIDTH)
    assert scene.SOCKET_INNER - scene.BLOCK_HALF[0] == pytest.approx(0.003)


def _lowered_by_the_arm(backend: SimBackend, offset, tilt) -> tuple[bool, np.ndarray, float]:
    """The expert brings the block over the held socket; then a fixed controller tilts the tool by
    ``tilt`` (rotation vector, rad), puts the block's bottom face ``offset`` (socket frame, m) off
    the socket's axis 6 mm above the rim and lowers the tool straight down at 3 cm/s for 3 s,
    with no correction. Returns (seated at some point, arrival offset (m), arrival tilt (rad))."""
    obs = backend.reset(0)
    expert = ScriptedExpert(backend, noise=0.0, seed=1)
    ph = backend.physics
    for _ in range(1200):
        action = expert.act(obs)
        backend.act(action)
        obs = backend.observe()
        d = ph.object_position("white_block") - ph.object_position("blue_socket")
        if expert.steps == {"left": "hold", "right": "align_block"} and math.hypot(d[0], d[1]) < 0.01:
            break
    else:
        pytest.fail(f"the expert did not bring the block over the socket: {expert.steps}")
    sp, rs = ph.object_pose("blue_socket")
    action = action.copy()
    action[10:13] = mat_to_rotvec(pin.exp3(np.asarray(tilt, float)) @ rotvec_to_mat(action[10:13]))
    target = sp + rs @ np.array([offset[0], offset[1], RIM + 0.006])

    def bottom() -> tuple[np.ndarray, np.ndarray]:
        bp, br = ph.object_pose("white_block")
        return bp - br[:, 2] * scene.BLOCK_HALF[2], br

    for _ in range(90):  # 1.5 s to arrive, 1 mm a tick at most
        b, _ = bottom()
        action[7:10] += np.clip(0.2 * (target - b), -0.001, 0.001)
        backend.act(action)
    b, br = bottom()
    arrival = rs.T @ (b - sp)
    arrival_tilt = math.acos(min(1.0, float(br[:, 2] @ rs[:, 2])))
    for _ in range(180):
        action[9] -= 0.03 / backend.control_hz
        backend.act(action)
        if block_inserted(ph):
            return True, arrival, arrival_tilt
    return False, arrival, arrival_tilt


@pytest.fixture(scope="module")
def backend() -> SimBackend:
    b = SimBackend()
    b.connect()
    yield b
    b.close()


@pytest.mark.parametrize(
    ("offset", "tilt"),
    [((0.004, 0.0), (0.0, -0.105, 0.0)), ((0.004, 0.0), (0.0, 0.105, 0.0)),
     ((0.0, 0.004), (0.105, 0.0, 0.0)), ((0.0, 0.004), (-0.105, 0.0, 0.0))],
    ids=["x-tilted-out", "x-tilted-in", "y-tilted-in", "y-tilted-out"],
)
def test_a_block_lowered_4_mm_and_6_degrees_off_the_axis_seats(backend: SimBackend, offset, tilt) -> None:
    seated, arrival, arrival_tilt = _lowered_by_the_arm(backend, offset, tilt)
    assert math.hypot(arrival[0], arrival[1]) > 0.0035 and arrival_tilt > math.radians(5)  # it did arrive off
    assert seated, (arrival, math.degrees(arrival_tilt))


@pytest.mark.parametrize(("lead_in", "seats"), [(scene.LEAD_IN, True), (0.0, False)], ids=["lead-in", "bare-rim"])
def test_the_lead_in_takes_a_block_that_the_bare_rim_stops(monkeypatch, lead_in: float, seats: bool) -> None:
    """8 mm off along the socket's y axis: the bare rim stops the block, the lead-in guides it in."""
    monkeypatch.setattr(scene, "LEAD_IN", lead_in)
    with SimBackend() as b:
        seated, arrival, _ = _lowered_by_the_arm(b, (0.0, 0.008), (0.0, 0.0, 0.0))
    assert arrival[1] > 0.0075
    assert seated == seats, arrival


@pytest.mark.parametrize(("lead_in", "seats"), [(scene.LEAD_IN, True), (0.0, False)], ids=["lead-in", "bare-rim"])
def test_a_block_released_4_mm_off_and_turned_6_degrees_drops_in_only_with_the_lead_in(
        monkeypatch, lead_in: float, seats: bool) -> None:
    monkeypatch.setattr(scene, "LEAD_IN", lead_in)
    p = Physics()
    BimanualAssemblyTask().initialize_episode(p, np.random.default_rng(0))
    centre = np.array([0.42, 0.0, 0.0])
    p.set_object_pose("blue_socket", centre, yaw_quat(0.0))
    p.set_object_pose("white_block", centre + [0.004, 0.0, RIM + 0.002 + scene.BLOCK_HALF[2]], yaw_quat(math.radians(6)))
    p.forward()
    p.step(1000)  # 2 s
    assert block_inserted(p) == seats
