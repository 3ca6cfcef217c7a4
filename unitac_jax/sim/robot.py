"""RealMan RM75 arm + parallel gripper + two gel pads, built into a `mujoco.MjSpec`.

Kinematics and inertias are RealMan's public rm_75.urdf (docs/CONTRACT.md). Frames are URDF-style:
each link body sits at its joint's origin (pos = origin xyz, quat = origin rpy), the hinge at the body
origin with the table's axis. Link shapes are capsules between consecutive joint origins (the real STL
meshes are not available); they are visible to the ray-cast cameras but collide with nothing, because
arm self-collision cannot happen in these tabletop motions and every pair costs MJX time.

Gripper: two slide fingers on the flange, one position actuator on the fixed tendon
`opening = q_left + q_right` (so `action[7]` is the distance between the two gel surfaces in metres;
commands down to `min_opening_command` < 0 squeeze harder, up to the actuator's force limit),
plus a joint equality keeping the fingers symmetric. Each finger carries a `box` gel pad named
`pad_left` / `pad_right` whose local +z points toward the other finger (the gel surface is the pad's +z
face) and whose local x/y lie along the face: the sensor convention of `unitac_jax.sim.tactile`.

Arm bodies have gravity compensation (`gravcomp = 1`): the real arm's servo loop holds position under
gravity, and without it a stiff-enough P controller would oscillate at 30 Hz targets.
"""

from __future__ import annotations

import dataclasses
import math

import mujoco
import numpy as np

ARM_JOINTS = tuple(f"joint{i}" for i in range(1, 8))
FINGER_JOINTS = ("finger_left", "finger_right")
ARM_ACTUATORS = tuple(f"act_joint{i}" for i in range(1, 8))
GRIPPER_ACTUATOR = "act_gripper"
GRIPPER_TENDON = "gripper_opening"
PAD_GEOMS = ("pad_left", "pad_right")
FINGER_GEOMS = ("finger_left_geom", "finger_right_geom")
HAND_BODY = "hand"
TCP_SITE = "tcp"
WRIST_CAMERA = "wrist"


@dataclasses.dataclass(frozen=True)
class JointRow:
    name: str
    child: str
    origin_xyz: tuple[float, float, float]
    origin_rpy: tuple[float, float, float]
    axis: tuple[float, float, float]
    limit: float  # symmetric, rad
    effort: float  # N·m
    velocity: float  # rad/s


@dataclasses.dataclass(frozen=True)
class LinkRow:
    mass: float
    com: tuple[float, float, float]
    inertia: tuple[float, float, float]


# rm_75.urdf: parent of row i is the child of row i-1 (base_link for joint1).
RM75_JOINTS = (
    JointRow("joint1", "Link1", (0, 0, 0.2405), (-1.5708, 0, 0), (0, -1, 0), 3.1, 60, 3.14),
    JointRow("joint2", "Link2", (0, 0, 0), (1.5708, 0, 0), (0, 1, 0), 2.268, 60, 3.14),
    JointRow("joint3", "Link3", (0, 0, 0.256), (-1.5708, 0, 0), (0, -1, 0), 3.1, 30, 3.92),
    JointRow("joint4", "Link4", (0, 0, 0), (1.5708, 0, 0), (0, 1, 0), 2.355, 30, 3.92),
    JointRow("joint5", "Link5", (0, 0, 0.21), (-1.5708, 0, 0), (0, -1, 0), 3.1, 10, 3.92),
    JointRow("joint6", "Link6", (0, 0, 0), (1.5708, 0, 0), (0, 1, 0), 2.233, 10, 3.92),
    JointRow("joint7", "Link7", (0, 0, 0.144), (0, 0, 0), (0, 0, 1), 6.28, 10, 3.92),
)

