"""What every task scene provides, and helpers shared by the task modules.

A task is a frozen dataclass with:
- `build(spec)`: adds its objects (free bodies), fixtures (mocap bodies, so per-episode fixture poses
  come from the reset key without recompiling) and the explicit contact pairs that can matter.
- `home_tcp_pos` / `home_yaw`: where the gripper starts (hand pointing down); the env solves IK once at
  build time. `grasp_width` (pad separation at reset) if the object starts grasped, else None.
- `resolve(mj_model) -> TaskIds`: static indices (body ids, qpos addresses, mocap ids, geom ids).
- `reset(ids, ctx, key) -> (qpos, mocap_pos, mocap_quat, info)`: per-episode randomisation of object and
  fixture poses; `info` is a dict of arrays carried in the state (targets, wiping coverage, …).
- `update(ids, m, d, info) -> info` (once per control step), `success(ids, m, d, info) -> bool[]`,
  `privileged(ids, m, d, info) -> dict` (poses/forces a scripted expert needs).
- `randomize(ids, m, key) -> dict of model fields` for domain randomisation by vmap.
- `phase_events(ids, m, d, info) -> {phase: bool[]}`: which of the task's `phases` (a subset of
  `sim.perturb.PHASES`) is under way in state `d`, for pushes whose onset is tied to one.
"""

from __future__ import annotations

import dataclasses
from typing import Any, ClassVar

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from unitac_jax.sim import robot as robot_lib

Info = dict[str, jax.Array]


@dataclasses.dataclass(frozen=True)
class ResetContext:
    """Static facts about the home configuration the task places things relative to."""

    qpos0: np.ndarray  # full qpos at home (arm from IK, fingers at the grasp width)
    mocap_pos0: np.ndarray
    mocap_quat0: np.ndarray
    tcp_pos: np.ndarray  # TCP world position at home
    tcp_mat: np.ndarray  # TCP world rotation at home (3, 3)


class TaskIds(dict):
    """Static integer indices of a compiled task scene (a plain dict; values are Python ints / tuples)."""

    def __getattr__(self, k):
        try:
            return self[k]
        except KeyError:
            raise AttributeError(f"task ids have no {k!r}; known: {sorted(self)}") from None


def free_joint_qpos_adr(m: mujoco.MjModel, body: str) -> int:
    b = m.body(body)
    if b.jntnum[0] != 1 or m.jnt_type[b.jntadr[0]] != mujoco.mjtJoint.mjJNT_FREE:
        raise ValueError(f"body {body!r} has no free joint")
    return int(m.jnt_qposadr[b.jntadr[0]])


def mocap_id(m: mujoco.MjModel, body: str) -> int:
    mid = int(m.body_mocapid[m.body(body).id])
    if mid < 0:
        raise ValueError(f"body {body!r} is not a mocap body")
    return mid


def geom_id(m: mujoco.MjModel, name: str) -> int:
    return int(m.geom(name).id)


def quat_mul(a: jax.Array, b: jax.Array) -> jax.Array:
    w1, x1, y1, z1 = a[0], a[1], a[2], a[3]
    w2, x2, y2, z2 = b[0], b[1], b[2], b[3]
    return jnp.stack(
        [
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        ]
    )


def yaw_quat(yaw: jax.Array) -> jax.Array:
    return jnp.stack([jnp.cos(yaw / 2), 0.0 * yaw, 0.0 * yaw, jnp.sin(yaw / 2)])


def quat_to_mat(q: jax.Array) -> jax.Array:
    return mjx._src.math.quat_to_mat(q)  # pylint: disable=protected-access


def uniform(key: jax.Array, half_range, shape=None) -> jax.Array:
    half = jnp.asarray(half_range, dtype=jnp.float32)
    return jax.random.uniform(key, half.shape if shape is None else shape, minval=-half, maxval=half)


def place_in_grasp(ctx: ResetContext, local_offset: jax.Array, local_quat: jax.Array) -> tuple[jax.Array, jax.Array]:
    """World pose of an object whose frame sits at `local_offset` (TCP frame) with `local_quat` rel. to TCP."""
    tcp_mat = jnp.asarray(ctx.tcp_mat, jnp.float32)
    pos = jnp.asarray(ctx.tcp_pos, jnp.float32) + tcp_mat @ local_offset
    tcp_quat = np.zeros(4)
    mujoco.mju_mat2Quat(tcp_quat, np.asarray(ctx.tcp_mat, np.float64).reshape(-1))
    return pos, quat_mul(jnp.asarray(tcp_quat, jnp.float32), local_quat)


def contact_normal_forces(m: mjx.Model, d: mjx.Data) -> jax.Array:
    """Normal force (N, >= 0) of every contact slot, zero for inactive ones."""
    from unitac_jax.sim import tactile

    return tactile.contact_forces(m, d)[:, 0]


def pair_mask(d: mjx.Data, geom_a: int, geom_b_ids) -> jax.Array:
    """Contact slots whose geoms are `geom_a` and one of `geom_b_ids` (either order)."""
    c = d._impl.contact  # pylint: disable=protected-access
    g1, g2 = c.geom[:, 0], c.geom[:, 1]
    b = jnp.asarray(np.asarray(geom_b_ids, np.int32))
    in_b1 = jnp.any(g1[:, None] == b[None], axis=1)
    in_b2 = jnp.any(g2[:, None] == b[None], axis=1)
    return ((g1 == geom_a) & in_b2) | ((g2 == geom_a) & in_b1)


