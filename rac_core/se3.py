"""Rigid-body transforms: frozen SO(3) and SE(3) types with exp, log, inverse and composition.

Conventions (used everywhere in the project):

- ``T_a_b`` is the pose of frame ``b`` expressed in frame ``a``; it maps points from ``b`` to ``a``:
  ``p_a = T_a_b @ p_b``. Composition chains frames: ``T_a_c = T_a_b @ T_b_c``.
- Rotations are stored as unit quaternions in scalar-first order ``(w, x, y, z)`` with ``w >= 0``
  (``q`` and ``-q`` are the same rotation; the canonical sign keeps equality tests meaningful).
  Browsers (WebXR) send ``(x, y, z, w)``: use :meth:`SO3.from_xyzw`.
- The tangent space of SO(3) is the rotation vector ``omega = theta * axis`` (radians); the tangent
  space of SE(3) is the twist ``xi = (rho, omega)``, translation part first.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import overload

import numpy as np

from rac_core.errors import InvalidInput

_SMALL = 1e-8  # below this angle (rad) the series expansions are used


class InvalidTransform(InvalidInput):
    """A rotation or transform was built from values that are not a valid group element."""


def _finite_vector(value: object, size: int, name: str) -> np.ndarray:
    array = np.asarray(value, dtype=np.float64)
    if array.shape != (size,):
        raise InvalidTransform(f"{name} must have shape ({size},), got {array.shape}", name=name)
    if not math.isfinite(float(array.sum())):  # a NaN or inf anywhere makes the sum non-finite
        raise InvalidTransform(f"{name} must be finite, got {array.tolist()}", name=name)
    return array


def vector_norm(v: np.ndarray) -> float:
    """Euclidean length of a 1-D float64 array: ``np.linalg.norm(v)``'s own arithmetic
    (``sqrt(v.dot(v))``, the same bits) without its per-call overhead, for small hot-path vectors."""
    return math.sqrt(v.dot(v))


def skew(v: np.ndarray) -> np.ndarray:
    """The matrix ``[v]x`` with ``[v]x @ u == cross(v, u)``."""
    x, y, z = v
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


@dataclass(frozen=True, eq=False)
class SO3:
    """A 3-D rotation stored as a unit quaternion ``wxyz`` (canonical sign ``w >= 0``).

    Group operations, with ``R(q)`` the rotation matrix of ``q``:

    - composition ``(a @ b).as_matrix() == a.as_matrix() @ b.as_matrix()`` (Hamilton product);
    - ``inverse`` is the conjugate, ``R^T``;
    - ``exp(omega)`` is the rotation by ``|omega|`` radians about ``omega / |omega|``:
      ``q = (cos(theta/2), sin(theta/2) * axis)``;
    - ``log`` is its inverse on angles in ``[0, pi]``: ``omega = 2 * atan2(|v|, w) * v / |v|``.
    """

    wxyz: np.ndarray

    def __post_init__(self) -> None:
        q = _finite_vector(self.wxyz, 4, "quaternion")
        norm = float(np.linalg.norm(q))
        if not 0.5 < norm < 2.0:
            raise InvalidTransform(f"quaternion norm must be close to 1, got {norm:.4g}", norm=norm)
        q = q / norm
        if q[0] < 0.0:
            q = -q
        q.setflags(write=False)
        object.__setattr__(self, "wxyz", q)

    @classmethod
    def _trusted(cls, w: float, x: float, y: float, z: float) -> SO3:
        """Build from components known to be finite and near unit norm (internal fast path)."""
        n = math.sqrt(w * w + x * x + y * y + z * z)
        if w < 0.0:
            n = -n
        q = np.array([w / n, x / n, y / n, z / n])
        q.setflags(write=False)
        obj = object.__new__(cls)
        object.__setattr__(obj, "wxyz", q)
        return obj

    # -- constructors -----------------------------------------------------------------------
    @classmethod
    def identity(cls) -> SO3:
        """The rotation that changes nothing."""
        return cls(np.array([1.0, 0.0, 0.0, 0.0]))

    @classmethod
    def from_xyzw(cls, xyzw: object) -> SO3:
        """Build from a scalar-last quaternion, the order WebXR and SciPy use."""
        q = _finite_vector(xyzw, 4, "quaternion")
        return cls(np.array([q[3], q[0], q[1], q[2]]))

    @classmethod
    def exp(cls, omega: object) -> SO3:
        """Rotation by ``|omega|`` radians about the axis ``omega``: the exponential map of so(3)."""
        wx, wy, wz = _finite_vector(omega, 3, "rotation vector").tolist()
        theta = math.sqrt(wx * wx + wy * wy + wz * wz)
        if theta < _SMALL:
            # sin(theta/2)/theta ~ 1/2 - theta^2/48
            c, k = 1.0 - theta**2 / 8.0, 0.5 - theta**2 / 48.0
        else:
            c, k = math.cos(theta / 2.0), math.sin(theta / 2.0) / theta
        return cls._trusted(c, k * wx, k * wy, k * wz)

    @classmethod
    def from_matrix(cls, matrix: object) -> SO3:
        """Build from a 3x3 rotation matrix (Shepperd's method, numerically stable for all angles)."""
        m = np.asarray(matrix, dtype=np.float64)
        if m.shape != (3, 3) or not np.all(np.isfinite(m)):
            raise InvalidTransform(f"rotation matrix must be a finite 3x3 array, got shape {m.shape}")
        if not np.allclose(m @ m.T, np.eye(3), atol=1e-5) or np.linalg.det(m) < 0:
            raise InvalidTransform("matrix is not a rotation (needs R @ R.T == I and det(R) == +1)")
        trace = np.trace(m)
        candidates = np.array([trace, m[0, 0], m[1, 1], m[2, 2]])
        i = int(np.argmax(candidates))
        if i == 0:
            s = 2.0 * np.sqrt(1.0 + trace)
            q = [0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
        elif i == 1:
            s = 2.0 * np.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
            q = [(m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s]
        elif i == 2:
            s = 2.0 * np.sqrt(1.0 - m[0, 0] + m[1, 1] - m[2, 2])
            q = [(m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s]
        else:
            s = 2.0 * np.sqrt(1.0 - m[0, 0] - m[1, 1] + m[2, 2])
            q = [(m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s]
        return cls(np.array(q))

    # -- group operations -------------------------------------------------------------------
    def log(self) -> np.ndarray:
        """The rotation vector ``theta * axis`` with ``theta`` in ``[0, pi]``: inverse of :meth:`exp`."""
        w, x, y, z = self.wxyz.tolist()
        norm_v = math.sqrt(x * x + y * y + z * z)
        # 2*atan2(|v|, w)/|v| ~ 2/w for small angles
        k = 2.0 / w if norm_v < _SMALL else 2.0 * math.atan2(norm_v, w) / norm_v
        return np.array([k * x, k * y, k * z])

    def inverse(self) -> SO3:
        """The opposite rotation (quaternion conjugate, matrix transpose)."""
        w, x, y, z = self.wxyz.tolist()
        return SO3._trusted(w, -x, -y, -z)

    def angle(self) -> float:
        """The rotation angle in radians, in ``[0, pi]``."""
        w, x, y, z = self.wxyz.tolist()
        return 2.0 * math.atan2(math.sqrt(x * x + y * y + z * z), w)

    def as_matrix(self) -> np.ndarray:
        """The 3x3 rotation matrix."""
        w, x, y, z = self.wxyz.tolist()
        return np.array(
            [
                [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
            ]
        )

    def as_xyzw(self) -> np.ndarray:
        """The quaternion in scalar-last order."""
        w, x, y, z = self.wxyz
        return np.array([x, y, z, w])

    def apply(self, point: object) -> np.ndarray:
        """Rotate a 3-vector: ``R @ p`` = ``p + 2w (u x p) + 2 u x (u x p)`` with ``q = (w, u)``."""
        px, py, pz = _finite_vector(point, 3, "point").tolist()
        w, x, y, z = self.wxyz.tolist()
        tx, ty, tz = 2.0 * (y * pz - z * py), 2.0 * (z * px - x * pz), 2.0 * (x * py - y * px)
        return np.array(
            [
                px + w * tx + (y * tz - z * ty),
                py + w * ty + (z * tx - x * tz),
                pz + w * tz + (x * ty - y * tx),
            ]
        )

    def interpolate(self, other: SO3, alpha: float) -> SO3:
        """Geodesic interpolation ``self @ exp(alpha * log(self^-1 @ other))``; alpha=0 gives self."""
        return self @ SO3.exp(alpha * (self.inverse() @ other).log())

    @overload
    def __matmul__(self, other: SO3) -> SO3: ...
    @overload
    def __matmul__(self, other: np.ndarray) -> np.ndarray: ...
    def __matmul__(self, other):
        """Compose rotations, or rotate a 3-vector."""
        if isinstance(other, SO3):
            w1, x1, y1, z1 = self.wxyz.tolist()
            w2, x2, y2, z2 = other.wxyz.tolist()
            return SO3._trusted(
                w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
                w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
                w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
            )
        return self.apply(other)

    def allclose(self, other: SO3, atol: float = 1e-9) -> bool:
        """Whether both are the same rotation within ``atol`` radians."""
        return (self.inverse() @ other).angle() <= atol

    def __repr__(self) -> str:
        return f"SO3(wxyz={np.round(self.wxyz, 6).tolist()})"


@dataclass(frozen=True, eq=False)
class SE3:
    """A rigid transform ``T = (R, p)`` acting on points as ``T @ x = R x + p``.

    - composition ``(R1, p1) @ (R2, p2) = (R1 R2, R1 p2 + p1)``;
    - ``inverse (R, p) = (R^T, -R^T p)``;
    - ``exp(rho, omega) = (exp(omega), V(omega) rho)`` with the left Jacobian
      ``V = I + (1 - cos t)/t^2 [w]x + (t - sin t)/t^3 [w]x^2`` (``t = |omega|``);
    - ``log`` is its inverse: ``omega = log(R)``, ``rho = V^-1 p``.
    """

    rotation: SO3
    translation: np.ndarray

    def __post_init__(self) -> None:
        if not isinstance(self.rotation, SO3):
            raise InvalidTransform(f"rotation must be an SO3, got {type(self.rotation).__name__}")
        p = _finite_vector(self.translation, 3, "translation").copy()
        p.setflags(write=False)
        object.__setattr__(self, "translation", p)

    @classmethod
    def _trusted(cls, rotation: SO3, translation: np.ndarray) -> SE3:
        """Build from parts known to be valid (internal fast path)."""
        translation.setflags(write=False)
        obj = object.__new__(cls)
        object.__setattr__(obj, "rotation", rotation)
        object.__setattr__(obj, "translation", translation)
        return obj

    # -- constructors -----------------------------------------------------------------------
    @classmethod
    def identity(cls) -> SE3:
        """The transform that changes nothing."""
        return cls(SO3.identity(), np.zeros(3))

    @classmethod
    def from_translation(cls, translation: object) -> SE3:
        """A pure translation."""
        return cls(SO3.identity(), np.asarray(translation, dtype=np.float64))

    @classmethod
    def from_rotation(cls, rotation: SO3) -> SE3:
        """A pure rotation about the origin."""
        return cls(rotation, np.zeros(3))

    @classmethod
    def from_matrix(cls, matrix: object) -> SE3:
        """Build from a 4x4 homogeneous matrix."""
        m = np.asarray(matrix, dtype=np.float64)
        if m.shape != (4, 4) or not np.allclose(m[3], [0.0, 0.0, 0.0, 1.0]):
            raise InvalidTransform("homogeneous matrix must be 4x4 with last row (0, 0, 0, 1)")
        return cls(SO3.from_matrix(m[:3, :3]), m[:3, 3])

    @classmethod
    def from_pos_rotvec(cls, vector: object) -> SE3:
        """Build from ``(x, y, z, rx, ry, rz)``: a position and a rotation vector (the action layout)."""
        v = _finite_vector(vector, 6, "position + rotation vector")
        return cls(SO3.exp(v[3:]), v[:3])

    @classmethod
    def exp(cls, twist: object) -> SE3:
        """The exponential map of se(3) for a twist ``(rho, omega)``."""
        xi = _finite_vector(twist, 6, "twist")
        rho, omega = xi[:3], xi[3:]
        return cls(SO3.exp(omega), _left_jacobian(omega) @ rho)

    # -- group operations -------------------------------------------------------------------
    def log(self) -> np.ndarray:
        """The twist ``(rho, omega)`` whose exponential is this transform."""
        omega = self.rotation.log()
        rho = np.linalg.solve(_left_jacobian(omega), self.translation)
        return np.concatenate([rho, omega])

    def inverse(self) -> SE3:
        """The transform undoing this one: ``(R^T, -R^T p)``."""
        r_inv = self.rotation.inverse()
        return SE3._trusted(r_inv, -(r_inv @ self.translation))

    def as_matrix(self) -> np.ndarray:
        """The 4x4 homogeneous matrix."""
        m = np.eye(4)
        m[:3, :3] = self.rotation.as_matrix()
        m[:3, 3] = self.translation
        return m

    def as_pos_rotvec(self) -> np.ndarray:
        """``(x, y, z, rx, ry, rz)``: the per-arm pose layout of the 14-D action."""
        return np.concatenate([self.translation, self.rotation.log()])

    def apply(self, point: object) -> np.ndarray:
        """Transform a 3-D point: ``R x + p``."""
        return self.rotation @ _finite_vector(point, 3, "point") + self.translation

    @overload
    def __matmul__(self, other: SE3) -> SE3: ...
    @overload
    def __matmul__(self, other: np.ndarray) -> np.ndarray: ...
    def __matmul__(self, other):
        """Compose transforms, or transform a 3-D point."""
        if isinstance(other, SE3):
            return SE3._trusted(self.rotation @ other.rotation, self.rotation @ other.translation + self.translation)
        return self.apply(other)

    def allclose(self, other: SE3, atol: float = 1e-9) -> bool:
        """Same rotation within ``atol`` radians and same translation within ``atol`` metres."""
        return self.rotation.allclose(other.rotation, atol) and bool(
            np.linalg.norm(self.translation - other.translation) <= atol
        )

    def __repr__(self) -> str:
        return f"SE3(rotation={self.rotation!r}, translation={np.round(self.translation, 6).tolist()})"


def _left_jacobian(omega: np.ndarray) -> np.ndarray:
    theta = float(np.linalg.norm(omega))
    k = skew(omega)
    if theta < 1e-5:
        return np.eye(3) + 0.5 * k + k @ k / 6.0
    return (
        np.eye(3)
        + (1.0 - np.cos(theta)) / theta**2 * k
        + (theta - np.sin(theta)) / theta**3 * (k @ k)
    )
