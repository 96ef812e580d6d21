"""The WebXR page in Chromium, and a controller trace replayed through ``/ws/teleop``."""

from __future__ import annotations

import json
import math
import time

import numpy as np
import pytest

from rac_core.arbitration import Event
from rac_core.sim import STATE_NAMES
from rac_core.station import Subscriber
from rac_core.teleop import parse_teleop_message
from rac_core.vocabulary import Actor, EpisodeMode
from tests.waiting import wait_for

HZ = 60.0  # the trace's message rate (a headset's frame rate is 72-120 Hz; 60 is the station's)
START = {"left": (0.25, 1.10, -0.35), "right": (-0.25, 1.05, -0.30)}  # headset frame, far from any robot pose
QUAT = (0.0, 0.0, 0.0, 1.0)
MOVE = np.array([0.06, 0.04, -0.05])  # the left controller's motion while engaged (m, headset frame)


def controller_trace() -> list[dict]:
    """A controller trace as the page sends it: released, engaged and still, a smooth move, release."""
    frames = []
    seq = 0

    def add(seconds: float, grip: bool, left_offset) -> None:
        nonlocal seq
        n = int(round(seconds * HZ))
        for k in range(n):
            seq += 1
            off = left_offset(k / max(1, n - 1))
            frames.append({
                "type": "teleop", "seq": seq, "t_client": 1_765_540_000.0 + seq / HZ,
                "left": {"pose": {"position": list(np.add(START["left"], off)), "quaternion": list(QUAT)},
                         "buttons": {"grip": grip, "trigger": 0.0, "a_x": False, "b_y": False}},
                "right": {"pose": {"position": list(START["right"]), "quaternion": list(QUAT)},
                          "buttons": {"grip": grip, "trigger": 0.0, "a_x": False, "b_y": False}},
            })

    add(0.5, False, lambda s: np.zeros(3))
    add(0.6, True, lambda s: np.zeros(3))
    add(1.5, True, lambda s: MOVE * (0.5 - 0.5 * math.cos(math.pi * s)))
    add(1.0, True, lambda s: MOVE)
    add(0.2, False, lambda s: MOVE)
    return frames


def test_the_trace_is_schema_valid():
    trace = controller_trace()
    assert [parse_teleop_message(m).seq for m in trace] == list(range(1, len(trace) + 1))


@pytest.fixture
def vr_page(stack, browser):
    page = browser.new_page()
    problems: list[str] = []
    page.on("console", lambda m: problems.append(f"console {m.type}: {m.text}") if m.type == "error" else None)
    page.on("pageerror", lambda exc: problems.append(f"page error: {exc}"))
    page.goto(f"{stack.api_url}/vr?station={stack.world.station_id}")
    page.wait_for_function("window.racVR && document.getElementById('status').textContent !== 'Checking for WebXR ...'")
    try:
        yield page, problems
    finally:
        page.close()


@pytest.mark.slow
@pytest.mark.browser
def test_vr_page_loads_without_errors_and_says_webxr_is_unavailable(vr_page, artifacts):
    page, problems = vr_page
    page.screenshot(path=str(artifacts / "vr_no_headset.png"))
    status = page.locator("#status")
    assert "WebXR not available" in status.text_content()
    assert "unavailable" in status.get_attribute("class")
    assert page.locator("#enter").is_disabled()
    assert page.locator("#clutch").text_content() == "CLUTCH RELEASED"
    assert problems == []


@pytest.mark.slow
@pytest.mark.browser
def test_vr_page_builds_messages_in_the_teleop_schema(vr_page):
    page, problems = vr_page
    message = page.evaluate("""() => {
      const pose = {position: {x: 0.1, y: 1.2, z: -0.3}, orientation: {x: 0, y: 0.7071068, z: 0, w: 0.7071068}};
      const button = (pressed, value) => ({pressed: pressed, value: value});
      // xr-standard: 0 trigger, 1 squeeze (grip), 2 touchpad, 3 thumbstick, 4 A/X, 5 B/Y
      const left = {buttons: [button(false, 0.25), button(true, 1), button(false, 0), button(false, 0),
                              button(true, 1), button(false, 0)]};
      const right = {buttons: [button(true, 1.0), button(false, 0)]};
      return racVR.teleopMessage(7, 1765540000.5, racVR.controllerMessage(pose, left),
                                 racVR.controllerMessage(pose, right));
    }""")
    parsed = parse_teleop_message(json.dumps(message))
    assert parsed.seq == 7
    assert parsed.left.buttons.grip and parsed.left.buttons.a_x and not parsed.left.buttons.b_y
    assert parsed.left.buttons.trigger == pytest.approx(0.25)
    assert not parsed.right.buttons.grip and parsed.right.buttons.trigger == 1.0
    assert parsed.left.pose.position == pytest.approx((0.1, 1.2, -0.3))
    assert problems == []


