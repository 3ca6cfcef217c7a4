"""Wiping tasks: a grasped sponge must press on a surface with force inside a band along a path.

The sponge starts grasped above the surface (a mocap fixture moved per episode). A path of N waypoints
lies on the surface; each control step, the waypoint nearest the sponge–surface contact (within
`cover_radius`) is marked covered when the normal force is inside `[force_lo, force_hi]` N. Success:
covered fraction ≥ `success_fraction`. Too light a touch covers nothing and too hard a press does not
count either, so the task needs the force signal (tactile shear/normal), not just the visual path.

- wipe_board: a flat board (box) on the table; a straight 14 cm path along x.
- wipe_vase: a curved vase (a sphere, r = 7 cm); the path is a 100° arc over its top in the x–z plane,
  so the wrist must follow the surface normal to keep the force in band.

What only touch resolves: the surface's height (`surface_height_range`, both tasks, drawn at reset) and the
vase's curvature (`radius_range`, a model field drawn by `randomize`, so it varies where models are
domain-randomised: synthesis, not the nominal-model evaluation). The force band is a fraction of a millimetre
of press on the rigid sponge, and the cameras at the presets' resolutions place the surface to about a
millimetre (experiments/probes/surface_localisation.py, docs/SIM.md "Wiping: what the cameras and the pads
resolve"), so the band is held by feeling the force, not by the seen height. Zero ranges give the fixed
surface of earlier datasets.
"""

from __future__ import annotations

import dataclasses
from typing import ClassVar

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from unitac_jax.sim import scene as scene_lib
from unitac_jax.sim.tasks import base


@dataclasses.dataclass(frozen=True)
class _Wipe(base.Task):
    category: str = "wipe"
    sponge_half: tuple[float, float, float] = (0.015, 0.010, 0.025)  # y = across the pads
    sponge_offset_z: float = 0.012  # sponge centre below the TCP (its tip sticks out past the fingers)
    grasp_width: float | None = 0.020
    n_waypoints: int = 12
    cover_radius: float = 0.012
    force_lo: float = 2.0
    force_hi: float = 10.0
    success_fraction: float = 0.8
    fixture_xy_range: tuple[float, float] = (0.015, 0.015)
    surface_friction: float = 0.3
    # Half-range (m) of the surface's height offset drawn per episode: beyond the cameras' error on it, so
    # the press depth that puts the force in band is found by touch (0: the fixed height of earlier data).
    surface_height_range: float = 0.004

    def _build_sponge(self, spec):
        spec.add_material(name="sponge_mat", rgba=[0.95, 0.85, 0.2, 1.0])
        sponge = base.add_free_body(spec, "sponge", pos=(0.35, 0, 0.2))
        base.box(sponge, "sponge_geom", self.sponge_half, material="sponge_mat", mass=0.02)
        for pad in base.PADS:
            # condim 3: the sponge is large against the pads (its patch resists spin), and condim 6 here
            # cost wipe_board 3–6 of 32 episodes (measured); the small parts keep condim 6.
            scene_lib.add_pair(spec, pad, "sponge_geom", friction=1.2, condim=3)
        scene_lib.add_pair(spec, "sponge_geom", scene_lib.TABLE_GEOM, friction=0.5)

    def _waypoints_local(self) -> np.ndarray:
        raise NotImplementedError

    def resolve(self, m):
        return base.TaskIds(
            object_body=int(m.body("sponge").id),
            object_qadr=base.free_joint_qpos_adr(m, "sponge"),
            fixture_mocap=base.mocap_id(m, "wipe_surface"),
            fixture_body=int(m.body("wipe_surface").id),
            sponge_geom=base.geom_id(m, "sponge_geom"),
            surface_geom=base.geom_id(m, "wipe_surface_geom"),
        )

    def reset(self, ids, ctx, key):
        k_xy, k_g, k_h = jax.random.split(key, 3)
        qpos = jnp.asarray(ctx.qpos0, jnp.float32)
        offset = jnp.array([base.uniform(k_g, 0.003), 0.0, self.sponge_offset_z])
        pos, quat = base.place_in_grasp(ctx, offset, jnp.array([0.0, 1.0, 0.0, 0.0]))
        a = ids["object_qadr"]
        qpos = qpos.at[a : a + 3].set(pos).at[a + 3 : a + 7].set(quat)
        mocap_pos = jnp.asarray(ctx.mocap_pos0, jnp.float32)
        mocap_quat = jnp.asarray(ctx.mocap_quat0, jnp.float32)
        mocap_pos = mocap_pos.at[ids["fixture_mocap"], :2].add(base.uniform(k_xy, self.fixture_xy_range))
        height = base.uniform(k_h, self.surface_height_range)
        mocap_pos = mocap_pos.at[ids["fixture_mocap"], 2].add(height)
        info = {
            "covered": jnp.zeros((self.n_waypoints,), bool),
            "surface_force": jnp.zeros(()),
            "surface_height": height,
        }
        return qpos, mocap_pos, mocap_quat, info

    def surface_radius(self, ids, m) -> jax.Array:
        """The vase's radius in model `m` (domain-randomised); the board has none (0)."""
        return jnp.zeros(())

    def reset_info(self, ids, m, info):
        return {**info, "surface_radius": self.surface_radius(ids, m)}

    def waypoints(self, ids, m, d) -> jax.Array:
        """World positions of the path waypoints (n, 3) on the surface of model `m`."""
        b = ids["fixture_body"]
        local = jnp.asarray(self._waypoints_local(), jnp.float32)
        return d.xpos[b] + self._scale_path(ids, m, local) @ d.xmat[b].T

    def _scale_path(self, ids, m, local):
        return local

    def update(self, ids, m, d, info):
        force, where = base.force_between(m, d, ids["sponge_geom"], (ids["surface_geom"],))
        wp = self.waypoints(ids, m, d)
        dist = jnp.linalg.norm(wp - where[None], axis=-1)
        nearest = jnp.argmin(dist)
        in_band = (force >= self.force_lo) & (force <= self.force_hi)
        hit = in_band & (dist[nearest] <= self.cover_radius)
        covered = info["covered"].at[nearest].set(info["covered"][nearest] | hit)
        return {**info, "covered": covered, "surface_force": force}

    def success(self, ids, m, d, info):
        return jnp.mean(info["covered"].astype(jnp.float32)) >= self.success_fraction

    def privileged(self, ids, m, d, info):
        b = ids["object_body"]
        force, where = base.force_between(m, d, ids["sponge_geom"], (ids["surface_geom"],))
        return {
            "object_pos": d.xpos[b],
            "object_quat": d.xquat[b],
            "target_pos": d.xpos[ids["fixture_body"]],
            "waypoints": self.waypoints(ids, m, d),
            "surface_height": info["surface_height"],
            "surface_radius": info["surface_radius"],  # the episode's model, recorded at reset
            "covered": info["covered"],
            "contact_force": force,
            "contact_pos": where,
            "force_band": jnp.array([self.force_lo, self.force_hi]),
        }

    # "align" for wiping: a waypoint has been covered, i.e. the sponge presses within the force band on the
    # path, the phase where a push changes the pressure that feedback must hold.
    phases: ClassVar[tuple[str, ...]] = ("reset", "contact", "align")

    def phase_events(self, ids, m, d, info):
        return {**super().phase_events(ids, m, d, info), "align": jnp.any(info["covered"])}


