"""Signing in and out: the token check, building a signed-in browser's page, revoked sessions."""

from __future__ import annotations

import html
import threading
from typing import Any

from rac_core.vocabulary import Role
from server.api.auth import Principal, hash_token, is_bootstrap_token, may_drive, principal_for_token
from storage.db import Database
from storage.repositories import users as users_repo
from webui.console.view import _ClientView


TOKEN_HINT = "rac_... (from `rac token create YOUR_NAME`)"  # the sign-in field's hint: where a token comes from


def drivable_stations(db: Database, principal: Principal, live: list[int]) -> list[int]:
    """The live stations ``principal`` may drive (``server.api.auth.may_drive``: supervisors all,
    operators their own)."""
    with db.session() as session:
        return [sid for sid in live if may_drive(session, principal, sid)]


class SessionsMixin:
    """The console's sign-in and sessions: who may see which station, and when a browser is signed out."""

    def _on_connect(self, client: Any) -> None:
        client.gui.configure_theme(control_width="large", show_share_button=False, dark_mode=False)
        folder = client.gui.add_folder("Sign in")
        with folder:
            client.gui.add_markdown("**RaC operator console.** Paste your API token to sign in.")
            token = client.gui.add_text("Token", initial_value="", hint=TOKEN_HINT)
            button = client.gui.add_button("Sign in", color="green")

        signing_in = threading.Lock()  # a double click must not build the console twice

        @button.on_click
        def _(_event: Any) -> None:
            if not signing_in.acquire(blocking=False):
                return
            # the API's own check (server.api.auth): the same tokens, roles and deactivations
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
                # the full-width page (server.api.routes.supervisor), signed in with this same token
                client.gui.add_html(supervisor_link_html(self.settings, token))
                view.dashboard = DashboardView(client, self.db, self.store, refresh_s=self.config.dashboard_refresh_s)
                view.dashboard.refresh()
        with self._lock:
            self._views[client.client_id] = view
        if self.server is not None and client.client_id not in self.server.get_clients():
            self._on_disconnect(client)  # it left while the console was being built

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

