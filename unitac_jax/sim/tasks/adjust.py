"""In-hand adjustment: slide (pencil) or turn (tube) a grasped object to a target pose *in the grasp*.

Both objects start grasped with their axis along the TCP x axis (along the pad face, across the finger
length). The target, drawn per episode and stored in `info["target"]`, is relative to the hand, so the
arm cannot reach it by moving: the expert must push the object against the environment (a stop block
or the table) while loosening the grip just enough to let it slip: a matter of grip force and shear,
which the tactile fields report and the cameras barely see.

- adjust_pencil: pencil (capsule r 3.5 mm, 15 cm long). Offset = (pencil centre − TCP) · TCP x.
  Starts 15–25 mm off-centre toward the stop block (a mocap box on the table in front of its far tip),
  target −5…+5 mm; pushing the far tip on the block slides the pencil toward TCP +x (world −x at home).
  Success: |offset − target| ≤ 2 mm and the pencil still held (`held`).
- adjust_tube: tube (capsule r 9 mm, 12 cm long, smoother: pad–tube friction 0.8). Angle = rotation of
  the tube axis about the pad normal (TCP y) from TCP x. Starts at 0, target 15…29°; pressing one end on
  the table pivots it in the grasp. Success: |angle − target| ≤ 4° and still held (`held`).
  Targets stop at 29°: the arm cannot tilt the hand much past 0.55 rad here (see `target_range`).

"Held" is geometric: the part's centre stays within a few mm of the grasp frame (`held_radius` of the TCP:
off the pencil's axis for the pencil, whose slide along it is the task's measure; all of it for the tube).
With the stick–slip element (`physics.stiction`, on by default) a gripped part does not creep, so a part that
has moved that far in the hand has slipped out of the grasp. `held_test="grasp"` keeps the contact test the
tasks used while MuJoCo's soft friction let a held part creep (both pads press, the axis crosses the faces).
"""

from __future__ import annotations

import dataclasses
from typing import ClassVar, Literal

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from unitac_jax.sim import scene as scene_lib
from unitac_jax.sim.tasks import base

# Capsule local z along TCP x: +90° about TCP y.
_ALONG_TCP_X = jnp.array([np.cos(np.pi / 4), 0.0, np.sin(np.pi / 4), 0.0], jnp.float32)


def _tcp_frame(d, tcp_site):
    return d.site_xpos[tcp_site], d.site_xmat[tcp_site]


