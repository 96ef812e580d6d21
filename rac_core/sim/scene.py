"""MJCF of the bimanual-assembly scene, generated from the parameters in this module.

Two 7-DoF arms with the kinematics and joint limits of a UFACTORY xArm 7 (modified
Denavit-Hartenberg figures of the public user manual), built from capsules and cylinders,
each ending in a parallel-jaw gripper with high-friction pads. A table, the three task
objects (white block, blue socket with a handle, pink cap; the rims of the socket's and the
cap's cavities have a 45-degree lead-in, ``LEAD_IN``), a platform, an overhead camera and one
wrist camera per arm.

The same generator writes a single-arm MJCF (``arm_mjcf``) that Pinocchio loads for the
inverse kinematics, so the IK and the simulator share one kinematic description.

World frame: z up, table top at z = 0, the arms face +x. Each arm's robot base frame has the
world's orientation and sits at ``ARM_BASES[arm]``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

# xArm 7 modified DH (alpha_{i-1} rad, a_{i-1} m, d_i m) per joint, from the user manual.
XARM7_MDH = (
    (0.0, 0.0, 0.267),
    (-math.pi / 2, 0.0, 0.0),
    (math.pi / 2, 0.0, 0.293),
    (math.pi / 2, 0.0525, 0.0),
    (math.pi / 2, 0.0775, 0.3425),
    (math.pi / 2, 0.0, 0.0),
    (-math.pi / 2, 0.076, 0.097),
)
# Joint limits (rad) from the datasheet; the continuous joints are limited to +-2 pi there too.
XARM7_LIMITS = (
    (-2 * math.pi, 2 * math.pi),
    (-2.059, 2.0944),
    (-2 * math.pi, 2 * math.pi),
    (-0.19198, 3.927),
    (-2 * math.pi, 2 * math.pi),
    (-1.69297, math.pi),
    (-2 * math.pi, 2 * math.pi),
)
JOINT_TORQUE = (50.0, 50.0, 32.0, 32.0, 32.0, 20.0, 20.0)  # actuator force limit per joint (N m)
JOINT_KP = (1200.0, 1200.0, 800.0, 800.0, 400.0, 300.0, 200.0)  # position servo gain (N m / rad)
JOINT_DAMPING = (60.0, 60.0, 40.0, 40.0, 15.0, 12.0, 8.0)  # joint viscous damping (N m s / rad)
LINK_RADIUS = (0.050, 0.045, 0.045, 0.040, 0.040, 0.032, 0.032)  # capsule radius per link (m)

ARMS = ("left", "right")
ARM_BASES = {"left": np.array([0.0, 0.40, 0.0]), "right": np.array([0.0, -0.40, 0.0])}  # base origin (m)
ARM_REACH = 0.70  # xArm 7 reach from the shoulder axis (m)

FINGER_TRAVEL = 0.0425  # travel of each finger (m); max opening = 2 x travel
FINGER_FORCE = 30.0  # grip force limit per finger (N)
TCP_OFFSET = 0.095  # tool centre point along the flange z axis (m), between the pads
PAD_FRICTION = 1.6  # sliding friction of the finger pads

TABLE_HALF = (0.55, 0.85)  # table top half extents in x, y (m)
TABLE_CENTER = (0.35, 0.0)  # table top centre (m)

BLOCK_HALF = (0.020, 0.020, 0.040)  # white block half sizes (m)
SOCKET_INNER = 0.023  # half width of the sockets' square cavities (m): 3 mm clearance per side
WALL = 0.012  # wall thickness of socket and cap (m)
SOCKET_FLOOR = 0.010  # thickness of the blue socket's floor (m)
SOCKET_DEPTH = 0.040  # depth of the blue socket's cavity (m)
HANDLE_HALF = (0.012, 0.035, 0.020)  # blue socket handle half sizes (m), along +y of the socket
CAP_TOP = 0.008  # thickness of the pink cap's top plate (m)
CAP_DEPTH = 0.035  # depth of the pink cap's cavity (m)
CAP_HEIGHT = CAP_DEPTH + CAP_TOP  # pink cap, rim to top (m)
OUTER_HALF = SOCKET_INNER + WALL  # half width of the outside of the socket and of the cap (m)
# Lead-in (chamfer) on the inner edge of the socket's rim and of the cap's rim, as machined parts
# have: each wall's inner edge is cut back by a thin plate on a 45-degree slope, so that a part
# arriving a few mm or degrees off slides into the cavity. Below the chamfer the cavity keeps its
# SOCKET_INNER clearance; the mouth widens to SOCKET_INNER + LEAD_IN_WIDTH at the rim.
LEAD_IN = 0.010  # length of each chamfer plate along its slope (m); 0 = no lead-in
LEAD_IN_ANGLE = math.pi / 4  # slope of the chamfer from the vertical (rad)
LEAD_IN_WIDTH = LEAD_IN * math.sin(LEAD_IN_ANGLE)  # how far the chamfer cuts into the wall, horizontally (m)
LEAD_IN_DEPTH = LEAD_IN * math.cos(LEAD_IN_ANGLE)  # how far below the rim the chamfer reaches (m)
LEAD_IN_PLATE = 0.002  # thickness of a chamfer plate (m)
LEAD_IN_FRICTION = 0.3  # sliding friction of the chamfer faces (they take precedence in their contacts)
LEAD_IN_ON_CAP = True  # the pink cap's rim has the same lead-in
PLATFORM_HALF = (0.085, 0.085, 0.015)  # platform half sizes (m); top at 2 x half z
PLATFORM_POS = np.array([0.60, 0.42])  # platform centre (m), in front of the left arm only

BLOCK_MASS = 0.10  # kg
SOCKET_MASS = 0.20  # kg
CAP_MASS = 0.08  # kg

# Home joint configuration: tool pointing down, some 0.3 m in front of the base, elbow up.
HOME_Q = (0.0, -0.35, 0.0, 0.95, 0.0, 1.30, 0.0)

CAMERAS = ("overhead", "left_wrist", "right_wrist")


@dataclass(frozen=True)
class CameraSpec:
    """An overhead camera placement (world frame)."""

    pos: tuple[float, float, float]  # camera position (m)
    target: tuple[float, float, float]  # point the optical axis passes through (m)
    fovy: float  # vertical field of view (degrees)


OVERHEAD = CameraSpec(pos=(0.22, 0.0, 1.2), target=(0.40, 0.0, 0.0), fovy=55.0)  # nearly top-down, left arm on the left
WRIST_FOVY = 75.0  # vertical field of view of the wrist cameras (degrees)


def _fmt(v) -> str:
    return " ".join(f"{float(x):.6g}" for x in np.ravel(v))


def mdh_body_frame(alpha: float, a: float, d: float) -> tuple[np.ndarray, np.ndarray]:
    """Body position and quaternion (w, x, y, z) of a modified-DH link frame in its parent.

    ``T = RotX(alpha) TransX(a) RotZ(theta) TransZ(d) = TransX(a) RotX(alpha) TransZ(d) RotZ(theta)``,
    so the fixed part is ``pos = (a, -sin(alpha) d, cos(alpha) d)``, ``quat = RotX(alpha)``
    and the joint turns about the body's z axis.
    """
    pos = np.array([a, -math.sin(alpha) * d, math.cos(alpha) * d])
    quat = np.array([math.cos(alpha / 2), math.sin(alpha / 2), 0.0, 0.0])
    return pos, quat


def tcp_forward_kinematics(q) -> tuple[np.ndarray, np.ndarray]:
    """Tool centre point (position, rotation) in the base frame for joints ``q``, from the MDH table."""
    t = np.eye(4)
    for (alpha, a, d), qi in zip(XARM7_MDH, q):
        ca, sa, cq, sq = math.cos(alpha), math.sin(alpha), math.cos(qi), math.sin(qi)
        fixed = np.array([[1, 0, 0, a], [0, ca, -sa, -sa * d], [0, sa, ca, ca * d], [0, 0, 0, 1.0]])
        joint = np.array([[cq, -sq, 0, 0], [sq, cq, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]])
        t = t @ fixed @ joint
    return t[:3, :3] @ np.array([0.0, 0.0, TCP_OFFSET]) + t[:3, 3], t[:3, :3]


def look_at_xyaxes(pos, target) -> str:
    """MJCF ``xyaxes`` of a camera at ``pos`` looking at ``target`` with world z up."""
    f = np.asarray(target, float) - np.asarray(pos, float)
    f /= np.linalg.norm(f)
    z = -f
    x = np.cross([0.0, 0.0, 1.0], z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return _fmt(np.concatenate([x, y]))


def _wrist_xyaxes() -> str:
    """Wrist camera on the palm's side, looking along the approach axis towards the fingertips."""
    f = np.array([-0.055, 0.0, 0.17])
    f /= np.linalg.norm(f)
    z = -f
    x = np.array([0.0, 1.0, 0.0])
    y = np.cross(z, x)
    return _fmt(np.concatenate([x, y]))


