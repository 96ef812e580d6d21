"""The ``/ws/teleop`` message schema, the WebXR device and the stale-input guard."""

from __future__ import annotations

import copy
import json

import numpy as np
import pytest

from rac_core.arbitration import Event
from rac_core.errors import InvalidInput
from rac_core.se3 import SE3
from rac_core.teleop import (
    ControllerState,
    Hand,
    MalformedTeleopMessage,
    OutOfOrderTeleopMessage,
    StaleInputGuard,
    TeleopDevice,
    TeleopSample,
    WebXRTeleopDevice,
    parse_teleop_message,
    teleop_message_schema,
)
from tests.teleop_fakes import HeldSample

GOOD = {
    "type": "teleop",
    "seq": 7,
    "t_client": 1765540000.25,
    "left": {
        "pose": {"position": [0.1, 1.2, -0.3], "quaternion": [0.0, 0.0, 0.38268343, 0.92387953]},
        "buttons": {"grip": True, "trigger": 0.8, "a_x": False, "b_y": True},
    },
    "right": None,
}


def with_change(path: list, value) -> dict:
    msg = copy.deepcopy(GOOD)
    node = msg
    for key in path[:-1]:
        node = node[key]
    node[path[-1]] = value
    return msg


def test_a_good_message_becomes_poses_and_buttons() -> None:
    message = parse_teleop_message(json.dumps(GOOD))
    assert message.seq == 7 and message.right is None
    pose = message.left.pose.to_se3()
    np.testing.assert_allclose(pose.translation, [0.1, 1.2, -0.3])
    # (x, y, z, w) = 45 degrees about z
    assert pose.rotation.angle() == pytest.approx(np.pi / 4, abs=1e-6)
    np.testing.assert_allclose(pose.rotation.log() / pose.rotation.angle(), [0, 0, 1], atol=1e-6)
    assert message.left.buttons.grip and message.left.buttons.b_y and not message.left.buttons.a_x


@pytest.mark.parametrize(
    ("raw", "complaint"),
    [
        ("{not json", "not valid JSON"),
        ("[1, 2]", "JSON object"),
        ('{"seq": 1, "t_client": 0, "left": {"pose": {"position": [NaN, 0, 0], "quaternion": [0, 0, 0, 1]}, '
         '"buttons": {"grip": true, "trigger": 0}}}', "left.pose.position.0: Input should be a finite number"),
        ('{"seq": 1, "t_client": 0, "left": {"pose": {"position": [Infinity, 0, 0], "quaternion": [0, 0, 0, 1]}, '
         '"buttons": {"grip": true, "trigger": 0}}}', "finite"),
    ],
)
def test_malformed_text_is_refused_with_a_message(raw: str, complaint: str) -> None:
    with pytest.raises(MalformedTeleopMessage) as err:
        parse_teleop_message(raw)
    assert complaint in str(err.value)


@pytest.mark.parametrize(
    ("path", "value", "complaint"),
    [
        (["left", "pose", "position"], [0.1, 1.2], "left.pose.position"),
        (["left", "pose", "quaternion"], [0.0, 0.0, 0.0, 0.0], "unit norm"),
        (["left", "pose", "quaternion"], [0.0, 0.0, 0.0, 2.0], "unit norm"),
        (["left", "buttons", "trigger"], 1.5, "left.buttons.trigger"),
        (["left", "buttons", "trigger"], "0.5", "left.buttons.trigger"),
        (["left", "buttons", "grip"], 1, "left.buttons.grip"),
        (["left", "buttons", "extra"], True, "extra"),
        (["seq"], -1, "seq"),
        (["seq"], "7", "seq"),
        (["type"], "pose", "type"),
        (["left"], None, "at least one of 'left' and 'right'"),
    ],
)
def test_invalid_fields_are_refused_naming_the_field(path, value, complaint) -> None:
    with pytest.raises(MalformedTeleopMessage) as err:
        parse_teleop_message(with_change(path, value))
    assert complaint in str(err.value)


def test_schema_documents_every_button() -> None:
    schema = json.dumps(teleop_message_schema())
    for name in ("grip", "trigger", "a_x", "b_y", "quaternion", "t_client", "seq"):
        assert name in schema


