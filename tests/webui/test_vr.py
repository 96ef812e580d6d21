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
from rac_core.teleop import Hand, parse_teleop_message
from rac_core.vocabulary import Actor, EpisodeMode
from tests.waiting import wait_for, wait_until

HZ = 60.0  # the trace's message rate (a headset's frame rate is 72-120 Hz; 60 is the station's)
START = {"left": (0.25, 1.10, -0.35), "right": (-0.25, 1.05, -0.30)}  # headset frame, far from any robot pose
QUAT = (0.0, 0.0, 0.0, 1.0)
MOVE = np.array([0.06, 0.04, -0.05])  # the left controller's motion while engaged (m, headset frame)
RELEASED_S, STILL_S, MOVE_S, HOLD_S = 0.5, 0.6, 1.5, 1.0  # the trace's parts, before the 0.2 s release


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

    add(RELEASED_S, False, lambda s: np.zeros(3))
    add(STILL_S, True, lambda s: np.zeros(3))
    add(MOVE_S, True, lambda s: MOVE * (0.5 - 0.5 * math.cos(math.pi * s)))
    add(HOLD_S, True, lambda s: MOVE)
    add(0.2, False, lambda s: MOVE)
    return frames


def _frames(seconds: float) -> int:
    return int(round(seconds * HZ))


def test_the_trace_is_schema_valid():
    trace = controller_trace()
    assert [parse_teleop_message(m).seq for m in trace] == list(range(1, len(trace) + 1))


@pytest.fixture(scope="module")
def rac_serve_headset_frame(tmp_path_factory) -> np.ndarray:
    """The WebXR-to-base rotation of the clutch of the sim station that ``rac serve`` starts
    (``rac_app.serve.create_app``, the console left out), read from the running station."""
    from contextlib import contextmanager

    from fastapi.testclient import TestClient

    from rac_app import serve
    from storage import migrate
    from tests.server.conftest import make_settings

    root = tmp_path_factory.mktemp("rac-serve")
    url = f"sqlite:///{root / 'rac.db'}"
    migrate.upgrade(url)
    settings = make_settings(root / "data", url).model_copy(
        update={"sim_station": True, "camera_width": 64, "camera_height": 64})

    @contextmanager
    def no_console(_app):
        yield None

    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(serve, "console_service", no_console)
        app = serve.create_app(settings)
        with TestClient(app):
            (station_id,) = app.state.stations.ids()  # sim-1, the one station `rac serve` starts
            return app.state.stations.get(station_id).human.clutch.config.headset_to_base.as_matrix()


@pytest.mark.slow
def test_the_stack_maps_the_headset_to_the_base_as_rac_serve_does(stack, rac_serve_headset_frame):
    """The browser tests drive the headset frame ``rac serve`` drives, not a frame of their own."""
    stack_frame = stack.service.human.clutch.config.headset_to_base.as_matrix()
    assert not np.allclose(rac_serve_headset_frame, np.eye(3))  # WebXR's y-up axes are not the base's z-up ones
    np.testing.assert_allclose(stack_frame, rac_serve_headset_frame)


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
    """Every tick's actor, commanded action, measured left tool centre point (base frame), the
    time it was logged (monotonic s, after the tick read its input) and the safety limits that
    acted on its action."""

    def __init__(self) -> None:
        self.ticks: list[tuple[Actor, np.ndarray, np.ndarray, float, tuple[str, ...]]] = []
        self._left = STATE_NAMES.index("left.ee_pos.x")

    def on_step(self, record) -> None:
        state = record.observation.state
        self.ticks.append((record.frame.actor, np.array(record.frame.action, dtype=float),
                           np.array(state[self._left:self._left + 3], dtype=float), time.monotonic(),
                           tuple(record.frame.safety)))

    def followed(self, since: int, expected: np.ndarray, tolerance: float) -> bool:
        """Whether the newest tick's tool centre point is ``expected`` away from tick ``since``'s."""
        ticks = self.ticks[:]
        return len(ticks) > since and np.linalg.norm(ticks[-1][2] - ticks[since][2] - expected) < tolerance


