"""The operator console in headless Chromium against a live API + sim station + console.

Screenshots land in ``test-artifacts/`` (gitignored).
"""

from __future__ import annotations

import time

import numpy as np

import pytest

from tests.waiting import wait_for, wait_until
from tests.webui.conftest import SwayPolicy, gui_input, press, sign_in

pytestmark = [pytest.mark.slow, pytest.mark.browser]


@pytest.fixture(autouse=True)
def no_episode_left(stack):
    """Each test starts and leaves the station idle (the swaying policy never ends an episode)."""
    _abort(stack)
    yield
    _abort(stack)


def _abort(stack) -> None:
    from rac_core.arbitration import Event

    service = stack.service
    if service.loop.snapshot().running:
        try:
            service.request(Event.OPERATOR_ABORT)
        except Exception:  # it ended meanwhile
            pass
    wait_until(lambda: not service.loop.snapshot().running, 20, "the aborted episode never ended", 0.1)
    stack.gizmo.set_clutch(False)


@pytest.fixture(scope="module")
def stack_policy():
    # a policy that keeps the arms moving and never ends the episode: the browser may be slow here
    return lambda backend: SwayPolicy()


def station_state(stack, token: str) -> dict:
    """The station's state through the REST API (``GET /api/v1/stations/{id}/state``)."""
    import httpx

    response = httpx.get(f"{stack.api_url}/api/v1/stations/{stack.world.station_id}/state",
                         headers={"Authorization": f"Bearer {token}"}, timeout=30)
    assert response.status_code == 200, response.text
    return response.json()


def wait_for_phase(stack, token: str, phase: str, timeout: float = 20.0) -> dict:
    return wait_for(lambda: station_state(stack, token), lambda state: state["snapshot"]["phase"] == phase,
                    timeout, f"phase {phase!r}", 0.2)


OVERHEAD_DIGEST = """async () => {
  // the overhead view is the first camera image of the Cameras panel; digest the JPEG it shows. The
  // page replaces it at the camera view rate and revokes the blob it replaced, which a read on a
  // loaded machine may outlast: read the newest one again then, a few times, within this one call.
  for (let attempt = 0; attempt < 20; attempt++) {
    const img = document.querySelector("img[src^='blob:']");
    if (!img) return null;
    try {
      const bytes = new Uint8Array(await (await fetch(img.src)).arrayBuffer());
      let h = 0;
      for (const x of bytes) h = (h * 31 + x) >>> 0;
      return [bytes.length, h];
    } catch (e) {
      await new Promise(resolve => setTimeout(resolve, 10));
    }
  }
  return null;
}"""

BLOB_IMAGES = "() => document.querySelectorAll(\"img[src^='blob:']\").length"


def camera_diagnosis(page, stack) -> str:
    """What the console sent and what the page shows, for a failure message."""
    try:
        shown = page.evaluate(BLOB_IMAGES)
    except Exception as exc:  # the page itself is stuck or gone
        shown = f"unknown ({type(exc).__name__})"
    latest = stack.service.latest
    return (f"the console published {dict(stack.console.published)} images, the station's newest frame is "
            f"{latest.seq} ({'with' if latest.observation is not None else 'without'} an observation), "
            f"the page shows {shown} camera images")


def shown_frames(page) -> int:
    """The frame count the status panel shows."""
    import re

    status = page.locator("#rac-status")
    status.wait_for(timeout=10_000)
    match = re.search(r"frames (\d+)", status.inner_text())
    assert match, status.inner_text()
    return int(match.group(1))


def overhead_digest(page, stack, timeout: float = 60.0):
    def digest():
        try:
            return page.evaluate(OVERHEAD_DIGEST)
        except Exception:  # the page navigated or re-rendered mid-read: read again
            return None

    return wait_for(digest, lambda d: d is not None, timeout,
                    lambda: f"no camera image arrived: {camera_diagnosis(page, stack)}", 0.1)