def test_device_keeps_the_latest_good_sample_and_bad_messages_change_nothing() -> None:
    clock = iter([10.0, 10.02, 10.04, 10.06])
    device = WebXRTeleopDevice(clock=lambda: next(clock))
    assert isinstance(device, TeleopDevice) and device.latest() is None
    device.connect()
    sample = device.submit(json.dumps(GOOD))
    assert device.latest() is sample and sample.t_received == 10.0 and sample.clutch_held(Hand.LEFT)
    assert not sample.clutch_held(Hand.RIGHT)
    with pytest.raises(MalformedTeleopMessage):
        device.submit(json.dumps(with_change(["left", "buttons", "trigger"], float("nan"))))
    with pytest.raises(OutOfOrderTeleopMessage, match="greater than 7"):
        device.submit(json.dumps(with_change(["seq"], 7)))
    assert device.latest() is sample and device.rejected == 2 and device.accepted == 1
    newer = device.submit(with_change(["seq"], 8))
    assert device.latest() is newer and newer.controllers[Hand.LEFT].trigger == 0.8
    # a new connection restarts the sequence numbers
    device.disconnect()
    with pytest.raises(MalformedTeleopMessage, match="not connected"):
        device.submit(with_change(["seq"], 9))
    device.connect()
    assert device.submit(with_change(["seq"], 0)).seq == 0


def test_stale_input_while_engaged_holds_until_the_clutch_is_released_and_re_engaged() -> None:
    guard = StaleInputGuard(timeout_s=0.1)
    last = 0.0
    assert not guard.check(0.05, engaged=True, last_input_at=last)
    assert not guard.check(0.10, engaged=True, last_input_at=last)  # exactly 100 ms is still fresh
    assert guard.check(0.11, engaged=True, last_input_at=last)  # 110 ms without input: hold
    # input resumes but the clutch is still (reported) held: keep holding, re-engaging is required
    assert guard.check(0.12, engaged=True, last_input_at=0.12)
    assert guard.trips == 1
    assert not guard.check(0.13, engaged=False, last_input_at=0.13)  # released
    assert not guard.check(0.14, engaged=True, last_input_at=0.14)  # engaged again: drives
    # released with no input is never stale (the policy or a hold drives anyway)
    assert not guard.check(5.0, engaged=False, last_input_at=0.14)
    # engaged before any input arrived: hold
    assert StaleInputGuard().check(0.0, engaged=True, last_input_at=None)
    with pytest.raises(InvalidInput, match="timeout_s"):
        StaleInputGuard(timeout_s=0.0)


def _buttons(grip=False, a_x=False, b_y=False, hand=Hand.RIGHT, seq=0):
    return TeleopSample({hand: ControllerState(SE3.identity(), grip, 0.0, a_x, b_y)}, seq, 0.0, 0.0)


def test_button_edges_become_arbitration_events() -> None:
    # the station's own path: TeleopInput, the loop's human input, on a device that counts nothing
    from rac_core.arbitration import Phase
    from rac_core.station import TeleopInput

    device = HeldSample()
    human = TeleopInput(device, stale_after_s=0.1)
    human.begin_episode(None, None)

    def edges(sample: TeleopSample | None, now: float = 0.0) -> list[Event]:
        device.sample = sample
        return human.events(Phase.POLICY, None, None, now=now)

    assert edges(None) == []
    assert edges(_buttons(grip=True)) == [Event.CLUTCH_ENGAGE]
    assert edges(_buttons(grip=True)) == []  # held: no repeat
    assert edges(_buttons(grip=True, a_x=True)) == [Event.MARK_CORRECTING]
    assert edges(_buttons(grip=True, a_x=True)) == []
    assert edges(_buttons(grip=False)) == [Event.CLUTCH_RELEASE]
    assert edges(_buttons(grip=False, b_y=True, hand=Hand.LEFT)) == [Event.END_INTERVENTION]
    # stale input while engaged: one release, and no engagement until the grip is really released
    assert edges(_buttons(grip=True)) == [Event.CLUTCH_ENGAGE]
    assert edges(_buttons(grip=True), now=0.2) == [Event.CLUTCH_RELEASE]  # 200 ms without a newer sample
    assert edges(_buttons(grip=True)) == []
    assert edges(_buttons(grip=False)) == []
    assert edges(_buttons(grip=True)) == [Event.CLUTCH_ENGAGE]