def _replay(ws, trace: list[dict], ticks: TickLog, expected: np.ndarray) -> tuple[list[str], float]:
    """Send ``trace`` at ``HZ``, each message once its ack for the last came; the hold at the end of
    the move goes on (the same pose, fresh sequence numbers) until the arm has followed, for at
    most 20 s: a loaded machine runs the simulation slower than the clock. Returns the acks'
    phases and when the first moving message was sent (monotonic s)."""
    phases, move_sent = [], math.inf
    move_at = _frames(RELEASED_S) + _frames(STILL_S)
    hold_at = move_at + _frames(MOVE_S)
    hold_until = math.inf
    seq, i, t0 = 0, 0, time.monotonic()
    while i < len(trace):
        delay = t0 + seq / HZ - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        elif delay < -1 / HZ:  # starved by a loaded machine: go on at HZ from now, not in a burst
            t0 -= delay  # that the socket's rate limit would answer with errors
        if i == move_at:
            move_sent = time.monotonic()
        if i == hold_at and hold_until == math.inf:
            hold_until = time.monotonic() + 20.0
        holding = i == hold_at + _frames(HOLD_S) - 1 and time.monotonic() < hold_until and not ticks.followed(
            _still_end(ticks.ticks, move_sent), expected, 0.01)
        seq += 1
        message = {**trace[i], "seq": seq, "t_client": trace[0]["t_client"] + seq / HZ}
        ws.send(json.dumps(message))
        ack = json.loads(ws.recv(timeout=5))
        assert ack["type"] == "ack", ack
        phases.append(ack["phase"])
        i += 0 if holding else 1
    return phases, move_sent


def _still_end(ticks: list, move_sent: float) -> int:
    """The index of the last tick logged before the first moving message was sent."""
    return max(0, sum(1 for t in ticks if t[3] < move_sent) - 1)


def _wait_for_phase(service, phase: str, timeout: float = 30.0) -> None:
    wait_for(lambda: service.loop.snapshot().phase, lambda now: now == phase, timeout, f"phase {phase}", 0.05)


@pytest.mark.slow
def test_a_replayed_trace_moves_the_end_effector_relative_to_the_latch(stack, artifacts, rac_serve_headset_frame):
    from websockets.sync.client import connect

    service = stack.service
    service.start_episode(stack.world.round_id, mode=EpisodeMode.INTERVENTION, operator_id=None)
    _wait_for_phase(service, "policy")
    trace = controller_trace()
    (artifacts / "controller_trace.json").write_text(json.dumps(trace))
    ticks = TickLog()
    service.loop.subscribers.append(ticks)  # every tick the loop runs from here on
    url = f"ws://127.0.0.1:{stack.api_port}/ws/teleop/{stack.world.station_id}"
    protocols = ["rac.v1", f"rac.token.{stack.world.operator_token}"]  # as the page offers them
    r_b_v = rac_serve_headset_frame  # the controller's motion must reach the base as under `rac serve`
    expected = r_b_v @ MOVE
    try:
        with connect(url, subprotocols=protocols, open_timeout=10) as ws:
            phases, move_sent = _replay(ws, trace, ticks, expected)
    finally:
        service.loop.subscribers.remove(ticks)
        _end_episode(service)  # the next test starts one of its own
    assert "recovery" in phases  # the clutch took over

    actors = [t[0] for t in ticks.ticks]
    first = actors.index(Actor.HUMAN)
    last = len(actors) - 1 - actors[::-1].index(Actor.HUMAN)
    cmd = np.array([t[1] for t in ticks.ticks])
    ee = np.array([t[2] for t in ticks.ticks])
    # no jump on engage: the first human target is the last commanded one, and it stays there
    # while the controller is still (every tick before the first moving message was sent)
    assert np.linalg.norm(cmd[first, 0:3] - cmd[first - 1, 0:3]) < 1e-4
    still = max(first, _still_end(ticks.ticks, move_sent))
    jump = np.abs(cmd[first:still + 1, 0:3] - cmd[first, 0:3]).max()
    assert jump < 1e-4, f"the target moved {jump * 1000:.1f} mm while the controller was still"
    # the target moved by the controller's motion, mapped to the base frame
    moved_cmd = cmd[last, 0:3] - cmd[first, 0:3]
    assert np.linalg.norm(moved_cmd - expected) < 0.003, (moved_cmd, expected)
    # the right controller stood still: so did its target
    assert np.abs(cmd[first:last + 1, 7:10] - cmd[first, 7:10]).max() < 1e-4
    # and the arm followed: the measured tool centre point moved the same way
    moved_ee = ee[last] - ee[still]
    assert np.linalg.norm(moved_ee - expected) < 0.015, (moved_ee, expected)