RM75_LINKS = {
    "base_link": LinkRow(1.862, (0.00049987, 5.2709e-05, 0.060019), (0.0017232, 0.0017051, 0.00090158)),
    "Link1": LinkRow(1.574, (0.000241, -0.013273, -0.00995), (0.002487573, 0.002321038, 0.001450554)),
    "Link2": LinkRow(1.217, (-0.000357, -0.106789, 0.005329), (0.003494121, 0.000892721, 0.003444080)),
    "Link3": LinkRow(1.11, (0.000003, -0.01398, -0.011324), (0.001836663, 0.001498875, 0.001062545)),
    "Link4": LinkRow(0.685, (-0.000005, -0.084658, 0.004747), (0.001282444, 0.000373013, 0.001256177)),
    "Link5": LinkRow(0.619, (0.000078, -0.012937, -0.008781), (0.000627336, 0.000542455, 0.000370291)),
    "Link6": LinkRow(0.602, (-0.000014, -0.078524, 0.002819), (0.000780774, 0.000289973, 0.000763955)),
    "Link7": LinkRow(0.107, (0.001094, -0.000077, -0.010119), (0.000044123, 0.000035078, 0.000065445)),
}


@dataclasses.dataclass(frozen=True)
class RobotConfig:
    # Position-servo gains (N·m/rad) and joint damping (N·m·s/rad): roughly critically damped for the
    # arm's reflected inertia + armature, so a 30 Hz target step settles within one control period
    # without overshoot; forces are clipped to the table's efforts.
    kp: tuple[float, ...] = (1200.0, 1200.0, 600.0, 600.0, 200.0, 200.0, 100.0)
    damping: tuple[float, ...] = (60.0, 60.0, 25.0, 25.0, 6.0, 6.0, 3.0)
    armature: tuple[float, ...] = (0.1, 0.1, 0.05, 0.05, 0.02, 0.02, 0.02)
    gripper_kp: float = 2000.0  # N/m on the opening: 1 cm squeeze command ≈ 20 N grip
    # Lowest opening *command* (m). Below 0 means "squeeze harder": the fingers stop on the object (or on
    # each other at 0), and the servo force kp·(width − command) grows until the forcerange clips it, so
    # a firm grip of a 9 mm part reaches the 40 N limit (2000 N/m × (9 + 20) mm = 58 N → 40 N) instead of
    # kp × width = 18 N with a [0, max] range.
    min_opening_command: float = -0.02
    gripper_damping: float = 20.0  # N·s/m per finger
    gripper_force: float = 40.0  # N, actuator force range
    max_opening: float = 0.09  # m between the gel surfaces
    finger_mass: float = 0.08
    pad_half_size: tuple[float, float, float] = (0.010, 0.0125, 0.002)  # x, y along face; z = gel thickness/2
    pad_friction: float = 1.2  # silicone gel on plastic/metal: high friction
    hand_mass: float = 0.4


def rpy_to_quat(rpy) -> np.ndarray:
    """URDF rpy (extrinsic X, Y, Z) to a MuJoCo (w, x, y, z) quaternion."""
    q = np.zeros(4)
    mujoco.mju_euler2Quat(q, np.asarray(rpy, dtype=np.float64), "XYZ")
    return q


def axis_angle_quat(axis, angle: float) -> np.ndarray:
    axis = np.asarray(axis, dtype=np.float64)
    axis = axis / np.linalg.norm(axis)
    return np.concatenate([[math.cos(angle / 2)], math.sin(angle / 2) * axis])


# Link capsule radii (m) and the segment each link spans: from its origin to the next joint origin.
_LINK_RADII = {
    "base_link": 0.05,
    "Link1": 0.045,
    "Link2": 0.04,
    "Link3": 0.04,
    "Link4": 0.035,
    "Link5": 0.035,
    "Link6": 0.032,
    "Link7": 0.03,
}


def _visual_geom(body, name, **kw):
    # Visual-only: cameras see it (group 0), the collision filter never pairs it.
    return body.add_geom(name=name, contype=0, conaffinity=0, group=0, **kw)