def test_buttons_held_when_the_episode_starts_must_be_released_first() -> None:
    from rac_core.arbitration import Phase
    from rac_core.station import TeleopInput

    device = HeldSample()
    device.sample = _buttons(grip=True, a_x=True, b_y=True)
    human = TeleopInput(device)
    human.begin_episode(None, None)
    assert human.events(Phase.POLICY, None, None, now=0.0) == []
    device.sample = _buttons()
    assert human.events(Phase.POLICY, None, None, now=0.0) == []
    device.sample = _buttons(grip=True, a_x=True, b_y=True)
    assert human.events(Phase.POLICY, None, None, now=0.0) == [
        Event.CLUTCH_ENGAGE, Event.MARK_CORRECTING, Event.END_INTERVENTION]


class NewSampleEveryRead(HeldSample):
    """A device whose sample changes on every read: the right controller 1 mm further along x each time."""

    reads = 0

    def latest(self) -> TeleopSample:
        self.reads += 1
        pose = SE3.from_translation([0.001 * self.reads, 1.0, 0.0])
        grip = self.reads > 1  # released when the episode starts, held from the first tick on
        return TeleopSample({Hand.RIGHT: ControllerState(pose, grip, 0.0, False, False)}, self.reads, 0.0, 0.0)


def test_events_and_action_of_one_tick_see_the_same_sample() -> None:
    from rac_core.arbitration import Phase
    from rac_core.station import TeleopInput

    device = NewSampleEveryRead()
    human = TeleopInput(device)
    human.begin_episode(None, None)
    commanded = np.array([0.4, 0.2, 0.2, 0, 0, 0, 0.0, 0.4, -0.2, 0.2, 0, 0, 0, 0.0])
    start = commanded.copy()
    ticks = 10
    for tick in range(ticks):
        events = human.events(Phase.POLICY if tick == 0 else Phase.CORRECTION, None, None, now=0.0)
        assert events == ([Event.CLUTCH_ENGAGE] if tick == 0 else [])
        commanded = human.action(Phase.CORRECTION, None, commanded, now=0.0)
    assert device.reads == 1 + ticks  # one read when the episode starts, then one per tick
    # the arm follows the samples the ticks read: latched on the first tick's, 1 mm per tick since
    # (reading again for the action would latch on a later sample and move 2 mm per tick)
    moved = np.linalg.norm(commanded[7:10] - start[7:10])
    assert moved == pytest.approx(0.001 * (ticks - 1), abs=1e-9)


def test_a_tap_shorter_than_a_tick_is_not_lost():
    """Press and release of A/X between two control ticks still marks "correcting" once."""
    from rac_core.arbitration import Event, Phase
    from rac_core.station import TeleopInput

    device = WebXRTeleopDevice(clock=lambda: 0.0)
    device.connect()

    def msg(seq, a):
        pose = {"position": [0.0, 0.0, 0.0], "quaternion": [0.0, 0.0, 0.0, 1.0]}
        return {"seq": seq, "t_client": seq / 72, "right": {"pose": pose, "buttons": {"grip": True, "trigger": 0.0, "a_x": a}}}

    device.submit(msg(1, False))
    human = TeleopInput(device)
    human.begin_episode(None, None)
    device.submit(msg(2, True))  # tap ...
    device.submit(msg(3, False))  # ... released before the loop polls
    events = human.events(Phase.RECOVERY, None, None, now=0.0)
    assert events.count(Event.MARK_CORRECTING) == 1
    assert Event.MARK_CORRECTING not in human.events(Phase.CORRECTION, None, None, now=0.0)
    assert device.latest().a_x_presses == 1


def _vr(seq: int, z: float, grip: bool, trigger: float = 0.0, a_x: bool = False, b_y: bool = False) -> dict:
    pose = {"position": [0.0, 1.0, z], "quaternion": [0.0, 0.0, 0.0, 1.0]}
    return {"seq": seq, "t_client": seq / 72,
            "right": {"pose": pose, "buttons": {"grip": grip, "trigger": trigger, "a_x": a_x, "b_y": b_y}}}


