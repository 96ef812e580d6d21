"""The station's teleop devices together (headset page and desktop gizmo behind one input)."""

from __future__ import annotations

import numpy as np

from rac_core.arbitration import Event, Phase
from rac_core.station import TeleopInput
from rac_core.teleop import Hand, WebXRTeleopDevice
from server.station.service import _AnyDevice
from rac_core.gizmo import GizmoTeleopDevice


COMMANDED = np.array([0.4, 0.2, 0.2, 0, 0, 0, 0.0, 0.4, -0.2, 0.2, 0, 0, 0, 0.0])


def _vr(seq: int, grip: bool, a_x: bool = False, b_y: bool = False) -> dict:
    pose = {"position": [0.0, 1.0, 0.0], "quaternion": [0.0, 0.0, 0.0, 1.0]}
    return {"seq": seq, "t_client": seq / 72,
            "right": {"pose": pose, "buttons": {"grip": grip, "trigger": 0.0, "a_x": a_x, "b_y": b_y}}}


def test_button_presses_of_two_devices_are_not_mixed_up():
    # the console's gizmo counts no presses; fresher than the headset, it must not turn the
    # headset's presses of an earlier episode into new ones (nor hide the headset's next press)
    clock = [0.0]
    headset = WebXRTeleopDevice(clock=lambda: clock[0])
    headset.connect()
    gizmo = GizmoTeleopDevice(clock=lambda: clock[0])
    gizmo.connect()
    both = _AnyDevice({"webxr": headset, "gizmo": gizmo})
    headset.submit(_vr(1, grip=False, a_x=True))  # an earlier episode: A and B pressed once
    headset.submit(_vr(2, grip=False, b_y=True))
    headset.submit(_vr(3, grip=False))
    clock[0] = 1.0
    for hand in Hand:
        gizmo.set_pose(hand, (0.3, 0.0, 0.2), (1.0, 0.0, 0.0, 0.0))
    gizmo.set_clutch(True)  # the desktop operator took over, then let go: the gizmo is freshest
    gizmo.set_clutch(False)
    human = TeleopInput(both)
    human.begin_episode(None, None)
    clock[0] = 2.0
    headset.submit(_vr(4, grip=True))  # the headset operator grips, no button
    assert human.events(Phase.POLICY, None, None, now=2.0) == [Event.CLUTCH_ENGAGE]
    headset.submit(_vr(5, grip=True, a_x=True))
    assert Event.MARK_CORRECTING in human.events(Phase.RECOVERY, None, None, now=2.0)


def test_the_gizmo_outlives_a_hiccup_of_its_heartbeat_but_a_headset_does_not():
    # the gizmo's heartbeat is a thread in the console's process, which a busy machine holds up
    # now and then; its samples say how long they stay valid, a headset's keep the 100 ms
    from rac_core.teleop import STALE_AFTER_S
    from rac_core.gizmo import HEARTBEAT_TIMEOUT_S

    clock = [0.0]
    gizmo = GizmoTeleopDevice(clock=lambda: clock[0])
    gizmo.connect()
    for hand in Hand:
        gizmo.set_pose(hand, (0.3, 0.0, 0.2), (1.0, 0.0, 0.0, 0.0))
    human = TeleopInput(gizmo)
    human.begin_episode(None, None)
    gizmo.set_clutch(True)
    assert human.events(Phase.POLICY, None, None, now=0.0) == [Event.CLUTCH_ENGAGE]
    assert STALE_AFTER_S < 0.3 < HEARTBEAT_TIMEOUT_S < 0.6
    assert human.events(Phase.RECOVERY, None, None, now=0.3) == []  # 300 ms without a heartbeat: still held
    gizmo_held = human.action(Phase.RECOVERY, None, COMMANDED, now=0.3)
    assert gizmo_held is not None
    assert human.events(Phase.RECOVERY, None, None, now=0.6) == [Event.CLUTCH_RELEASE]  # 600 ms: stale
    assert human.action(Phase.RECOVERY, None, COMMANDED, now=0.6) is None  # the arm holds

    headset = WebXRTeleopDevice(clock=lambda: clock[0])
    headset.connect()
    human = TeleopInput(headset)
    headset.submit(_vr(1, grip=False))
    human.begin_episode(None, None)
    headset.submit(_vr(2, grip=True))
    assert human.events(Phase.POLICY, None, None, now=0.0) == [Event.CLUTCH_ENGAGE]
    assert human.events(Phase.RECOVERY, None, None, now=0.3) == [Event.CLUTCH_RELEASE]  # 300 ms: stale