def add_robot(spec: mujoco.MjSpec, cfg: RobotConfig = RobotConfig(), base_pos=(0.0, 0.0, 0.0)) -> None:
    """Add the RM75 + gripper + pads + wrist camera to `spec.worldbody`."""
    if len(cfg.kp) != 7 or len(cfg.damping) != 7 or len(cfg.armature) != 7:
        raise ValueError("RobotConfig.kp / damping / armature need 7 entries, one per arm joint")
    spec.add_material(name="robot_mat", rgba=[0.85, 0.85, 0.88, 1.0], specular=0.3)
    spec.add_material(name="gripper_mat", rgba=[0.15, 0.15, 0.17, 1.0])
    spec.add_material(name="pad_mat", rgba=[0.95, 0.55, 0.1, 1.0])

    base = spec.worldbody.add_body(name="base_link", pos=list(base_pos))
    _set_inertial(base, RM75_LINKS["base_link"])
    segments = [j.origin_xyz for j in RM75_JOINTS[1:]] + [(0, 0, 0)]
    _visual_geom(
        base,
        "base_link_geom",
        type=mujoco.mjtGeom.mjGEOM_CAPSULE,
        size=[_LINK_RADII["base_link"], 0, 0],
        fromto=[0, 0, 0.03, 0, 0, RM75_JOINTS[0].origin_xyz[2]],
        material="robot_mat",
    )

    parent = base
    for row, seg in zip(RM75_JOINTS, segments):
        body = parent.add_body(name=row.child, pos=list(row.origin_xyz), quat=list(rpy_to_quat(row.origin_rpy)))
        _set_inertial(body, RM75_LINKS[row.child])
        body.gravcomp = 1.0
        i = int(row.name[-1]) - 1
        body.add_joint(
            name=row.name,
            type=mujoco.mjtJoint.mjJNT_HINGE,
            axis=list(row.axis),
            range=[-row.limit, row.limit],
            limited=mujoco.mjtLimited.mjLIMITED_TRUE,
            damping=cfg.damping[i],
            armature=cfg.armature[i],
        )
        r = _LINK_RADII[row.child]
        if np.linalg.norm(seg) > 1e-6:
            _visual_geom(
                body,
                row.child + "_geom",
                type=mujoco.mjtGeom.mjGEOM_CAPSULE,
                size=[r, 0, 0],
                fromto=[0, 0, 0, *seg],
                material="robot_mat",
            )
        else:  # a joint-housing link of zero length: a sphere at the joint
            _visual_geom(
                body, row.child + "_geom", type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[r * 1.1, 0, 0], material="robot_mat"
            )
        act = spec.add_actuator(name="act_" + row.name, target=row.name, trntype=mujoco.mjtTrn.mjTRN_JOINT)
        act.set_to_position(kp=cfg.kp[i])
        act.ctrlrange = [-row.limit, row.limit]
        act.ctrllimited = mujoco.mjtLimited.mjLIMITED_TRUE
        act.forcerange = [-row.effort, row.effort]
        act.forcelimited = mujoco.mjtLimited.mjLIMITED_TRUE
        parent = body

    _add_gripper(spec, parent, cfg)


def _set_inertial(body, link: LinkRow) -> None:
    body.mass = link.mass
    body.ipos = list(link.com)
    body.inertia = list(link.inertia)
    body.explicitinertial = True