def test_taking_over_again_after_the_policy_drove_latches_afresh():
    # HG-DAgger hands back to the policy on release, so the human action is not asked for while
    # the controller moves; the next grip must start from where the robot is, not add that motion
    from rac_core.arbitration import Phase
    from rac_core.station import TeleopInput

    device = WebXRTeleopDevice(clock=lambda: 0.0)
    device.connect()
    human = TeleopInput(device)
    held = np.array([0.4, 0.2, 0.2, 0, 0, 0, 1.0, 0.4, -0.2, 0.2, 0, 0, 0, 1.0])  # both grippers closed
    device.submit(_vr(1, 0.0, grip=False))
    human.begin_episode(None, None)
    device.submit(_vr(2, 0.0, grip=True, trigger=1.0))
    assert human.events(Phase.POLICY, None, None, now=0.0) == [Event.CLUTCH_ENGAGE]
    command = held
    for seq in range(3, 6):  # the human drives the right arm 1.5 cm
        device.submit(_vr(seq, -0.005 * (seq - 2), grip=True, trigger=1.0))
        human.events(Phase.CORRECTION, None, None, now=0.0)
        command = human.action(Phase.CORRECTION, None, command, now=0.0)
    device.submit(_vr(6, -0.015, grip=False))
    assert human.events(Phase.CORRECTION, None, None, now=0.0) == [Event.CLUTCH_RELEASE]
    for seq in range(7, 10):  # the policy drives; the operator moves the controller 15 cm meanwhile
        device.submit(_vr(seq, -0.015 - 0.05 * (seq - 6), grip=False))
        human.events(Phase.POLICY, None, None, now=0.0)
    robot_now = command.copy()
    robot_now[7:10] += [0.03, 0.0, 0.0]  # where the policy left the arm
    device.submit(_vr(10, -0.165, grip=True, trigger=0.0))  # grip again, trigger released
    assert human.events(Phase.POLICY, None, None, now=0.0) == [Event.CLUTCH_ENGAGE]
    first = human.action(Phase.CORRECTION, None, robot_now, now=0.0)
    assert np.allclose(first, robot_now)  # no jump, and the closed gripper stays closed ...
    device.submit(_vr(11, -0.165, grip=True, trigger=0.0))
    human.events(Phase.CORRECTION, None, None, now=0.0)
    assert human.action(Phase.CORRECTION, None, first, now=0.0)[13] == 1.0  # ... until the trigger picks it up



def test_a_newer_connection_replaces_the_older_and_its_grip_is_not_a_continuation():
    from rac_core.arbitration import Phase
    from rac_core.station import TeleopInput
    from rac_core.teleop import SupersededTeleopConnection

    device = WebXRTeleopDevice(clock=lambda: 0.0)
    first = device.connect()
    human = TeleopInput(device)
    human.begin_episode(None, None)
    command = np.array([0.4, 0.2, 0.2, 0, 0, 0, 0.0, 0.4, -0.2, 0.2, 0, 0, 0, 0.0])
    device.submit(_vr(1, 0.0, grip=True), first)
    assert human.events(Phase.POLICY, None, None, now=0.0) == [Event.CLUTCH_ENGAGE]
    command = human.action(Phase.RECOVERY, None, command, now=0.0)

    second = device.connect()  # another headset (or the same one, reconnected) on this station
    with pytest.raises(SupersededTeleopConnection):
        device.submit(_vr(2, 0.0, grip=True), first)  # the old one is refused ...
    device.submit(_vr(1, 0.3, grip=True), second)  # ... and the new one starts its own count, grip held
    # a held grip on another stream: the arm holds until that grip is released and pressed again
    assert human.events(Phase.RECOVERY, None, None, now=0.0) == [Event.CLUTCH_RELEASE]
    assert human.action(Phase.RECOVERY, None, command, now=0.0) is None
    device.submit(_vr(2, 0.3, grip=False), second)
    assert human.events(Phase.RECOVERY, None, None, now=0.0) == []
    device.submit(_vr(3, 0.3, grip=True), second)
    assert human.events(Phase.RECOVERY, None, None, now=0.0) == [Event.CLUTCH_ENGAGE]
    assert np.allclose(human.action(Phase.RECOVERY, None, command, now=0.0), command)  # no jump: latched afresh


