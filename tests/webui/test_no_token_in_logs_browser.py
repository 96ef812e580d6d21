"""No bearer token in the server's log after a whole session, browsers included.

``tests/server/api/test_no_token_in_logs.py``'s REST and socket session against `rac serve`, and then
what people do in a browser: ana signs in to the console (and someone with an unknown token is
refused), a supervisor opens the supervisor page through the console's link (the token rides in
the URL's fragment, which no server sees), and ana's /vr page streams her controllers to
``/ws/teleop`` (Chromium has no headset: a stand-in WebXR runtime, the page's own code). The
log of that one server must hold none of the tokens.
"""

from __future__ import annotations

import httpx
import pytest

from tests.server.api.test_no_token_in_logs import Serve, api_and_socket_session, assert_no_token_in
from tests.webui.conftest import REFUSED, sign_in
from tests.webui.test_vr import FAKE_WEBXR

pytestmark = [pytest.mark.slow, pytest.mark.browser]


def test_a_session_with_the_console_supervisor_and_vr_pages_leaves_no_token_in_the_log(tmp_path, browser):
    serve = Serve(tmp_path)
    try:
        session = api_and_socket_session(serve)
        api = httpx.Client(base_url=f"{serve.base}/api/v1", headers={"Authorization": f"Bearer {serve.admin}"},
                           timeout=10)
        sue = api.post("/users", json={"name": "sue", "role": "supervisor"}).json()["id"]
        session.tokens["sue's"] = api.post(f"/users/{sue}/tokens", json={"name": "browser"}).json()["token"]
        errors: list[str] = []

        page = browser.new_page(viewport={"width": 1200, "height": 800})
        page.on("pageerror", lambda exc: errors.append(str(exc)))
        sign_in(page, serve.console_url, session.tokens["the unknown"], refused=True)
        page.get_by_text(REFUSED).wait_for(timeout=15_000)
        sign_in(page, serve.console_url, session.tokens["ana's"])
        page.get_by_text("Signed in as ana (operator)").wait_for(timeout=30_000)
        page.get_by_text("CLUTCH RELEASED").wait_for(timeout=30_000)  # her station's controls
        page.close()

        page = browser.new_page(viewport={"width": 1200, "height": 800})
        page.on("pageerror", lambda exc: errors.append(str(exc)))
        sign_in(page, serve.console_url, session.tokens["sue's"])
        tab = page.get_by_role("tab", name="Dashboard")
        tab.wait_for(timeout=60_000)
        tab.click(force=True)
        link = page.locator("#rac-supervisor-link")
        link.wait_for(timeout=30_000)
        assert "#token=" in link.get_attribute("href") and "?token=" not in link.get_attribute("href")
        with page.context.expect_page() as opened:
            link.click(force=True)
        supervisor = opened.value
        supervisor.on("pageerror", lambda exc: errors.append(str(exc)))
        # signed in by the link's fragment
        supervisor.wait_for_function("document.getElementById('who').textContent === 'sue (supervisor)'",
                                     timeout=30_000)
        supervisor.close()
        page.close()

        page = browser.new_page()
        page.on("pageerror", lambda exc: errors.append(str(exc)))
        page.add_init_script(FAKE_WEBXR)
        page.goto(f"{serve.base}/vr?station={session.station}")
        page.evaluate("() => { fakeXR.set('left', [0.2, 1.0, -0.3], false); fakeXR.set('right', [-0.2, 1.0, -0.3], false); }")
        page.locator("#token").fill(session.tokens["ana's"])
        page.wait_for_function("!document.getElementById('enter').disabled", timeout=30_000)
        page.locator("#enter").click()
        page.get_by_text(f"Streaming controllers to station {session.station}").wait_for(timeout=30_000)
        page.wait_for_function("Number(document.getElementById('sent').textContent) > 10", timeout=30_000)
        page.close()
        assert errors == []
    finally:
        log = serve.stop()
    assert_no_token_in(log, session)
    assert "GET /supervisor" in log and "GET /vr?station=" in log, log[-3000:]  # the pages were logged