@dataclasses.dataclass(frozen=True)
class _Adjust(base.Task):
    category: str = "adjust"
    prefix: str = ""
    radius: float = 0.0035
    half_length: float = 0.075
    mass: float = 0.01
    pad_friction: float = 1.0
    target_range: tuple[float, float] = (-0.025, -0.015)
    start_range: float = 0.003
    tolerance: float = 0.002
    # "Still held" (see `held`): "radius" (the object's centre within `held_radius` of the TCP) or "grasp"
    # (both pads press on the object, its axis crossing the pad faces).
    held_test: Literal["radius", "grasp"] = "radius"
    held_min_force: float = 0.5  # N per pad ("grasp"): an object the pads only graze is not held
    held_radius: float = 0.003
    # How evaluation reports |measure − target| (closed_loop.progress_measures): scale from the measure's SI unit.
    measure_unit: str = "mm"
    measure_scale: float = 1e3
    # None: the scene's PAIR_SOLIMP for the pad–object pairs.
    pad_solimp: tuple[float, float, float, float, float] | None = None

    def _add_object(self, spec, material):
        body = base.add_free_body(spec, self.prefix, pos=(0.35, 0, 0.1))
        g = body.add_geom(
            name=self.prefix + "_geom",
            type=mujoco.mjtGeom.mjGEOM_CAPSULE,
            size=[self.radius, self.half_length, 0],
            contype=0,
            conaffinity=0,
            material=material,
        )
        g.mass = self.mass
        for pad in base.PADS:
            scene_lib.add_pair(spec, pad, self.prefix + "_geom", friction=self.pad_friction, solimp=self.pad_solimp)
        scene_lib.add_pair(spec, self.prefix + "_geom", scene_lib.TABLE_GEOM, friction=0.8)

    def resolve(self, m):
        ids = base.TaskIds(
            object_body=int(m.body(self.prefix).id),
            object_qadr=base.free_joint_qpos_adr(m, self.prefix),
            object_geom=base.geom_id(m, self.prefix + "_geom"),
            tcp_site=int(m.site("tcp").id),
            pad_geoms=tuple(base.geom_id(m, g) for g in base.PADS),
        )
        return ids

    def _start_offset(self, key) -> tuple[jax.Array, jax.Array]:
        """(local offset in the TCP frame, local quat) at reset."""
        return jnp.array([base.uniform(key, self.start_range), 0.0, 0.0]), _ALONG_TCP_X

    def reset(self, ids, ctx, key):
        k_start, k_target, k_fix = jax.random.split(key, 3)
        qpos = jnp.asarray(ctx.qpos0, jnp.float32)
        offset, quat_local = self._start_offset(k_start)
        pos, quat = base.place_in_grasp(ctx, offset, quat_local)
        a = ids["object_qadr"]
        qpos = qpos.at[a : a + 3].set(pos).at[a + 3 : a + 7].set(quat)
        lo, hi = self.target_range
        target = jax.random.uniform(k_target, (), minval=lo, maxval=hi)
        mocap_pos, mocap_quat = self._place_fixture(ids, ctx, k_fix)
        return qpos, mocap_pos, mocap_quat, {"target": target}

    def _place_fixture(self, ids, ctx, key):
        return jnp.asarray(ctx.mocap_pos0, jnp.float32), jnp.asarray(ctx.mocap_quat0, jnp.float32)

    def in_hand(self, ids, d) -> tuple[jax.Array, jax.Array, jax.Array]:
        """Object centre in the TCP frame (3,), its axis in the TCP frame (3,)."""
        p, r = _tcp_frame(d, ids["tcp_site"])
        b = ids["object_body"]
        centre = r.T @ (d.xpos[b] - p)
        axis = r.T @ d.xmat[b][:, 2]
        axis = axis * jnp.where(axis[0] < 0, -1.0, 1.0)  # a capsule has no head/tail: take the +x-ward end
        return centre, axis

    def held(self, ids, m, d) -> jax.Array:
        """Is the object still in the grasp? `held_test` "radius": its centre within `held_radius` of the TCP
        (the y/z offset for the pencil, whose x offset is the task's measure; all of it for the tube). "grasp":
        each pad presses on it with at least `held_min_force`, and its axis passes through the pad faces (the
        axis point nearest the TCP lies within the face's half-extents along TCP x and z).

        Why "radius" again: "grasp" stood in while soft friction let a gripped part creep a few mm along the
        pads; with static friction a part that far from the grasp frame has slipped (docs/EXPERTS.md)."""
        centre, axis = self.in_hand(ids, d)
        if self.held_test == "radius":
            return jnp.linalg.norm(self._off_axis(centre)) <= self.held_radius
        if self.held_test != "grasp":
            raise ValueError(f"{self.name}: held_test must be 'grasp' or 'radius', got {self.held_test!r}")
        pads = ids["pad_geoms"]
        fn = base.contact_normal_forces(m, d)  # once for both pads
        forces = jnp.stack([jnp.sum(fn * base.pair_mask(d, ids["object_geom"], [p])) for p in pads])
        nearest = centre - jnp.dot(centre, axis) * axis
        # Pad box local (x, y) span the gel face; local y runs along the finger (TCP z), see robot.py.
        half = m.geom_size[pads[0]]
        on_face = (jnp.abs(nearest[0]) <= half[0]) & (jnp.abs(nearest[2]) <= half[1])
        return jnp.all(forces >= self.held_min_force) & on_face

    def _off_axis(self, centre):
        """The part of the in-hand centre offset the radius test counts."""
        return centre

    def success(self, ids, m, d, info):
        """Still held, and the in-hand `measure` (pencil slide, tube angle) within `tolerance` of the target."""
        return self.held(ids, m, d) & (jnp.abs(self.measure(ids, d) - info["target"]) <= self.tolerance)

    def privileged(self, ids, m, d, info):
        centre, axis = self.in_hand(ids, d)
        b = ids["object_body"]
        c = d._impl.contact  # pylint: disable=protected-access
        g = ids["object_geom"]
        mine = (c.geom[:, 0] == g) | (c.geom[:, 1] == g)
        pads = jnp.asarray(ids["pad_geoms"])
        with_pad = jnp.any((c.geom[:, :1] == pads[None]) | (c.geom[:, 1:] == pads[None]), axis=1)
        return {
            "object_pos": d.xpos[b],
            "object_quat": d.xquat[b],
            "object_in_hand": centre,
            "axis_in_hand": axis,
            "measure": self.measure(ids, d),
            "target": info["target"],
            # N, object against the environment (stop block / table), not the pads
            "contact_force": jnp.sum(base.contact_normal_forces(m, d) * (mine & ~with_pad)),
        }

    # Fine alignment: the in-hand measure within ALIGN_TOLERANCES × tolerance of its target, the last part
    # of the slide or turn where the grip is loosened and a push shifts the part the most.
    ALIGN_TOLERANCES: ClassVar[float] = 3.0
    phases: ClassVar[tuple[str, ...]] = ("reset", "contact", "align")

    def phase_events(self, ids, m, d, info):
        near = jnp.abs(self.measure(ids, d) - info["target"]) <= self.ALIGN_TOLERANCES * self.tolerance
        return {**super().phase_events(ids, m, d, info), "align": near}


