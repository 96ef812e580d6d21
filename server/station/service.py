"""Live stations inside the service: backend + real-time control loop thread + recorder + teleop.

:class:`StationService` is what ``rac serve`` runs for a station. API routes, websockets and the
viser console only call its methods, which post commands to the loop or read its snapshots; none
of them ever runs on the control thread or makes it wait.
"""

from __future__ import annotations

import itertools
import logging
import threading
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, fields, replace
from typing import Any

import numpy as np

from rac_core.arbitration import OPERATOR_EVENTS, ArbitrationMode, Event, TransitionResult
from rac_core.backend import Backend, Observation, RobotView
from rac_core.clutch import ClutchConfig
from rac_core.errors import Conflict, InvalidInput, NotFound, RacError
from rac_core.frame import Frame
from rac_core.runtime import Policy
from rac_core.station import (
    LIVE_EPISODE_LIMIT_S,
    EpisodeSpec,
    StationConfig,
    StationLoop,
    StationSnapshot,
    Subscriber,
    TeleopInput,
    TickRecord,
)
from rac_core.teleop import TeleopDevice, WebXRTeleopDevice, merged_press_counts
from rac_core.vocabulary import MAX_INT32, EpisodeMode, EpisodeStatus, Outcome, Protocol
from server.station.checkpoint_policy import checkpoint_id_of
from server.station.recorder import EpisodeRecorder, FinishedEpisode
from server.station.window import LoopWindow
from storage.db import Database
from storage.framestore import FrameStore
from storage.repositories import budget

EVENT_WAIT_S = 1.0  # how long an API call waits for the loop to consume its event (s)
IDLE_FRAME_WAIT_S = 10.0  # how long start() waits for the cameras' first frame of the idle scene (s)
VIEW_FIELDS = ("tool_poses", "joint_positions")  # snapshot fields only a 3D view draws: not in the API's station state

log = logging.getLogger(__name__)


def arbitration_mode(protocol: Protocol, episode_mode: EpisodeMode) -> ArbitrationMode:
    """The station mode for an episode of ``episode_mode`` in an experiment of ``protocol``."""
    if episode_mode == EpisodeMode.DEMO:
        return ArbitrationMode.DEMO
    if episode_mode == EpisodeMode.EVAL:
        return ArbitrationMode.EVAL
    if protocol == Protocol.DAGGER:
        # the oracle drives the simulator's expert in forks of the simulator: no person can, so a live
        # station refuses it rather than record RaC episodes into a dagger round
        raise Conflict("a dagger round is labelled by the simulator's scripted expert, not at a station: "
                       "collect it with rac collect")
    return ArbitrationMode.HG_DAGGER if protocol == Protocol.HG_DAGGER else ArbitrationMode.RAC


class LatestFrame(Subscriber):
    """Keeps a reference to the newest tick's frame and observation for the UI publisher (no copy
    on the loop thread)."""

    def __init__(self) -> None:
        self.frame: Frame | None = None  # the newest tick's frame (its action, sub-task, times)
        self.observation: Observation | None = None
        self.seq = 0

    def on_episode_start(self, spec: EpisodeSpec, first: Observation) -> None:
        self.observation = first
        self.seq += 1

    def show_idle(self, observation: Observation) -> None:
        """Show ``observation`` while no episode has run yet (no tick record goes with it)."""
        self.frame = None
        self.observation = observation
        self.seq += 1

    def on_step(self, record: TickRecord) -> None:
        self.frame = record.frame
        self.observation = record.observation
        self.seq += 1


@dataclass
class StationState:
    """A station's live state as the API and the state stream report it."""

    station_id: int
    snapshot: dict[str, Any]
    round_id: int | None
    budget: dict[str, Any] | None
    teleop: dict[str, Any]
    last_episode: dict[str, Any] | None


