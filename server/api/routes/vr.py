"""The WebXR teleoperation page, ``GET /vr``, served by the FastAPI app.

A VR headset's browser opens ``/vr?station=<id>``, the operator pastes a token and presses
"Enter VR"; the page then streams both controllers' poses and buttons over
``/ws/teleop/{station}`` (the token in the handshake's subprotocol offer
``["rac.v1", "rac.token.<T>"]``, never in the URL) once per XR animation frame (the headset's frame rate), in
the ``rac_core.teleop.TeleopMessage`` schema, and shows the clutch state the station reports
back in every ``ack`` (the whole view turns green while engaged).

Button mapping (WebXR ``xr-standard`` gamepad):

| button | index | meaning |
|---|---|---|
| grip (squeeze) | 1 | clutch: held = the human drives that arm |
| trigger | 0 | gripper command, 0 open .. 1 closed |
| A (right) / X (left) | 4 | "recovered, now correcting" |
| B (right) / Y (left) | 5 | end intervention |

Poses are sent in the XR ``local-floor`` reference space (y up, -z forward, metres); the
station's ``ClutchConfig.headset_to_base`` maps those axes to the robot base. Without WebXR (a
desktop browser) the page says so and offers nothing to enter; it never throws.
"""

from __future__ import annotations

from pathlib import Path

from fastapi import APIRouter
from fastapi.responses import FileResponse

STATIC_DIR = Path(__file__).resolve().parents[1] / "static"  # server/api/static: vr.html and vr.js

router = APIRouter(tags=["webxr"])


@router.get("/vr", include_in_schema=False)
def vr_page() -> FileResponse:
    """The WebXR teleoperation page."""
    return FileResponse(STATIC_DIR / "vr.html", media_type="text/html")


@router.get("/vr/vr.js", include_in_schema=False)
def vr_script() -> FileResponse:
    """The page's script."""
    return FileResponse(STATIC_DIR / "vr.js", media_type="text/javascript")
