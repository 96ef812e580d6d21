"""The console's settings (``ConsoleConfig``) and the constants its parts share."""

from __future__ import annotations

from dataclasses import dataclass

from rac_core.backend import CAMERA_NAMES
from rac_core.errors import InvalidInput

CAMERAS = CAMERA_NAMES  # the views, in display order
ACK_KEY = "rac-console-frame-ack"  # localStorage key the delivery round trip reads (its value is unused)
BUDGET_REFRESH_S = 1.0  # how often the console re-reads a round's budget (s)
SESSION_CHECK_S = 3.0  # how often signed-in tokens, station assignments and the collecting rounds are re-read (s)
NO_ROUND = "(no collecting round)"
GIZMO_GRACE_S = 1.0  # an engaged gizmo the station does not report as engaged after this long is released (s)
VIEW_3D_MODES = {"live": None, "1 Hz": 1.0, "paused": 0.0}  # 3D view refresh: status rate, 1 Hz, never


@dataclass(frozen=True)
class ConsoleConfig:
    """Rates and quality of the console.

    ``camera_view_hz`` is how often the browser's camera views are refreshed; the rate at which
    the station records and publishes camera frames is ``StationConfig.camera_hz``.
    """

    camera_view_hz: float = 20.0  # camera views refreshed per second in the browser (Hz); frames in between are dropped
    status_hz: float = 10.0  # status panel and 3D view refresh rate (Hz)
    view_3d: str = "1 Hz"  # the 3D view's initial mode (VIEW_3D_MODES; each browser can change its own)
    viser_lighting: bool = False  # True: viser's own lighting (shadow cascades, image-based light); costly without a GPU

    def __post_init__(self) -> None:
        if self.view_3d not in VIEW_3D_MODES:
            raise InvalidInput(f"view_3d must be one of {tuple(VIEW_3D_MODES)}, not {self.view_3d!r}")
    heartbeat_hz: float = 50.0  # gizmo heartbeats while its clutch is engaged (Hz); stale after 100 ms
    heartbeat_nice: int | None = -5  # nice level the heartbeat thread asks for (None: the process's)
    jpeg_quality: int = 80  # JPEG quality of the camera views (0-100)
    frames_in_flight: int = 0  # > 0: frame sets a page may not have taken in yet (round trips); 0: off (see webui.console)
    ack_timeout_s: float = 2.0  # a frame set whose round trip has not come back after this is written off (s)
    dashboard_refresh_s: float = 3.0  # how often the dashboard re-reads the database (s)
