"""The viser operator console: live station view, controls, desktop teleop, and the dashboard tab.

``OperatorConsole(manager, db, store, settings).start()`` runs a ``viser.ViserServer`` on
``settings.viser_port`` in the same process as the API and the stations. Every browser tab is a
viser client with its own GUI: it first asks for a token (checked like the API's bearer tokens),
then shows what the role allows: operators the station they are assigned to, supervisors and
admins any live station plus the supervisor dashboard (``webui.dashboard``).

Threading: nothing here runs on the control thread or makes it wait.
A camera publisher thread reads the station's newest frame (``StationService.latest``) at camera
rate, JPEG-encodes it and replaces the image of each signed-in client in place. Stale frames are
dropped, never queued: viser coalesces a client's image updates that are not yet on the wire (its
per-client buffer keeps the newest update per image while the socket is busy) and the page shows
only the newest image it has handled.

Backpressure (``ConsoleConfig.frames_in_flight`` > 0): the console also keeps at most that many
frame sets per client that its page has not yet taken in. It learns what the page took in from a
round trip through the page's message queue (``page_round_trip``), one at a time per client, sent
after a frame set and answered once the page has handled everything before it. A busy page or a
slow network thus gets fewer frames, each of them the newest, instead of a longer queue (in the
socket buffers as much as in the browser); the frames left out are counted per client
(``_ClientView.frames_dropped``), and the status panel and 3D view ride on the same round trip.
It is off by default: in viser 1.1.1 the only public round trip (a localStorage read) is not a
GUI-only message, so the page renders its 3D canvas for each one (a 250 ms settle window), and on
a software-WebGL browser that costs more than the queue it saves (``bench/bench_console.py
--compare``).

A status thread reads ``StationLoop.snapshot()`` at a modest rate: the status, and the robot's joint
positions and tool poses for the 3D view (the console never touches the backend itself).
Button callbacks only post commands (``StationService.request`` / ``start_episode``), on viser's
callback threads.

The 3D view and the camera views: viser's page applies a batch of messages that touches its 3D
scene inside its render loop, and renders on for 250 ms after it; a batch of GUI-only messages
(camera images, status, banners) it applies at once. A 3D view that follows the robot thus keeps
the canvas rendering and makes camera images wait for rendered frames, which a browser without
a GPU (software WebGL, each frame read back for software compositing) cannot afford. Each browser
picks how often its 3D view follows the robot (``VIEW_3D_MODES``: live, 1 Hz, paused; the initial
mode is ``ConsoleConfig.view_3d``); the view follows live whenever that browser holds the gizmo
clutch. The console also turns off viser's default shadow cascades (nothing in the view casts a
shadow) and its image-based light, in favour of a hemisphere light (``ConsoleConfig.viser_lighting``
keeps viser's own).
"""

from __future__ import annotations

import html
import logging
import threading
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from rac_core.arbitration import Event
from rac_core.backend import CAMERA_NAMES, ToolPose
from rac_core.errors import InvalidInput, RacError
from rac_core.gizmo import GizmoTeleopDevice
from rac_core.realtime import raise_thread_priority
from rac_core.teleop import Hand
from rac_core.vocabulary import EpisodeMode, Protocol, RoundStatus, Role
from server.auth import Principal, hash_token, is_bootstrap_token, principal_for_token
from server.station.service import StationManager, StationService
from storage.db import Database
from storage.framestore import FrameStore
from storage.repositories import budget as budget_repo
from storage.repositories import experiments as experiments_repo
from storage.repositories import stations as stations_repo
from storage.repositories import users as users_repo
from webui.scene3d import RobotScene

log = logging.getLogger(__name__)

CAMERAS = CAMERA_NAMES  # the views, in display order
ACK_KEY = "rac-console-frame-ack"  # localStorage key the delivery round trip reads (its value is unused)
BUDGET_REFRESH_S = 1.0  # how often the console re-reads a round's budget (s)
SESSION_CHECK_S = 3.0  # how often signed-in tokens, station assignments and the collecting rounds are re-read (s)
NO_ROUND = "(no collecting round)"
GIZMO_GRACE_S = 1.0  # an engaged gizmo the station does not report as engaged after this long is released (s)
VIEW_3D_MODES = {"live": None, "1 Hz": 1.0, "paused": 0.0}  # 3D view refresh: status rate, 1 Hz, never
PHASE_COLOURS = {  # banner background per arbitration phase
    "policy": "#1f6feb",
    "recovery": "#d29922",
    "correction": "#a371f7",
    "ended": "#57606a",
    None: "#57606a",
}


# The camera panel's page style: the views fill the panel's width, the panel scrolls (never cuts
# one off), and viser's "Software WebGL rendering detected" notice, which would sit over the 3D
# view for good, is not shown (the "3D view" dropdown's hint says what software rendering costs).
CAMERA_LAYOUT_HTML = """<style>
.mantine-ScrollArea-content:has(#rac-camera-layout) img[src^="blob:"] {
  width: 100% !important; height: auto !important;
}
#webgl-software-rendering { display: none !important; }
</style><span id="rac-camera-layout"></span>"""


@dataclass(frozen=True)
class ConsoleConfig:
    """Rates and quality of the console."""

    camera_hz: float = 20.0  # camera views refreshed per second (Hz); frames in between are dropped
    status_hz: float = 10.0  # status panel and 3D view refresh rate (Hz)
    view_3d: str = "1 Hz"  # the 3D view's initial mode (VIEW_3D_MODES; each browser can change its own)
    viser_lighting: bool = False  # True: viser's own lighting (shadow cascades, image-based light); costly without a GPU

    def __post_init__(self) -> None:
        if self.view_3d not in VIEW_3D_MODES:
            raise InvalidInput(f"view_3d must be one of {tuple(VIEW_3D_MODES)}, not {self.view_3d!r}")
    heartbeat_hz: float = 50.0  # gizmo heartbeats while its clutch is engaged (Hz); stale after 100 ms
    heartbeat_nice: int | None = -5  # nice level the heartbeat thread asks for (None: the process's)
    jpeg_quality: int = 80  # JPEG quality of the camera views (0-100)
    frames_in_flight: int = 0  # > 0: frame sets a page may not have taken in yet (round trips); 0: off, see above
    ack_timeout_s: float = 2.0  # a frame set whose round trip has not come back after this is written off (s)
    dashboard_refresh_s: float = 3.0  # how often the dashboard re-reads the database (s)