@dataclasses.dataclass(frozen=True)
class AdjustPencil(_Adjust):
    name: str = "adjust_pencil"
    instruction: str = "slide the pencil back in the grasp"
    prefix: str = "pencil"
    home_tcp_pos: tuple[float, float, float] = (0.32, 0.0, 0.06)
    grasp_width: float | None = 0.007
    # The pencil starts grasped 15–25 mm off-centre toward the stop block (its far tip sticking out); the
    # target is near the middle of the grasp. Pushing the far tip on the block slides the pencil toward
    # the TCP's +x (world −x at home): the offset grows from the start toward the target. Ending near the
    # middle matters: held 15–25 mm off-centre, the 10 g pencil's weight pivots it in the grasp by MuJoCo's
    # soft-friction creep (≈ 2 mrad per step, whatever the grip), which swings its centre off the TCP axis
    # by more than the 3 mm the predicate allows within a few seconds.
    start_interval: tuple[float, float] = (-0.025, -0.015)
    target_range: tuple[float, float] = (-0.005, 0.005)
    stop_half: tuple[float, float, float] = (0.01, 0.03, 0.04)
    stop_gap: float = 0.02  # between the far tip of a pencil 25 mm off-centre and the stop block

    def _start_offset(self, key):
        lo, hi = self.start_interval
        x = jax.random.uniform(key, (), minval=lo, maxval=hi)
        return jnp.array([x, 0.0, 0.0]), _ALONG_TCP_X

    def build(self, spec):
        spec.add_material(name="pencil_mat", rgba=[0.95, 0.75, 0.1, 1.0])
        spec.add_material(name="stop_mat", rgba=[0.35, 0.35, 0.4, 1.0])
        self._add_object(spec, "pencil_mat")
        # In front of the pencil's far tip (world +x; the TCP x axis points to world −x at home).
        x = (
            self.home_tcp_pos[0]
            + self.half_length
            + self.radius
            - self.start_interval[0]
            + self.stop_gap
            + self.stop_half[0]
        )
        stop = base.add_mocap_body(spec, "pencil_stop", pos=(x, self.home_tcp_pos[1], self.stop_half[2]))
        base.box(stop, "pencil_stop_geom", self.stop_half, material="stop_mat")
        scene_lib.add_pair(spec, "pencil_geom", "pencil_stop_geom", friction=0.5)

    def resolve(self, m):
        ids = super().resolve(m)
        ids["stop_mocap"] = base.mocap_id(m, "pencil_stop")
        ids["stop_body"] = int(m.body("pencil_stop").id)
        return ids

    def _place_fixture(self, ids, ctx, key):
        pos = jnp.asarray(ctx.mocap_pos0, jnp.float32)
        pos = pos.at[ids["stop_mocap"], 1].add(base.uniform(key, 0.01))
        return pos, jnp.asarray(ctx.mocap_quat0, jnp.float32)

    def measure(self, ids, d):
        return self.in_hand(ids, d)[0][0]  # slide offset along TCP x (m)

    def _off_axis(self, centre):
        return centre[1:]  # the slide along TCP x is the task's measure, not a loss of grasp

    def privileged(self, ids, m, d, info):
        out = super().privileged(ids, m, d, info)
        out["target_pos"] = d.xpos[ids["stop_body"]]
        return out


@dataclasses.dataclass(frozen=True)
class AdjustTube(_Adjust):
    name: str = "adjust_tube"
    instruction: str = "turn the tube in the grasp"
    prefix: str = "tube"
    home_tcp_pos: tuple[float, float, float] = (0.33, 0.0, 0.08)
    radius: float = 0.009
    half_length: float = 0.05
    mass: float = 0.03
    pad_friction: float = 0.8
    grasp_width: float | None = 0.018
    # rad (15–29°). The in-hand angle cannot exceed the hand's tilt about world y, and the RM75 holds the
    # hand at most ≈0.55 rad off vertical at this home pose (joint4 limit; measured with solve_ik_c, as
    # for wipe_vase's near side); the pivot needs ≈0.05 rad of tilt beyond the target. The earlier
    # 15–35° range put its top 15% out of reach.
    target_range: tuple[float, float] = (0.26, 0.50)
    tolerance: float = 0.07  # rad (4°)
    held_radius: float = 0.005
    measure_unit: str = "deg"
    measure_scale: float = float(180.0 / np.pi)

    def build(self, spec):
        spec.add_material(name="tube_mat", rgba=[0.2, 0.75, 0.35, 1.0])
        self._add_object(spec, "tube_mat")

    def measure(self, ids, d):
        _, axis = self.in_hand(ids, d)
        return jnp.arctan2(-axis[2], axis[0])  # rotation about TCP y, positive tilting the +x end up

    def privileged(self, ids, m, d, info):
        out = super().privileged(ids, m, d, info)
        out["target_pos"] = out["object_pos"]
        return out