def _arm_xml(arm: str, for_pinocchio: bool = False) -> str:
    """The body tree of one arm; geoms and actuated joints are prefixed with the arm name."""
    p = arm
    if arm == "left":
        ctype, caff, rgba = 2, 5, "0.85 0.85 0.88 1"
    else:
        ctype, caff, rgba = 4, 3, "0.78 0.80 0.86 1"
    col = f'contype="{ctype}" conaffinity="{caff}"'
    out = []
    base = ARM_BASES[arm]
    out.append(f'<body name="{p}_base" pos="{_fmt(base)}">')
    if not for_pinocchio:
        out.append(f'<geom name="{p}_pedestal" type="cylinder" size="0.065 0.04" pos="0 0 0.04" rgba="0.25 0.25 0.28 1" {col}/>')
    depth = 1
    mdh = list(XARM7_MDH)
    for i, (alpha, a, d) in enumerate(mdh):
        pos, quat = mdh_body_frame(alpha, a, d)
        j = i + 1
        lo, hi = XARM7_LIMITS[i]
        out.append(f'<body name="{p}_link{j}" pos="{_fmt(pos)}" quat="{_fmt(quat)}"'
                   + ('' if for_pinocchio else ' gravcomp="1"') + '>')
        out.append('<inertial pos="0 0 0" mass="1.2" diaginertia="0.006 0.006 0.004"/>')
        if for_pinocchio:
            out.append(f'<joint name="{p}_joint{j}" type="hinge" axis="0 0 1" range="{lo:.6g} {hi:.6g}"/>')
        else:
            out.append(
                f'<joint name="{p}_joint{j}" type="hinge" axis="0 0 1" range="{lo:.6g} {hi:.6g}" '
                f'damping="{JOINT_DAMPING[i]}" armature="0.1"/>'
            )
            r = LINK_RADIUS[i]
            # Joint housing, and a capsule towards the next joint's origin.
            out.append(f'<geom type="cylinder" size="{r:.4g} {r * 0.9:.4g}" rgba="{rgba}" {col} density="0"/>')
            if i + 1 < len(mdh):
                npos, _ = mdh_body_frame(*mdh[i + 1])
                if np.linalg.norm(npos) > 1e-6:
                    out.append(
                        f'<geom type="capsule" fromto="0 0 0 {_fmt(npos)}" size="{r * 0.85:.4g}" '
                        f'rgba="{rgba}" {col} density="0"/>'
                    )
        depth += 1
    # Gripper on link 7's flange; its z axis is the approach direction, fingers close along y.
    out.append(f'<body name="{p}_gripper" pos="0 0 0"' + ('' if for_pinocchio else ' gravcomp="1"') + '>')
    out.append('<inertial pos="0 0 0.03" mass="0.6" diaginertia="0.001 0.001 0.001"/>')
    out.append(f'<site name="{p}_tcp" pos="0 0 {TCP_OFFSET}" size="0.006" rgba="1 0.2 0.2 0.6" group="4"/>')
    if for_pinocchio:
        out.append(f'<body name="{p}_tcp_frame" pos="0 0 {TCP_OFFSET}"><inertial pos="0 0 0" mass="0.001" diaginertia="1e-7 1e-7 1e-7"/></body>')
    else:
        out.append(f'<geom type="cylinder" size="0.035 0.012" pos="0 0 0.012" rgba="0.3 0.3 0.32 1" {col} density="0"/>')
        out.append(f'<geom name="{p}_palm" type="box" size="0.022 0.05 0.016" pos="0 0 0.036" rgba="0.2 0.2 0.22 1" {col} density="0"/>')
        out.append(
            f'<camera name="{p}_wrist" pos="0.055 0 0.03" xyaxes="{_wrist_xyaxes()}" fovy="{WRIST_FOVY}"/>'
        )
        for side, sign in (("a", 1.0), ("b", -1.0)):
            out.append(f'<body name="{p}_finger_{side}" pos="0 0 0.05" gravcomp="1">')
            out.append(f'<joint name="{p}_finger_{side}" type="slide" axis="0 {sign:g} 0" range="0 {FINGER_TRAVEL}" damping="80" armature="0.01"/>')
            out.append(
                f'<geom name="{p}_finger_{side}_link" type="box" size="0.009 0.005 0.032" pos="0 {sign * 0.010:.4g} 0.030" '
                f'rgba="0.25 0.25 0.27 1" {col} mass="0.05"/>'
            )
            out.append(
                f'<geom name="{p}_pad_{side}" type="box" size="0.009 0.002 0.016" pos="0 {sign * 0.003:.4g} {TCP_OFFSET - 0.05:.4g}" '
                f'rgba="0.1 0.1 0.1 1" friction="{PAD_FRICTION} 0.02 0.001" condim="4" {col} mass="0.01" '
                f'solref="0.004 1" solimp="0.95 0.99 0.001"/>'
            )
            out.append('</body>')
    out.append('</body>')
    out.extend('</body>' for _ in range(len(mdh)))
    out.append('</body>')
    return "\n".join(out)


