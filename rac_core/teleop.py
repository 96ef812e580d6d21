"""Teleoperation input: the device interface, the ``/ws/teleop`` message schema and the stale-input guard.

A browser (WebXR page on a VR headset, or a desktop stand-in) sends one JSON message per
animation frame on ``/ws/teleop``::

    {
      "type": "teleop",
      "seq": 1042,                      # strictly increasing per connection
      "t_client": 1765540000.123,       # sender's clock, seconds
      "left":  {"pose": {"position": [x, y, z], "quaternion": [qx, qy, qz, qw]},
                "buttons": {"grip": true, "trigger": 0.8, "a_x": false, "b_y": false}},
      "right": null                     # a controller that is not tracked
    }

Poses are in the headset's reference space (metres; quaternion scalar-last, as WebXR gives it).
Buttons: ``grip`` held = clutch engaged (the human drives that arm); ``trigger`` in [0, 1] =
gripper command (0 open, 1 closed); ``a_x`` = "recovered, now correcting"; ``b_y`` = "end
intervention". The JSON schema is :func:`teleop_message_schema`.

Limits (each refusal names one, :class:`TeleopLimit`, and changes nothing: the station keeps the
last accepted sample, so an engaged clutch holds that pose, and releases as for any silence after
``STALE_AFTER_S`` without a valid message):

- every number finite (``NaN``, ``Infinity`` and ``1e400``, which JSON readers turn into infinity,
  are refused); a controller position within the controller workspace, a box of
  ``CONTROLLER_WORKSPACE_M`` metres either way of the reference space's origin on every axis (room
  scale; ``1e300`` is no place a hand can be); a unit quaternion; a trigger in [0, 1];
- ``seq`` an int64, ``0 <= seq <= MAX_SEQ`` (2^63 - 1), strictly increasing per connection.
  There is no wrap-around (at 90 messages a second int64 lasts 3 billion years): a number past
  ``MAX_SEQ`` is refused and leaves the last accepted number as it was, so the connection goes on.
  A sender that starts counting again (a reloaded page, a counter reset) opens a new connection:
  numbers start over with each connection, and on the same one a lower number is refused.
"""

from __future__ import annotations

import dataclasses

import json
import math
import threading
import time
from abc import ABC, abstractmethod
from collections.abc import Mapping
from dataclasses import dataclass
from enum import StrEnum
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator
from pydantic_core import PydanticCustomError

from rac_core.errors import Conflict, InvalidInput
from rac_core.se3 import SE3, SO3

STALE_AFTER_S = 0.100  # seconds without a message while engaged before the robot holds
QUATERNION_NORM_TOLERANCE = 0.05  # accepted deviation of |q| from 1 before a pose is refused
MAX_MESSAGE_CHARS = 64 * 1024  # a controller message is about 400 characters; anything this long is refused unread
CONTROLLER_WORKSPACE_M = 10.0  # metres from the reference space's origin a controller may be, per axis
MAX_SEQ = 2**63 - 1  # sequence numbers are int64


class Hand(StrEnum):
    """Which controller, and which arm it drives (left controller drives the left arm)."""

    LEFT = "left"
    RIGHT = "right"


class TeleopLimit(StrEnum):
    """Which rule a refused ``/ws/teleop`` message broke (named in its error frame)."""

    SCHEMA = "schema"  # not JSON, wrong shape or type, unknown field, no controller
    MESSAGE_SIZE = "message_size"  # longer than MAX_MESSAGE_CHARS
    FINITE = "finite"  # NaN or infinity
    WORKSPACE = "workspace"  # a controller position outside CONTROLLER_WORKSPACE_M
    UNIT_QUATERNION = "unit_quaternion"  # |q| not within QUATERNION_NORM_TOLERANCE of 1
    TRIGGER_RANGE = "trigger_range"  # trigger outside [0, 1]
    SEQ_RANGE = "seq_range"  # seq outside [0, MAX_SEQ] (int64)
    SEQ_ORDER = "seq_order"  # seq not above the connection's last accepted one
    NOT_CONNECTED = "not_connected"  # the device takes no input
    BINARY = "binary"  # a binary websocket frame: messages are JSON text frames
    RATE = "rate"  # more messages per second than the socket takes (the excess is dropped unread)


class MalformedTeleopMessage(InvalidInput):
    """A ``/ws/teleop`` message that does not follow the schema; it changes nothing.

    ``context["limit"]`` is the :class:`TeleopLimit` it broke, ``context["field"]`` where (if a field).
    """