def drivable_stations(db: Database, principal: Principal, live: list[int]) -> list[int]:
    """The live stations ``principal`` may drive: supervisors all, operators their own."""
    if principal.has_role(Role.SUPERVISOR):
        return list(live)
    with db.session() as session:
        return [sid for sid in live if stations_repo.is_station_operator(session, sid, principal.user_id)]


def episode_mode_for(protocol: Protocol, round_index: int) -> EpisodeMode:
    """The episode mode a round of an experiment collects (round 0 and batched demos: demos)."""
    if round_index == 0 or protocol == Protocol.BATCHED_DEMOS:
        return EpisodeMode.DEMO
    return EpisodeMode.INTERVENTION


def clutch_html(engaged: bool) -> str:
    """The large clutch indicator."""
    colour, text = ("#2da44e", "CLUTCH ENGAGED: HUMAN DRIVES") if engaged else ("#6e7781", "CLUTCH RELEASED")
    return (
        f'<div id="rac-clutch" data-engaged="{str(engaged).lower()}" style="background:{colour};color:#fff;'
        f'font-size:1.5em;font-weight:700;text-align:center;padding:14px;border-radius:8px">{text}</div>'
    )


def phase_html(phase: str | None, running: bool, last_outcome: str | None) -> str:
    """The phase banner (policy / recovery / correction / ended, or idle with the last outcome)."""
    label = (phase or "idle").upper() if running else (f"ENDED ({last_outcome})" if last_outcome else "IDLE")
    colour = PHASE_COLOURS.get(phase if running else "ended", "#57606a")
    return (
        f'<div id="rac-phase" data-phase="{html.escape(str(phase if running else "ended"))}" style="background:{colour};'
        f'color:#fff;font-size:1.3em;font-weight:700;text-align:center;padding:10px;border-radius:8px">'
        f"PHASE: {html.escape(label)}</div>"
    )


def status_html(snap: Any, budget: dict | None) -> str:
    """Sub-task list, timer and counters of a snapshot (HTML: ``#rac-status``, one
    ``data-subtask`` row per sub-task, ``done`` / ``now`` / ``todo``)."""
    rows = []
    names = snap.subtask_names or tuple(f"sub-task {i + 1}" for i in range(snap.n_subtasks))
    for i, name in enumerate(names):
        done, now = i < snap.progress, i == snap.subtask and snap.running
        mark = "✓ done" if done else ("▶ now" if now else "○")
        state = "done" if done else ("now" if now else "todo")
        weight = "600" if now else "400"
        rows.append(f'<div data-subtask="{state}" style="font-weight:{weight}">'
                    f"{mark} {i + 1}. {html.escape(str(name))}</div>")
    minutes, seconds = divmod(int(snap.elapsed_s), 60)
    episode = html.escape(str(snap.episode_id or "-"))
    mode = html.escape(str(snap.mode or "-"))
    rows.append(f'<div style="margin-top:6px"><b>Episode</b> {episode} ({mode}) · '
                f"<b>time</b> {minutes:02d}:{seconds:02d} · <b>frames</b> {snap.frame}</div>")
    rows.append(f"<div><b>late ticks</b> {snap.late_ticks} · <b>dropped</b> {snap.dropped_ticks} · "
                f"<b>stalls</b> {snap.stall_ticks} · <b>interventions</b> {snap.interventions}</div>")
    if budget:
        rows.append(f"<div><b>Budget</b> {int(budget.get('charged', 0))} / {int(budget.get('budget', 0))} frames</div>")
    if snap.last_error:
        rows.append(f'<div style="color:#cf222e"><b>Error:</b> {html.escape(str(snap.last_error))}</div>')
    if snap.held:
        rows.append(f'<div id="rac-held" style="color:#cf222e;font-weight:600">Robot held: {html.escape(snap.held)}. '
                    "Fix the cause, then press Resume robot.</div>")
    return f'<div id="rac-status" style="font-size:0.875em;line-height:1.55;padding:0 2px">{"".join(rows)}</div>'


@dataclass
class _ClientView:
    """What one signed-in browser shows of one station."""

    client: Any
    principal: Principal
    station_id: int | None = None
    images: dict[str, Any] = field(default_factory=dict)
    overlay_on: Any = None
    overlay_opacity: Any = None
    clutch: Any = None
    phase: Any = None
    status: Any = None
    budget_bar: Any = None
    gizmo_button: Any = None
    grippers: dict[Hand, Any] = field(default_factory=dict)
    gizmos: dict[Hand, Any] = field(default_factory=dict)
    targets: dict[Hand, Any] = field(default_factory=dict)
    robot: RobotScene | None = None
    view_3d: Any = None  # the "3D view" mode dropdown (None: no 3D view)
    scene_at: float = -1e9  # when the 3D view was last refreshed (monotonic s)
    scene_pending: bool = True  # the next status refresh redraws the 3D view whatever its mode
    dashboard: Any = None
    last_html: dict[str, str] = field(default_factory=dict)
    overlays: dict[float, Any] = field(default_factory=dict)
    images_sent: int = 0  # camera frame sets sent to this client
    frames_dropped: int = 0  # newer frames left out because the page had not taken in the ones in flight
    confirmed: int = 0  # frame sets the page has taken in (answered round trips; written-off ones count)
    trip_pending: bool = False  # a delivery round trip is on its way (at most one at a time)
    acks_lost: int = 0  # round trips written off after ConsoleConfig.ack_timeout_s
    sent_at: float = -1e9  # when the last frame set went out (monotonic s)
    dropped_seq: int = -1  # the newest frame counted in frames_dropped
    status_at: float = -1e9  # when the status panel and 3D view were last refreshed (monotonic s)
    refresh_lock: threading.Lock = field(default_factory=threading.Lock)
    engaged_at: float | None = None  # when this client's gizmo clutch was engaged (monotonic s)
    token_hash: str | None = None  # of the token it signed in with (None: the bootstrap admin)
    round_choice: Any = None  # the "Round" dropdown (None: no station tab)

    @property
    def in_flight(self) -> int:
        """Frame sets sent that the page has not taken in yet (as far as the console knows)."""
        return self.images_sent - self.confirmed