def test_operator_drives_the_station_from_the_console(stack, browser, artifacts):
    token = stack.world.operator_token
    page = browser.new_page(viewport={"width": 1200, "height": 800})
    errors: list[str] = []
    page.on("pageerror", lambda exc: errors.append(str(exc)))
    try:
        page.goto(stack.console_url)
        page.get_by_role("button", name="Sign in").wait_for(timeout=30_000)
        page.screenshot(path=str(artifacts / "console_login.png"))
        assert page.get_by_text("CLUTCH RELEASED").count() == 0  # nothing shown before sign-in

        sign_in(page, stack.console_url, token)
        page.get_by_text("CLUTCH RELEASED").wait_for(timeout=30_000)
        assert page.get_by_text("Signed in as op (operator)").count() == 1
        assert page.get_by_role("tab", name="Dashboard").count() == 0  # operators see no dashboard

        press(page, "Start episode")
        state = wait_for_phase(stack, token, "policy")
        assert state["snapshot"]["running"] and state["snapshot"]["mode"] == "rac"
        page.get_by_text("PHASE: POLICY").wait_for(timeout=10_000)

        first, frames_before = overhead_digest(page, stack), shown_frames(page)
        wait_for(lambda: overhead_digest(page, stack), lambda digest: digest != first, 30,
                 lambda: f"the overhead view did not change while the policy ran: {camera_diagnosis(page, stack)}",
                 0.2)
        wait_for(lambda: shown_frames(page), lambda frames: frames > frames_before, 20,
                 "the frame count stood still while the policy ran", 0.2)
        assert "▶ now 1. insert_block" in page.locator("#rac-status").inner_text()
        press(page, "Abort")
        state = wait_for_phase(stack, token, "ended")
        assert state["snapshot"]["last_outcome"] == "aborted"

        # a second episode: the operator takes over at once with the desktop gizmo
        press(page, "Start episode")
        wait_for_phase(stack, token, "policy")
        page.screenshot(path=str(artifacts / "console_policy.png"))
        press(page, "Engage gizmo clutch")
        state = wait_for_phase(stack, token, "recovery")
        assert state["snapshot"]["clutch"] is True
        page.get_by_text("CLUTCH ENGAGED: HUMAN DRIVES").wait_for(timeout=10_000)
        page.get_by_text("PHASE: RECOVERY").wait_for(timeout=10_000)
        page.screenshot(path=str(artifacts / "console_recovery.png"))

        press(page, "Recovered, now correcting")
        wait_for_phase(stack, token, "correction")
        page.get_by_text("PHASE: CORRECTION").wait_for(timeout=10_000)
        page.screenshot(path=str(artifacts / "console_correction.png"))

        press(page, "End intervention")
        state = wait_for_phase(stack, token, "ended")
        assert not state["snapshot"]["running"]
        page.get_by_text("PHASE: ENDED").first.wait_for(timeout=10_000)
        # the episode ended while the gizmo clutch was held: the console lets go of it by itself
        page.get_by_role("button", name="Engage gizmo clutch").wait_for(timeout=20_000)
        assert not stack.gizmo.engaged
        page.screenshot(path=str(artifacts / "console_ended.png"))
        assert errors == []
    finally:
        page.close()


LARGEST_CANVAS = """() => {
  // viser's 3D view is the page's largest canvas
  let best = null;
  for (const c of document.querySelectorAll("canvas")) {
    const r = c.getBoundingClientRect();
    if (!best || r.width * r.height > best.width * best.height) best = {x: r.x, width: r.width, height: r.height};
  }
  return best;
}"""


def test_the_3d_view_lies_uncovered_between_the_camera_and_control_panels(stack, browser, artifacts):
    page = browser.new_page(viewport={"width": 1200, "height": 800})
    try:
        sign_in(page, stack.console_url, stack.world.operator_token)
        page.get_by_text("CLUTCH RELEASED").wait_for(timeout=30_000)
        page.wait_for_selector("img[src^='blob:']", timeout=30_000)

        def layout() -> tuple[dict, dict, dict]:
            return (page.evaluate(LARGEST_CANVAS), page.locator("img[src^='blob:']").first.bounding_box(),
                    page.get_by_text("Signed in as").bounding_box())

        def uncovered(boxes: tuple[dict, dict, dict]) -> bool:
            canvas, cameras, controls = boxes
            # nothing of the 3D view (the gizmos the operator drags) hides under either panel
            return (canvas["x"] >= cameras["x"] + cameras["width"] - 1
                    and canvas["x"] + canvas["width"] <= controls["x"] + 1
                    and canvas["width"] >= 300 and canvas["height"] >= 600)

        wait_for(layout, uncovered, 10, "the 3D view (canvas, cameras, controls) lies under a panel", 0.1)  # docks settle
        page.screenshot(path=str(artifacts / "console_layout.png"))
    finally:
        page.close()


