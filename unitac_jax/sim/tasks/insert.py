"""Insertion tasks: a grasped plug into a socket with sub-millimetre clearance.

The object starts grasped between the pads, above the socket; the socket (a mocap fixture: a floor and,
per pin, four walls forming a box frame whose top is a flat port face `face_margin` wide around the
mouth) is shifted and turned per episode, by more than the cameras place it at the training presets'
resolution (experiments/probes/camera_localisation.py), so a plug aimed by a camera lands on the face. With 0.3 mm clearance per
side a misalignment of more than that jams the pin on a wall top: vision sees the approach, the pads'
shear sees the jam.

- insert_usb: a USB-A-like plug (housing 16 × 9 × 20 mm, metal tip 12 × 4.5 × 14 mm) goes down into a
  12 mm deep socket on the table.
- insert_plug: a two-blade power plug (housing 24 × 18 × 28 mm, blades 6.5 × 1.5 × 16 mm, 12.7 mm
  apart) goes down into a two-slot outlet 12 mm deep.
Success (both): every pin's end is ≥ 10 mm below the socket mouth and within 1 mm of its slot axis; the
plugs are 180°-symmetric, so either pin→slot assignment counts (`pins_in_slots`).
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

CLEARANCE = 0.0003  # m per side (0.6 mm total < 1 mm)
WALL_HALF_T = 0.00075


def _slot_walls(
    body, prefix: str, hole_half_xy, center_xy, depth: float, floor_z: float, material: str, wall_half_t: float
):
    """Four walls around a rectangular hole; returns their geom names."""
    hx, hy = hole_half_xy
    cx, cy = center_xy
    t = wall_half_t
    zc = floor_z + depth / 2
    walls = {
        f"{prefix}_xp": ((t, hy + 2 * t, depth / 2), (cx + hx + t, cy, zc)),
        f"{prefix}_xn": ((t, hy + 2 * t, depth / 2), (cx - hx - t, cy, zc)),
        f"{prefix}_yp": ((hx, t, depth / 2), (cx, cy + hy + t, zc)),
        f"{prefix}_yn": ((hx, t, depth / 2), (cx, cy - hy - t, zc)),
    }
    for name, (half, pos) in walls.items():
        base.box(body, name, half, pos, material=material)
    return list(walls)


@dataclasses.dataclass(frozen=True)
class _Insert(base.Task):
    category: str = "insert"
    prefix: str = ""
    housing_half: tuple[float, float, float] = (0.008, 0.0045, 0.010)  # y = across the pads
    pin_half: tuple[float, float, float] = (0.006, 0.00225, 0.007)
    pin_x: tuple[float, ...] = (0.0,)  # pin centres along the plug's x
    socket_depth: float = 0.012
    floor_top: float = 0.002
    success_depth: float = 0.010
    success_lateral: float = 0.001
    socket_xy_range: tuple[float, float] = (0.012, 0.012)
    socket_yaw_range: float = 0.15
    grasp_z_range: float = 0.003
    grasp_x_range: float = 0.002
    housing_mass: float = 0.012
    pin_mass: float = 0.004
    pin_rgba_material: str = "pin_mat"
    wall_half_thickness: float = WALL_HALF_T
    # A flat port face of this width (m) around every mouth, at the mouth's height: the slot walls are
    # thickened to it, so a pin that comes down off the mouth (aimed by a camera-grade estimate, whose
    # error exceeds the clearance) stands on a face it can slide across until it drops in, as on a real
    # receptacle's panel. 0: the thin box-frame walls (`wall_half_thickness`) beside which it falls to
    # the socket floor.
    face_margin: float = 0.004
    # Socket retention: soft site-to-site `connect` equalities (one per pin) that switch on once every
    # pin is `latch_depth` deep and centred, then pull each pin end to `latch_seat` above the socket floor
    # and hold it there (a detent). None: no latch.
    latch_depth: float | None = 0.009
    latch_seat: float = 0.0005  # where the insertion expert holds the pin ends (its floor_gap)
    latch_solref: tuple[float, float] = (0.01, 1.0)
    # Stiff enough that a pull up to the release force leaves a seated plug past the success depth (a real
    # socket's contacts hold the plug where it sits until they let go); MuJoCo's default (0.9, 0.95) let the
    # USB plug sag to 8.4 mm under 10 N.
    latch_solimp: tuple[float, float, float] = (0.99, 0.995, 0.001)
    # N: the latch lets go when it pulls the plug into the socket harder than this (the extraction force).
    # 10 N is the USB specification's minimum extraction force for a USB-A receptacle; a pull above it frees
    # the plug, and a plug pushed back to `latch_depth` latches again. None: the latch never lets go.
    latch_release_force: float | None = 10.0

    def _n(self, s: str) -> str:
        return f"{self.prefix}_{s}"

    def wall_half_t(self) -> float:
        """Half-thickness of the slot walls: the port face's half width, at least `wall_half_thickness`."""
        if not self.face_margin >= 0:
            raise ValueError(f"{self.name}: face_margin must be a width >= 0 (m), got {self.face_margin}")
        return max(self.wall_half_thickness, self.face_margin / 2)

    def build(self, spec: mujoco.MjSpec) -> None:
        spec.add_material(name="pin_mat", rgba=[0.75, 0.75, 0.8, 1.0], specular=0.6)
        spec.add_material(name="housing_mat", rgba=[0.1, 0.2, 0.7, 1.0])
        spec.add_material(name="socket_mat", rgba=[0.2, 0.2, 0.2, 1.0])
        plug = base.add_free_body(spec, self._n("plug"), pos=(0.35, 0, 0.05))
        base.box(plug, self._n("housing"), self.housing_half, material="housing_mat", mass=self.housing_mass)
        pin_z = -self.housing_half[2] - self.pin_half[2]
        sock = base.add_mocap_body(spec, self._n("socket"), pos=(self.home_tcp_pos[0], self.home_tcp_pos[1], 0.0))
        span = max(abs(x) for x in self.pin_x) + self.pin_half[0] + 0.006
        floor = self._n("socket_floor")
        base.box(
            sock,
            floor,
            (span, self.pin_half[1] + 0.006, self.floor_top / 2),
            (0, 0, self.floor_top / 2),
            material="socket_mat",
        )
        sock.add_site(name=self._n("mouth"), pos=[0, 0, self.floor_top + self.socket_depth], size=[0.001, 0, 0])
        for pad in base.PADS:
            scene_lib.add_pair(spec, pad, self._n("housing"), friction=1.2)
        hole = (self.pin_half[0] + CLEARANCE, self.pin_half[1] + CLEARANCE)
        for i, x in enumerate(self.pin_x):
            pin = self._n(f"pin{i}")
            base.box(plug, pin, self.pin_half, (x, 0, pin_z), material="pin_mat", mass=self.pin_mass)
            plug.add_site(name=pin + "_end", pos=[x, 0, pin_z - self.pin_half[2]], size=[0.001, 0, 0])
            sock.add_site(name=self._n(f"slot{i}"), pos=[x, 0, self.floor_top + self.socket_depth], size=[0.001, 0, 0])
            walls = _slot_walls(
                sock,
                self._n(f"slot{i}_wall"),
                hole,
                (x, 0),
                self.socket_depth,
                self.floor_top,
                "socket_mat",
                self.wall_half_t(),
            )
            for w in walls + [floor]:
                scene_lib.add_pair(spec, pin, w, friction=0.3)
            scene_lib.add_pair(spec, pin, scene_lib.TABLE_GEOM, friction=0.5)

        if self.latch_depth is not None:
            self._add_latch(spec, sock)

    def _add_latch(self, spec, sock) -> None:
        """One site-to-site `connect` per pin and per pin→slot assignment (a plug goes in either way
        round), all off; `constrain` switches on the set of the assignment the plug is seated in. With a
        connect per pin a seated two-blade plug cannot pivot about one latch point."""
        n = len(self.pin_x)
        for i, x in enumerate(self.pin_x):
            sock.add_site(
                name=self._n(f"slot{i}_seat"), pos=[x, 0, self.floor_top + self.latch_seat], size=[0.001, 0, 0]
            )
        for a, slots in enumerate(self._assignments()):
            for i in range(n):
                eq = spec.add_equality(name=self._n(f"latch{a}_pin{i}"))
                eq.type = mujoco.mjtEq.mjEQ_CONNECT
                eq.objtype = mujoco.mjtObj.mjOBJ_SITE
                eq.name1, eq.name2 = self._n(f"pin{i}_end"), self._n(f"slot{slots[i]}_seat")
                eq.active = False
                eq.solref = list(self.latch_solref)
                eq.solimp = [*self.latch_solimp, 0.5, 2.0]  # width, then MuJoCo's default midpoint and power

    def _assignments(self) -> tuple[tuple[int, ...], ...]:
        """Pin→slot maps `pins_in_slots` chooses between: direct, and (several pins) reversed."""
        n = len(self.pin_x)
        direct = tuple(range(n))
        return (direct,) if n == 1 else (direct, direct[::-1])

    def resolve(self, m):
        n = len(self.pin_x)
        latch_eqs = (
            tuple(
                tuple(int(m.equality(self._n(f"latch{a}_pin{i}")).id) for i in range(n))
                for a in range(len(self._assignments()))
            )
            if self.latch_depth is not None
            else ()
        )
        # MJX lays out the constraint rows of connect equalities first, three per connect in equality-id
        # order, active or not: a latch's world-frame force is efc_force at these static rows.
        connects = [int(i) for i in np.nonzero(np.asarray(m.eq_type) == mujoco.mjtEq.mjEQ_CONNECT)[0]]
        return base.TaskIds(
            object_body=int(m.body(self._n("plug")).id),
            object_qadr=base.free_joint_qpos_adr(m, self._n("plug")),
            socket_mocap=base.mocap_id(m, self._n("socket")),
            socket_body=int(m.body(self._n("socket")).id),
            pin_end_sites=tuple(int(m.site(self._n(f"pin{i}_end")).id) for i in range(n)),
            slot_sites=tuple(int(m.site(self._n(f"slot{i}")).id) for i in range(n)),
            mouth_site=int(m.site(self._n("mouth")).id),
            pin_geoms=tuple(base.geom_id(m, self._n(f"pin{i}")) for i in range(n)),
            # [assignment][pin] equality ids (empty without a latch)
            latch_eqs=latch_eqs,
            # [assignment][pin] first constraint row of each latch connect
            latch_rows=tuple(tuple(3 * connects.index(e) for e in eqs) for eqs in latch_eqs),
        )

    def latched(self, ids, d) -> jax.Array:
        """bool: the socket's latch holds the plug (False without a latch)."""
        if self.latch_depth is None:
            return jnp.zeros((), bool)
        return jnp.any(d.eq_active[jnp.asarray(ids["latch_eqs"])])

    def latch_pull(self, ids, d) -> jax.Array:
        """[assignments] N: how hard each assignment's latch pulls the plug into the socket (along the
        socket's −z, summed over its pins) in the last physics step; 0 where it is off."""
        eqs = jnp.asarray(ids["latch_eqs"])  # [assignments, pins]
        rows = jnp.asarray(ids["latch_rows"])
        f = d._impl.efc_force  # pylint: disable=protected-access
        up = d.xmat[ids["socket_body"]][:, 2]
        # A connect's rows are world x, y, z of (pin end − seat); their force acts on the pin end.
        f_pin = jnp.stack([f[rows + k] for k in range(3)], axis=-1)  # [assignments, pins, 3]
        return -jnp.sum(jnp.where(d.eq_active[eqs], f_pin @ up, 0.0), axis=-1)

    def constrain(self, ids, m, d):
        if self.latch_depth is None:
            return d
        eqs = jnp.asarray(ids["latch_eqs"])  # [assignments, pins]
        broken = jnp.zeros((eqs.shape[0],), bool)
        if self.latch_release_force is not None:
            # A pull beyond the extraction force frees the plug, as the spring contacts of a real socket do.
            broken = self.latch_pull(ids, d) > self.latch_release_force
            d = d.replace(eq_active=d.eq_active.at[eqs].set(d.eq_active[eqs] & ~broken[:, None]))
        already = self.latched(ids, d) | jnp.any(broken)
        seated = jnp.stack(
            [
                jnp.all((-p[:, 2] >= self.latch_depth) & (jnp.linalg.norm(p[:, :2], axis=-1) <= self.success_lateral))
                for p in self._assignment_offsets(ids, d)
            ]
        )
        # Latch the first seated assignment; it stays latched until a pull breaks it (not in the step it breaks:
        # the plug leaves before the next check) or the next reset.
        first = seated & (jnp.cumsum(seated) == 1)
        engage = (~already) & first
        active = d.eq_active.at[eqs].set(d.eq_active[eqs] | engage[:, None])
        return d.replace(eq_active=active)

    def reset(self, ids, ctx, key):
        k_xy, k_yaw, k_gz, k_gx = jax.random.split(key, 4)
        qpos = jnp.asarray(ctx.qpos0, jnp.float32)
        # Plug frame relative to the TCP: the hand points down, so the plug's up (+z) is TCP -z.
        offset = jnp.array([base.uniform(k_gx, self.grasp_x_range), 0.0, base.uniform(k_gz, self.grasp_z_range)])
        pos, quat = base.place_in_grasp(ctx, offset, jnp.array([0.0, 1.0, 0.0, 0.0]))
        a = ids["object_qadr"]
        qpos = qpos.at[a : a + 3].set(pos).at[a + 3 : a + 7].set(quat)
        mid = ids["socket_mocap"]
        mocap_pos = jnp.asarray(ctx.mocap_pos0, jnp.float32).at[mid, :2].add(base.uniform(k_xy, self.socket_xy_range))
        mocap_quat = (
            jnp.asarray(ctx.mocap_quat0, jnp.float32)
            .at[mid]
            .set(base.yaw_quat(base.uniform(k_yaw, self.socket_yaw_range)))
        )
        return qpos, mocap_pos, mocap_quat, {}

    def _assignment_offsets(self, ids, d) -> list[jax.Array]:
        """Per pin→slot assignment of `_assignments()`: [n_pins, 3] pin ends relative to their slot
        mouths in the socket frame (rows in slot order)."""
        r = d.xmat[ids["socket_body"]]
        ends = d.site_xpos[jnp.array(ids["pin_end_sites"])]
        slots = d.site_xpos[jnp.array(ids["slot_sites"])]
        return [(ends[jnp.array(pins)] - slots) @ r for pins in self._assignments()]

    def pins_in_slots(self, ids, d) -> jax.Array:
        """[n_pins, 3] each pin end relative to its slot mouth, in the socket frame (z up).

        The plugs are 180°-symmetric (one centred tip, or two equal blades), so a plug goes in either way
        round: for several pins the pin→slot assignment is the one with the smaller total lateral error
        (pin i in slot i, or in slot n−1−i), and success / the experts use that assignment.
        """
        offsets = self._assignment_offsets(ids, d)
        if len(offsets) == 1:
            return offsets[0]
        direct, swapped = offsets
        err = lambda p: jnp.sum(jnp.sum(p[:, :2] ** 2, axis=-1))
        return jnp.where(err(swapped) < err(direct), swapped, direct)

    def success(self, ids, m, d, info):
        p = self.pins_in_slots(ids, d)
        deep = -p[:, 2] >= self.success_depth
        centred = jnp.linalg.norm(p[:, :2], axis=-1) <= self.success_lateral
        return jnp.all(deep & centred)

    def privileged(self, ids, m, d, info):
        b = ids["object_body"]
        ends = d.site_xpos[jnp.array(ids["pin_end_sites"])]
        c = d._impl.contact  # pylint: disable=protected-access
        pins = jnp.asarray(ids["pin_geoms"])
        involved = jnp.any((c.geom[:, :1] == pins[None]) | (c.geom[:, 1:] == pins[None]), axis=1)
        return {
            "object_pos": d.xpos[b],
            "object_quat": d.xquat[b],
            "tip_pos": jnp.mean(ends, axis=0),  # mean pin end
            "target_pos": d.site_xpos[ids["mouth_site"]],  # socket mouth centre (mean of the slots)
            "target_quat": d.xquat[ids["socket_body"]],
            "pins_in_slots": self.pins_in_slots(ids, d),
            "contact_force": jnp.sum(base.contact_normal_forces(m, d) * involved),  # N, pins vs socket / table
            "latched": self.latched(ids, d),
        }

    # Fine alignment: every pin end within ALIGN_LATERAL of its slot axis and at most ALIGN_HEIGHT above the
    # mouth, the last few millimetres where a push can only be corrected by what the pads and the camera see.
    ALIGN_LATERAL: ClassVar[float] = 0.002
    ALIGN_HEIGHT: ClassVar[float] = 0.005
    phases: ClassVar[tuple[str, ...]] = ("reset", "contact", "align")

    def phase_events(self, ids, m, d, info):
        """ "contact" also counts the pins entering the socket mouth: at 0.3 mm clearance a well-aligned plug
        goes in without touching a wall, and from there on the socket guides it, as a touch would."""
        p = self.pins_in_slots(ids, d)
        lateral = jnp.linalg.norm(p[:, :2], axis=-1)
        near = jnp.all((lateral <= self.ALIGN_LATERAL) & (p[:, 2] <= self.ALIGN_HEIGHT))
        entered = jnp.any((p[:, 2] <= 0.0) & (lateral <= self.ALIGN_LATERAL))
        events = super().phase_events(ids, m, d, info)
        return {**events, "contact": events["contact"] | entered, "align": near}


@dataclasses.dataclass(frozen=True)
class InsertUSB(_Insert):
    name: str = "insert_usb"
    instruction: str = "insert the usb plug into the socket"
    prefix: str = "usb"
    home_tcp_pos: tuple[float, float, float] = (0.35, 0.0, 0.075)
    grasp_width: float | None = 0.009


@dataclasses.dataclass(frozen=True)
class InsertPlug(_Insert):
    name: str = "insert_plug"
    instruction: str = "plug the power plug into the outlet"
    prefix: str = "power"
    home_tcp_pos: tuple[float, float, float] = (0.35, 0.0, 0.085)
    housing_half: tuple[float, float, float] = (0.012, 0.009, 0.014)  # the pad face fits inside its face
    pin_half: tuple[float, float, float] = (0.00325, 0.00075, 0.008)
    pin_x: tuple[float, ...] = (-0.00635, 0.00635)
    grasp_width: float | None = 0.018
    housing_mass: float = 0.04
    pin_mass: float = 0.003