class OutOfOrderTeleopMessage(InvalidInput):
    """A message whose sequence number is not above the last accepted one; it changes nothing."""


class SupersededTeleopConnection(Conflict):
    """A message on a connection that a newer one to the same station replaced; it changes nothing."""


# -- wire schema -----------------------------------------------------------------------------

# Strict: a JSON string "0.5" or a boolean 1 is refused rather than coerced.
FiniteFloat = Annotated[float, Field(strict=True, allow_inf_nan=False)]
StrictBool = Annotated[bool, Field(strict=True)]


class PoseMessage(BaseModel):
    """A controller pose in the headset reference space."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    position: tuple[FiniteFloat, FiniteFloat, FiniteFloat] = Field(description="metres, headset frame")
    quaternion: tuple[FiniteFloat, FiniteFloat, FiniteFloat, FiniteFloat] = Field(
        description="orientation as (x, y, z, w), unit norm"
    )

    @field_validator("position")
    @classmethod
    def _in_workspace(cls, p: tuple[float, float, float]) -> tuple[float, float, float]:
        if any(abs(c) > CONTROLLER_WORKSPACE_M for c in p):
            raise PydanticCustomError(
                TeleopLimit.WORKSPACE.value,
                "position ({p}) m is outside the controller workspace: at most {limit} m from the origin per axis",
                {"p": ", ".join(f"{c:.4g}" for c in p), "limit": CONTROLLER_WORKSPACE_M},
            )
        return p

    @field_validator("quaternion")
    @classmethod
    def _unit_norm(cls, q: tuple[float, float, float, float]) -> tuple[float, float, float, float]:
        norm = math.hypot(*q)  # no overflow to inf for large components
        if abs(norm - 1.0) > QUATERNION_NORM_TOLERANCE:
            raise PydanticCustomError(TeleopLimit.UNIT_QUATERNION.value,
                                      "quaternion must have unit norm (|q| = {norm})", {"norm": f"{norm:.4g}"})
        return q

    def to_se3(self) -> SE3:
        """The pose as ``T_headset_controller``."""
        return SE3(SO3.from_xyzw(self.quaternion), self.position)


class ButtonsMessage(BaseModel):
    """Button state of one controller."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    grip: StrictBool = Field(description="clutch: held = the human drives this arm")
    trigger: FiniteFloat = Field(ge=0.0, le=1.0, description="gripper command, 0 open .. 1 closed")
    a_x: StrictBool = Field(default=False, description="A (right) / X (left): recovered, now correcting")
    b_y: StrictBool = Field(default=False, description="B (right) / Y (left): end intervention")


class ControllerMessage(BaseModel):
    """Pose and buttons of one tracked controller."""

    model_config = ConfigDict(extra="forbid")

    pose: PoseMessage
    buttons: ButtonsMessage


