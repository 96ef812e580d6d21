"""The desktop gizmo: a browser's transform handles drive the station's ``GizmoTeleopDevice``."""

from __future__ import annotations

import logging
import time
from typing import Any

from rac_core.errors import RacError
from rac_core.gizmo import GizmoTeleopDevice
from rac_core.realtime import raise_thread_priority
from rac_core.teleop import Hand
from server.station.service import StationService
from webui.console.config import GIZMO_GRACE_S
from webui.console.view import _ClientView

log = logging.getLogger(__name__)


class GizmoMixin:
    """The gizmo handles, the clutch a browser holds, its heartbeat thread and its safety release."""

    @staticmethod
    def _gizmo_of(service: StationService | None) -> GizmoTeleopDevice | None:
        if service is None:
            return None
        for device in service.devices.values():
            if isinstance(device, GizmoTeleopDevice):
                return device
        return None

    def _build_desktop_teleop(self, view: _ClientView, gizmo: GizmoTeleopDevice) -> None:
        gui = view.client.gui
        with gui.add_folder("Desktop teleop"):
            gui.add_markdown("Drag the gizmos in the 3D view; the clutch makes the robot follow them.")
            view.gizmo_button = gui.add_button("Engage gizmo clutch", color="green")
            for hand in Hand:
                view.grippers[hand] = gui.add_slider(f"{hand.value} gripper", min=0.0, max=1.0, step=0.05,
                                                     initial_value=0.0)
        self._build_gizmos(view, gizmo)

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
        self._engage_gizmo(view, gizmo)

    def _engage_gizmo(self, view: _ClientView, gizmo: GizmoTeleopDevice) -> None:
        """Take the driver's seat and engage the clutch at the gizmos' poses (refused: nothing held)."""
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
        record = service.latest.frame if service is not None else None
        for i, hand in enumerate(Hand):
            value = float(record.action[7 * i + 6]) if record is not None else 0.0
            view.grippers[hand].value = round(value, 2)
            gizmo.set_gripper(hand, min(1.0, max(0.0, value)))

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

    def _check_gizmo_only(self, view: _ClientView) -> None:
        service = self._service(view.station_id)
        if service is not None and view.clutch is not None:
            with view.refresh_lock:
                self._check_gizmo_held(view, self._gizmo_of(service), service.loop.snapshot())

    @staticmethod
    def _update_gizmo_button(view: _ClientView, gizmo: Any) -> None:
        if view.gizmo_button is not None and gizmo is not None:
            engaged_here = gizmo.engaged and gizmo.driver == view.client.client_id
            label = "Release gizmo clutch" if engaged_here else "Engage gizmo clutch"
            if view.gizmo_button.label != label:
                view.gizmo_button.label = label
                view.gizmo_button.color = "red" if engaged_here else "green"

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