class TickLog(Subscriber):
    """Every tick's actor, commanded action and measured left tool centre point (base frame)."""

    def __init__(self) -> None:
        self.ticks: list[tuple[Actor, np.ndarray, np.ndarray]] = []
        self._left = STATE_NAMES.index("left.ee_pos.x")

    def on_step(self, record) -> None:
        state = record.observation.state
        self.ticks.append((record.frame.actor, np.array(record.frame.action, dtype=float),
                           np.array(state[self._left:self._left + 3], dtype=float)))


def _wait_for_phase(service, phase: str, timeout: float = 30.0) -> None:
    wait_for(lambda: service.loop.snapshot().phase, lambda now: now == phase, timeout, f"phase {phase}", 0.05)


@pytest.mark.slow
def test_a_replayed_trace_moves_the_end_effector_relative_to_the_latch(stack, artifacts):
    from websockets.sync.client import connect

    service = stack.service
    service.start_episode(stack.world.round_id, mode=EpisodeMode.INTERVENTION, operator_id=None)
    _wait_for_phase(service, "policy")
    trace = controller_trace()
    (artifacts / "controller_trace.json").write_text(json.dumps(trace))
    ticks = TickLog()
    service.loop.subscribers.append(ticks)  # every tick the loop runs from here on
    url = f"ws://127.0.0.1:{stack.api_port}/ws/teleop/{stack.world.station_id}?token={stack.world.operator_token}"
    phases = []
    try:
        with connect(url, open_timeout=10) as ws:
            t0 = time.monotonic()
            for i, message in enumerate(trace):
                delay = t0 + i / HZ - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
                ws.send(json.dumps(message))
                ack = json.loads(ws.recv(timeout=5))
                assert ack["type"] == "ack", ack
                phases.append(ack["phase"])
    finally:
        service.loop.subscribers.remove(ticks)
    service.request(Event.OPERATOR_ABORT)
    assert "recovery" in phases  # the clutch took over

    actors = [t[0] for t in ticks.ticks]
    first = actors.index(Actor.HUMAN)
    last = len(actors) - 1 - actors[::-1].index(Actor.HUMAN)
    cmd = np.array([t[1] for t in ticks.ticks])
    ee = np.array([t[2] for t in ticks.ticks])
    # no jump on engage: the first human target is the last commanded one, and it stays there
    # while the controller is still (0.6 s after engaging)
    assert np.linalg.norm(cmd[first, 0:3] - cmd[first - 1, 0:3]) < 1e-4
    still = first + int(0.4 * HZ)
    jump = np.abs(cmd[first:still, 0:3] - cmd[first, 0:3]).max()
    assert jump < 1e-4, f"the target moved {jump * 1000:.1f} mm while the controller was still"
    # the target moved by the controller's motion, mapped to the base frame
    r_b_v = service.human.clutch.config.headset_to_base.as_matrix()
    expected = r_b_v @ MOVE
    moved_cmd = cmd[last, 0:3] - cmd[first, 0:3]
    assert np.linalg.norm(moved_cmd - expected) < 0.003, (moved_cmd, expected)
    # the right controller stood still: so did its target
    assert np.abs(cmd[first:last + 1, 7:10] - cmd[first, 7:10]).max() < 1e-4
    # and the arm followed: the measured tool centre point moved the same way
    moved_ee = ee[last] - ee[still]
    assert np.linalg.norm(moved_ee - expected) < 0.015, (moved_ee, expected)