class TeleopMessage(BaseModel):
    """One message on ``/ws/teleop``: both controllers (null when not tracked), stamped by the client."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    type: Literal["teleop"] = "teleop"
    seq: int = Field(strict=True, ge=0, le=MAX_SEQ,
                     description="sequence number: int64, strictly increasing per connection (a new connection "
                                 "starts over; no wrap-around)")
    t_client: FiniteFloat = Field(ge=0.0, description="sender's clock when the poses were sampled, seconds")
    left: ControllerMessage | None = None
    right: ControllerMessage | None = None

    @model_validator(mode="after")
    def _at_least_one_controller(self) -> TeleopMessage:
        if self.left is None and self.right is None:
            raise ValueError("at least one of 'left' and 'right' must be present")
        return self

    def controller(self, hand: Hand) -> ControllerMessage | None:
        """The message part of one hand."""
        return self.left if hand == Hand.LEFT else self.right


def teleop_message_schema() -> dict[str, Any]:
    """The JSON schema of a ``/ws/teleop`` message (for OpenAPI / README)."""
    return TeleopMessage.model_json_schema()


def _describe(error: ValidationError) -> str:
    parts = []
    for item in error.errors():
        where = ".".join(str(p) for p in item["loc"]) or "message"
        parts.append(f"{where}: {item['msg']}")
    return "; ".join(parts)


def _limit_of(item: Any) -> TeleopLimit:
    """The limit one pydantic error item stands for."""
    kind, loc = item["type"], item["loc"]
    if kind in {limit.value for limit in TeleopLimit}:
        return TeleopLimit(kind)
    if kind in ("finite_number", "float_parsing"):
        return TeleopLimit.FINITE
    if loc[-1:] == ("seq",) and kind in ("less_than_equal", "greater_than_equal"):
        return TeleopLimit.SEQ_RANGE
    if loc[-1:] == ("trigger",) and kind in ("less_than_equal", "greater_than_equal"):
        return TeleopLimit.TRIGGER_RANGE
    return TeleopLimit.SCHEMA


def parse_teleop_message(raw: str | bytes | Mapping[str, Any]) -> TeleopMessage:
    """Validate one message; raise :class:`MalformedTeleopMessage` saying what was wrong.

    Non-finite numbers (``NaN``, ``Infinity``; Python's JSON reader accepts them), out-of-range
    triggers, non-unit quaternions, unknown fields and wrong shapes are all refused.
    """
    if isinstance(raw, (str, bytes, bytearray)):
        if len(raw) > MAX_MESSAGE_CHARS:
            raise MalformedTeleopMessage(f"message is {len(raw)} characters long; at most {MAX_MESSAGE_CHARS}",
                                         limit=TeleopLimit.MESSAGE_SIZE)
        try:
            data = json.loads(raw)
        except (ValueError, UnicodeDecodeError, RecursionError) as exc:
            raise MalformedTeleopMessage(f"message is not valid JSON: {type(exc).__name__}: {exc}",
                                         limit=TeleopLimit.SCHEMA) from None
    else:
        data = raw
    if not isinstance(data, Mapping):
        raise MalformedTeleopMessage(f"message must be a JSON object, got {type(data).__name__}",
                                     limit=TeleopLimit.SCHEMA)
    try:
        return TeleopMessage.model_validate(data)
    except ValidationError as exc:
        first = exc.errors()[0]
        raise MalformedTeleopMessage(f"invalid teleop message: {_describe(exc)}", limit=_limit_of(first),
                                     field=".".join(str(p) for p in first["loc"]) or None) from None


def refusal_frame(
    error: InvalidInput, *, clutch_engaged: bool, phase: str | None, last_seq: int | None
) -> dict[str, Any]:
    """The ``/ws/teleop`` error frame for a refused message: what was wrong, which limit, and the
    state the refusal left the station in (the message changed nothing)."""
    limit = error.context.get("limit", TeleopLimit.SCHEMA)
    if clutch_engaged:
        left = (f"the clutch stays engaged, holding the last accepted pose (released after "
                f"{STALE_AFTER_S * 1000:.0f} ms without a valid message)")
    else:
        left = "the clutch stays released"
    return {
        "type": "error",
        "status": 422,
        "limit": str(limit),
        "field": error.context.get("field"),
        "message": f"{error.message}. Nothing changed: {left}",
        "clutch": "engaged" if clutch_engaged else "released",
        "phase": phase,
        "last_seq": last_seq,
    }


# -- domain samples and the device interface -------------------------------------------------


@dataclass(frozen=True)
class ControllerState:
    """What one controller says at one instant."""

    pose: SE3  # T_headset_controller, metres
    grip: bool  # clutch held
    trigger: float  # gripper command, 0 open .. 1 closed
    a_x: bool  # "recovered, now correcting" pressed
    b_y: bool  # "end intervention" pressed


@dataclass(frozen=True)
class TeleopSample:
    """The latest input of a teleop device: the controllers that are tracked, and when it arrived."""

    controllers: Mapping[Hand, ControllerState]
    seq: int  # sender's sequence number
    t_client: float  # sender's clock, seconds
    t_received: float  # receiver's monotonic clock (time.monotonic()), seconds
    # Presses of A/X and B/Y counted by the device since it connected: a tap shorter than a
    # control tick still shows up as a count the loop has not seen yet (0: not counted).
    a_x_presses: int = 0
    b_y_presses: int = 0
    # Which input stream it came from (device and connection): a held grip that changes stream
    # is not a continuation (the station makes the operator grip again), whatever the poses say.
    source: str = ""
    # How long this input stays valid without a newer sample while engaged (None: the station's
    # stale-input timeout, STALE_AFTER_S). A stream over the network (the headset) keeps the
    # default; an in-process device whose liveness is a heartbeat (the console's gizmo) says more.
    stale_after_s: float | None = None

    @classmethod
    def from_message(cls, message: TeleopMessage, t_received: float) -> TeleopSample:
        """Convert a validated wire message."""
        controllers: dict[Hand, ControllerState] = {}
        for hand in Hand:
            part = message.controller(hand)
            if part is not None:
                b = part.buttons
                controllers[hand] = ControllerState(part.pose.to_se3(), b.grip, b.trigger, b.a_x, b.b_y)
        return cls(controllers, message.seq, message.t_client, t_received)

    def clutch_held(self, hand: Hand) -> bool:
        """Whether this hand's grip is held (an untracked controller is released)."""
        state = self.controllers.get(hand)
        return state is not None and state.grip


class TeleopDevice(ABC):
    """A source of controller poses and buttons, one per operator station (lerobot-style).

    Implementations receive input on their own thread (a websocket, a SpaceMouse driver, a
    scripted operator) and keep only the latest sample; the control loop polls it once per tick
    with :meth:`latest` and never waits.
    """

    @abstractmethod
    def connect(self) -> None:
        """Start receiving input."""

    @abstractmethod
    def disconnect(self) -> None:
        """Stop receiving input; :meth:`latest` keeps returning the last sample."""

    @property
    @abstractmethod
    def is_connected(self) -> bool:
        """Whether input is being received."""

    @abstractmethod
    def latest(self) -> TeleopSample | None:
        """The most recent sample, or None if nothing has arrived yet. Never blocks."""


class WebXRTeleopDevice(TeleopDevice):
    """The device behind ``/ws/teleop``: the websocket handler calls :meth:`submit` per message.

    A message that is malformed or out of order raises a typed error (the handler answers with an
    error frame) and leaves the latest sample untouched.
    """

    def __init__(self, clock=time.monotonic) -> None:
        self._clock = clock
        self._lock = threading.Lock()
        self._latest: TeleopSample | None = None
        self._connected = False
        self._presses = PressCounter()  # A/X and B/Y presses since creation (kept across reconnects)
        self.accepted = 0  # messages accepted
        self.rejected = 0  # messages refused (malformed or out of order)
        self._connection = 0  # number of the newest connection
        self._last_seq: int | None = None  # the newest connection's last accepted seq

    def connect(self) -> int:
        """Accept messages from a new connection, which replaces any earlier one; returns its number.

        Sequence numbers start over; messages submitted with an earlier connection's number are
        refused (:class:`SupersededTeleopConnection`).
        """
        with self._lock:
            self._connected = True
            self._last_seq = None
            self._presses.release()
            self._connection += 1
            return self._connection

    def disconnect(self) -> None:
        """Refuse further messages."""
        with self._lock:
            self._connected = False

    @property
    def is_connected(self) -> bool:
        """Whether a client is connected."""
        return self._connected

    @property
    def last_seq(self) -> int | None:
        """The newest connection's last accepted sequence number (None before its first message)."""
        with self._lock:
            return self._last_seq

    def submit(self, raw: str | bytes | Mapping[str, Any], connection: int | None = None) -> TeleopSample:
        """Validate and store one message of ``connection`` (None: the newest); return the sample it became."""
        try:
            message = parse_teleop_message(raw)
        except MalformedTeleopMessage:
            with self._lock:
                self.rejected += 1
            raise
        with self._lock:
            if not self._connected:
                self.rejected += 1
                raise MalformedTeleopMessage("teleop device is not connected", limit=TeleopLimit.NOT_CONNECTED)
            if connection is not None and connection != self._connection:
                self.rejected += 1
                raise SupersededTeleopConnection("a newer connection to this station's teleop took over")
            if self._last_seq is not None and message.seq <= self._last_seq:
                self.rejected += 1
                raise OutOfOrderTeleopMessage(
                    f"seq must be greater than {self._last_seq}, got {message.seq} (numbers start over only "
                    "on a new connection)",
                    limit=TeleopLimit.SEQ_ORDER,
                    field="seq",
                    seq=message.seq,
                    last_seq=self._last_seq,
                )
            sample = TeleopSample.from_message(message, self._clock())
            a_x, b_y = self._presses.update(buttons_held(sample))
            sample = dataclasses.replace(sample, a_x_presses=a_x, b_y_presses=b_y,
                                         source=f"webxr#{self._connection}")
            self._last_seq = message.seq
            self._latest = sample
            self.accepted += 1
            return sample

    def latest(self) -> TeleopSample | None:
        """The most recent accepted sample."""
        with self._lock:
            return self._latest


class StaleInputGuard:
    """Holds the robot when teleop input stops while the clutch is engaged.

    If no message arrived for ``timeout_s`` while engaged, the guard trips: the arm must hold its
    commanded pose, and the guard stays tripped, even when messages resume, until the operator
    releases the clutch; the next engagement then re-latches the clutch mapping, so input that
    resumes from a moved controller cannot make the robot jump.
    """

    def __init__(self, timeout_s: float = STALE_AFTER_S) -> None:
        if not timeout_s > 0:
            raise InvalidInput(f"timeout_s must be positive, got {timeout_s}")
        self.timeout_s = timeout_s  # seconds without input while engaged before tripping
        self.tripped = False
        self.trips = 0  # times the guard tripped (per episode; reset() clears it)

    def reset(self) -> None:
        """Start a new episode."""
        self.tripped = False
        self.trips = 0

    def check(self, now: float, *, engaged: bool, last_input_at: float | None,
              timeout_s: float | None = None) -> bool:
        """Return True when the arm must hold this tick. ``now``/``last_input_at`` on one monotonic clock;
        ``timeout_s`` overrides the guard's own for this input (``TeleopSample.stale_after_s``)."""
        if not engaged:
            self.tripped = False
            return False
        if self.tripped:
            return True
        if last_input_at is None or now - last_input_at > (timeout_s or self.timeout_s):
            self.tripped = True
            self.trips += 1
            return True
        return False


# -- button presses: the one rule --------------------------------------------------------------

PRESS_BUTTONS = ("a_x", "b_y")  # the buttons whose presses are events: "correcting", "end intervention"


def held(sample: TeleopSample | None, button: str) -> bool:
    """Whether ``button`` (``grip``, ``a_x``, ``b_y``) is held on any controller of ``sample`` (None: nothing yet)."""
    return sample is not None and any(getattr(c, button) for c in sample.controllers.values())


def buttons_held(sample: TeleopSample | None) -> tuple[bool, bool]:
    """Whether A/X and B/Y are held on any controller of ``sample``."""
    return held(sample, "a_x"), held(sample, "b_y")


def press_counts(sample: TeleopSample | None) -> tuple[int, int]:
    """The A/X and B/Y presses a device counted up to ``sample`` ((0, 0): none, or it counts none)."""
    return (sample.a_x_presses, sample.b_y_presses) if sample is not None else (0, 0)


def merged_press_counts(samples: list[TeleopSample]) -> tuple[int, int]:
    """The press counts of several devices together: each counts its own, so the sum grows exactly
    when one of them counted a new press, whichever device is freshest."""
    return sum(s.a_x_presses for s in samples), sum(s.b_y_presses for s in samples)


class PressCounter:
    """The one rule for A/X and B/Y presses: a sample in which a button is held, after one in which
    it was not, is one press of it.

    A device counts on every message it receives (``TeleopSample.a_x_presses``), so a tap shorter
    than a control tick is still seen; the station's :class:`ButtonPresses` counts on every tick
    for a device that counts nothing.
    """

    def __init__(self, held_now: tuple[bool, bool] = (False, False)) -> None:
        self.counts = (0, 0)  # presses of A/X and B/Y counted so far
        self._held = held_now  # buttons held in the last sample (held at the start: no press until released)

    def update(self, held_now: tuple[bool, bool]) -> tuple[int, int]:
        """Count the presses of one more sample's buttons; returns the counts."""
        self.counts = (self.counts[0] + (held_now[0] and not self._held[0]),
                       self.counts[1] + (held_now[1] and not self._held[1]))
        self._held = held_now
        return self.counts

    def release(self) -> None:
        """A new input stream: its buttons start released (the counts go on)."""
        self._held = (False, False)


class ButtonPresses:
    """The station's one detector of new A/X and B/Y presses, sample by sample (once per tick).

    Where the sample carries the device's press count of a button (nonzero), a press is a count
    beyond the last one seen, so taps between ticks count; otherwise it is a :class:`PressCounter`
    edge of the held level between ticks. :meth:`begin` starts an episode: presses counted before
    belong to earlier episodes, and a button already held must be released first.
    """

    def __init__(self) -> None:
        self._levels = PressCounter()
        self._seen = (0, 0)

    def begin(self, sample: TeleopSample | None) -> None:
        """Start from ``sample``: nothing in it is a new press."""
        self._levels = PressCounter(buttons_held(sample))
        self._seen = press_counts(sample)

    def update(self, sample: TeleopSample | None) -> tuple[bool, bool]:
        """Whether A/X and B/Y were pressed since the last sample."""
        before = self._levels.counts
        after = self._levels.update(buttons_held(sample))
        counted = press_counts(sample)
        new = tuple(c > s if c else a > b for c, s, a, b in zip(counted, self._seen, after, before, strict=True))
        self._seen = (max(self._seen[0], counted[0]), max(self._seen[1], counted[1]))
        return new[0], new[1]