# A WebXR runtime for the /vr page in headless Chromium, which has no headset: ``navigator.xr``
# gives an immersive-vr session whose two controllers the test poses through ``window.fakeXR``.
# Everything else is the page's own code: its Enter VR button, its socket, its per-frame messages.
FAKE_WEBXR = """
(() => {
  const now = () => performance.now() / 1000;
  const hands = {};
  const device = {
    set(hand, position, grip) { hands[hand] = {from: position, to: position, t0: now(), seconds: 0, grip: grip}; },
    grip(grip) { for (const h of Object.values(hands)) h.grip = grip; },
    // a smooth (cosine) move of ``hand`` by ``offset`` over ``seconds``
    move(hand, offset, seconds) {
      const h = hands[hand], at = device.position(hand);
      Object.assign(h, {from: at, to: at.map((v, i) => v + offset[i]), t0: now(), seconds: seconds});
    },
    position(hand) {
      const h = hands[hand];
      const s = h.seconds > 0 ? Math.min(1, (now() - h.t0) / h.seconds) : 1;
      const w = 0.5 - 0.5 * Math.cos(Math.PI * s);
      return h.from.map((v, i) => v + w * (h.to[i] - v));
    },
  };
  const button = (pressed) => ({pressed: pressed, touched: pressed, value: pressed ? 1 : 0});
  const source = (hand) => ({
    handedness: hand, targetRayMode: "tracked-pointer", gripSpace: {hand: hand}, targetRaySpace: {hand: hand},
    get gamepad() {  // xr-standard: 0 trigger, 1 squeeze (grip), 2 touchpad, 3 thumbstick, 4 A/X, 5 B/Y
      const grip = !!(hands[hand] && hands[hand].grip);
      return {mapping: "xr-standard", buttons: [button(false), button(grip), button(false), button(false),
                                                button(false), button(false)]};
    },
  });
  const session = {
    inputSources: [source("left"), source("right")],
    renderState: {baseLayer: null},
    ended: false,
    listeners: {},
    updateRenderState(state) { this.renderState = Object.assign({}, this.renderState, state); },
    async requestReferenceSpace(kind) { return {kind: kind, addEventListener() {}}; },
    addEventListener(name, fn) { (this.listeners[name] = this.listeners[name] || []).push(fn); },
    async end() { this.ended = true; for (const fn of this.listeners.end || []) fn(); },
    requestAnimationFrame(callback) {  // the headset's display: 60 frames a second
      setTimeout(() => { if (!session.ended) callback(performance.now(), frame); }, 1000 / 60);
    },
  };
  const frame = {
    session: session,
    getPose(space, refSpace) {
      if (!hands[space.hand]) return null;
      const [x, y, z] = device.position(space.hand);
      return {transform: {position: {x: x, y: y, z: z, w: 1}, orientation: {x: 0, y: 0, z: 0, w: 1}}};
    },
  };
  window.XRWebGLLayer = class { constructor(s, gl) { this.framebuffer = null; } };
  Object.defineProperty(navigator, "xr", {configurable: true, value: {
    isSessionSupported: async (mode) => mode === "immersive-vr",
    requestSession: async (mode, options) => session,
  }});
  window.fakeXR = device;
})();
"""


BROWSER_MOVE_S = 4.0  # how long the page's controller takes for MOVE (s)