class StationService:
    """One live station: its backend, control loop thread, recorder and teleop devices."""

    def __init__(
        self,
        station_id: int,
        db: Database,
        store: FrameStore,
        backend: Backend,
        *,
        policy_for: Callable[[int], Policy | None] | None = None,
        control_hz: float | None = None,
        max_episode_s: float = LIVE_EPISODE_LIMIT_S,
        extra_devices: dict[str, TeleopDevice] | None = None,
        clutch: ClutchConfig | None = None,
        view: RobotView | None = None,
    ) -> None:
        self.station_id = station_id
        self.db = db
        self.store = store
        self.backend = backend
        self.policy_for = policy_for  # experiment id -> the policy its next episode should run
        self.teleop = WebXRTeleopDevice()
        self.teleop.connect()
        self.devices: dict[str, TeleopDevice] = {"webxr": self.teleop, **(extra_devices or {})}
        self.human = TeleopInput(_AnyDevice(self.devices), clutch)
        self.recorder = EpisodeRecorder(db, store, backend=backend)  # tracks milestones on a sim
        self.latest = LatestFrame()
        hz = control_hz or backend.control_hz
        self.loop = StationLoop(
            backend,
            human=self.human,
            config=StationConfig(control_hz=hz, realtime=True, max_episode_s=max_episode_s),
            subscribers=[self.recorder, self.latest],
            view=view,  # the loop's snapshots then carry the robot's joints and tool poses
        )
        self.window = LoopWindow(self.loop.stats)  # the last minute's timing, for the supervisor's page
        self.loop.subscribers.append(self.window)
        self._lock = threading.Lock()
        self._round_id: int | None = None
        self._policy_key: object = None
        self._checkpoint_id: int | None = None  # the registered checkpoint the loop's policy comes from
        self.last_finished: FinishedEpisode | None = None
        # the round's budget as last read, keyed by (round, epoch): an episode this station starts or
        # files takes a new epoch (its budget changed), so a reused read is never older than that
        self._epochs = itertools.count()  # next() is atomic: the API's and the recorder's threads both bump
        self._budget_epoch = next(self._epochs)
        self._budget_read: tuple[tuple[int, int], float, dict[str, Any] | None] | None = None  # key, when, summary
        self.budget_reads = 0  # budget summaries read from the database by state() so far
        self.recorder.on_finished.append(self._on_finished)
        self.swaps: list[tuple[float, str]] = []  # (time, policy name) of every hot swap
        self.loop.on_policy_swap.append(lambda name: self.swaps.append((time.time(), name)))

    # -- lifecycle ---------------------------------------------------------------------------------
    def start(self) -> None:
        """Connect the backend, show the scene as it stands (before any episode), start the loop thread."""
        if not self.backend.is_connected:
            self.backend.connect()
        self._show_idle_scene()
        self.loop.start()

    def _show_idle_scene(self) -> None:
        # Rendered here, on the caller's thread and before the loop thread exists, so the control
        # loop never waits for it and nothing else touches the backend meanwhile. Without it the
        # camera views stay black until the first episode starts.
        if not self.backend.camera_names:
            return
        deadline = time.monotonic() + IDLE_FRAME_WAIT_S
        try:
            obs = self.backend.observe()
            while not obs.images and time.monotonic() < deadline:  # frames arrive asynchronously
                time.sleep(0.02)
                obs = self.backend.observe()
        except RacError:
            log.exception("station %s: no idle frame", self.station_id)
            return
        if obs.images:
            self.latest.show_idle(obs)
        else:
            log.warning("station %s: the cameras sent no frame within %.0f s", self.station_id, IDLE_FRAME_WAIT_S)

    def stop(self) -> None:
        """Abort a running episode, stop the loop, file what was recorded, release the backend."""
        self.loop.stop()
        self.recorder.wait_idle(30)
        self.backend.close()

    @property
    def view(self) -> RobotView | None:
        """The robot's model for a 3D view (its joints and tool poses are in the loop's snapshots)."""
        return self.loop.view

    @property
    def round_id(self) -> int | None:
        """The round the station's current (or last) episode records into."""
        return self._round_id

    def _on_finished(self, finished: FinishedEpisode) -> None:
        # filed (and charged): a budget read before is stale; bumped first, so that whoever sees
        # the filed episode also sees its budget
        self._budget_epoch = next(self._epochs)
        self.last_finished = finished

    # -- commands ------------------------------------------------------------------------------------
    def start_episode(
        self, round_id: int, *, mode: EpisodeMode, operator_id: int | None, seed: int | None = None
    ) -> int:
        """Create the episode row in ``round_id`` and start it on the loop; returns its id.

        Conflict if an episode is running here, the round is not collecting or refuses the mode.
        """
        with self._lock:
            if self.loop.busy or self.loop.snapshot().running:
                raise Conflict(f"station {self.station_id} is already running an episode")
            held = self.backend.hold_reason()
            if held is not None:
                raise Conflict(f"station {self.station_id} is held: {held}", held=held)
            self.recorder.wait_idle(30)
            with self.db.session() as session:
                rnd = budget.get_round(session, round_id)
                protocol = rnd.experiment.protocol
                experiment_id = rnd.experiment_id
            arb = arbitration_mode(protocol, mode)
            if arb != ArbitrationMode.DEMO:
                policy = self.policy_for(experiment_id) if self.policy_for else None
                if policy is not None:
                    key = (checkpoint_id_of(policy), policy.metadata.name)
                    if key != self._policy_key:
                        self.loop.swap_policy(policy)  # takes effect at this episode's start
                        self._policy_key = key
                        self._checkpoint_id = key[0]
                elif self.loop.policy_name is None:
                    raise Conflict("no policy is available for this experiment yet")
            seed = int(seed if seed is not None else np.random.default_rng().integers(MAX_INT32 + 1))
            with self.db.session() as session:
                episode = budget.start_episode(
                    session, round_id, mode=mode, station_id=self.station_id, operator_id=operator_id, seed=seed,
                    initial_config={"protocol": protocol.value, "policy": self.loop.policy_name},
                    policy_checkpoint_id=None if arb == ArbitrationMode.DEMO else self._checkpoint_id,
                )
                episode_id = episode.id
            self._round_id = round_id
            self._budget_epoch = next(self._epochs)  # one more episode recording in the round
            try:
                self.loop.start_episode(EpisodeSpec(mode=arb, seed=seed, episode_id=episode_id))
            except Conflict:
                with self.db.session() as session:  # the row must not stay "recording" forever
                    budget.finish_episode(session, episode_id, outcome=Outcome.FAILURE, progress=0, length=0,
                                          human_frames=0, intervened=False, status=EpisodeStatus.ABORTED)
                self._budget_epoch = next(self._epochs)
                raise
            return episode_id

    def resume(self) -> None:
        """The operator's Resume: let a held robot move again (between episodes only).

        Conflict while an episode runs, or with the controller's reason when it refuses (e.g. the
        emergency stop is still pressed); the robot then stays held.
        """
        with self._lock:
            if self.loop.busy or self.loop.snapshot().running:
                raise Conflict(f"station {self.station_id} is running an episode: resume between episodes")
            try:
                self.backend.resume()
            except RacError as exc:
                raise Conflict(f"station {self.station_id} stays held: {exc}", held=str(exc)) from None

    def request(self, event: Event) -> TransitionResult:
        """Apply an arbitration event at the next tick and return what happened to it."""
        if not self.loop.snapshot().running:
            raise Conflict(f"station {self.station_id} has no episode running")
        future = self.loop.request(Event(event))
        try:
            return future.result(timeout=EVENT_WAIT_S)
        except TimeoutError:
            raise Conflict("the control loop did not take the event in time") from None

    def state(self, *, budget_max_age_s: float = 0.0) -> StationState:
        """Snapshot, budget of the current round, teleop counters and the last filed episode.

        ``budget_max_age_s``: the round's budget may be one read from the database at most this
        long ago (s; 0: read it now). A read from before this station started or filed its latest
        episode is never reused, so only changes made elsewhere (another station or process, a
        supervisor) can show that much later. The ``/ws/station`` feed rebuilds its frame ten
        times a second and the query was nearly all of a rebuild's CPU time.
        """
        snap: StationSnapshot = self.loop.snapshot()
        summary = self._budget(budget_max_age_s)
        last = None
        if self.last_finished is not None:
            f = self.last_finished
            last = {
                "episode_id": f.episode_id,
                "outcome": f.summary.outcome.value,
                "aborted": f.summary.aborted,
                "progress": f.summary.progress,
                "milestone": f.milestone,
                "length": f.committed_frames,
                "human_frames": f.summary.human_frames,
                "charged": f.charged,
                "error": f.error,
            }
        return StationState(
            station_id=self.station_id,
            snapshot={f.name: getattr(snap, f.name) for f in fields(snap) if f.name not in VIEW_FIELDS},
            round_id=self._round_id,
            budget=summary,
            teleop={"connected": self.teleop.is_connected, "accepted": self.teleop.accepted,
                    "rejected": self.teleop.rejected, "stale_trips": self.human.guard.trips},
            last_episode=last,
        )

    def _budget(self, max_age_s: float) -> dict[str, Any] | None:
        """The current round's budget summary (a copy), read again unless a read of this round and
        epoch is younger than ``max_age_s``; None without a round (or when it is gone)."""
        round_id = self._round_id
        if round_id is None:
            return None
        key = (round_id, self._budget_epoch)  # taken before the query: a bump meanwhile makes it stale
        read = self._budget_read
        now = time.monotonic()
        if read is not None and read[0] == key and now - read[1] < max_age_s:
            return None if read[2] is None else dict(read[2])
        with self.db.session() as session:
            try:
                summary = asdict(budget.budget_summary(session, round_id))
            except NotFound:
                summary = None
        self.budget_reads += 1
        self._budget_read = (key, now, summary)
        return None if summary is None else dict(summary)


