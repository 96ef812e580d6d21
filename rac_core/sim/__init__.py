"""MuJoCo simulator of the ``bimanual-assembly`` task: scene, physics, task detectors, IK, expert, cameras.

``SimBackend`` implements ``rac_core.backend.Backend``; ``ScriptedExpert`` completes or recovers
the current sub-task; ``run_episode`` runs the expert headless. Importing this package also
registers the gymnasium environment ``rac/BimanualAssembly-v0`` (see ``gym_env``) when gymnasium
is installed.
"""

from __future__ import annotations

from rac_core.sim.env import PRIVILEGED_NAMES, STATE_NAMES, SimBackend, SimConfig, Workspace
from rac_core.sim.expert import EpisodeResult, ScriptedExpert, run_episode
from rac_core.sim.task import SUBTASKS, TASK_NAME, BimanualAssemblyTask

try:  # registration is a convenience for people who bring their own learners
    from rac_core.sim import gym_env as _gym_env  # noqa: F401
except ImportError:  # pragma: no cover - gymnasium is a declared dependency
    pass

__all__ = [
    "PRIVILEGED_NAMES",
    "STATE_NAMES",
    "SUBTASKS",
    "TASK_NAME",
    "BimanualAssemblyTask",
    "EpisodeResult",
    "ScriptedExpert",
    "SimBackend",
    "SimConfig",
    "Workspace",
    "run_episode",
]