# -- limits: each refusal names the rule it broke ------------------------------------------------


@pytest.mark.parametrize(
    ("path", "value", "limit", "field"),
    [
        (["left", "pose", "position"], [1e300, 0.0, 0.0], "workspace", "left.pose.position"),
        (["left", "pose", "position"], [0.0, -10.5, 0.0], "workspace", "left.pose.position"),
        (["left", "pose", "position"], [float("nan"), 0.0, 0.0], "finite", "left.pose.position.0"),
        (["left", "pose", "quaternion"], [1e300, 0.0, 0.0, 1.0], "unit_quaternion", "left.pose.quaternion"),
        (["left", "buttons", "trigger"], 1.5, "trigger_range", "left.buttons.trigger"),
        (["seq"], 2**63, "seq_range", "seq"),
        (["seq"], 2**70, "seq_range", "seq"),
        (["seq"], -1, "seq_range", "seq"),
        (["seq"], "7", "schema", "seq"),
    ],
)
def test_a_refused_message_names_the_limit_and_the_field(path, value, limit, field) -> None:
    with pytest.raises(MalformedTeleopMessage) as err:
        parse_teleop_message(json.dumps(with_change(path, value)))
    assert err.value.context["limit"] == limit and err.value.context["field"] == field, err.value.message


def test_infinity_spelled_as_a_huge_literal_is_refused_as_non_finite() -> None:
    raw = json.dumps(GOOD).replace("0.1, 1.2, -0.3", "1e400, 1.2, -0.3")  # Python reads 1e400 as inf
    with pytest.raises(MalformedTeleopMessage) as err:
        parse_teleop_message(raw)
    assert err.value.context["limit"] == "finite"


def test_a_position_just_inside_the_workspace_is_accepted() -> None:
    from rac_core.teleop import CONTROLLER_WORKSPACE_M

    edge = [CONTROLLER_WORKSPACE_M, -CONTROLLER_WORKSPACE_M, 0.0]
    assert parse_teleop_message(with_change(["left", "pose", "position"], edge)).left.pose.position == tuple(edge)


def test_sequence_numbers_are_int64_and_an_out_of_range_one_does_not_poison_the_connection() -> None:
    from rac_core.teleop import MAX_SEQ

    device = WebXRTeleopDevice()
    device.connect()
    device.submit(with_change(["seq"], 5))
    with pytest.raises(MalformedTeleopMessage, match="seq"):
        device.submit(with_change(["seq"], 2**70))
    assert device.last_seq == 5
    assert device.submit(with_change(["seq"], 6)).seq == 6  # normal numbers go on being accepted
    assert device.submit(with_change(["seq"], MAX_SEQ)).seq == MAX_SEQ  # the largest one is fine
    with pytest.raises(OutOfOrderTeleopMessage) as err:  # no wrap-around on a connection ...
        device.submit(with_change(["seq"], 0))
    assert err.value.context["limit"] == "seq_order" and "new connection" in err.value.message
    device.connect()  # ... a new connection starts over
    assert device.last_seq is None and device.submit(with_change(["seq"], 0)).seq == 0


def test_the_refusal_frame_says_what_the_clutch_was_left_doing() -> None:
    from rac_core.teleop import refusal_frame

    with pytest.raises(MalformedTeleopMessage) as err:
        parse_teleop_message(with_change(["left", "pose", "position"], [1e300, 0.0, 0.0]))
    engaged = refusal_frame(err.value, clutch_engaged=True, phase="recovery", last_seq=41)
    assert engaged["type"] == "error" and engaged["status"] == 422
    assert (engaged["limit"], engaged["field"], engaged["clutch"], engaged["phase"], engaged["last_seq"]) == (
        "workspace", "left.pose.position", "engaged", "recovery", 41)
    assert "outside the controller workspace" in engaged["message"]
    assert "clutch stays engaged, holding the last accepted pose" in engaged["message"]
    released = refusal_frame(err.value, clutch_engaged=False, phase="policy", last_seq=None)
    assert released["clutch"] == "released" and "clutch stays released" in released["message"]
    json.dumps(engaged, allow_nan=False)  # a strict JSON frame
