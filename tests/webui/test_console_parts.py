"""Console pieces without a browser: sign-in, who drives what, the banners, the 3D model view."""

from __future__ import annotations

import numpy as np
import pytest

from rac_core.vocabulary import EpisodeMode, Protocol, Role
from server.api.auth import hash_token, new_token, principal_for_token
from storage.repositories import stations, users
from webui.console import clutch_html, drivable_stations, episode_mode_for, phase_html
from webui.live import free_port
from webui.scene3d import RobotScene, capsule_mesh, cylinder_mesh

ADMIN = "console-test-admin-token"


def make_user(db, name: str, role: Role) -> tuple[int, str]:
    token = new_token()
    with db.session() as s:
        user = users.create_user(s, name=name, role=role)
        users.create_token(s, user.id, token_hash=hash_token(token), name="t")
        return user.id, token


def test_operators_drive_only_their_station(sqlite_db):
    op, _ = make_user(sqlite_db, "op", Role.OPERATOR)
    sup, _ = make_user(sqlite_db, "sup", Role.SUPERVISOR)
    with sqlite_db.session() as s:
        mine = stations.create_station(s, name="a").id
        other = stations.create_station(s, name="b").id
        stations.assign_operator(s, mine, op)
    op_p = principal_for_token(make_user(sqlite_db, "op-token-holder", Role.OPERATOR)[1], ADMIN, sqlite_db.session)
    assert drivable_stations(sqlite_db, op_p, [mine, other]) == []
    from server.api.auth import Principal

    assert drivable_stations(sqlite_db, Principal(op, "op", Role.OPERATOR), [mine, other]) == [mine]
    assert drivable_stations(sqlite_db, Principal(sup, "sup", Role.SUPERVISOR), [mine, other]) == [mine, other]


@pytest.mark.parametrize(
    "protocol, index, mode",
    [(Protocol.RAC, 0, EpisodeMode.DEMO), (Protocol.RAC, 1, EpisodeMode.INTERVENTION),
     (Protocol.HG_DAGGER, 2, EpisodeMode.INTERVENTION), (Protocol.BATCHED_DEMOS, 1, EpisodeMode.DEMO)],
)
def test_the_round_decides_the_episode_mode(protocol, index, mode):
    assert episode_mode_for(protocol, index) == mode


def test_banners_say_what_is_going_on():
    assert "CLUTCH ENGAGED" in clutch_html(True) and 'data-engaged="true"' in clutch_html(True)
    assert "CLUTCH RELEASED" in clutch_html(False)
    assert "PHASE: CORRECTION" in phase_html("correction", True, None)
    assert "ENDED (aborted)" in phase_html("ended", False, "aborted")
    assert "IDLE" in phase_html(None, False, None)
    assert "<script>" not in phase_html("<script>", True, None)  # escaped


def test_meshes_are_closed_and_sized():
    for verts, faces, radius, top in (capsule_mesh(0.04, 0.1) + (0.04, 0.14), cylinder_mesh(0.03, 0.2) + (0.03, 0.2)):
        assert faces.max() < len(verts) and faces.min() >= 0
        assert np.isclose(np.abs(verts[:, 2]).max(), top)
        assert np.isclose(np.linalg.norm(verts[:, :2], axis=1).max(), radius)
        # closed surface: every edge is shared by exactly two faces
        edges = {}
        for f in faces:
            for a, b in ((f[0], f[1]), (f[1], f[2]), (f[2], f[0])):
                key = (min(a, b), max(a, b))
                edges[key] = edges.get(key, 0) + 1
        assert set(edges.values()) == {2}


def test_the_3d_view_follows_the_sim_joints():
    import viser

    from rac_core.sim.physics import Physics

    physics = Physics()
    server = viser.ViserServer(host="127.0.0.1", port=free_port(), verbose=False)
    try:
        robot = RobotScene(server.scene, physics.model)
        left_tcp_body = int(physics.model.site_bodyid[physics.tcp_site["left"]])
        handle = robot.bodies[left_tcp_body]
        before = np.array(handle.position)
        q = physics.data.qpos.copy()
        q[physics.arm_qpos["left"][0]] += 0.5  # turn the left shoulder
        robot.update(q)
        after = np.array(handle.position)
        assert np.linalg.norm(after - before) > 0.05
        physics.data.qpos[:] = q
        physics.forward()
        assert np.allclose(after, physics.data.xpos[left_tcp_body], atol=1e-9)
    finally:
        server.stop()


def test_an_unknown_3d_view_mode_is_refused():
    from rac_core.errors import InvalidInput
    from webui.console import VIEW_3D_MODES, ConsoleConfig

    assert ConsoleConfig().view_3d == "1 Hz" and set(VIEW_3D_MODES) == {"live", "1 Hz", "paused"}
    with pytest.raises(InvalidInput, match="view_3d must be one of"):
        ConsoleConfig(view_3d="sometimes")