@dataclasses.dataclass(frozen=True)
class WipeBoard(_Wipe):
    name: str = "wipe_board"
    instruction: str = "wipe the board with the sponge"
    home_tcp_pos: tuple[float, float, float] = (0.28, 0.0, 0.11)
    board_half: tuple[float, float, float] = (0.10, 0.07, 0.006)
    board_center: tuple[float, float, float] = (0.35, 0.0, 0.006)

    def build(self, spec):
        self._build_sponge(spec)
        spec.add_material(name="board_mat", rgba=[0.95, 0.95, 0.95, 1.0])
        board = base.add_mocap_body(spec, "wipe_surface", pos=self.board_center)
        base.box(board, "wipe_surface_geom", self.board_half, material="board_mat")
        scene_lib.add_pair(spec, "sponge_geom", "wipe_surface_geom", friction=self.surface_friction)

    def _waypoints_local(self):
        x = np.linspace(-0.07, 0.07, self.n_waypoints)
        return np.stack([x, np.zeros_like(x), np.full_like(x, self.board_half[2])], axis=1)


@dataclasses.dataclass(frozen=True)
class WipeVase(_Wipe):
    name: str = "wipe_vase"
    instruction: str = "wipe the curved vase with the sponge"
    home_tcp_pos: tuple[float, float, float] = (0.35, 0.0, 0.2)
    radius: float = 0.07
    center: tuple[float, float, float] = (0.35, 0.0, 0.06)  # partly sunk in the table: a squat vase
    arc_half_angle: float = 0.87  # rad, ≈ 50° each side of the top
    # Half-range (m) of the radius drawn per model by `randomize` (the curvature the cameras do not resolve);
    # the path scales with it. 0: the fixed 7 cm sphere.
    radius_range: float = 0.005

    def randomize(self, ids, m, key):
        k_base, k_r = jax.random.split(key)
        fields = super().randomize(ids, m, k_base)
        g = ids["surface_geom"]
        r = self.radius + base.uniform(k_r, self.radius_range)
        fields["geom_size"] = m.geom_size.at[g, 0].set(r)
        fields["geom_rbound"] = m.geom_rbound.at[g].set(r)
        return fields

    def surface_radius(self, ids, m):
        return m.geom_size[ids["surface_geom"], 0]

    def _scale_path(self, ids, m, local):
        return local * (self.surface_radius(ids, m) / self.radius)

    def build(self, spec):
        self._build_sponge(spec)
        spec.add_material(name="vase_mat", rgba=[0.3, 0.55, 0.8, 1.0], specular=0.5)
        vase = base.add_mocap_body(spec, "wipe_surface", pos=self.center)
        vase.add_geom(
            name="wipe_surface_geom",
            type=mujoco.mjtGeom.mjGEOM_SPHERE,
            size=[self.radius, 0, 0],
            contype=0,
            conaffinity=0,
            material="vase_mat",
        )
        scene_lib.add_pair(spec, "sponge_geom", "wipe_surface_geom", friction=self.surface_friction)

    def _waypoints_local(self):
        phi = np.linspace(-self.arc_half_angle, self.arc_half_angle, self.n_waypoints)
        r = self.radius
        return np.stack([r * np.sin(phi), np.zeros_like(phi), r * np.cos(phi)], axis=1)