def _add_gripper(spec: mujoco.MjSpec, flange, cfg: RobotConfig) -> None:
    hand = flange.add_body(name=HAND_BODY, pos=[0, 0, 0])
    hand.gravcomp = 1.0
    hand.mass = cfg.hand_mass
    hand.ipos = [0, 0, 0.02]
    hand.inertia = [4e-4, 3e-4, 3e-4]
    hand.explicitinertial = True
    _visual_geom(
        hand, "palm", type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.025, 0.05, 0.02], pos=[0, 0, 0.02], material="gripper_mat"
    )
    # D405-like camera on the palm's back, looking past the fingers (MuJoCo cameras look along -z).
    cam_pos = np.array([-0.055, 0.0, 0.005])
    look_at = np.array([0.0, 0.0, 0.11])
    hand.add_camera(
        name=WRIST_CAMERA, pos=list(cam_pos), quat=list(lookat_quat(cam_pos, look_at, up=(1, 0, 0))), fovy=58.0
    )
    _visual_geom(
        hand,
        "wrist_cam_housing",
        type=mujoco.mjtGeom.mjGEOM_BOX,
        size=[0.01, 0.021, 0.0115],
        pos=[-0.067, 0, 0.005],
        material="gripper_mat",
    )  # behind the lens

    px, py, pz = cfg.pad_half_size
    finger_half = (0.012, 0.005, 0.045)
    for side, sign in (("left", 1.0), ("right", -1.0)):
        finger = hand.add_body(name="finger_" + side, pos=[0, 0, 0.04])
        finger.gravcomp = 1.0
        finger.mass = cfg.finger_mass
        finger.ipos = [0, sign * 0.01, 0.045]
        finger.inertia = [6e-5, 6e-5, 1e-5]
        finger.explicitinertial = True
        finger.add_joint(
            name="finger_" + side,
            type=mujoco.mjtJoint.mjJNT_SLIDE,
            axis=[0, sign, 0],
            range=[0.0, cfg.max_opening / 2],
            limited=mujoco.mjtLimited.mjLIMITED_TRUE,
            damping=cfg.gripper_damping,
            armature=0.01,
        )
        # At q = 0 the gel surface of each pad lies on the hand's y = 0 plane (opening 0).
        finger.add_geom(
            name=f"finger_{side}_geom",
            type=mujoco.mjtGeom.mjGEOM_BOX,
            contype=0,
            conaffinity=0,
            size=list(finger_half),
            pos=[0, sign * (2 * pz + finger_half[1]), finger_half[2]],
            material="gripper_mat",
        )
        # Pad local +z toward the other finger: rotate +90° (left) / -90° (right) about hand x.
        pad_quat = axis_angle_quat((1, 0, 0), sign * math.pi / 2)
        finger.add_geom(
            name="pad_" + side,
            type=mujoco.mjtGeom.mjGEOM_BOX,
            contype=0,
            conaffinity=0,
            size=[px, py, pz],
            pos=[0, sign * pz, PAD_CENTER_Z],
            quat=list(pad_quat),
            friction=[cfg.pad_friction, 0.01, 0.001],
            material="pad_mat",
            condim=3,
        )
    hand.add_site(name=TCP_SITE, pos=[0, 0, 0.04 + PAD_CENTER_Z], size=[0.004, 0, 0])

    tendon = spec.add_tendon(name=GRIPPER_TENDON)
    tendon.wrap_joint("finger_left", 1.0)
    tendon.wrap_joint("finger_right", 1.0)
    act = spec.add_actuator(name=GRIPPER_ACTUATOR, target=GRIPPER_TENDON, trntype=mujoco.mjtTrn.mjTRN_TENDON)
    act.set_to_position(kp=cfg.gripper_kp)
    act.ctrlrange = [cfg.min_opening_command, cfg.max_opening]
    act.ctrllimited = mujoco.mjtLimited.mjLIMITED_TRUE
    act.forcerange = [-cfg.gripper_force, cfg.gripper_force]
    act.forcelimited = mujoco.mjtLimited.mjLIMITED_TRUE
    spec.add_equality(
        name="finger_sym",
        type=mujoco.mjtEq.mjEQ_JOINT,
        name1="finger_right",
        name2="finger_left",
        data=[0, 1, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0],
        objtype=mujoco.mjtObj.mjOBJ_JOINT,
    )


PAD_CENTER_Z = 0.07  # pad centre along the finger, from the finger base (m); near the fingertip


def lookat_quat(pos, target, up=(0, 0, 1)) -> np.ndarray:
    """Quaternion of a MuJoCo camera at `pos` looking at `target` (camera -z forward, +y up)."""
    fwd = np.asarray(target, float) - np.asarray(pos, float)
    fwd /= np.linalg.norm(fwd)
    z = -fwd
    x = np.cross(np.asarray(up, float), z)
    if np.linalg.norm(x) < 1e-9:
        raise ValueError("lookat_quat: `up` is parallel to the viewing direction; pick another up vector")
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    mat = np.stack([x, y, z], axis=1)
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, mat.reshape(-1))
    return q