def test_the_3d_view_mode_sets_how_often_the_robot_is_redrawn():
    from types import SimpleNamespace

    from server.api.auth import Principal
    from webui.console import ConsoleConfig, OperatorConsole, _ClientView

    console = OperatorConsole(None, None, None, SimpleNamespace(host="127.0.0.1", viser_port=0),
                              config=ConsoleConfig())
    client = SimpleNamespace(client_id=7)
    view = _ClientView(client=client, principal=Principal(None, "op", Role.OPERATOR),
                       view_3d=SimpleNamespace(value="live"))
    view.scene_at, view.scene_pending = 100.0, False
    released = SimpleNamespace(engaged=False, driver=None)
    held_here = SimpleNamespace(engaged=True, driver=7)
    held_elsewhere = SimpleNamespace(engaged=True, driver=8)
    assert console.scene_due(view, released, 100.01)  # live: every status refresh
    view.view_3d.value = "1 Hz"
    assert not console.scene_due(view, released, 100.5) and console.scene_due(view, released, 101.0)
    view.view_3d.value = "paused"
    assert not console.scene_due(view, released, 1e6)
    assert not console.scene_due(view, held_elsewhere, 1e6)
    assert console.scene_due(view, held_here, 100.01)  # the operator holding the gizmo sees it live
    view.scene_pending = True  # the mode just changed: the view shows the robot once, even paused
    assert console.scene_due(view, released, 100.01)


def test_before_the_first_episode_the_released_gizmos_sit_on_the_tools():
    # before any episode there is no tick yet: the loop's first snapshot must still put the gizmos
    # on the end effectors (where an operator grabs them), not at the world origin
    from types import SimpleNamespace

    import viser

    from rac_core.sim import SimBackend, SimConfig
    from rac_core.sim_view import SimRobotView
    from rac_core.station import StationLoop
    from rac_core.teleop import Hand
    from server.api.auth import Principal
    from webui.console import ConsoleConfig, OperatorConsole, _ClientView

    backend = SimBackend(SimConfig())
    backend.connect()
    backend.reset(seed=3)
    service = SimpleNamespace(loop=StationLoop(backend, view=SimRobotView(backend)))  # all the console reads
    server = viser.ViserServer(host="127.0.0.1", port=free_port(), verbose=False)
    try:
        console = OperatorConsole(None, None, None, SimpleNamespace(host="127.0.0.1", viser_port=0),
                                  config=ConsoleConfig())
        view = _ClientView(client=SimpleNamespace(client_id=1), principal=Principal(None, "op", Role.OPERATOR))
        for hand in Hand:
            view.gizmos[hand] = server.scene.add_transform_controls(f"/teleop/{hand.value}", scale=0.15)
            view.targets[hand] = server.scene.add_frame(f"/targets/{hand.value}")
        console._refresh_scene(view, service, None)
        physics = backend.physics
        for hand in Hand:
            tool = physics.data.site_xpos[physics.tcp_site[hand.value]]
            assert np.linalg.norm(np.asarray(view.gizmos[hand].position) - tool) < 1e-6, hand
            assert np.linalg.norm(np.asarray(view.targets[hand].position) - tool) < 1e-6, hand
            assert np.linalg.norm(tool) > 0.1  # (the origin would have passed for a tool there)
    finally:
        server.stop()
        backend.close()


def test_the_status_lists_the_subtasks_and_counts_what_the_operator_watches():
    from dataclasses import replace

    from rac_core.station import StationSnapshot
    from webui.console import status_html

    snap = StationSnapshot(running=True, episode_id=12, mode="rac", phase="recovery", clutch=True, subtask=1, progress=1,
                           n_subtasks=3, subtask_names=("insert_block", "seat_cap", "<b>place</b>"), frame=754,
                           elapsed_s=75.9, late_ticks=4, dropped_ticks=2, stall_ticks=1, interventions=3,
                           policy="pi_1", last_outcome=None, last_error=None)
    text = status_html(snap, {"charged": 310, "budget": 5000})
    assert "✓ done 1. insert_block" in text and "▶ now 2. seat_cap" in text
    assert "○ 3. &lt;b&gt;place&lt;/b&gt;" in text  # names are escaped
    assert "<b>time</b> 01:15" in text and "<b>frames</b> 754" in text and "Episode</b> 12 (rac)" in text
    assert "<b>late ticks</b> 4" in text and "<b>dropped</b> 2" in text and "<b>stalls</b> 1" in text
    assert "<b>interventions</b> 3" in text and "<b>Budget</b> 310 / 5000 frames" in text
    assert "Error" not in text

    idle = status_html(replace(snap, running=False, progress=3, last_error="render process died"), None)
    assert idle.count('data-subtask="done"') == 3 and "▶ now" not in idle  # nothing is "now" between episodes
    assert "Budget" not in idle and "<b>Error:</b> render process died" in idle


class _Button:
    def __init__(self) -> None:
        self.label, self.color = "Engage gizmo clutch", "green"


class _Browser:
    """The client surface the gizmo clutch uses: an id and notifications."""

    def __init__(self, client_id: int) -> None:
        self.client_id = client_id
        self.notes: list[str] = []

    def add_notification(self, title: str, body: str, **_kw) -> None:
        self.notes.append(title)