def test_a_wrong_token_is_refused_and_shows_nothing(stack, browser):
    page = browser.new_page()
    try:
        sign_in(page, stack.console_url, "rac_not-a-token", refused=True)
        page.get_by_text("Unknown or revoked token.").wait_for(timeout=15_000)
        assert page.get_by_text("CLUTCH RELEASED").count() == 0
        assert page.locator("img[src^='blob:']").count() == 0
    finally:
        page.close()


def test_an_operator_without_a_station_cannot_drive(stack, browser, artifacts):
    page = browser.new_page()
    try:
        sign_in(page, stack.console_url, stack.world.other_operator_token)
        page.get_by_text("No live station is assigned to you").wait_for(timeout=30_000)
        assert page.get_by_role("button", name="Start episode").count() == 0
        assert page.get_by_role("button", name="Engage gizmo clutch").count() == 0
        page.screenshot(path=str(artifacts / "console_unassigned_operator.png"))
    finally:
        page.close()


OVERHEAD_JPEG = """async () => {
  const img = document.querySelector("img[src^='blob:']");
  const bytes = new Uint8Array(await (await fetch(img.src)).arrayBuffer());
  let s = "";
  for (const b of bytes) s += String.fromCharCode(b);
  return btoa(s);
}"""


def overhead_image(page, timeout: float = 10.0):
    import base64

    import cv2
    import numpy as np

    def image():
        try:
            data = base64.b64decode(page.evaluate(OVERHEAD_JPEG))
            return cv2.cvtColor(cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
        except Exception:  # the blob was replaced while being read
            return None

    return wait_for(image, lambda im: im is not None, timeout, "could not read the overhead image", 0.1,
                    show=lambda _: "no image")


def test_the_heatmap_overlay_toggles_on_the_overhead_view(stack, browser, artifacts):
    import numpy as np

    from rac_core.heatmap import Heatmap
    from rac_core.vocabulary import EpisodeMode, HeatmapTracker
    from storage.repositories import budget, heatmaps

    size = stack.camera_size
    counts = np.zeros((3, 2, size, size), np.float32)
    counts[:, :, size // 4: 3 * size // 4, size // 4: 3 * size // 4] = 50.0  # demos went to the centre
    page = browser.new_page(viewport={"width": 1200, "height": 800})
    try:
        sign_in(page, stack.console_url, stack.world.supervisor_token)
        page.get_by_text("CLUTCH RELEASED").wait_for(timeout=30_000)
        # built while the console runs, stored as HeatmapService stores a build: the file, then its row
        path = "heatmaps/browser_centre.npz"
        Heatmap(grippers=("left", "right"), subtasks=(0, 1, 2), counts=counts,
                start_boxes=-np.ones((3, 2, 4), np.int32)).save(stack.settings.artifacts_dir / path)
        with stack.db.session() as s:
            round0 = budget.round_by_index(s, stack.world.experiment_id, 0)
            heatmap_id = heatmaps.create_heatmap(s, experiment_id=stack.world.experiment_id, round_id=round0.id,
                                                 tracker=HeatmapTracker.SIM, path=path, params={"episodes": 2}).id
        note = page.locator("#rac-heatmap[data-shown='true']")
        note.wait_for(timeout=60_000)  # picked up without a restart (the GUI itself may take 20 s to build here)
        assert f"Heatmap {heatmap_id}: experiment {stack.world.experiment_id}, round 0" in note.inner_text()
        stack.service.start_episode(stack.world.round_id, mode=EpisodeMode.INTERVENTION, operator_id=None)
        press(page, "Engage gizmo clutch")  # the arms hold: frames with and without the overlay compare
        wait_for_phase(stack, stack.world.supervisor_token, "recovery")
        plain = _steady_overhead_image(page)  # the episode's frames, not the idle ones before it
        checkbox = page.locator(
            "xpath=//label[normalize-space()='Heatmap overlay']/ancestor::*[.//input][1]//input").first
        # the overlay's controls sit under the overhead view, above the wrist cameras
        label = page.locator("xpath=//label[normalize-space()='Heatmap overlay']").first.bounding_box()
        overhead, wrist = (page.locator("img[src^='blob:']").nth(i).bounding_box() for i in (0, 1))
        assert overhead["y"] + overhead["height"] <= label["y"] < wrist["y"], (overhead, label, wrist)
        checkbox.click(force=True)
        c = slice(size // 3, 2 * size // 3)
        shown = wait_for(lambda: overhead_image(page).astype(int), lambda im: np.abs(im[c, c] - plain[c, c]).mean() > 25,
                         20, "the overlay did not show", 0.3,
                         show=lambda im: f"centre changed by {np.abs(im[c, c] - plain[c, c]).mean():.1f}")
        corner = np.abs(shown[:size // 8, :size // 8] - plain[:size // 8, :size // 8]).mean()
        assert corner < 10, "the overlay coloured places the demos never went"
        page.screenshot(path=str(artifacts / "console_heatmap_overlay.png"))
        press(page, "Abort")
    finally:
        page.close()


def _steady_overhead_image(page, timeout_s: float = 30.0):
    """The overhead view once it shows the scene and two frames 0.3 s apart agree (the held arms
    stand still in it)."""
    frames: list[np.ndarray] = []  # the last two read, 0.3 s apart

    def steady() -> bool:
        frames[:] = [*frames[-1:], overhead_image(page).astype(int)]
        if len(frames) < 2:
            return False
        previous, current = frames
        shows_scene = current.std() > 5.0  # not the blank image shown before the first frame
        return shows_scene and previous.shape == current.shape and np.abs(current - previous).mean() < 2.0

    wait_until(steady, timeout_s, "the overhead view never stood still", 0.3)
    return frames[-1]


def choose(page, label: str, option: str) -> None:
    """Pick ``option`` in the viser dropdown labelled ``label``."""
    gui_input(page, label).click(force=True)
    page.get_by_role("option", name=option, exact=True).click(force=True)


def page_view(stack, with_3d: bool = False):
    """The console's view of the page signed in last (the newest client): it is registered once
    its GUI is built, a moment after the page shows it."""
    def newest():
        clients = stack.console.server.get_clients()
        views = [v for v in stack.console.views() if v.client.client_id in clients]
        view = max(views, key=lambda v: v.client.client_id, default=None)
        if view is None or view.client.client_id != max(clients, default=None):
            return None
        return view if view.view_3d is not None or not with_3d else None

    return wait_for(newest, lambda view: view is not None, 20, "the signed-in page has no console view", 0.05)


def choose_3d_mode(page, view, mode: str) -> None:
    """Pick ``mode`` in the "3D view" dropdown and wait until the console has acted on it: the
    redraw the changed mode asks for is drawn, and later refreshes follow the mode."""
    changes = view.view_3d_changes
    choose(page, "3D view", mode)
    wait_until(lambda: view.view_3d_changes > changes and view.view_3d.value == mode, 20,
               f"the 3D view mode {mode!r} did not reach the console", 0.05)


def view_offset(stack, view) -> float:
    """How far (m) the left tool as the 3D view shows it is from where the sim has it now."""
    shown, real = tool_positions(stack, view, samples=1, every_s=0.0)
    return float(np.linalg.norm(shown[0] - real[0]))


def tool_positions(stack, view, samples: int = 8, every_s: float = 0.2):
    """The left tool body as the 3D view shows it and as the sim has it, sampled over time."""
    import numpy as np

    physics = stack.service.backend.physics
    body = int(physics.model.site_bodyid[physics.tcp_site["left"]])
    shown, real = [], []
    for _ in range(samples):
        shown.append(np.array(view.robot.bodies[body].position))
        real.append(physics.data.xpos[body].copy())
        time.sleep(every_s)
    return np.array(shown), np.array(real)


def test_a_paused_3d_view_stands_still_until_the_gizmo_clutch_is_held(stack, browser, artifacts):
    import numpy as np

    token = stack.world.operator_token
    page = browser.new_page(viewport={"width": 1200, "height": 800})
    try:
        sign_in(page, stack.console_url, token)
        page.get_by_text("CLUTCH RELEASED").wait_for(timeout=30_000)
        view = page_view(stack, with_3d=True)
        assert view.view_3d.value == "1 Hz"  # the default: the camera views come first
        press(page, "Start episode")
        wait_for_phase(stack, token, "policy")

        choose_3d_mode(page, view, "paused")
        shown, real = tool_positions(stack, view)
        assert np.ptp(real, axis=0).max() > 0.01, "the swaying policy did not move the tool"
        assert np.ptp(shown, axis=0).max() == 0.0, "a paused 3D view still followed the robot"

        choose_3d_mode(page, view, "live")
        shown, real = tool_positions(stack, view)
        assert np.ptp(shown, axis=0).max() > 0.01, "the live 3D view did not follow the robot"
        assert np.linalg.norm(shown[-1] - real[-1]) < 0.02

        choose_3d_mode(page, view, "paused")
        # the swaying robot leaves the paused view behind: what follows shows it catching up
        stale = wait_for(lambda: view_offset(stack, view), lambda off: off > 0.01, 20,
                         "the robot never moved away from the paused 3D view", 0.1)
        press(page, "Engage gizmo clutch")  # the operator takes over: the view shows the robot again, live
        wait_for_phase(stack, token, "recovery")
        wait_for(lambda: view_offset(stack, view), lambda off: off < 0.003, 10,
                 f"the held gizmo's 3D view lags (was {stale:.3f} m off)", 0.2)
        page.screenshot(path=str(artifacts / "console_3d_paused_gizmo_held.png"))
        press(page, "Abort")
    finally:
        page.close()


def test_a_revoked_token_signs_the_browser_out_and_frees_the_gizmo(stack, browser, artifacts):
    from rac_core.vocabulary import Role
    from server.api.auth import hash_token, new_token
    from storage.repositories import users

    token = new_token()
    with stack.db.session() as s:
        user = users.create_user(s, name="sup-revoked", role=Role.SUPERVISOR)  # supervisors drive every station
        token_id = users.create_token(s, user.id, token_hash=hash_token(token), name="browser").id
    page = browser.new_page(viewport={"width": 1200, "height": 800})
    try:
        sign_in(page, stack.console_url, token)
        page.get_by_text("CLUTCH RELEASED").wait_for(timeout=30_000)
        press(page, "Start episode")
        wait_for_phase(stack, stack.world.supervisor_token, "policy")
        press(page, "Engage gizmo clutch")
        wait_for_phase(stack, stack.world.supervisor_token, "recovery")  # the browser drives the arms

        with stack.db.session() as s:
            users.revoke_token(s, token_id)  # as DELETE /api/v1/users/{id}/tokens/{token_id} does
        page.get_by_text("your token was revoked").wait_for(timeout=20_000)
        page.get_by_role("button", name="Sign in").wait_for(timeout=10_000)  # back at the sign-in
        page.screenshot(path=str(artifacts / "console_signed_out.png"))
        assert page.locator("#rac-clutch:visible, #rac-status:visible").count() == 0
        assert not stack.gizmo.engaged and stack.gizmo.driver is None  # the arms are not left to a gone browser
        state = station_state(stack, stack.world.supervisor_token)
        assert not state["snapshot"]["clutch"], state  # and the station no longer follows its gizmo
    finally:
        page.close()


def test_a_round_opened_after_sign_in_can_be_picked_without_a_reload(stack, browser):
    from rac_core.vocabulary import Protocol
    from storage.repositories import budget, experiments

    page = browser.new_page(viewport={"width": 1200, "height": 800})
    try:
        sign_in(page, stack.console_url, stack.world.operator_token)
        page.get_by_text("CLUTCH RELEASED").wait_for(timeout=30_000)
        with stack.db.session() as s:
            task_id = experiments.get_experiment(s, stack.world.experiment_id).task_id
            exp = experiments.create_experiment(s, name="late-exp", task_id=task_id, protocol=Protocol.RAC,
                                                round_budget=1000, num_rounds=2)
            round_id = budget.open_round(s, exp.id).id  # round 0: demonstrations
        try:
            label = "late-exp · round 0 · demo"

            def picked() -> bool:
                gui_input(page, "Round").click(force=True)
                option = page.get_by_role("option", name=label, exact=True)
                if option.count():
                    option.click(force=True)
                    return True
                page.keyboard.press("Escape")
                return False

            # the console re-reads the rounds every few seconds
            wait_until(picked, 20, "the new round never appeared in the Round dropdown", 1.0)
            view = page_view(stack)
            wait_for(lambda: view.round_choice.value, lambda value: value == label, 10,
                     "the pick never reached the console (Start uses it)", 0.1)
        finally:
            with stack.db.session() as s:
                budget.close_round(s, round_id)
    finally:
        page.close()