class _AnyDevice(TeleopDevice):
    """Several teleop devices (VR page, desktop gizmo) behind one: the freshest sample wins."""

    def __init__(self, devices: dict[str, TeleopDevice]) -> None:
        self.devices = devices

    def connect(self) -> None:
        for d in self.devices.values():
            d.connect()

    def disconnect(self) -> None:
        for d in self.devices.values():
            d.disconnect()

    @property
    def is_connected(self) -> bool:
        return any(d.is_connected for d in self.devices.values())

    def latest(self):
        samples = [s for s in (d.latest() for d in self.devices.values()) if s is not None]
        if not samples:
            return None
        newest = max(samples, key=lambda s: s.t_received)
        if len(samples) == 1:
            return newest
        # the station compares press counts between ticks, so whichever device is freshest must
        # not make another's earlier presses look new (or hide them)
        a_x, b_y = merged_press_counts(samples)
        return replace(newest, a_x_presses=a_x, b_y_presses=b_y)


class StationNotLive(Conflict):
    """The station is registered but not running in this server process (HTTP 409: the station
    exists, its state refuses the request; an unknown station id is a NotFound, 404)."""


class StationManager:
    """The live stations of this process, by station id."""

    def __init__(self) -> None:
        self._stations: dict[int, StationService] = {}

    def add(self, service: StationService) -> None:
        """Register (and start) a live station."""
        if service.station_id in self._stations:
            raise Conflict(f"station {service.station_id} is already live")
        service.start()
        self._stations[service.station_id] = service

    def get(self, station_id: int) -> StationService:
        """The live station, or StationNotLive when it is not running in this process (whether the
        station is registered at all is the database's question: ask it first)."""
        service = self._stations.get(station_id)
        if service is None:
            raise StationNotLive(f"station {station_id} is not live in this server", station_id=station_id)
        return service

    def ids(self) -> list[int]:
        """Ids of the live stations."""
        return sorted(self._stations)

    def stop_all(self) -> None:
        """Stop every live station."""
        for service in self._stations.values():
            service.stop()
        self._stations.clear()


def validate_event_name(name: str) -> Event:
    """An operator event by name, or InvalidInput listing the allowed ones."""
    try:
        event = Event(name)
    except ValueError:
        event = None
    if event not in OPERATOR_EVENTS:
        raise InvalidInput(f"event must be one of {sorted(e.value for e in OPERATOR_EVENTS)}, got {name!r}",
                           field="event")
    return event