def _gizmo_station():
    from types import SimpleNamespace

    from rac_core.gizmo import GizmoTeleopDevice

    gizmo = GizmoTeleopDevice()
    gizmo.connect()
    return gizmo, SimpleNamespace(devices={"gizmo": gizmo}, latest=SimpleNamespace(frame=None))


def _gizmo_view(client_id: int, station_id: int = 1):
    from types import SimpleNamespace

    from rac_core.teleop import Hand
    from server.api.auth import Principal
    from webui.console import _ClientView

    view = _ClientView(client=_Browser(client_id), principal=Principal(None, f"u{client_id}", Role.OPERATOR),
                       station_id=station_id)
    view.gizmo_button = _Button()
    for i, hand in enumerate(Hand):
        view.gizmos[hand] = SimpleNamespace(position=(0.3, 0.4 - 0.8 * i, 0.2), wxyz=(1.0, 0.0, 0.0, 0.0))
        view.grippers[hand] = SimpleNamespace(value=0.0)
    return view


def test_a_watching_browser_neither_takes_nor_drops_the_drivers_gizmo_clutch():
    from types import SimpleNamespace

    from rac_core.teleop import Hand
    from webui.console import OperatorConsole

    gizmo, service = _gizmo_station()
    console = OperatorConsole(SimpleNamespace(get=lambda _id: service), None, None,
                              SimpleNamespace(host="127.0.0.1", viser_port=0))
    driver, watcher = _gizmo_view(1), _gizmo_view(2)
    console.toggle_gizmo_clutch(driver)
    assert gizmo.engaged and gizmo.driver == 1 and driver.gizmo_button.label == "Release gizmo clutch"

    console.toggle_gizmo_clutch(watcher)  # its button says "Engage": pressing it must not release the driver
    assert gizmo.engaged and gizmo.driver == 1 and watcher.client.notes == ["Busy"]
    console.gripper_moved(watcher, Hand.LEFT, 0.9)  # nor do its sliders or gizmos command anything
    console.gizmo_moved(watcher, Hand.LEFT, (0.9, 0.9, 0.9), (1.0, 0.0, 0.0, 0.0))
    sample = gizmo.latest()
    assert sample.controllers[Hand.LEFT].trigger == 0.0
    console.gripper_moved(driver, Hand.LEFT, 0.9)
    assert gizmo.latest().controllers[Hand.LEFT].trigger == 0.9  # the driver's slider does

    console.toggle_gizmo_clutch(driver)
    assert not gizmo.engaged and gizmo.driver is None and driver.gizmo_button.label == "Engage gizmo clutch"
    console.toggle_gizmo_clutch(watcher)  # now free: the watcher may take over
    assert gizmo.engaged and gizmo.driver == 2


def test_switching_station_releases_the_clutch_of_the_one_left_behind():
    from types import SimpleNamespace

    from rac_core.teleop import Hand
    from webui.console import OperatorConsole

    (first, one), (second, two) = _gizmo_station(), _gizmo_station()
    services = {1: one, 2: two}
    console = OperatorConsole(SimpleNamespace(get=lambda station_id: services[station_id]), None, None,
                              SimpleNamespace(host="127.0.0.1", viser_port=0))
    view = _gizmo_view(1, station_id=1)
    console.toggle_gizmo_clutch(view)
    assert first.engaged and first.driver == 1
    console.choose_station(view, 2)
    assert not first.engaged and first.driver is None  # station 1 is free for its other operators
    assert view.gizmo_button.label == "Engage gizmo clutch"
    console.gizmo_moved(view, Hand.LEFT, (0.5, 0.5, 0.5), (1.0, 0.0, 0.0, 0.0))
    console.gizmo_moved(view, Hand.RIGHT, (0.5, -0.5, 0.5), (1.0, 0.0, 0.0, 0.0))
    assert second.latest() is not None and first.latest().controllers[Hand.LEFT].pose.translation[0] != 0.5


def test_the_gizmo_heartbeat_thread_asks_to_run_ahead_of_the_rest(sqlite_db):
    # its 50 Hz "still here" keeps the station's 100 ms stale-input timeout from dropping a held
    # gizmo clutch on a busy machine
    import os
    from types import SimpleNamespace

    from server.station.service import StationManager
    from tests.conftest import can_raise_thread_priority
    from tests.waiting import wait_for
    from webui.console import ConsoleConfig, OperatorConsole

    allowed = can_raise_thread_priority()
    settings = SimpleNamespace(host="127.0.0.1", viser_port=free_port(), admin_token=ADMIN)
    console = OperatorConsole(StationManager(), sqlite_db, None, settings, config=ConsoleConfig(heartbeat_nice=-5))
    console.start()
    try:
        thread = next(t for t in console._threads if t.name == "console-gizmo")
        process_level = os.getpriority(os.PRIO_PROCESS, os.getpid())
        want = -5 if allowed else process_level
        wait_for(lambda: os.getpriority(os.PRIO_PROCESS, thread.native_id), lambda level: level == want, 5,
                 f"the gizmo thread at nice {want}", 0.01)
        others = [t for t in console._threads if t.name != "console-gizmo"]
        assert all(os.getpriority(os.PRIO_PROCESS, t.native_id) == process_level for t in others)
    finally:
        console.stop()
