"""The WebXR page is served by the API app itself (``server.api.routes.vr``), no UI package needed."""

from __future__ import annotations

from fastapi.testclient import TestClient


def test_vr_page_and_script_are_served(app):
    with TestClient(app) as client:
        page = client.get("/vr?station=1")
        script = client.get("/vr/vr.js")
    assert page.status_code == 200 and page.headers["content-type"].startswith("text/html")
    assert "vr.js" in page.text
    assert script.status_code == 200 and "javascript" in script.headers["content-type"]
    assert "/ws/teleop/" in script.text
