"""Gear assembly: lower a grasped gear onto a shaft so that it meshes with a fixed gear.

Fixture (one mocap body, moved and turned per episode): a vertical shaft (capsule r 4 mm) on a collar,
and a fixed mating gear whose centre is one centre distance away along the fixture's +x. Held gear (free
body, grasped by a handle on its hub): a square bore (four boxes, 0.5 mm clearance around the shaft)
and box teeth on its pitch circle. Both gears have the same circular pitch; a fixed tooth points at the
shaft, so the held gear meshes only when one of its tooth gaps faces the fixed gear; the fixture's yaw
is drawn over ± half a pitch, so the gear starts up to half a pitch off the meshing phase and must be
turned (joint 7) to mesh. Unmeshed, its teeth sit on the fixed teeth
8 mm above the seat, a stall the pads feel long before a camera sees it.

Contact pairs are filtered to what can touch: held teeth × the 3 fixed teeth facing the shaft, bore ×
shaft, bore × collar, pads × handle.

- assemble_gear_large: held gear 12 teeth on a 30 mm pitch radius (fixed gear: 8 teeth, 20 mm).
- assemble_gear_small: held gear 8 teeth on a 20 mm pitch radius (fixed gear: 8 teeth, 20 mm).
Success: held gear centre within 1.5 mm of the shaft axis and seated (plane ≤ 2 mm above the seat).
"""

from __future__ import annotations

import dataclasses
import math
from typing import ClassVar

import jax
import jax.numpy as jnp
import mujoco

from unitac_jax.sim import scene as scene_lib
from unitac_jax.sim.tasks import base

TOOTH_RADIAL_HALF = 0.004
TOOTH_Z_HALF = 0.004
FIXED_TEETH = 8
FIXED_RADIUS = 0.02
SHAFT_RADIUS = 0.004
BORE_HALF = SHAFT_RADIUS + 0.0005
BORE_WALL_HALF = 0.002
COLLAR_TOP = 0.004
SHAFT_TOP = 0.04


def _pitch() -> float:
    return 2 * math.pi * FIXED_RADIUS / FIXED_TEETH


def _tooth_tangential_half() -> float:
    return _pitch() / 4 - 0.0002  # tooth a bit under half a pitch: 0.9 mm total backlash at the pitch circle


def _add_teeth(body, prefix, n, radius, phase, centre_xy, z, material):
    names = []
    for i in range(n):
        th = phase + 2 * math.pi * i / n
        name = f"{prefix}{i}"
        g = base.box(
            body,
            name,
            (TOOTH_RADIAL_HALF, _tooth_tangential_half(), TOOTH_Z_HALF),
            (centre_xy[0] + radius * math.cos(th), centre_xy[1] + radius * math.sin(th), z),
            material=material,
        )
        g.quat = [math.cos(th / 2), 0, 0, math.sin(th / 2)]
        names.append((name, th))
    return names


