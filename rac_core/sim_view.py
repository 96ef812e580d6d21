"""The simulator's :class:`~rac_core.backend.RobotView`: the MuJoCo model, its joints, and action
targets in world coordinates.

Each arm's base frame has the world's orientation and sits at ``scene.ARM_BASES[arm]``; an action's
orientation ``r`` is the tool rotation ``exp(r) @ R_DOWN`` (see ``rac_core.sim.env``).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from rac_core.backend import ARM_ACTION_DIM, ARMS, RobotView, ToolPose, validate_action
from rac_core.se3 import SO3
from rac_core.sim import scene
from rac_core.sim.env import R_DOWN, SimBackend

TOOL_DOWN = SO3.from_matrix(R_DOWN)  # the tool's rotation at r = 0 (pointing down)


class SimRobotView(RobotView):
    """What a 3D view shows of a :class:`~rac_core.sim.env.SimBackend`.

    Called by the station loop on the control thread, between ticks, when nothing else steps the
    simulation; it only reads.
    """

    def __init__(self, backend: SimBackend) -> None:
        self._physics = backend.physics

    @property
    def model(self) -> Any:
        """The scene's ``mujoco.MjModel``."""
        return self._physics.model

    def joint_positions(self) -> np.ndarray:
        """A copy of ``qpos`` (arm and finger joints, the objects' free joints)."""
        return self._physics.data.qpos.copy()

    def tool_poses(self, action: np.ndarray) -> tuple[ToolPose, ...]:
        """World poses of the action's end-effector targets (left, right)."""
        a = validate_action(action)
        poses = []
        for i, arm in enumerate(ARMS):
            block = a[ARM_ACTION_DIM * i: ARM_ACTION_DIM * i + 6]
            position = block[:3] + scene.ARM_BASES[arm]
            wxyz = (SO3.exp(block[3:]) @ TOOL_DOWN).wxyz  # composed as quaternions: cheap on the control thread
            poses.append(ToolPose(position=tuple(float(x) for x in position), wxyz=tuple(float(x) for x in wxyz)))
        return tuple(poses)
