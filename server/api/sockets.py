"""What the station websockets share, so that watching a station costs its control loop nothing.

- :class:`StateFeed`: the loop publishes one snapshot per tick (``StationLoop.snapshot()``, a
  reference swapped under its lock, never waited on by the loop). The feed turns the latest one
  into the ``/ws/station`` frame (with the round's budget, read from the database) at most
  ``hz`` times a second *per station*, however many sockets read it, and every socket takes the
  newest frame at its own pace: a slow reader skips frames for itself only. Before it, each
  socket built its own state, with its own database query, ten times a second: 100 sockets of an
  operator not even assigned to the station took the loop from 60 to 38 Hz. The round's budget
  in the frame is read from the database at most once per ``FEED_BUDGET_MAX_AGE_S`` (and at once
  after the station starts or files an episode): read on every rebuild, that query was nearly all
  of the CPU time the sockets took from the control loop's core.
- :class:`ObserverSlots`: caps on the open ``/ws/station`` sockets per user and per station
  (``Settings.observers_per_user``, ``observers_per_station``); past a cap a socket is refused
  (``TooManyObservers``, closed with 4429 and the reason).
- :class:`MessageRate`: a token bucket per ``/ws/teleop`` socket (``Settings.teleop_max_hz``,
  above a headset's frame rate): a message past it is answered with a ``rate`` error frame
  without being parsed, and counted.
"""

from __future__ import annotations

import json
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import TYPE_CHECKING, Any

from rac_core.teleop import TeleopLimit
from server.api.auth import Principal

if TYPE_CHECKING:
    from server.station.service import StationService

OBSERVER_CLOSE_CODE = 4429  # 4000 + HTTP 429 Too Many Requests
TELEOP_BURST_S = 0.25  # a teleop socket may send this many seconds' worth of messages at once (s)
# how old the round's budget in a /ws/station frame may be (s): changes made elsewhere than the
# station (another station or process, a supervisor) show within it; the station's own at once
FEED_BUDGET_MAX_AGE_S = 1.0


class StateFeed:
    """The latest ``/ws/station`` frame of one station, rebuilt at most ``hz`` times a second.

    :meth:`latest` never waits: while one reader rebuilds the frame, the others get the one
    before. Thread-safe (readers call it from worker threads).
    """

    def __init__(self, service: StationService, hz: float, clock: Callable[[], float] = time.monotonic) -> None:
        self.service = service
        self.period_s = 1.0 / hz  # the least time between two rebuilt frames (s)
        self._clock = clock
        self._lock = threading.Lock()  # held while one reader rebuilds
        self._version = 0
        self._text = ""
        self._built_at = -float("inf")
        self.builds = 0  # frames built so far (however many sockets read them)

    def fresh(self) -> tuple[int, str] | None:
        """``(version, frame)`` if the frame is younger than a period, else None (then call :meth:`latest`)."""
        if self._version and self._clock() - self._built_at < self.period_s:
            return self._version, self._text
        return None

    def latest(self) -> tuple[int, str]:
        """``(version, frame)``: the newest frame, rebuilt first if it is a period old and nobody is at it."""
        if self.fresh() is None:
            # the first frame is waited for (there is none to give yet); a later one never is
            if self._lock.acquire(blocking=not self._version):
                try:
                    if self.fresh() is None:
                        state = self.service.state(budget_max_age_s=FEED_BUDGET_MAX_AGE_S)
                        self._text = json.dumps({"type": "state", **state.__dict__}, default=str)
                        self._built_at = self._clock()
                        self._version += 1
                        self.builds += 1
                finally:
                    self._lock.release()
        return self._version, self._text


class TooManyObservers(Exception):
    """A ``/ws/station`` socket past a cap; the message says which and how to get under it."""


def _holder(principal: Principal) -> str:
    return f"user {principal.user_id}" if principal.user_id is not None else principal.name


class ObserverSlots:
    """The open ``/ws/station`` sockets, counted per user and per station, and each station's feed."""

    def __init__(self, per_user: int, per_station: int, hz: float) -> None:
        self.per_user = per_user  # sockets one user may hold open, all stations together
        self.per_station = per_station  # sockets one station serves, all users together
        self.hz = hz  # rate of every station's feed (Hz)
        self._lock = threading.Lock()
        self._by_user: Counter[str] = Counter()
        self._by_station: Counter[int] = Counter()
        self._feeds: dict[int, StateFeed] = {}

    @contextmanager
    def slot(self, station_id: int, principal: Principal) -> Iterator[None]:
        """Hold one observer slot while the block runs; :class:`TooManyObservers` past a cap."""
        user = _holder(principal)
        with self._lock:
            if self._by_user[user] >= self.per_user:
                raise TooManyObservers(
                    f"{principal.name} already has {self._by_user[user]} station streams open, the most one "
                    f"user may (RAC_OBSERVERS_PER_USER={self.per_user}); close one first")
            if self._by_station[station_id] >= self.per_station:
                raise TooManyObservers(
                    f"station {station_id} already serves {self._by_station[station_id]} streams, the most "
                    f"it may (RAC_OBSERVERS_PER_STATION={self.per_station}); try again later")
            self._by_user[user] += 1
            self._by_station[station_id] += 1
        try:
            yield
        finally:
            with self._lock:
                self._by_user[user] -= 1
                self._by_station[station_id] -= 1

    def open(self, station_id: int) -> int:
        """Open observer sockets of a station."""
        with self._lock:
            return self._by_station[station_id]

    def feed(self, service: StationService) -> StateFeed:
        """The station's feed (one per live service)."""
        with self._lock:
            feed = self._feeds.get(service.station_id)
            if feed is None or feed.service is not service:
                feed = self._feeds[service.station_id] = StateFeed(service, self.hz)
            return feed


class MessageRate:
    """A token bucket: ``hz`` messages a second on average, ``hz * burst_s`` at once."""

    def __init__(self, hz: float, burst_s: float = TELEOP_BURST_S, clock: Callable[[], float] = time.monotonic) -> None:
        self.hz = hz  # messages per second (Hz)
        self.capacity = max(1.0, hz * burst_s)  # messages
        self._clock = clock
        self._tokens = self.capacity
        self._at = clock()
        self.dropped = 0  # messages refused so far

    def take(self) -> bool:
        """True if one more message may pass now; False (and counted) if it is over the rate."""
        now = self._clock()
        self._tokens = min(self.capacity, self._tokens + (now - self._at) * self.hz)
        self._at = now
        if self._tokens >= 1.0:
            self._tokens -= 1.0
            return True
        self.dropped += 1
        return False


def rate_refusal(rate: MessageRate) -> dict[str, Any]:
    """The error frame of a teleop message over the socket's rate (it was not read)."""
    return {
        "type": "error",
        "status": 429,
        "limit": str(TeleopLimit.RATE),
        "field": None,
        "message": f"more than {rate.hz:g} messages per second: this one was dropped unread "
                   f"({rate.dropped} so far on this connection). Nothing changed",
        "dropped": rate.dropped,
    }