def _box(name: str, half, pos, rgba: str, extra: str = "") -> str:
    return f'<geom name="{name}" type="box" size="{_fmt(half)}" pos="{_fmt(pos)}" rgba="{rgba}" {extra}/>'


def _walls(prefix: str, z0: float, depth: float, rim_up: bool, lead_in: float, rgba: str, contact: str,
           friction: str) -> list[str]:
    """Four walls round a square cavity of half width ``SOCKET_INNER``, from ``z0`` up to ``z0 + depth``.

    The cavity's mouth is at the top (``rim_up``: the socket) or at the bottom (the cap). With a
    ``lead_in`` > 0 the inner edge of each wall at the mouth is chamfered, from three convex boxes
    that overlap: a full-thickness part away from the mouth, a thinner outer part along the mouth,
    and a plate tilted ``LEAD_IN_ANGLE`` whose face is the chamfer (the space behind it is closed
    by the other two). The plates of neighbouring walls run past each other at the corners, so
    their faces meet in the funnel's corner valleys. MJCF of the geoms, in the object's frame.
    """
    i, t = SOCKET_INNER, WALL
    s_out = i + t
    w, h = lead_in * math.sin(LEAD_IN_ANGLE), lead_in * math.cos(LEAD_IN_ANGLE)  # chamfer width, depth (m)
    if w >= t or h >= depth:
        raise ValueError(f"a {lead_in} m lead-in does not fit a {t} m wall {depth} m deep")
    mouth_z = z0 + depth if rim_up else z0
    up = 1.0 if rim_up else -1.0  # from the chamfer's inner edge towards the mouth, in z
    out = []
    # (sign, axis) of each wall's outward normal; the x walls span the full outer width.
    for k, (sg, ax) in enumerate(((1, 0), (-1, 0), (1, 1), (-1, 1))):
        def vec(u: float, v: float, z: float) -> tuple[float, float, float]:
            """(across the wall, along it, z) -> the body frame."""
            return (sg * u, v, z) if ax == 0 else (v, sg * u, z)

        def size(hu: float, hv: float, hz: float) -> tuple[float, float, float]:
            return (hu, hv, hz) if ax == 0 else (hv, hu, hz)

        along = s_out if ax == 0 else i  # half length of the full-thickness part along the wall
        col = f'{contact} friction="{friction}"'
        if lead_in <= 0:
            out.append(_box(f"{prefix}_wall{k}", size(t / 2, along, depth / 2), vec(i + t / 2, 0, z0 + depth / 2),
                            rgba, col))
            continue
        body_z = (z0, z0 + depth - h) if rim_up else (z0 + h, z0 + depth)  # full-thickness part
        out.append(_box(f"{prefix}_wall{k}", size(t / 2, along, (body_z[1] - body_z[0]) / 2),
                        vec(i + t / 2, 0, sum(body_z) / 2), rgba, col))
        rim_z = sorted((mouth_z - up * h, mouth_z))  # outer part beside the chamfer
        out.append(_box(f"{prefix}_rim{k}", size((t - w) / 2, s_out, h / 2), vec(i + w + (t - w) / 2, 0, sum(rim_z) / 2),
                        rgba, col))
        slope = np.array([w, up * h]) / lead_in  # (across, z) up the chamfer's face towards the mouth
        normal = up * np.array([-slope[1], slope[0]])  # the face's normal, into the cavity
        centre = np.array([i + w / 2, mouth_z - up * h / 2]) - normal * LEAD_IN_PLATE / 2
        x_axis, z_axis = np.array(vec(slope[0], 0.0, slope[1])), np.array(vec(normal[0], 0.0, normal[1]))
        y_axis = np.cross(z_axis, x_axis)
        out.append(
            f'<geom name="{prefix}_lead_in{k}" type="box" size="{_fmt((lead_in / 2, i + w, LEAD_IN_PLATE / 2))}" '
            f'pos="{_fmt(vec(centre[0], 0, centre[1]))}" xyaxes="{_fmt(np.concatenate([x_axis, y_axis]))}" '
            f'rgba="{rgba}" {contact} friction="{LEAD_IN_FRICTION} 0.02 0.001" priority="1"/>'
        )
    return out