class OperatorConsole:
    """The viser console of the stations in this process (see the module docstring)."""

    def __init__(
        self,
        manager: StationManager,
        db: Database,
        store: FrameStore,
        settings: Any,
        *,
        config: ConsoleConfig | None = None,
        host: str | None = None,
        port: int | None = None,
        heatmap: Any = None,
        frame_hook: Callable[[str, np.ndarray, Any], np.ndarray] | None = None,
    ) -> None:
        self.manager = manager
        self.db = db
        self.store = store
        self.settings = settings
        self.config = config or ConsoleConfig()
        self.host = host or settings.host
        self.port = port or settings.viser_port
        self.heatmap = heatmap  # rac_core.heatmap.Heatmap shown on the overhead view, or None
        self.frame_hook = frame_hook  # (camera, image, tick record) -> image shown; for the bench's stamps
        self.server: Any = None
        self._views: dict[int, _ClientView] = {}
        self._budgets: dict[int, tuple[float, dict | None]] = {}  # round id -> (read at, summary)
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._wake = threading.Event()  # a page took its frames in: the camera publisher may send again
        self._threads: list[threading.Thread] = []
        self._acks: ThreadPoolExecutor | None = None  # waits for the pages' round trips
        self._flight_lock = threading.Lock()  # guards _ClientView.confirmed and trip_pending
        self.published = {cam: 0 for cam in CAMERAS}  # camera frames sent (all clients), per camera
        self.busy_s = {"cameras": 0.0, "status": 0.0, "dashboard": 0.0}  # time spent per publisher thread (s)

    # -- lifecycle -------------------------------------------------------------------------------
    def start(self) -> None:
        """Start the viser server and the publisher threads."""
        import viser

        self.server = viser.ViserServer(host=self.host, port=self.port, label="RaC console", verbose=False)
        self.server.scene.set_up_direction("+z")
        # nothing in the 3D view casts a shadow, but viser's default light renders three shadow
        # cascades a frame anyway; its image-based lighting costs as much again in a browser that
        # renders WebGL in software (see bench/bench_console.py)
        if not self.config.viser_lighting:
            self.server.scene.configure_default_lights(enabled=True, cast_shadow=False)
            self.server.scene.configure_environment_map(None)
            self.server.scene.add_light_hemisphere("/lights/sky", sky_color=(255, 255, 255),
                                                   ground_color=(120, 120, 130), intensity=1.2)
        self.server.on_client_connect(self._on_connect)
        self.server.on_client_disconnect(self._on_disconnect)
        self._stop.clear()
        for name, target in (("console-cameras", self._camera_loop), ("console-status", self._status_loop),
                             ("console-dashboard", self._dashboard_loop), ("console-gizmo", self._heartbeat_loop)):
            thread = threading.Thread(target=target, name=name, daemon=True)
            thread.start()
            self._threads.append(thread)

    def stop(self) -> None:
        """Stop the threads and the viser server."""
        self._stop.set()
        self._wake.set()
        for thread in self._threads:
            thread.join(5)
        self._threads.clear()
        if self.server is not None:
            self.server.stop()  # pending round trips fail at once: their clients are gone
            self.server = None
        if self._acks is not None:
            self._acks.shutdown(wait=True, cancel_futures=True)
            self._acks = None

    @property
    def url(self) -> str:
        """Where browsers open the console."""
        return f"http://{self.host}:{self.port}"

    def views(self) -> list[_ClientView]:
        """The signed-in clients (a copy)."""
        with self._lock:
            return list(self._views.values())

    def _service(self, station_id: int | None) -> StationService | None:
        if station_id is None:
            return None
        try:
            return self.manager.get(station_id)
        except RacError:
            return None

    @staticmethod
    def _gizmo_of(service: StationService | None) -> GizmoTeleopDevice | None:
        if service is None:
            return None
        for device in service.devices.values():
            if isinstance(device, GizmoTeleopDevice):
                return device
        return None

    # -- sign in ---------------------------------------------------------------------------------
    def _on_connect(self, client: Any) -> None:
        client.gui.configure_theme(control_width="large", show_share_button=False, dark_mode=False)
        folder = client.gui.add_folder("Sign in")
        with folder:
            client.gui.add_markdown("**RaC operator console.** Paste your API token to sign in.")
            token = client.gui.add_text("Token", initial_value="", hint="rac_... (from `rac users token`)")
            button = client.gui.add_button("Sign in", color="green")

        signing_in = threading.Lock()  # a double click must not build the console twice

        @button.on_click
        def _(_event: Any) -> None:
            if not signing_in.acquire(blocking=False):
                return
            # the API's own check (server.auth): the same tokens, roles and deactivations
            principal = principal_for_token(token.value.strip(), self.settings.admin_token, self.db.session)
            if principal is None:
                signing_in.release()
                client.add_notification("Sign-in failed", "Unknown or revoked token.", color="red",
                                        auto_close_seconds=5.0)
                return
            folder.remove()
            bootstrap = is_bootstrap_token(token.value.strip(), self.settings.admin_token)
            self._build(client, principal, None if bootstrap else hash_token(token.value.strip()),
                        token=token.value.strip())

    def _on_disconnect(self, client: Any) -> None:
        with self._lock:
            view = self._views.pop(client.client_id, None)
        if view is None:
            return
        gizmo = self._gizmo_of(self._service(view.station_id))
        if gizmo is not None and gizmo.driver == client.client_id:
            gizmo.set_clutch(False)  # the browser that drove the arms left: hand back at once
            gizmo.driver = None

    def _build(self, client: Any, principal: Principal, token_hash: str | None = None, *,
               token: str | None = None) -> None:
        view = _ClientView(client=client, principal=principal, token_hash=token_hash)
        # the control panel docked right, as the camera panel is docked left: the 3D view gets the
        # space between them, uncovered (both arms in sight), and a browser that draws it in
        # software has about half the pixels to draw (bench/bench_console.py); each dock collapses
        client.gui.main_panel.dock_right()
        client.camera.position = (-0.95, 0.0, 1.35)  # behind the arms, as an operator stands
        client.camera.look_at = (0.4, 0.0, 0.0)
        stations = drivable_stations(self.db, principal, self.manager.ids())
        view.station_id = stations[0] if stations else None
        tabs = client.gui.add_tab_group()
        with tabs.add_tab("Station"):
            client.gui.add_markdown(f"Signed in as **{html.escape(principal.name)}** ({principal.role.value})")
            if view.station_id is None:
                client.gui.add_markdown("No live station is assigned to you. Ask a supervisor to assign one.")
            else:
                self._build_station(view, stations)
        if principal.has_role(Role.SUPERVISOR):
            from webui.dashboard import DashboardView, supervisor_link_html

            with tabs.add_tab("Dashboard"):
                # the full-width page (server.routes.supervisor), signed in with this same token
                client.gui.add_html(supervisor_link_html(self.settings, token))
                view.dashboard = DashboardView(client, self.db, self.store, refresh_s=self.config.dashboard_refresh_s)
                view.dashboard.refresh()
        with self._lock:
            self._views[client.client_id] = view
        if self.server is not None and client.client_id not in self.server.get_clients():
            self._on_disconnect(client)  # it left while the console was being built

    # -- the station tab -------------------------------------------------------------------------
    def _build_station(self, view: _ClientView, stations: list[int]) -> None:
        client = view.client
        gui = client.gui
        if len(stations) > 1:
            choice = gui.add_dropdown("Station", [str(s) for s in stations], initial_value=str(view.station_id))

            @choice.on_update
            def _(_e: Any) -> None:
                self.choose_station(view, int(choice.value))

        # the clutch, the phase and the camera views live in their own panel, docked left, so
        # they stay in sight while the control panel scrolls
        panel = gui.add_panel()
        with panel.add_tab("Cameras"):
            gui.add_html(CAMERA_LAYOUT_HTML)
            view.clutch = gui.add_html(clutch_html(False))
            view.phase = gui.add_html(phase_html(None, False, None))
            for cam in CAMERAS:
                view.images[cam] = gui.add_image(np.zeros((224, 224, 3), np.uint8), label=cam, format="jpeg",
                                                 jpeg_quality=self.config.jpeg_quality)
            view.overlay_on = gui.add_checkbox("Heatmap overlay", initial_value=False,
                                               disabled=self.heatmap is None,
                                               hint="Where round-0 demos went (needs a built heatmap)")
            view.overlay_opacity = gui.add_slider("Overlay opacity", min=0.0, max=1.0, step=0.05, initial_value=0.5)
        panel.dock_left()
        panel.set_width(340)
        view.status = gui.add_html("")
        view.budget_bar = gui.add_progress_bar(0.0, color="teal")

        with gui.add_folder("Episode"):
            self._build_episode_controls(view)
            service = self._service(view.station_id)
            if service is not None and service.backend.operator_resume:
                resume = gui.add_button("Resume robot", color="green",
                                        hint="After start-up or a fault nothing moves until you press this")
                resume.on_click(lambda e: self.resume_robot(view))
        with gui.add_folder("Intervention"):
            mark = gui.add_button("Recovered, now correcting", color="violet")
            end = gui.add_button("End intervention", color="orange")
            mark.on_click(lambda e: self._post(view, Event.MARK_CORRECTING))
            end.on_click(lambda e: self._post(view, Event.END_INTERVENTION))
        with gui.add_folder("Outcome"):
            ok = gui.add_button("Success", color="green")
            fail = gui.add_button("Failure", color="red")
            abort = gui.add_button("Abort", color="gray")
            ok.on_click(lambda e: self._post(view, Event.TASK_SUCCESS))
            fail.on_click(lambda e: self._post(view, Event.TASK_FAILURE))
            abort.on_click(lambda e: self._post(view, Event.OPERATOR_ABORT))
        service = self._service(view.station_id)
        if service is not None and service.view is not None:
            view.robot = RobotScene(client.scene, service.view.model)
        gizmo = self._gizmo_of(service)
        if view.robot is not None or gizmo is not None:
            view.view_3d = gui.add_dropdown(
                "3D view", tuple(VIEW_3D_MODES), initial_value=self.config.view_3d,
                hint="How often the 3D view follows the robot. Live suits a browser with a GPU; one "
                     "without redraws the view in software, which slows the camera views (1 Hz or "
                     "paused keep them fluid). It follows live while you hold the gizmo clutch.")

            @view.view_3d.on_update
            def _(_e: Any) -> None:
                view.scene_pending = True  # a changed mode shows the robot now
                self.refresh_status(view)
        if gizmo is not None:
            with gui.add_folder("Desktop teleop"):
                gui.add_markdown("Drag the gizmos in the 3D view; the clutch makes the robot follow them.")
                view.gizmo_button = gui.add_button("Engage gizmo clutch", color="green")
                for hand in Hand:
                    view.grippers[hand] = gui.add_slider(f"{hand.value} gripper", min=0.0, max=1.0, step=0.05,
                                                         initial_value=0.0)
            self._build_gizmos(view, gizmo)

    def _build_episode_controls(self, view: _ClientView) -> None:
        gui = view.client.gui
        rounds = self._collecting_rounds()
        labels = [label for label, _ in rounds] or [NO_ROUND]
        choice = gui.add_dropdown("Round", labels, initial_value=labels[0])
        view.round_choice = choice
        seed = gui.add_number("Seed (-1 random)", initial_value=-1, min=-1, max=2**31 - 1, step=1)
        start = gui.add_button("Start episode", color="blue")

        @start.on_click
        def _(_e: Any) -> None:
            current = dict(self._collecting_rounds())
            picked = current.get(choice.value)
            if picked is None:
                self._notify(view, "No round", "Pick a collecting round (a supervisor opens rounds).", error=True)
                return
            service = self._service(view.station_id)
            if service is None:
                self._notify(view, "Station offline", f"station {view.station_id} is not live", error=True)
                return
            round_id, mode = picked
            try:
                s = int(seed.value)
                episode_id = service.start_episode(round_id, mode=mode, operator_id=view.principal.user_id,
                                                   seed=None if s < 0 else s)
            except RacError as exc:
                self._notify(view, "Cannot start", str(exc), error=True)
                return
            self._notify(view, "Episode started", f"episode {episode_id} ({mode.value})")

    def _collecting_rounds(self) -> list[tuple[str, tuple[int, EpisodeMode]]]:
        out = []
        with self.db.session() as session:
            for exp in experiments_repo.list_experiments(session, limit=500).items:
                for rnd in exp.rounds:
                    if rnd.status == RoundStatus.COLLECTING:
                        mode = episode_mode_for(exp.protocol, rnd.index)
                        label = f"{exp.name} · round {rnd.index} · {mode.value}"
                        out.append((label, (rnd.id, mode)))
        return out

    def _post(self, view: _ClientView, event: Event) -> None:
        service = self._service(view.station_id)
        if service is None:
            self._notify(view, "Station offline", f"station {view.station_id} is not live", error=True)
            return
        try:
            result = service.request(event)
        except RacError as exc:
            self._notify(view, "Refused", str(exc), error=True)
            return
        if not result.accepted:
            self._notify(view, "Refused", f"{event.value}: {result.reason}", error=True)

    def resume_robot(self, view: _ClientView) -> None:
        """The Resume robot button: the held robot may move again, or the controller's reason why not."""
        service = self._service(view.station_id)
        if service is None:
            self._notify(view, "Station offline", f"station {view.station_id} is not live", error=True)
            return
        try:
            service.resume()
        except RacError as exc:
            self._notify(view, "Still held", str(exc), error=True)
            return
        self._notify(view, "Robot resumed", "the arms follow the station from where they are")

    @staticmethod
    def _notify(view: _ClientView, title: str, body: str, *, error: bool = False) -> None:
        view.client.add_notification(title, body, color="red" if error else "green", auto_close_seconds=4.0)

    # -- the desktop gizmo -----------------------------------------------------------------------
    def _build_gizmos(self, view: _ClientView, gizmo: GizmoTeleopDevice) -> None:
        scene = view.client.scene
        gizmo.connect()
        for hand in Hand:
            handle = scene.add_transform_controls(f"/teleop/{hand.value}", scale=0.15, depth_test=False)
            view.gizmos[hand] = handle
            view.targets[hand] = scene.add_frame(f"/targets/{hand.value}", axes_length=0.06, axes_radius=0.005)
            handle.on_update(lambda event, hand=hand: self.gizmo_moved(view, hand, event.target.position,
                                                                        event.target.wxyz))
        for hand, slider in view.grippers.items():
            slider.on_update(lambda _event, hand=hand, slider=slider: self.gripper_moved(view, hand, slider.value))

        @view.gizmo_button.on_click
        def _(_e: Any) -> None:
            self.toggle_gizmo_clutch(view)

    def choose_station(self, view: _ClientView, station_id: int) -> None:
        """Show (and drive) ``station_id`` in ``view``; the clutch of the station it leaves is released."""
        self._release_gizmo(view)
        view.station_id = station_id
        gizmo = self._gizmo_of(self._service(station_id))
        if gizmo is not None:
            gizmo.connect()

    def gizmo_moved(self, view: _ClientView, hand: Hand, position: Any, wxyz: Any) -> None:
        """``view``'s browser dragged the gizmo of ``hand`` (ignored while another browser drives)."""
        gizmo = self._gizmo_of(self._service(view.station_id))  # the station this browser shows now
        if gizmo is not None and gizmo.driver in (None, view.client.client_id):
            gizmo.set_pose(hand, position, wxyz)

    def gripper_moved(self, view: _ClientView, hand: Hand, value: float) -> None:
        """``view``'s gripper slider of ``hand`` moved: it commands the gripper only while this browser drives."""
        gizmo = self._gizmo_of(self._service(view.station_id))
        if gizmo is not None and gizmo.driver == view.client.client_id:
            gizmo.set_gripper(hand, value)

    def toggle_gizmo_clutch(self, view: _ClientView) -> None:
        """Engage the desktop clutch (latching at the gizmos' poses) or release it."""
        gizmo = self._gizmo_of(self._service(view.station_id))
        if gizmo is None:
            return
        mine = gizmo.driver == view.client.client_id
        if gizmo.engaged and (mine or gizmo.driver is None):
            self._release_gizmo(view)
            return
        if gizmo.engaged or not (mine or gizmo.driver is None):
            # a browser watching the same station never takes or drops the driver's clutch
            self._notify(view, "Busy", "another browser drives the gizmos", error=True)
            return
        gizmo.driver = view.client.client_id
        view.engaged_at = None  # a fresh grace period for the station to see the grip
        try:
            service = self._service(view.station_id)
            if view.view_3d is not None and view.view_3d.value != "live" and service is not None:
                with view.refresh_lock:  # a slow or paused view's gizmos may lag the tools: back onto them first
                    self._refresh_scene(view, service, None)
            for hand, handle in view.gizmos.items():
                gizmo.set_pose(hand, handle.position, handle.wxyz)
            self._sync_grippers(view, gizmo)
            gizmo.set_clutch(True)
        except RacError as exc:  # a bad pose: nothing engaged, and nobody left holding the driver's seat
            gizmo.driver = None
            self._notify(view, "Gizmo clutch not engaged", str(exc), error=True)
            return
        view.gizmo_button.label = "Release gizmo clutch"
        view.gizmo_button.color = "red"

    def _release_gizmo(self, view: _ClientView) -> None:
        """Release the gizmo clutch of ``view``'s station if this browser drives it (or nobody does)."""
        gizmo = self._gizmo_of(self._service(view.station_id))
        if gizmo is None or gizmo.driver not in (None, view.client.client_id):
            return
        if gizmo.engaged:
            gizmo.set_clutch(False)
        gizmo.driver = None
        view.engaged_at = None
        if view.gizmo_button is not None:
            view.gizmo_button.label = "Engage gizmo clutch"
            view.gizmo_button.color = "green"

    def _sync_grippers(self, view: _ClientView, gizmo: GizmoTeleopDevice) -> None:
        service = self._service(view.station_id)
        record = service.latest.record if service is not None else None
        for i, hand in enumerate(Hand):
            value = float(record.action[7 * i + 6]) if record is not None else 0.0
            view.grippers[hand].value = round(value, 2)
            gizmo.set_gripper(hand, min(1.0, max(0.0, value)))

    # -- publisher threads -----------------------------------------------------------------------
    def _camera_loop(self) -> None:
        # wakes at camera rate, and as soon as a page has taken its frames in (so a page slower than
        # the camera rate gets its next frame without waiting for the next tick)
        period = 1.0 / self.config.camera_hz
        last_seq: dict = {}  # (client, station) -> the last frame number sent
        next_t = time.monotonic()
        while not self._stop.is_set():
            t0 = time.perf_counter()
            try:
                self.publish_cameras(last_seq)
            except Exception:  # a browser that vanished mid-update must not stop the publisher
                log.exception("camera publisher")
            self.busy_s["cameras"] += time.perf_counter() - t0
            now = time.monotonic()
            if next_t <= now:
                next_t = now + period - (now - next_t) % period  # fell behind: skip, never queue
            self._wake.wait(next_t - now)
            self._wake.clear()

    def publish_cameras(self, last_seq: dict | None = None) -> int:
        """Send the newest camera frames to every signed-in client that can take them; returns images sent.

        A client gets a frame set at most at camera rate, and only while fewer than
        ``ConsoleConfig.frames_in_flight`` of the sets it was sent are still on their way to its
        page; a newer frame it does not get is counted in its ``frames_dropped``.
        """
        last_seq = last_seq if last_seq is not None else {}
        sent = 0
        encoded: dict[tuple[int | None, int, str, Any], np.ndarray] = {}  # frames shared by clients of a station
        for view in self.views():
            try:
                sent += self._publish_to(view, last_seq, encoded)
            except Exception:  # one client's failure (it just left, say) must not starve the others
                log.exception("camera frames for client %s", view.client.client_id)
        return sent

    def _publish_to(self, view: _ClientView, last_seq: dict, encoded: dict) -> int:
        """The newest frame set of ``view``'s station to ``view``, if it can take it; returns images sent."""
        service = self._service(view.station_id)
        if service is None or not view.images:
            return 0
        limit = self.config.frames_in_flight
        latest = service.latest
        seq, obs, record = latest.seq, latest.observation, latest.record
        key = (view.client.client_id, view.station_id)  # each station numbers its own frames
        if obs is None or last_seq.get(key) == seq:
            return 0
        now = time.monotonic()
        if limit > 0 and now - view.sent_at < 0.9 / self.config.camera_hz:
            return 0  # woken by a round trip less than a camera period after the last set
        if limit > 0 and view.in_flight >= limit:
            if view.dropped_seq != seq:  # count each frame left out once
                view.dropped_seq = seq
                view.frames_dropped += 1
            return 0
        last_seq[key] = seq
        sent = 0
        subtask = record.subtask if record is not None else 0
        for cam in CAMERAS:
            image = obs.images.get(cam)
            if image is None:
                continue
            overlay = None
            if cam == "overhead" and self.heatmap is not None and view.overlay_on.value:
                overlay = round(float(view.overlay_opacity.value), 2)
            cache_key = (view.station_id, seq, cam, overlay)
            shown = encoded.get(cache_key)
            if shown is None:
                shown = image
                if overlay is not None:
                    shown = self._overlay(view, overlay).render(np.asarray(image), subtask)
                if self.frame_hook is not None:
                    shown = self.frame_hook(cam, shown, record)
                encoded[cache_key] = shown
            view.images[cam].image = shown
            self.published[cam] += 1
            sent += 1
        view.images_sent += 1
        view.sent_at = now
        if limit > 0:
            self._follow_with_round_trip(view, now)
        return sent

    def _follow_with_round_trip(self, view: _ClientView, now: float) -> None:
        """After a frame set: the status and 3D view if due, then a round trip unless one is on its way."""
        view.client.flush()  # the images go out on their own, ahead of the status and the round trip
        if now - view.status_at >= 0.9 / self.config.status_hz:
            self.refresh_status(view)  # under the same round trip (the status thread skips a busy page)
        with self._flight_lock:
            if view.trip_pending:
                return  # the answer to the pending one frees slots; the next set asks again
            view.trip_pending = True
        try:
            self._ack_pool().submit(self._await_page, view, view.images_sent)
        except RuntimeError:  # shutting down
            with self._flight_lock:
                view.trip_pending = False

    def _ack_pool(self) -> ThreadPoolExecutor:
        with self._flight_lock:
            if self._acks is None:
                self._acks = ThreadPoolExecutor(max_workers=8, thread_name_prefix="console-ack")
            return self._acks

    def _await_page(self, view: _ClientView, upto: int) -> None:
        """Wait (on a pool thread) until ``view``'s page has taken in frame sets up to number ``upto``."""
        answered = False
        try:
            answered = page_round_trip(view.client, self.config.ack_timeout_s)
        finally:
            with self._flight_lock:
                if not answered:
                    view.acks_lost += 1  # written off: the client still gets frames, one set per timeout
                view.confirmed = max(view.confirmed, upto)
                view.trip_pending = False
            self._wake.set()

    def _overlay(self, view: _ClientView, opacity: float) -> Any:
        from rac_core.heatmap import HeatmapOverlay

        if opacity not in view.overlays:
            view.overlays = {opacity: HeatmapOverlay(self.heatmap, opacity=opacity)}
        return view.overlays[opacity]

    def _status_loop(self) -> None:
        # a page still taking in its frames is left alone (the camera publisher refreshes its status
        # with its next frame set, under the same round trip), except for the gizmo's safety release
        period = 1.0 / self.config.status_hz
        checked_at = time.monotonic()
        while not self._stop.wait(period):
            t0 = time.perf_counter()
            if time.monotonic() - checked_at >= SESSION_CHECK_S:
                checked_at = time.monotonic()
                try:
                    self.check_sessions()
                    self.refresh_round_choices()
                except Exception:  # the database away for a moment: try again next time
                    log.exception("session and round check")
            for view in self.views():
                try:
                    if self._page_behind(view):
                        self._check_gizmo_only(view)
                    elif self.config.frames_in_flight <= 0 or time.monotonic() - view.status_at >= 0.9 * period:
                        self.refresh_status(view)  # (with round trips the camera publisher may just have)
                except Exception:  # a client that disconnected mid-update
                    log.exception("status refresh of client %s", view.client.client_id)
            self.busy_s["status"] += time.perf_counter() - t0

    def check_sessions(self) -> None:
        """Sign out every browser whose token was revoked or whose station was taken from it."""
        for view in self.views():
            reason = self._signed_out_because(view)
            if reason is not None:
                self.sign_out(view, reason)

    def _signed_out_because(self, view: _ClientView) -> str | None:
        if view.token_hash is not None:  # (the bootstrap admin's token is the server's own setting)
            with self.db.session() as session:
                row = users_repo.find_active_token(session, view.token_hash)
                if row is None:
                    return "your token was revoked"
                if row.user.role != view.principal.role:
                    return "your role changed"
        if view.station_id is not None and view.station_id not in drivable_stations(
                self.db, view.principal, self.manager.ids()):
            return f"you no longer drive station {view.station_id}"
        return None

    def sign_out(self, view: _ClientView, reason: str) -> None:
        """Release what ``view`` drives, clear its page and show the sign-in again, saying why."""
        client = view.client
        with self._lock:
            if self._views.pop(client.client_id, None) is None:
                return
        self._release_gizmo(view)
        with view.refresh_lock:
            client.gui.reset()
            client.scene.reset()
        self._notify(view, "Signed out", f"{reason}; sign in again to go on.", error=True)
        self._on_connect(client)

    def refresh_round_choices(self) -> None:
        """Bring every "Round" dropdown up to date with the rounds collecting now."""
        views = [v for v in self.views() if v.round_choice is not None]
        if not views:
            return
        labels = tuple(label for label, _ in self._collecting_rounds()) or (NO_ROUND,)
        for view in views:
            choice = view.round_choice
            if tuple(choice.options) != labels:
                current = choice.value
                choice.options = labels
                choice.value = current if current in labels else labels[0]

    def _page_behind(self, view: _ClientView) -> bool:
        limit = self.config.frames_in_flight
        return limit > 0 and view.in_flight >= limit

    def _check_gizmo_only(self, view: _ClientView) -> None:
        service = self._service(view.station_id)
        if service is not None and view.clutch is not None:
            with view.refresh_lock:
                self._check_gizmo_held(view, self._gizmo_of(service), service.loop.snapshot())

    def _heartbeat_loop(self) -> None:
        # the gizmo's "still here" while a connected browser holds its clutch (see rac_core.gizmo). Its
        # work is tiny but its timing is a safety timeout's: ahead of the console's other threads
        # and the browser, a busy machine does not make the station drop the clutch (refused
        # without CAP_SYS_NICE: logged, and it runs at the process's level)
        if self.config.heartbeat_nice is not None:
            raise_thread_priority(self.config.heartbeat_nice)
        period = 1.0 / self.config.heartbeat_hz
        while not self._stop.wait(period):
            for view in self.views():
                try:
                    gizmo = self._gizmo_of(self._service(view.station_id))
                    if gizmo is not None and gizmo.driver == view.client.client_id:
                        gizmo.heartbeat()
                except Exception:  # one client's failure must not end every clutch's heartbeat
                    log.exception("gizmo heartbeat of client %s", view.client.client_id)

    def _dashboard_loop(self) -> None:
        # its own thread: database reads and figure rendering must not delay the live views
        while not self._stop.wait(self.config.dashboard_refresh_s):
            t0 = time.perf_counter()
            for view in self.views():
                if view.dashboard is None:
                    continue
                try:
                    view.dashboard.refresh()
                except Exception:  # a client that disconnected mid-update
                    log.exception("dashboard refresh of client %s", view.client.client_id)
            self.busy_s["dashboard"] += time.perf_counter() - t0

    def refresh_status(self, view: _ClientView) -> None:
        """Update one client's clutch indicator, banner, counters, budget, 3D view and gizmo."""
        with view.refresh_lock:  # the status thread and the camera publisher both refresh
            view.status_at = time.monotonic()
            self._refresh_status(view)

    def _refresh_status(self, view: _ClientView) -> None:
        service = self._service(view.station_id)
        if service is None or view.clutch is None:
            return
        snap = service.loop.snapshot()
        budget = self._budget(service)
        self._set_html(view, "clutch", view.clutch, clutch_html(snap.running and snap.clutch))
        self._set_html(view, "phase", view.phase, phase_html(snap.phase, snap.running, snap.last_outcome))
        text = status_html(snap, budget)
        if view.last_html.get("status") != text:
            view.status.content = text
            view.last_html["status"] = text
        if budget and budget["budget"]:
            view.budget_bar.value = float(min(100.0, 100.0 * budget["charged"] / budget["budget"]))
        gizmo = self._gizmo_of(service)
        self._check_gizmo_held(view, gizmo, snap)
        if self.scene_due(view, gizmo, view.status_at):
            self._refresh_scene(view, service, gizmo)
        self._update_gizmo_button(view, gizmo)

    def scene_due(self, view: _ClientView, gizmo: Any, now: float) -> bool:
        """Whether ``view``'s 3D view follows the robot at this refresh: its mode's rate, or always
        while it holds the gizmo clutch (the first refresh after a mode change always does)."""
        if view.scene_pending or (gizmo is not None and gizmo.engaged and gizmo.driver == view.client.client_id):
            return True
        rate = VIEW_3D_MODES.get(view.view_3d.value) if view.view_3d is not None else None
        if rate is None:
            return True
        return now - view.scene_at >= (1.0 / rate if rate > 0 else float("inf"))

    def _refresh_scene(self, view: _ClientView, service: StationService, gizmo: Any) -> None:
        # everything drawn comes from the loop's snapshot (copies made on the control thread)
        view.scene_at = time.monotonic()
        view.scene_pending = False
        snap = service.loop.snapshot()
        if view.robot is not None and snap.joint_positions is not None:
            view.robot.update(snap.joint_positions)
        if view.targets and snap.tool_poses:
            self._update_targets(view, snap.tool_poses, gizmo)

    def _update_targets(self, view: _ClientView, poses: tuple[ToolPose, ...], gizmo: Any) -> None:
        """Put the target frames (and released gizmos) at the tools' target ``poses`` (one per hand)."""
        for hand, pose in zip(Hand, poses, strict=True):
            pos, rot = np.asarray(pose.position), np.asarray(pose.wxyz)
            view.targets[hand].position = pos
            view.targets[hand].wxyz = rot
            # a released gizmo sits on its end effector, ready to be grabbed
            if gizmo is None or not gizmo.engaged or gizmo.driver != view.client.client_id:
                view.gizmos[hand].position = pos
                view.gizmos[hand].wxyz = rot

    @staticmethod
    def _update_gizmo_button(view: _ClientView, gizmo: Any) -> None:
        if view.gizmo_button is not None and gizmo is not None:
            engaged_here = gizmo.engaged and gizmo.driver == view.client.client_id
            label = "Release gizmo clutch" if engaged_here else "Engage gizmo clutch"
            if view.gizmo_button.label != label:
                view.gizmo_button.label = label
                view.gizmo_button.color = "red" if engaged_here else "green"

    def _budget(self, service: StationService) -> dict | None:
        """The round's charged / budget frames, read at most every BUDGET_REFRESH_S (it changes per episode)."""
        round_id = service.round_id  # the round the station records into
        if round_id is None:
            return None
        now = time.monotonic()
        cached = self._budgets.get(round_id)
        if cached is not None and now - cached[0] < BUDGET_REFRESH_S:
            return cached[1]
        try:
            with self.db.session() as session:
                summary = budget_repo.budget_summary(session, round_id)
            value = {"charged": summary.charged, "budget": summary.budget}
        except RacError:
            value = None
        self._budgets[round_id] = (now, value)
        return value

    def _check_gizmo_held(self, view: _ClientView, gizmo: GizmoTeleopDevice | None, snap: Any) -> None:
        """Release a gizmo clutch the station no longer honours (input went stale, episode ended)."""
        if gizmo is None or not gizmo.engaged or gizmo.driver != view.client.client_id:
            view.engaged_at = None
            return
        now = time.monotonic()
        if view.engaged_at is None:
            view.engaged_at = now
        if snap.clutch or now - view.engaged_at < GIZMO_GRACE_S:
            return
        gizmo.set_clutch(False)
        gizmo.driver = None
        view.engaged_at = None
        reason = "the input went stale, so the station holds the arms" if snap.running else "the episode ended"
        self._notify(view, "Gizmo clutch released", f"{reason}; engage again to drive.", error=snap.running)

    @staticmethod
    def _set_html(view: _ClientView, key: str, handle: Any, content: str) -> None:
        if view.last_html.get(key) != content:
            handle.content = content
            view.last_html[key] = content


def page_round_trip(client: Any, timeout_s: float) -> bool:
    """Block until ``client``'s page has handled every message queued to it before this call.

    viser has no delivery acknowledgement of its own; this uses its public localStorage read
    (``ClientHandle.local_storage.get_item``), a request the page answers from its message handler,
    in order after the messages queued before it (the image updates). The value read is unused.
    False when the page did not answer within ``timeout_s`` (or the client left, or the browser
    refuses localStorage): the caller writes that frame set off rather than waiting forever. A viser
    without ``local_storage`` (older versions) cannot tell: False after waiting ``timeout_s``, so
    the client still gets frames, at one set per timeout.
    """
    storage = getattr(client, "local_storage", None)
    if storage is None:
        time.sleep(timeout_s)
        return False
    try:
        storage.get_item(ACK_KEY, timeout=timeout_s)
    except (TimeoutError, RuntimeError):
        return False
    return True
