"""A small MjSpec scene for the sensor tests: two slide-jointed gel pads squeezing a free object.

World axes: the pads close along x, y is horizontal, z is up; gravity is off so that only the grip and
the test's external pulls load the pads. Pad frames follow the pad convention of `unitac_jax.sim.tactile`:
  left pad  (x < 0): local z = world +x (gel faces the object), local y = world +z, local x = world +y
  right pad (x > 0): local z = world -x,                        local y = world +z, local x = world -y
so a pull of the object along world +y is a pull along the left pad's +x and the right pad's -x.

Two free objects share the model so that one compiled rollout covers both: a box (face contact) and a
capsule lying along world y (line contact along the pads' local x). `initial_qpos(m, which)` puts one of
them between the pads and parks the other out of the way (gravity is off, so parked bodies stay put).
Both sit off the pad centre so that the contact-centroid test is not trivially at the centre.
A mocap "occluder" box (no collisions) is parked out of view and moved in by the camera tests; static
primitives of every ray-castable type (a cylinder included) sit behind the grasp for ray checks.
"""

from __future__ import annotations

import mujoco
import numpy as np

PAD_HALF = (0.012, 0.016, 0.003)  # (sx, sy, sz): 24 x 32 mm gel face, 6 mm thick pad
PAD_Z = 0.10
GAP = 0.004  # gap between each gel face and the box before closing
KP = 400.0  # N/m position-actuator gain: grip force ~ KP * (ctrl - contact travel)
# Per object: geom type, size, half-extent along the squeeze axis (world x), centre relative to the pad
# centres (world) when grasped, local axes (columns: geom x, y, z in world), parking spot (world).
OBJECTS = {
    "box": dict(
        type=mujoco.mjtGeom.mjGEOM_BOX,
        size=(0.010, 0.004, 0.005),
        half_x=0.010,
        offset=(0.0, 0.005, -0.004),
        axes=((1, 0, 0), (0, 1, 0), (0, 0, 1)),
        park=(0.15, 0.0, -0.3),
    ),
    "capsule": dict(
        type=mujoco.mjtGeom.mjGEOM_CAPSULE,
        size=(0.006, 0.007, 0.0),
        half_x=0.006,
        offset=(0.0, 0.002, -0.003),
        axes=((0, 0, 1), (1, 0, 0), (0, 1, 0)),
        park=(-0.15, 0.0, -0.3),
    ),
}
OBJ_HALF = OBJECTS["box"]["size"]
# Slide travel at which a pad touches each object (the pads start GAP away from the box).
CONTACT_TRAVEL = {name: GAP + OBJECTS["box"]["half_x"] - o["half_x"] for name, o in OBJECTS.items()}
OBJ_COLOR = (0.9, 0.1, 0.1, 1.0)
OCCLUDER_COLOR = (0.1, 0.2, 0.9, 1.0)
OCCLUDER_PARK = (0.0, 0.0, -1.0)


def _quat_from_axes(x, y, z) -> np.ndarray:
    mat = np.stack([x, y, z], axis=1).astype(np.float64).reshape(-1)  # columns = local axes in world
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, mat)
    return q