def _objects_xml() -> str:
    """The three free task objects, placed by ``Physics.set_object_pose`` at reset."""
    hb = BLOCK_HALF
    s_out = SOCKET_INNER + WALL
    contact, friction = 'contype="1" conaffinity="7" condim="4"', "1.0 0.02 0.001"
    obj = f'{contact} friction="{friction}"'
    white = "0.95 0.95 0.93 1"
    blue = "0.15 0.35 0.85 1"
    pink = "0.95 0.45 0.65 1"
    out = [f'<body name="white_block" pos="0.4 -0.15 {hb[2]}"><freejoint name="white_block"/>',
           f'<inertial pos="0 0 0" mass="{BLOCK_MASS}" diaginertia="{_fmt(np.array([hb[1]**2 + hb[2]**2, hb[0]**2 + hb[2]**2, hb[0]**2 + hb[1]**2]) * BLOCK_MASS / 3)}"/>',
           _box("white_block", hb, (0, 0, 0), white, obj),
           '<site name="white_block" size="0.004" group="4"/>',
           '</body>']
    # Blue socket: body origin at the centre of its bottom face.
    out.append('<body name="blue_socket" pos="0.4 0.2 0"><freejoint name="blue_socket"/>')
    out.append(f'<inertial pos="0 0.01 0.02" mass="{SOCKET_MASS}" diaginertia="0.00015 0.00015 0.0002"/>')
    out.append(_box("blue_socket_floor", (s_out, s_out, SOCKET_FLOOR / 2), (0, 0, SOCKET_FLOOR / 2), blue, obj))
    out += _walls("blue_socket", SOCKET_FLOOR, SOCKET_DEPTH, True, LEAD_IN, blue, contact, friction)
    out.append(_box("blue_socket_handle", HANDLE_HALF, (0, s_out + HANDLE_HALF[1], HANDLE_HALF[2] + 0.004), blue, obj))
    out.append('<site name="blue_socket" size="0.004" group="4"/>')
    out.append('</body>')
    # Pink cap: an upside-down cup; body origin at the centre of its bottom rim.
    ch = CAP_DEPTH + CAP_TOP
    out.append(f'<body name="pink_cap" pos="0.5 -0.3 0"><freejoint name="pink_cap"/>')
    out.append(f'<inertial pos="0 0 {ch * 0.6:.4g}" mass="{CAP_MASS}" diaginertia="0.00005 0.00005 0.00006"/>')
    out.append(_box("pink_cap_top", (s_out, s_out, CAP_TOP / 2), (0, 0, CAP_DEPTH + CAP_TOP / 2), pink, obj))
    out += _walls("pink_cap", 0.0, CAP_DEPTH, False, LEAD_IN if LEAD_IN_ON_CAP else 0.0, pink, contact,
                  friction)
    out.append('<site name="pink_cap" size="0.004" group="4"/>')
    out.append('</body>')
    return "\n".join(out)


