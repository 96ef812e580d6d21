"""The station's teleop devices together (headset page and desktop gizmo behind one input)."""

from __future__ import annotations

from rac_core.arbitration import Event, Phase
from rac_core.station import TeleopInput
from rac_core.teleop import Hand, WebXRTeleopDevice
from server.station.service import _AnyDevice
from webui.gizmo import GizmoTeleopDevice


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