@dataclasses.dataclass(frozen=True)
class _Gear(base.Task):
    category: str = "assemble"
    teeth: int = 12
    radius: float = 0.03
    home_tcp_pos: tuple[float, float, float] = (0.35, 0.0, 0.09)
    # y = across the pads. Larger than the pad face in x and z so the pad's face lies inside the handle's:
    # then MJX's 4-point box-box manifold (the pad corners) matches MuJoCo C's; crossed faces give
    # 8 clip points that the two pick from differently, and the light gear spins differently in each.
    handle_half: tuple[float, float, float] = (0.012, 0.006, 0.015)
    handle_z: float = 0.022  # handle centre above the gear plane
    grasp_width: float | None = 0.012
    fixture_xy_range: tuple[float, float] = (0.01, 0.01)
    success_lateral: float = 0.0015
    success_height: float = 0.002

    @property
    def centre_distance(self) -> float:
        # Tips reach each other's pitch circle: 4 mm of radial overlap, where the box teeth's gaps
        # (which narrow toward the root) still take a tooth with ~0.8 mm backlash.
        return self.radius + FIXED_RADIUS + TOOTH_RADIAL_HALF

    @property
    def seat_z(self) -> float:
        """Gear-plane height (fixture frame) when the bore rests on the collar."""
        return COLLAR_TOP + TOOTH_Z_HALF

    def build(self, spec):
        spec.add_material(name="gear_mat", rgba=[0.8, 0.45, 0.15, 1.0], specular=0.5)
        spec.add_material(name="fixed_gear_mat", rgba=[0.45, 0.45, 0.5, 1.0], specular=0.5)
        # Fixture: shaft + collar at the origin, fixed gear one centre distance along +x.
        fix = base.add_mocap_body(spec, "gear_fixture", pos=(self.home_tcp_pos[0], self.home_tcp_pos[1], 0.0))
        base.box(fix, "gear_collar", (0.009, 0.009, COLLAR_TOP / 2), (0, 0, COLLAR_TOP / 2), material="fixed_gear_mat")
        shaft = fix.add_geom(
            name="gear_shaft",
            type=mujoco.mjtGeom.mjGEOM_CAPSULE,
            contype=0,
            conaffinity=0,
            fromto=[0, 0, COLLAR_TOP, 0, 0, SHAFT_TOP],
            size=[SHAFT_RADIUS, 0, 0],
            material="fixed_gear_mat",
        )
        del shaft
        cx = self.centre_distance
        fix.add_geom(
            name="fixed_gear_disc",
            type=mujoco.mjtGeom.mjGEOM_ELLIPSOID,
            contype=0,
            conaffinity=0,
            size=[FIXED_RADIUS - 0.002, FIXED_RADIUS - 0.002, 0.003],
            pos=[cx, 0, self.seat_z],
            material="fixed_gear_mat",
        )
        # A fixed tooth points at the shaft (angle π about the fixed gear's centre).
        fixed = _add_teeth(
            fix, "fixed_tooth", FIXED_TEETH, FIXED_RADIUS, math.pi, (cx, 0), self.seat_z, "fixed_gear_mat"
        )
        facing = [n for n, th in fixed if abs(math.remainder(th - math.pi, 2 * math.pi)) < 2.1 * math.pi / FIXED_TEETH]

        gear = base.add_free_body(spec, "gear", pos=(0.35, 0, 0.1))
        base.box(gear, "gear_handle", self.handle_half, (0, 0, self.handle_z), material="gear_mat", mass=0.01)
        gear.add_geom(
            name="gear_disc",
            type=mujoco.mjtGeom.mjGEOM_ELLIPSOID,
            contype=0,
            conaffinity=0,
            size=[self.radius - 0.002, self.radius - 0.002, 0.003],
            material="gear_mat",
            mass=0.02,
        )
        t = BORE_WALL_HALF
        bore = {
            "gear_bore_xp": ((t, BORE_HALF + 2 * t, TOOTH_Z_HALF), (BORE_HALF + t, 0, 0)),
            "gear_bore_xn": ((t, BORE_HALF + 2 * t, TOOTH_Z_HALF), (-BORE_HALF - t, 0, 0)),
            "gear_bore_yp": ((BORE_HALF, t, TOOTH_Z_HALF), (0, BORE_HALF + t, 0)),
            "gear_bore_yn": ((BORE_HALF, t, TOOTH_Z_HALF), (0, -BORE_HALF - t, 0)),
        }
        for name, (half, pos) in bore.items():
            base.box(gear, name, half, pos, material="gear_mat", mass=0.002)
            scene_lib.add_pair(spec, name, "gear_shaft", friction=0.2)
            scene_lib.add_pair(spec, name, "gear_collar", friction=0.4)
        # Held-gear teeth at phase 0: a tooth gap faces the fixed gear (+x) when the gear's yaw is π/teeth.
        held = _add_teeth(gear, "gear_tooth", self.teeth, self.radius, 0.0, (0, 0), 0.0, "gear_mat")
        for n, _ in held:
            for f in facing:
                scene_lib.add_pair(spec, n, f, friction=0.3)
        for pad in base.PADS:
            scene_lib.add_pair(spec, pad, "gear_handle", friction=1.2)

    def resolve(self, m):
        return base.TaskIds(
            object_body=int(m.body("gear").id),
            object_qadr=base.free_joint_qpos_adr(m, "gear"),
            fixture_mocap=base.mocap_id(m, "gear_fixture"),
            fixture_body=int(m.body("gear_fixture").id),
            tooth_geoms=tuple(base.geom_id(m, f"gear_tooth{i}") for i in range(self.teeth)),
        )

    def mesh_yaw(self) -> float:
        """Gear yaw (relative to the fixture) at which a tooth gap faces the fixed gear."""
        return math.pi / self.teeth

    def reset(self, ids, ctx, key):
        k_xy, k_yaw, k_g = jax.random.split(key, 3)
        qpos = jnp.asarray(ctx.qpos0, jnp.float32)
        # Gear up = TCP -z, handle faces parallel to the pads (a turned handle would start inside them).
        # The tooth phase is randomised through the fixture's yaw instead: ± half a pitch, so the gear's
        # offset from the nearest meshing phase is uniform over a whole pitch.
        offset = jnp.array([base.uniform(k_g, 0.002), 0.0, self.handle_z])
        pos, quat = base.place_in_grasp(ctx, offset, jnp.array([0.0, 1.0, 0.0, 0.0]))
        a = ids["object_qadr"]
        qpos = qpos.at[a : a + 3].set(pos).at[a + 3 : a + 7].set(quat)
        mid = ids["fixture_mocap"]
        mocap_pos = jnp.asarray(ctx.mocap_pos0, jnp.float32).at[mid, :2].add(base.uniform(k_xy, self.fixture_xy_range))
        mocap_quat = (
            jnp.asarray(ctx.mocap_quat0, jnp.float32)
            .at[mid]
            .set(base.yaw_quat(base.uniform(k_yaw, math.pi / self.teeth)))
        )
        return qpos, mocap_pos, mocap_quat, {}

    def gear_in_fixture(self, ids, d):
        """Gear centre (3,) in the fixture frame and its yaw relative to the fixture (rad)."""
        f, b = ids["fixture_body"], ids["object_body"]
        r = d.xmat[f]
        p = r.T @ (d.xpos[b] - d.xpos[f])
        x_axis = r.T @ d.xmat[b][:, 0]
        return p, jnp.arctan2(x_axis[1], x_axis[0])

    def success(self, ids, m, d, info):
        p, _ = self.gear_in_fixture(ids, d)
        return (jnp.linalg.norm(p[:2]) <= self.success_lateral) & (p[2] <= self.seat_z + self.success_height)

    def privileged(self, ids, m, d, info):
        p, yaw = self.gear_in_fixture(ids, d)
        pitch_angle = 2 * math.pi / self.teeth
        # Signed yaw error to the nearest meshing phase.
        yaw_err = jnp.remainder(yaw - self.mesh_yaw() + pitch_angle / 2, pitch_angle) - pitch_angle / 2
        c = d._impl.contact  # pylint: disable=protected-access
        teeth = jnp.asarray(ids["tooth_geoms"])
        involved = jnp.any((c.geom[:, :1] == teeth[None]) | (c.geom[:, 1:] == teeth[None]), axis=1)
        f = ids["fixture_body"]
        return {
            "object_pos": d.xpos[ids["object_body"]],
            "object_quat": d.xquat[ids["object_body"]],
            "target_pos": d.xpos[f] + d.xmat[f] @ jnp.array([0.0, 0.0, self.seat_z]),  # seated gear centre
            "target_quat": d.xquat[f],
            "gear_in_fixture": p,
            "mesh_yaw_error": yaw_err,
            "contact_force": jnp.sum(base.contact_normal_forces(m, d) * involved),  # N, tooth on tooth
        }

    # Fine alignment: the gear centre within ALIGN_LATERAL of the shaft and within ALIGN_HEIGHT above its
    # seat; meshing: its teeth's plane overlaps the fixed gear's (centre within a tooth height of the seat).
    ALIGN_LATERAL: ClassVar[float] = 0.003
    ALIGN_HEIGHT: ClassVar[float] = 0.015
    phases: ClassVar[tuple[str, ...]] = ("reset", "contact", "align", "mesh")

    def phase_events(self, ids, m, d, info):
        p, _ = self.gear_in_fixture(ids, d)
        centred = jnp.linalg.norm(p[:2]) <= self.ALIGN_LATERAL
        height = p[2] - self.seat_z
        return {
            **super().phase_events(ids, m, d, info),
            "align": centred & (height <= self.ALIGN_HEIGHT),
            "mesh": centred & (height <= 2 * TOOTH_Z_HALF),
        }


@dataclasses.dataclass(frozen=True)
class AssembleGearLarge(_Gear):
    name: str = "assemble_gear_large"
    instruction: str = "mount the large gear on the shaft so it meshes"
    teeth: int = 12
    radius: float = 0.03


@dataclasses.dataclass(frozen=True)
class AssembleGearSmall(_Gear):
    name: str = "assemble_gear_small"
    instruction: str = "mount the small gear on the shaft so it meshes"
    teeth: int = 8
    radius: float = 0.02
