"""Differential inverse kinematics of one arm with Pinocchio, built from the scene's own MJCF.

Each iteration solves the damped least-squares step

    dq = J^T (J J^T + lambda^2 I)^-1 e  +  (I - J^+ J) k_null (q_home - q)

where ``e = [p* - p, log3(R* R^T)]`` is the tool-centre-point error in the arm's base frame,
``J`` the frame Jacobian in base-aligned coordinates, and the null-space term keeps the
redundant 7th degree of freedom near the home posture. Steps are clamped in size and the
result in the joint limits.
"""

from __future__ import annotations

import os
import tempfile
from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from rac_core.se3 import vector_norm
from rac_core.sim import scene

try:  # the LAPACK kernel behind np.linalg.inv (same result), without its error-state set-up per call
    from numpy.linalg._umath_linalg import inv as _lapack_inv
except ImportError:  # pragma: no cover - a numpy without that private module
    _lapack_inv = None


def _inv(a: np.ndarray) -> np.ndarray:
    """``np.linalg.inv(a)`` of a well-conditioned float64 matrix (the damped ``J J^T``)."""
    return np.linalg.inv(a) if _lapack_inv is None else _lapack_inv(a, signature="d->d")


@dataclass(frozen=True)
class IKConfig:
    """Settings of the damped least-squares solver."""

    damping: float = 1e-3  # lambda of the damped pseudo-inverse (m or rad)
    null_gain: float = 0.05  # pull of the null-space posture task towards home (1 / iteration)
    max_step: float = 0.25  # largest joint change per iteration (rad)
    tol_pos: float = 2e-4  # position tolerance to stop iterating (m)
    tol_rot: float = 2e-3  # rotation tolerance to stop iterating (rad)
    limit_margin: float = 1e-3  # distance kept from the joint limits (rad)


class ArmIK:
    """Kinematics of one arm in its robot base frame: FK, Jacobian and damped least-squares IK."""

    def __init__(self, arm: str = "left", config: IKConfig | None = None) -> None:
        self.arm = arm
        self.config = config or IKConfig()
        fd, path = tempfile.mkstemp(suffix=".xml", prefix=f"rac_{arm}_arm_")
        try:
            with os.fdopen(fd, "w") as f:
                f.write(scene.arm_mjcf(arm))
            self.model = pin.buildModelFromMJCF(path)
        finally:
            os.unlink(path)
        self.data = self.model.createData()
        self.frame_id = self.model.getFrameId(f"{arm}_tcp")
        m = self.config.limit_margin
        self.lower = np.asarray(self.model.lowerPositionLimit) + m
        self.upper = np.asarray(self.model.upperPositionLimit) - m
        self.q_home = np.asarray(scene.HOME_Q, dtype=float)
        self._damping = (self.config.damping**2) * np.eye(6)  # lambda^2 I

    def fk(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Tool centre point (position, rotation matrix) in the base frame for joints ``q``."""
        pin.framesForwardKinematics(self.model, self.data, np.asarray(q, dtype=float))
        t = self.data.oMf[self.frame_id]
        return t.translation.copy(), t.rotation.copy()

    def solve(
        self,
        pos: np.ndarray,
        rot: np.ndarray,
        q0: np.ndarray,
        max_iters: int = 50,
        max_total_step: float | None = None,
    ) -> tuple[np.ndarray, bool]:
        """Joints reaching TCP pose (``pos``, rotation matrix ``rot``) from ``q0``; and whether converged.

        ``max_total_step`` (rad) bounds how far the result may move from ``q0`` in any joint,
        which the controller uses as a joint speed limit per control period.
        """
        c = self.config
        q = np.asarray(q0, dtype=float).clip(self.lower, self.upper)  # ndarray.clip = np.clip, without its dispatch
        lower, upper = self.lower, self.upper
        if max_total_step is not None:  # q lies in both boxes, so one clip to their overlap does both
            lower = np.maximum(lower, q - max_total_step)
            upper = np.minimum(upper, q + max_total_step)
        converged = False
        for _ in range(max_iters):
            pin.computeJointJacobians(self.model, self.data, q)
            t = pin.updateFramePlacement(self.model, self.data, self.frame_id)  # = data.oMf[frame_id], updated
            e_pos = pos - t.translation
            e_rot = pin.log3(rot @ t.rotation.T)
            if vector_norm(e_pos) < c.tol_pos and vector_norm(e_rot) < c.tol_rot:
                converged = True
                break
            jac = pin.getFrameJacobian(self.model, self.data, self.frame_id, pin.LOCAL_WORLD_ALIGNED)
            e = np.concatenate([e_pos, e_rot])
            j_pinv = jac.T @ _inv(jac @ jac.T + self._damping)
            null = c.null_gain * (self.q_home - q)
            dq = j_pinv @ (e - jac @ null) + null  # = J+ e + (I - J+ J) null
            n = max(map(abs, dq.tolist()))
            if n > c.max_step:
                dq *= c.max_step / n
            q = (q + dq).clip(lower, upper)
        return q, converged

    def pose_error(self, q: np.ndarray, pos: np.ndarray, rot: np.ndarray) -> tuple[float, float]:
        """(position error in m, rotation error in rad) of joints ``q`` against a TCP target."""
        p, r = self.fk(q)
        return float(np.linalg.norm(pos - p)), float(np.linalg.norm(pin.log3(rot @ r.T)))