def scene_mjcf(timestep: float = 0.002, offscreen: tuple[int, int] = (640, 640)) -> str:
    """The full scene as an MJCF string.

    ``timestep`` is the physics step (s); ``offscreen`` the largest (width, height) camera image.
    Shadows are off in the light and multisampling is off (``offsamples=0``).
    """
    tx, ty = TABLE_HALF
    cx, cy = TABLE_CENTER
    ph = PLATFORM_HALF
    actuators = []
    for arm in ARMS:
        for j in range(7):
            lo, hi = XARM7_LIMITS[j]
            actuators.append(
                f'<position name="{arm}_joint{j + 1}" joint="{arm}_joint{j + 1}" kp="{JOINT_KP[j]}" '
                f'forcerange="{-JOINT_TORQUE[j]} {JOINT_TORQUE[j]}" ctrlrange="{lo:.6g} {hi:.6g}"/>'
            )
        for side in ("a", "b"):
            actuators.append(
                f'<position name="{arm}_finger_{side}" joint="{arm}_finger_{side}" kp="2000" '
                f'forcerange="-{FINGER_FORCE} {FINGER_FORCE}" ctrlrange="0 {FINGER_TRAVEL}"/>'
            )
    w, h = offscreen
    return f"""<mujoco model="rac_bimanual_assembly">
<compiler angle="radian" autolimits="true"/>
<option timestep="{timestep:.8g}" integrator="implicitfast" cone="elliptic" impratio="10"/>
<visual>
  <global offwidth="{w}" offheight="{h}"/>
  <quality offsamples="0" shadowsize="0"/>
  <headlight ambient="0.35 0.35 0.35" diffuse="0.5 0.5 0.5" specular="0.05 0.05 0.05"/>
</visual>
<asset>
  <texture name="grid" type="2d" builtin="checker" rgb1="0.42 0.34 0.26" rgb2="0.40 0.32 0.24" width="64" height="64"/>
  <material name="table" texture="grid" texrepeat="8 12"/>
</asset>
<worldbody>
  <light name="sun" pos="0.4 0 2.0" dir="0 0 -1" directional="true" castshadow="false" diffuse="0.6 0.6 0.6"/>
  <geom name="floor" type="plane" size="3 3 0.1" pos="0 0 -0.75" rgba="0.55 0.57 0.6 1" contype="1" conaffinity="7"/>
  <geom name="table" type="box" size="{tx} {ty} 0.02" pos="{cx} {cy} -0.02" material="table" contype="1" conaffinity="7" friction="0.8 0.02 0.001"/>
  <geom name="table_leg" type="box" size="{tx * 0.9:.4g} {ty * 0.9:.4g} 0.36" pos="{cx} {cy} -0.40" rgba="0.3 0.25 0.2 1" contype="0" conaffinity="0"/>
  <geom name="platform" type="box" size="{_fmt(ph)}" pos="{PLATFORM_POS[0]} {PLATFORM_POS[1]} {ph[2]}" rgba="0.25 0.65 0.35 1" contype="1" conaffinity="7" friction="1.0 0.02 0.001"/>
  <camera name="overhead" pos="{_fmt(OVERHEAD.pos)}" xyaxes="{look_at_xyaxes(OVERHEAD.pos, OVERHEAD.target)}" fovy="{OVERHEAD.fovy}"/>
  {_arm_xml("left")}
  {_arm_xml("right")}
  {_objects_xml()}
</worldbody>
<contact>
  <exclude body1="left_base" body2="left_link1"/>
  <exclude body1="right_base" body2="right_link1"/>
</contact>
<actuator>
  {chr(10).join(actuators)}
</actuator>
</mujoco>
"""


def arm_mjcf(arm: str = "left") -> str:
    """A single arm on a fixed base at the origin of its robot base frame (for Pinocchio).

    Same MDH figures and TCP offset as ``scene_mjcf``; only kinematics, no actuators or contacts.
    """
    xml = _arm_xml(arm, for_pinocchio=True).replace(f'pos="{_fmt(ARM_BASES[arm])}"', 'pos="0 0 0"', 1)
    return f"""<mujoco model="{arm}_arm">
<compiler angle="radian" autolimits="true"/>
<worldbody>
{xml}
</worldbody>
</mujoco>
"""
