"""Bring up the simulated station that ``rac serve`` runs, and the policy each episode deploys.

The policy of an episode is the newest checkpoint registered for its experiment (hot-swapped in
between episodes by the loop), or, before any training, the weak scripted baseline so that
interventions happen for real.

``live_station`` is the one place a live station is wired (its teleop devices, the clutch's
WebXR-to-base frame, its 3D view): the sim station here, the xArm station (``robot.py``) and the
browser tests' ``webui.live.LiveStack`` all call it, so they drive the same headset frame.
``station_row`` finds (or creates) by its name the row ``rac serve``'s sim and xArm stations drive.
"""

from __future__ import annotations

import logging
import threading
from pathlib import Path
from typing import Any

import numpy as np

from rac_core.errors import NotFound
from rac_core.runtime import Policy
from server.settings import Settings
from server.station.checkpoint_policy import CheckpointPolicy, artifact_path, flow_policy
from server.station.service import StationManager, StationService
from storage.db import Database
from storage.framestore import FrameStore
from storage.repositories import checkpoints, stations

log = logging.getLogger(__name__)

SIM_STATION_NAME = "sim-1"  # the station row ``rac serve`` drives with the simulator
# WebXR ``local-floor`` axes (x right, y up, z back) in the robot base frame (x forward, y left, z up)
WEBXR_TO_BASE = np.array([[0.0, 0.0, -1.0], [-1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])


def desktop_gizmo() -> Any:
    """The desktop teleop device (``rac_core.gizmo``), its poses given in the WebXR axes the clutch
    maps to the base, so the gizmo and a headset move the arms the same way."""
    from rac_core.gizmo import GizmoTeleopDevice
    from rac_core.se3 import SO3

    return GizmoTeleopDevice(headset_to_base=SO3.from_matrix(WEBXR_TO_BASE))


def live_station(
    station_id: int,
    db: Database,
    store: FrameStore,
    backend: Any,
    manager: StationManager,
    *,
    policy_for: Any,
    max_episode_s: float,
    gizmo: Any = None,
    view: Any = None,
) -> StationService:
    """Start the live station of ``backend`` for row ``station_id`` and add it to ``manager``.

    Wired as every live station is: the WebXR device and the desktop ``gizmo`` (default: a new
    ``desktop_gizmo()``; read it back as ``service.devices["gizmo"]``), the clutch mapping WebXR
    ``local-floor`` axes to the robot base (``WEBXR_TO_BASE``), ``view`` for the 3D view (a sim's
    ``SimRobotView``; None on a robot). ``policy_for``: experiment id -> the episode's policy. The
    backend is closed if the station cannot be added.
    """
    from rac_core.clutch import ClutchConfig
    from rac_core.se3 import SO3

    service = StationService(station_id, db, store, backend, policy_for=policy_for, max_episode_s=max_episode_s,
                             extra_devices={"gizmo": gizmo if gizmo is not None else desktop_gizmo()},
                             clutch=ClutchConfig(headset_to_base=SO3.from_matrix(WEBXR_TO_BASE)), view=view)
    try:
        manager.add(service)
    except BaseException:
        backend.close()
        raise
    return service


def station_row(db: Database, name: str, backend: str) -> int:
    """The id of the station called ``name``, created (with ``backend``) on first use."""
    with db.session() as session:
        try:
            return stations.get_station_by_name(session, name).id
        except NotFound:
            return stations.create_station(session, name=name, backend=backend).id


class CheckpointPolicies:
    """Experiment id -> policy: the newest checkpoint (loaded once, cached), else a fallback."""

    def __init__(self, db: Database, artifacts_dir: Path, fallback, device: str = "cpu") -> None:
        self.db = db
        self.artifacts_dir = Path(artifacts_dir)
        self.fallback = fallback  # () -> Policy used before any checkpoint exists
        self.device = device
        self._lock = threading.Lock()
        self._cache: dict[int, Policy] = {}
        self._fallback: Policy | None = None

    def __call__(self, experiment_id: int) -> Policy | None:
        with self.db.session() as session:
            ckpt = checkpoints.newest_checkpoint(session, experiment_id)
            ckpt_id, ckpt_path = (ckpt.id, ckpt.path) if ckpt is not None else (None, None)
        with self._lock:
            if ckpt_id is None:
                if self._fallback is None:
                    self._fallback = self.fallback()
                return self._fallback
            if ckpt_id not in self._cache:
                policy = flow_policy(artifact_path(self.artifacts_dir, ckpt_path), ckpt_id, device=self.device)
                self._cache = {ckpt_id: CheckpointPolicy(policy, ckpt_id)}
            return self._cache[ckpt_id]


def start_sim_station(
    settings: Settings, db: Database, store: FrameStore, manager: StationManager, *, gizmo: Any = None
) -> StationService:
    """Create (or reuse) the ``sim-1`` station row and start a live simulated station for it.

    ``gizmo``: the desktop teleop device the console drives (default: ``desktop_gizmo()``).
    """
    from rac_core.backend import CAMERA_NAMES
    from rac_core.scripted_policies import WeakExpertPolicy
    from rac_core.sim.env import SimBackend, SimConfig
    from rac_core.sim_view import SimRobotView

    station_id = station_row(db, SIM_STATION_NAME, "sim")
    backend = SimBackend(SimConfig(
        control_hz=settings.control_hz,
        cameras=CAMERA_NAMES,
        image_size=(settings.camera_height, settings.camera_width),
        episode_seconds=settings.max_episode_s,
    ))
    policies = CheckpointPolicies(db, settings.artifacts_dir, fallback=lambda: WeakExpertPolicy(backend))
    service = live_station(station_id, db, store, backend, manager, policy_for=policies,
                           max_episode_s=settings.max_episode_s, gizmo=gizmo, view=SimRobotView(backend))
    log.info("simulated station %s (id %s) is live", SIM_STATION_NAME, station_id)
    return service