@pytest.mark.slow
@pytest.mark.browser
def test_the_vr_page_moves_the_arm_in_the_base_frame_rac_serve_uses(stack, browser, rac_serve_headset_frame):
    """A controller moved in the /vr page (Chromium, a stand-in WebXR runtime) moves the arm by the
    motion mapped through ``rac serve``'s WebXR-to-base frame: the frame the browser tests drive is
    the one operators get (an identity frame, or any other, puts the arm elsewhere)."""
    service = stack.service
    expected = rac_serve_headset_frame @ MOVE  # the controller's motion in the base, as under `rac serve`
    assert np.linalg.norm(expected - MOVE) > 0.05  # so an identity frame would put the arm elsewhere

    service.start_episode(stack.world.round_id, mode=EpisodeMode.INTERVENTION, operator_id=None)
    _wait_for_phase(service, "policy")
    ticks = TickLog()
    page = browser.new_page()
    problems: list[str] = []
    page.on("pageerror", lambda exc: problems.append(f"page error: {exc}"))
    page.add_init_script(FAKE_WEBXR)
    try:
        page.goto(f"{stack.api_url}/vr?station={stack.world.station_id}")
        page.evaluate("([left, right]) => { fakeXR.set('left', left, false); fakeXR.set('right', right, false); }",
                      [list(START["left"]), list(START["right"])])
        page.locator("#token").fill(stack.world.operator_token)
        page.wait_for_function("!document.getElementById('enter').disabled", timeout=30_000)  # WebXR found
        page.locator("#enter").click()
        page.get_by_text("Streaming controllers to station").wait_for(timeout=30_000)
        wait_until(lambda: service.teleop.accepted > 10, 30, "the page's messages reaching the station")

        service.loop.subscribers.append(ticks)
        page.evaluate("() => fakeXR.grip(true)")
        page.get_by_text("CLUTCH ENGAGED").wait_for(timeout=30_000)  # the station's ack, shown by the page
        engaged = _human_tick(ticks)
        # slow enough that a loaded machine's slow ticks stay under the safety filter's rate limit
        page.evaluate("([offset, seconds]) => fakeXR.move('left', offset, seconds)", [MOVE.tolist(), BROWSER_MOVE_S])
        final = np.add(START["left"], MOVE)
        wait_until(lambda: _left_position(service.teleop.latest()) is not None
                   and np.allclose(_left_position(service.teleop.latest()), final, atol=1e-6),
                   30, "the station receiving the move's last pose")
        seen = len(ticks.ticks)
        wait_until(lambda: len(ticks.ticks) >= seen + 3, 30, "ticks after the last pose arrived")
        commanded = ticks.ticks[-1][1][0:3] - ticks.ticks[engaged][1][0:3]
        limits = sorted({limit for t in ticks.ticks[engaged:] for limit in t[4]})
        assert np.linalg.norm(commanded - expected) < 0.003, (
            f"the target moved {commanded}, the controller's motion in rac serve's base frame is {expected} "
            f"({len(ticks.ticks) - engaged} ticks; safety limits that acted: {limits or 'none'})")
        # and the arm followed: its measured tool centre point moved the same way
        wait_until(lambda: ticks.followed(engaged, expected, 0.015), 30,
                   lambda: f"the left tool moving by {expected} (moved {ticks.ticks[-1][2] - ticks.ticks[engaged][2]})")
        page.evaluate("() => fakeXR.grip(false)")
        page.get_by_text("CLUTCH RELEASED").wait_for(timeout=30_000)
        assert problems == []
    finally:
        if ticks in service.loop.subscribers:
            service.loop.subscribers.remove(ticks)
        page.close()
        _end_episode(service)


def _end_episode(service) -> None:
    """Abort the running episode, if any, and wait until the station is idle."""
    from rac_core.errors import Conflict

    if service.loop.snapshot().running:
        try:
            service.request(Event.OPERATOR_ABORT)
        except Conflict:  # it ended meanwhile
            pass
    wait_until(lambda: not service.loop.busy, 30, "the episode ending")


def _left_position(sample) -> np.ndarray | None:
    """The left controller's position in ``sample`` (headset frame, m), None when it is not tracked."""
    left = sample.controllers.get(Hand.LEFT) if sample is not None else None
    return None if left is None else left.pose.translation


def _human_tick(ticks: TickLog, timeout: float = 30.0) -> int:
    """The index of the first tick a human drove (waits for it)."""
    return wait_for(lambda: next((i for i, t in enumerate(ticks.ticks) if t[0] == Actor.HUMAN), None),
                    lambda i: i is not None, timeout, "a tick the human drove", 0.02)
