"""Fixtures of the browser tests: Debian Chromium through Playwright, and a live stack to drive.

Chromium comes from the system package (``apt-get install chromium``); Playwright's own browser
download is never used. Without it the browser tests skip, saying so, unless ``RAC_REQUIRE_BROWSER``
is set (``.ci/run`` sets it): then they fail, so CI cannot go green with them skipped.
"""

from __future__ import annotations

import os
import shutil
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from rac_core.runtime import Policy, PolicyMetadata
from tests.waiting import wait_for

CHROMIUM = os.environ.get("RAC_CHROMIUM", "/usr/bin/chromium")
REQUIRE_BROWSER_ENV = "RAC_REQUIRE_BROWSER"  # set (to anything but "" or "0"): a missing Chromium fails
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking"]
ARTIFACTS = Path(__file__).resolve().parents[2] / "test-artifacts"  # screenshots (gitignored)


def chromium_available() -> bool:
    return Path(CHROMIUM).exists() or shutil.which("chromium") is not None


def without_chromium() -> None:
    """Skip the calling test for want of Chromium, or fail it where ``RAC_REQUIRE_BROWSER`` is set."""
    missing = f"Chromium is not installed at {CHROMIUM} (apt-get install chromium)"
    if os.environ.get(REQUIRE_BROWSER_ENV, "") not in ("", "0"):
        pytest.fail(f"{missing}, and {REQUIRE_BROWSER_ENV} says the browser tests must run")
    pytest.skip(missing)


@pytest.fixture(scope="module")
def browser() -> Iterator[object]:
    """A headless Debian Chromium (skips when it is not installed; fails then under RAC_REQUIRE_BROWSER)."""
    if not chromium_available():
        without_chromium()
    from playwright.sync_api import sync_playwright

    path = CHROMIUM if Path(CHROMIUM).exists() else shutil.which("chromium")
    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=path, args=CHROMIUM_ARGS)
        try:
            yield b
        finally:
            b.close()


@pytest.fixture(scope="module")
def stack_policy():
    """backend -> the policy of the live station (None: the stack's scripted weak expert)."""
    return None


# How long the live stack's station waits for teleop input before it holds the arms and releases
# the clutch (the product's are 100 ms for a stream and 0.5 s for the gizmo's heartbeat). Here the
# senders are threads of the test process itself (the console's heartbeat, a test's replayed
# trace), which a loaded machine can starve for longer than that; a trip then hands the arms back
# to the swaying policy, and a test about something else fails. The guard's own tests are in
# tests/rac_core/test_teleop.py and tests/server/station/test_station_live.py.
LOADED_MACHINE_STALE_S = 5.0


@pytest.fixture(scope="module")
def stack(tmp_path_factory, stack_policy) -> Iterator[object]:
    """API + sim station (three cameras) + console on free loopback ports, data in a tmp dir."""
    import rac_core.gizmo
    from webui.live import LiveStack

    data = tmp_path_factory.mktemp("live") / "data"
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(rac_core.gizmo, "HEARTBEAT_TIMEOUT_S", LOADED_MACHINE_STALE_S)
        live = LiveStack(data, policy_factory=stack_policy)
        live.start()
        live.service.human.guard.timeout_s = LOADED_MACHINE_STALE_S
        try:
            yield live
        finally:
            live.stop()


class SwayPolicy(Policy):
    """A policy that sways both tools sideways around where they started, forever.

    It keeps the cameras' view changing and never finishes (or fails) the task, so a test can take
    its time before the operator takes over.
    """

    def __init__(self, amplitude: float = 0.04, period_s: float = 3.0, chunk: int = 8) -> None:
        self.amplitude = amplitude  # sideways sway (m)
        self.period_s = period_s  # one sway (s)
        self.chunk = chunk
        self._meta = PolicyMetadata(name="sway", chunk_size=chunk)
        self._origin = None

    @property
    def metadata(self) -> PolicyMetadata:
        return self._meta

    def reset(self) -> None:
        self._origin = None

    def infer(self, observation) -> np.ndarray:
        state = np.asarray(observation["state"], dtype=float)
        if self._origin is None:
            # per arm 16 state entries: ee_pos 3, ee_rotvec 3, velocities 6, gripper 4 (command last)
            self._origin = np.concatenate([np.r_[state[16 * a: 16 * a + 6], state[16 * a + 15]] for a in (0, 1)])
        t = time.monotonic() + np.arange(self.chunk) / 60.0  # the live station runs in real time
        out = np.tile(self._origin, (self.chunk, 1))
        sway = self.amplitude * np.sin(2 * np.pi * t / self.period_s)
        out[:, 1] += sway
        out[:, 8] += sway
        return out


@pytest.fixture
def artifacts() -> Path:
    ARTIFACTS.mkdir(exist_ok=True)
    return ARTIFACTS


def gui_input(page, label: str):
    """The input of the viser GUI control labelled ``label``."""
    return page.locator(f"xpath=//label[normalize-space()='{label}']/ancestor::*[.//input][1]//input").first


def press(page, name: str) -> None:
    """Click a console button; force: the panel re-renders at 10 Hz, so it is never "stable".

    A pointer click waits for the page to take the input in, which needs a rendered frame; a
    loaded CI machine once kept headless Chromium from taking a click in for 30 s. The button's
    click event is then dispatched to it directly: the same handler, and what the button does is
    asserted by the caller either way.
    """
    from playwright.sync_api import TimeoutError as PlaywrightTimeout

    button = page.get_by_role("button", name=name)
    button.wait_for(timeout=30_000)
    try:
        button.click(force=True, timeout=20_000)
    except PlaywrightTimeout:
        button.dispatch_event("click", timeout=30_000)


REFUSED = "Unknown or revoked token."  # the console's answer to a token it does not know (or an empty one)

# Resolves once the page has run every timer it had set before: the one of the viser client's
# message throttle (50 ms, latest message wins) included, so a value it held back is on its way to
# the server before anything sent later can take its place.
PAGE_TIMERS_RUN = "() => new Promise(resolve => setTimeout(resolve, 100))"


def sign_in(page, url: str, token: str, *, refused: bool = False, timeout_s: float = 60.0) -> None:
    """Open the console and sign in with ``token``; return once signed in (``refused``: once refused).

    The page gives no sign that the token reached the server before the click: the value and the
    click share the client's message throttle, so the click can overtake the value on a slow
    machine and the console then sees an empty token. A refused sign-in that was not expected is
    therefore typed and clicked again, until ``timeout_s``.
    """
    page.goto(url)
    field = gui_input(page, "Token")
    field.wait_for(timeout=30_000)
    button = page.get_by_role("button", name="Sign in", exact=True)
    deadline = time.monotonic() + timeout_s
    while True:
        field.fill("")
        field.fill(token)
        field.blur()
        page.evaluate(PAGE_TIMERS_RUN)  # the value has left the throttle
        button.click(force=True)
        outcome = wait_for(lambda: "signed in" if button.count() == 0 else
                           "refused" if page.get_by_text(REFUSED).count() else None,
                           lambda seen: seen is not None, max(1.0, deadline - time.monotonic()),
                           "the console neither signed in nor refused the token", 0.1)
        if outcome == "signed in" or refused:
            return
        if time.monotonic() >= deadline:
            raise AssertionError(f"the console refused a token it should know ({timeout_s:g} s of tries)")
        page.get_by_text(REFUSED).first.wait_for(state="detached", timeout=15_000)  # (it closes after 5 s)