def build_spec() -> mujoco.MjSpec:
    spec = mujoco.MjSpec()
    spec.modelname = "sensor_scene"
    spec.option.timestep = 0.002
    spec.option.gravity = [0.0, 0.0, 0.0]
    spec.add_material(name="floor_mat", rgba=[0.3, 0.6, 0.3, 1.0])
    world = spec.worldbody

    floor = world.add_geom(name="floor", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[0.5, 0.5, 0.01])
    floor.material = "floor_mat"
    floor.contype = 0
    floor.conaffinity = 0

    pad_x = OBJECTS["box"]["half_x"] + GAP + PAD_HALF[2]
    for side, sign in (("left", -1.0), ("right", 1.0)):
        body = world.add_body(name=f"finger_{side}", pos=[sign * pad_x, 0.0, PAD_Z])
        body.add_joint(
            name=f"slide_{side}",
            type=mujoco.mjtJoint.mjJNT_SLIDE,
            axis=[-sign, 0.0, 0.0],
            damping=8.0,
            range=[-0.01, 0.03],
            limited=mujoco.mjtLimited.mjLIMITED_TRUE,
        )
        z = np.array([-sign, 0.0, 0.0])
        y = np.array([0.0, 0.0, 1.0])
        body.add_geom(
            name=f"pad_{side}",
            type=mujoco.mjtGeom.mjGEOM_BOX,
            size=list(PAD_HALF),
            mass=0.05,
            quat=_quat_from_axes(np.cross(y, z), y, z),
            rgba=[0.8, 0.8, 0.8, 1.0],
            friction=[1.0, 0.005, 0.0001],
        )
        act = spec.add_actuator(name=f"grip_{side}", target=f"slide_{side}", trntype=mujoco.mjtTrn.mjTRN_JOINT)
        act.set_to_position(kp=KP)
        act.ctrlrange = [-0.01, 0.05]
        act.ctrllimited = mujoco.mjtLimited.mjLIMITED_TRUE

    for name, o in OBJECTS.items():
        off = o["offset"]
        pos = [off[0], off[1], PAD_Z + off[2]] if name == "box" else list(o["park"])
        body = world.add_body(name=name, pos=pos)
        body.add_freejoint(name=f"{name}_free")
        body.add_geom(
            name="object" if name == "box" else name,
            type=o["type"],
            size=list(o["size"]),
            mass=0.05,
            rgba=list(OBJ_COLOR),
            quat=_quat_from_axes(*(np.asarray(a, float) for a in o["axes"])),
        )

    occ = world.add_body(name="occluder", mocap=True, pos=list(OCCLUDER_PARK))
    g = occ.add_geom(
        name="occluder", type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.02, 0.002, 0.02], rgba=list(OCCLUDER_COLOR)
    )
    g.contype = 0
    g.conaffinity = 0

    # Static primitives of every castable type behind the grasp (no collisions): ray-caster checks.
    verts = np.array([[0.02, 0, 0], [-0.02, 0, 0], [0, 0.02, 0], [0, -0.02, 0], [0, 0, 0.02], [0, 0, -0.02]])
    spec.add_mesh(name="octa", uservert=verts.reshape(-1).tolist())
    decor = [
        ("d_sphere", mujoco.mjtGeom.mjGEOM_SPHERE, [0.015, 0, 0], [-0.08, 0.12, 0.10], None),
        ("d_capsule", mujoco.mjtGeom.mjGEOM_CAPSULE, [0.01, 0.02, 0], [-0.04, 0.12, 0.10], [0.9, 0.3, 0.1, 0]),
        ("d_ellipsoid", mujoco.mjtGeom.mjGEOM_ELLIPSOID, [0.02, 0.01, 0.015], [0.0, 0.14, 0.14], None),
        ("d_cylinder", mujoco.mjtGeom.mjGEOM_CYLINDER, [0.012, 0.02, 0], [0.04, 0.12, 0.10], [0.3, 0.9, 0.2, 0.5]),
        ("d_box", mujoco.mjtGeom.mjGEOM_BOX, [0.01, 0.015, 0.02], [0.08, 0.12, 0.10], [0.5, 0.2, 0.4, 0.1]),
        ("d_mesh", mujoco.mjtGeom.mjGEOM_MESH, None, [0.0, 0.12, 0.05], [0.2, 0.1, 0.3, 0.4]),
    ]
    for name, typ, size, pos, axisangle in decor:
        g = world.add_geom(name=name, type=typ, pos=pos, rgba=[0.6, 0.6, 0.2, 1.0])
        if size is not None:
            g.size = size
        if typ == mujoco.mjtGeom.mjGEOM_MESH:
            g.meshname = "octa"
        if axisangle is not None:
            q = np.zeros(4)
            mujoco.mju_axisAngle2Quat(q, np.asarray(axisangle[:3]) / np.linalg.norm(axisangle[:3]), 0.7 + axisangle[3])
            g.quat = q
        g.contype = 0
        g.conaffinity = 0

    # Cameras look along their local -z with +y up.
    front = world.add_camera(name="front", pos=[0.0, -0.12, PAD_Z], fovy=40.0)
    front.quat = _quat_from_axes(np.array([1.0, 0, 0]), np.array([0, 0, 1.0]), np.array([0, -1.0, 0]))
    top = world.add_camera(name="top", pos=[0.0, 0.03, 0.25], fovy=45.0)
    top.quat = _quat_from_axes(np.array([1.0, 0, 0]), np.array([0, 1.0, 0]), np.array([0, 0, 1.0]))
    return spec


def build_model() -> mujoco.MjModel:
    return build_spec().compile()


def initial_qpos(m: mujoco.MjModel, which: str) -> np.ndarray:
    """qpos0 with object `which` ('box' or 'capsule') between the pads and the other one parked."""
    qpos = m.qpos0.copy()
    for name, o in OBJECTS.items():
        adr = m.jnt_qposadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, f"{name}_free")]
        off = o["offset"]
        qpos[adr : adr + 3] = [off[0], off[1], PAD_Z + off[2]] if name == which else o["park"]
    return qpos


def ids(m: mujoco.MjModel) -> dict:
    g = lambda n: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, n)
    b = lambda n: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, n)
    return {
        "pads": (g("pad_left"), g("pad_right")),
        "object": g("object"),
        "capsule": g("capsule"),
        "occluder": g("occluder"),
        "cams": (
            mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, "front"),
            mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, "top"),
        ),
        "occluder_mocap": int(m.body_mocapid[b("occluder")]),
        "bodies": {"box": b("box"), "capsule": b("capsule")},
    }
