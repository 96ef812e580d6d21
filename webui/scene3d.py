"""A viser 3D view of the MuJoCo scene: one frame per body, the body's geoms as primitives under it.

Built once from the ``MjModel`` (boxes as viser boxes, cylinders and capsules as meshes along the
geom's z axis, as MuJoCo defines them); :meth:`RobotScene.update` takes a ``qpos`` copy and moves
the body frames (forward kinematics on the view's own ``MjData``, so the control loop's data is
only read, never written or locked).
"""

from __future__ import annotations

from typing import Any

import mujoco
import numpy as np

ROOT = "/robot"  # scene-tree prefix of the model
MOVE_EPS_M = 2e-4  # a body that moved less than this since its last update is not sent again (m)
TURN_EPS = 1e-4  # same, for the quaternion's components


def _ring(radius: float, z: float, n: int) -> np.ndarray:
    a = np.linspace(0.0, 2 * np.pi, n, endpoint=False)
    return np.stack([radius * np.cos(a), radius * np.sin(a), np.full(n, z)], axis=1)


def capsule_mesh(radius: float, half_length: float, n: int = 16, rings: int = 4) -> tuple[np.ndarray, np.ndarray]:
    """Vertices and faces of a capsule along z (cylinder of ``2 * half_length`` plus hemispheres)."""
    layers = []
    for k in range(rings, 0, -1):  # bottom hemisphere, from the pole up
        phi = np.pi / 2 * k / rings
        layers.append(_ring(radius * np.cos(phi), -half_length - radius * np.sin(phi), n))
    layers.append(_ring(radius, -half_length, n))
    layers.append(_ring(radius, half_length, n))
    for k in range(1, rings + 1):
        phi = np.pi / 2 * k / rings
        layers.append(_ring(radius * np.cos(phi), half_length + radius * np.sin(phi), n))
    return _loft(layers, n)


def cylinder_mesh(radius: float, half_length: float, n: int = 24) -> tuple[np.ndarray, np.ndarray]:
    """Vertices and faces of a closed cylinder along z."""
    return _loft([_ring(radius, -half_length, n), _ring(radius, half_length, n)], n, caps=True)


def _loft(layers: list[np.ndarray], n: int, caps: bool = False) -> tuple[np.ndarray, np.ndarray]:
    verts = np.concatenate(layers)
    faces = []
    for layer in range(len(layers) - 1):
        for i in range(n):
            a, b = layer * n + i, layer * n + (i + 1) % n
            c, d = a + n, b + n
            faces += [(a, b, d), (a, d, c)]
    # close the ends with a centre vertex each (degenerate rings at the poles need it too)
    bottom, top = len(verts), len(verts) + 1
    z0, z1 = layers[0][0, 2], layers[-1][0, 2]
    verts = np.concatenate([verts, [[0.0, 0.0, z0], [0.0, 0.0, z1]]])
    last = (len(layers) - 1) * n
    for i in range(n):
        faces.append((bottom, (i + 1) % n, i))
        faces.append((top, last + i, last + (i + 1) % n))
    return verts.astype(np.float32), np.asarray(faces, dtype=np.uint32)


class RobotScene:
    """The scene's bodies and geoms in a viser scene (server-wide or one client's)."""

    def __init__(self, scene: Any, model: mujoco.MjModel) -> None:
        self.model = model
        self.data = mujoco.MjData(model)
        self.scene = scene
        self.bodies: dict[int, Any] = {}
        self._last: np.ndarray | None = None
        self._sent: dict[int, tuple[np.ndarray, np.ndarray]] = {}  # body -> pose last sent
        scene.add_grid(f"{ROOT}/floor", width=3.0, height=3.0, cell_size=0.1, position=(0.35, 0.0, 0.0))
        m = model
        for g in range(m.ngeom):
            gtype = int(m.geom_type[g])
            if gtype == mujoco.mjtGeom.mjGEOM_PLANE:
                continue
            if int(m.geom_group[g]) > 2 or m.geom_rgba[g][3] == 0:
                continue  # invisible / collision-only geoms
            body = int(m.geom_bodyid[g])
            if body not in self.bodies:
                self.bodies[body] = scene.add_frame(f"{ROOT}/body{body}", show_axes=False)
            name = f"{ROOT}/body{body}/geom{g}"
            rgb = tuple(int(c * 255) for c in m.geom_rgba[g][:3])
            size = m.geom_size[g]
            pose = {"position": tuple(m.geom_pos[g]), "wxyz": tuple(m.geom_quat[g])}
            if gtype == mujoco.mjtGeom.mjGEOM_BOX:
                scene.add_box(name, color=rgb, dimensions=tuple(2 * size), cast_shadow=False, receive_shadow=False,
                              **pose)
            elif gtype in (mujoco.mjtGeom.mjGEOM_CAPSULE, mujoco.mjtGeom.mjGEOM_CYLINDER):
                verts, faces = (capsule_mesh if gtype == mujoco.mjtGeom.mjGEOM_CAPSULE else cylinder_mesh)(
                    float(size[0]), float(size[1]))
                scene.add_mesh_simple(name, verts, faces, color=rgb, side="double", cast_shadow=False,
                                      receive_shadow=False, **pose)
            elif gtype == mujoco.mjtGeom.mjGEOM_SPHERE:
                scene.add_icosphere(name, radius=float(size[0]), color=rgb, **pose)
        self.update(None)

    def update(self, qpos: np.ndarray | None) -> None:
        """Move the bodies to ``qpos`` (a copy is taken; None: the model's default pose)."""
        if qpos is not None:
            q = np.array(qpos, dtype=np.float64, copy=True)
            if self._last is not None and np.array_equal(q, self._last):
                return  # nothing moved: send nothing
            self._last = q
            self.data.qpos[:] = q
        mujoco.mj_kinematics(self.model, self.data)
        for body, handle in self.bodies.items():
            pos, quat = self.data.xpos[body], self.data.xquat[body]
            sent = self._sent.get(body)
            # bodies at rest (table, pedestals, objects on the table) send nothing
            if sent is not None and np.abs(sent[0] - pos).max() < MOVE_EPS_M and np.abs(sent[1] - quat).max() < TURN_EPS:
                continue
            handle.position = pos.copy()
            handle.wxyz = quat.copy()
            self._sent[body] = (pos.copy(), quat.copy())