def force_between(m: mjx.Model, d: mjx.Data, geom_a: int, geom_b_ids) -> tuple[jax.Array, jax.Array]:
    """Total normal force between `geom_a` and the geoms `geom_b_ids`, and its force-weighted position."""
    fn = contact_normal_forces(m, d) * pair_mask(d, geom_a, geom_b_ids)
    total = jnp.sum(fn)
    pos = d._impl.contact.pos  # pylint: disable=protected-access
    where = jnp.sum(pos * fn[:, None], axis=0) / jnp.maximum(total, 1e-9)
    return total, where


# A phase event's contact: the held part's normal force on the fixture or surface above the solver's
# resting-contact noise (a few mN), well below any deliberate press (≥ 0.5 N in every task).
CONTACT_EVENT_N = 0.1


@dataclasses.dataclass(frozen=True)
class Task:
    name: str = ""
    category: str = ""
    instruction: str = ""
    home_tcp_pos: tuple[float, float, float] = (0.35, 0.0, 0.15)
    home_yaw: float = 0.0
    grasp_width: float | None = None  # pad separation at reset when the object starts grasped
    grasp_squeeze: float = 0.006  # commanded opening = grasp_width - squeeze (grip ≈ kp · squeeze)

    def build(self, spec: mujoco.MjSpec) -> None:
        raise NotImplementedError

    def resolve(self, m: mujoco.MjModel) -> TaskIds:
        raise NotImplementedError

    def reset(self, ids: TaskIds, ctx: ResetContext, key: jax.Array):
        raise NotImplementedError

    def update(self, ids: TaskIds, m: mjx.Model, d: mjx.Data, info: Info) -> Info:
        return info

    def reset_info(self, ids: TaskIds, m: mjx.Model, info: Info) -> Info:
        """At reset, with the episode's model: add to `info` what the episode's (domain-randomised) model fixes,
        so experts that get no model at `init` can read it."""
        return info

    def constrain(self, ids: TaskIds, m: mjx.Model, d: mjx.Data) -> mjx.Data:
        """After each control step's physics: switch task constraints (e.g. a socket latch) on or off."""
        return d

    def success(self, ids: TaskIds, m: mjx.Model, d: mjx.Data, info: Info) -> jax.Array:
        raise NotImplementedError

    def privileged(self, ids: TaskIds, m: mjx.Model, d: mjx.Data, info: Info) -> dict[str, jax.Array]:
        raise NotImplementedError

    def held_body(self, ids: TaskIds) -> int:
        """Body id of the object the perturbation profile pushes (the held / manipulated object)."""
        return ids["object_body"]

    def randomize(self, ids: TaskIds, m: mjx.Model, key: jax.Array) -> dict[str, Any]:
        """Per-model domain randomisation: pair friction ±20%, object mass ±20%."""
        k1, k2 = jax.random.split(key)
        fr_scale = jax.random.uniform(k1, (m.pair_friction.shape[0], 1), minval=0.8, maxval=1.2)
        mass_scale = jax.random.uniform(k2, (), minval=0.8, maxval=1.2)
        body = ids["object_body"]
        return {
            "pair_friction": m.pair_friction * fr_scale,
            "body_mass": m.body_mass.at[body].multiply(mass_scale),
            "body_inertia": m.body_inertia.at[body].multiply(mass_scale),
        }

    # The onset phases `phase_events` reports ("reset" is always under way).
    phases: ClassVar[tuple[str, ...]] = ("reset", "contact")

    def phase_events(self, ids: TaskIds, m: mjx.Model, d: mjx.Data, info: Info) -> dict[str, jax.Array]:
        """{phase: bool[]} of the phases under way in `d` (jittable): "contact" when the task's own
        privileged contact force (the held part on the fixture or surface, not the pads) exceeds
        CONTACT_EVENT_N. Tasks with an alignment or meshing phase add theirs."""
        force = self.privileged(ids, m, d, info)["contact_force"]
        return {"reset": jnp.ones((), bool), "contact": force > CONTACT_EVENT_N}


def add_free_body(spec: mujoco.MjSpec, name: str, pos=(0, 0, 0)):
    body = spec.worldbody.add_body(name=name, pos=list(pos))
    body.add_freejoint(name=name + "_free")
    return body


def add_mocap_body(spec: mujoco.MjSpec, name: str, pos=(0, 0, 0)):
    return spec.worldbody.add_body(name=name, pos=list(pos), mocap=True)


def box(body, name: str, half, pos=(0, 0, 0), material: str | None = None, mass: float | None = None, **kw):
    g = body.add_geom(
        name=name, type=mujoco.mjtGeom.mjGEOM_BOX, size=list(half), pos=list(pos), contype=0, conaffinity=0, **kw
    )
    if material:
        g.material = material
    if mass is not None:
        g.mass = mass
    return g


PADS = robot_lib.PAD_GEOMS
