"""Gel tactile sensor model (SPEC §3): per pad an H x W taxel field of (normal, shear_x, shear_y) in mm.

Pad convention (shared with the scene builder): each gel pad is a `box` geom with half-sizes (sx, sy, sz);
the gel surface is its local +z face. Taxel columns span local x in [-sx, sx] (W columns), rows span
local y from +sy (row 0) to -sy, so an image of the field shows the pad upright.
  channel 0: normal deformation, indentation of the gel surface along local -z, >= 0 (mm)
  channel 1, 2: shear displacement of the gel surface along local +x, +y (mm), positive where the
             object drags the surface that way (the tangential force on the pad points there).

Why not the solver's penetration: MJX contacts penetrate ~0.5 mm whatever the force (SPEC §7), so the
field is built from the contact *forces* and the object's *geometry* instead:

1. Forces. Per contact, the 6-D force is decoded from the constraint forces (`contact_forces`), moved
   to the pad frame and summed per touching geom g: normal load F_g (pressing into the gel) and tangential
   load T_g.
2. Footprint. Rays cast from inside the pad (one gel thickness h below the surface) along local +z give
   every candidate geom's height above the undeformed gel, gap_g(x). Relative to its lowest point,
   g_g(x) = gap_g(x) - min gap_g, this is the shape the gel must take where the object presses in.
3. Winkler contact. The gel is a layer of thickness h and Young's modulus E on a rigid backing, so a
   pressure p indents it by w = p h / E. A rigid object pushed in by delta_g indents w_g = max(0,
   delta_g - g_g(x)); delta_g solves (E / h) * sum_x w_g(x) * A_taxel = F_g (bisection). A flat face
   gives a uniform imprint of the overlap, a sphere a growing disc, an edge a line: the footprint grows
   with force the way a real gel's does.
4. Shear. Traction follows pressure (the tangential load is shared like the normal load), and a traction
   tau shears the layer by tau h / G (G = shear modulus).
5. Spread. The elastic layer couples neighbours over ~ its thickness: the fields are blurred with a
   normalised Gaussian of width `spread * h` (mass-conserving, separable, as two small matrix products).
6. The normal channel saturates at the gel thickness; seeded Gaussian noise (`noise_std`, mm) is added to
   all channels last (the noise floor of a real sensor).

Limits (documented, not hidden): all geoms touching one pad share nothing (each gets its own delta_g,
as separate rigid indenters); load from a contact the rays cannot see (e.g. on the pad's side face) is
in `pad_wrenches` but not in the field; height fields are not ray-cast.

Cost: rays = 2 pads x H x W x (candidate geoms colliding with the pad); the bisection is `solver_iters`
reductions over the grid. Both are static-shaped; everything is jittable and vmappable.
"""

from __future__ import annotations

import dataclasses
from typing import Sequence

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from unitac_jax.config import ConfigError
from unitac_jax.sim import camera

_MM = 1000.0


@dataclasses.dataclass(frozen=True)
class GelConfig:
    height: int = 24  # taxel rows (local y)
    width: int = 32  # taxel columns (local x)
    thickness: float = 2.0e-3  # gel layer thickness h (m): sets the indentation per pressure and the spread
    # Young's modulus E of the gel (Pa). A pressure p indents the layer by p * thickness / stiffness, so the
    # normal foundation stiffness is stiffness / thickness (N/m per m^2 of contact). 0.3 MPa: soft silicone,
    # ~1 mm indentation for 10 N over 0.7 cm^2.
    stiffness: float = 3.0e5
    shear_stiffness: float = 1.0e5  # shear modulus G (Pa): traction tau shears the surface by tau * h / G
    spread: float = 0.5  # Gaussian spread of the layer's response, in units of thickness
    noise_std: float = 0.01  # mm, additive Gaussian noise on every channel (the noise floor)
    solver_iters: int = 24  # bisection steps for the indentation depth (range / 2^iters resolution)
    ray_geomgroup: tuple[int, ...] = ()  # geom groups the gel can feel (1 = yes); () = every colliding geom


GEL_PRESETS = {
    "small": GelConfig(),
    # DM-Tac W: 240 x 320 field (SPEC §6).
    "dmtac": GelConfig(height=240, width=320),
    # TacVLA's 15 x 8 taxel array (SPEC §6); a coarse grid wants a slightly wider spread.
    "tacvla": GelConfig(height=15, width=8, spread=0.7),
}


def _check_config(cfg: GelConfig) -> None:
    if cfg.height < 1 or cfg.width < 1:
        raise ConfigError(f"GelConfig: taxel grid must be positive, got {cfg.height}x{cfg.width}")
    for name in ("thickness", "stiffness", "shear_stiffness"):
        if getattr(cfg, name) <= 0:
            raise ConfigError(f"GelConfig.{name} must be > 0, got {getattr(cfg, name)}")
    if cfg.spread < 0 or cfg.noise_std < 0:
        raise ConfigError(f"GelConfig: spread and noise_std must be >= 0, got {cfg.spread}, {cfg.noise_std}")
    if cfg.solver_iters < 1:
        raise ConfigError(f"GelConfig.solver_iters must be >= 1, got {cfg.solver_iters}")


def _jax_impl(d: mjx.Data):
    impl = getattr(d, "_impl", None)
    if impl is None or not hasattr(impl, "contact") or not hasattr(impl, "efc_force"):
        raise NotImplementedError(
            "tactile: needs MJX's JAX implementation (mjx.put_model(..., impl='jax')); "
            f"got data implementation {type(impl).__name__}"
        )
    return impl


def contact_forces(m: mjx.Model, d: mjx.Data) -> jax.Array:
    """[ncon, 6] force:torque of every contact slot in its contact frame (normal first), as
    `mujoco.mj_contactForce` returns it. Slots that are inactive or have no constraint rows are zero.

    The force acts on contact geom[1] from geom[0]; in world frame it is force[:3] @ contact.frame.
    """
    impl = _jax_impl(d)
    con = impl.contact
    dims = np.asarray(con.dim)
    ncon = dims.shape[0]
    out = jnp.zeros((ncon, 6), impl.efc_force.dtype)
    if ncon == 0:
        return out
    adr_all = np.asarray(con.efc_address)
    pyramidal = m.opt.cone == mujoco.mjtCone.mjCONE_PYRAMIDAL
    for dim in np.unique(dims):
        idx = np.nonzero(dims == dim)[0]
        adr = np.maximum(adr_all[idx], 0)
        if dim == 1:
            out = out.at[idx, 0].set(impl.efc_force[adr])
        elif pyramidal:
            # pyramid edges come in +/- pairs per friction direction: normal = sum, tangent_i = (e+ - e-) mu_i
            rows = impl.efc_force[adr[:, None] + np.arange(2 * (dim - 1))[None]]
            out = out.at[idx, 0].set(rows.sum(-1))
            tang = (rows[:, 0::2] - rows[:, 1::2]) * con.friction[idx, : dim - 1]
            out = out.at[idx, 1:dim].set(tang)
        else:
            out = out.at[idx, :dim].set(impl.efc_force[adr[:, None] + np.arange(dim)[None]])
    return out * (adr_all >= 0)[:, None]


def _check_pads(m: mjx.Model, pad_geom_ids: Sequence[int]) -> tuple[int, ...]:
    pads = tuple(int(p) for p in pad_geom_ids)
    if len(pads) != 2:
        raise ValueError(f"tactile: pad_geom_ids must name 2 pads (left, right), got {pad_geom_ids!r}")
    for p in pads:
        if not 0 <= p < m.ngeom:
            raise ValueError(f"tactile: pad geom id {p} out of range (model has {m.ngeom} geoms)")
        if int(np.asarray(m.geom_type)[p]) != int(mujoco.mjtGeom.mjGEOM_BOX):
            raise ValueError(
                f"tactile: pad geom {p} is a {mujoco.mjtGeom(int(np.asarray(m.geom_type)[p])).name}; "
                "gel pads must be box geoms whose local +z face is the gel surface"
            )
    return pads


def _pad_loads(m: mjx.Model, d: mjx.Data, forces: jax.Array, pad: int) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Per contact slot: force on the pad in the pad frame [ncon, 3], the other geom id, active mask."""
    con = _jax_impl(d).contact
    g0, g1 = con.geom[:, 0], con.geom[:, 1]
    on_pad = (g0 == pad) | (g1 == pad)
    active = on_pad & (con.dist < con.includemargin)
    f_world = jnp.einsum("ci,cij->cj", forces[:, :3], con.frame.reshape(-1, 3, 3))  # on geom[1]
    sign = jnp.where(g1 == pad, 1.0, -1.0)
    f_pad = jnp.einsum("ci,ij->cj", sign[:, None] * f_world, d.geom_xmat[pad])  # world -> pad frame
    other = jnp.where(g1 == pad, g0, g1)
    return f_pad * active[:, None], other, active


def pad_wrenches(m: mjx.Model, d: mjx.Data, pad_geom_ids: Sequence[int]) -> jax.Array:
    """[2, 3] total contact force on each pad in its own frame: (fx, fy, fn).

    fx, fy: tangential force the touching objects exert on the pad along its local +x / +y (N);
    fn: normal force pressing into the gel (along local -z), >= 0 in a grasp (N).
    """
    pads = _check_pads(m, pad_geom_ids)
    if _jax_impl(d).contact.dim.shape[0] == 0:
        return jnp.zeros((2, 3))
    forces = contact_forces(m, d)
    out = []
    for pad in pads:
        f_pad, _, _ = _pad_loads(m, d, forces, pad)
        total = f_pad.sum(0)
        out.append(jnp.stack([total[0], total[1], -total[2]]))
    return jnp.stack(out)


def felt_geoms(cfg: GelConfig, m: mjx.Model, pad: int) -> np.ndarray:
    """Static ids of the geoms that can touch `pad` (contype/conaffinity or an explicit <pair>), ray-castable."""
    contype, conaff = np.asarray(m.geom_contype), np.asarray(m.geom_conaffinity)
    bodies = np.asarray(m.geom_bodyid)
    weld = np.asarray(m.body_weldid)
    can = ((contype & conaff[pad]) | (contype[pad] & conaff)) != 0
    for g1, g2 in zip(np.asarray(m.pair_geom1), np.asarray(m.pair_geom2)):
        if g1 == pad:
            can[g2] = True
        if g2 == pad:
            can[g1] = True
    can &= weld[bodies] != weld[bodies[pad]]  # nothing on the pad's own (welded) body
    if cfg.ray_geomgroup:
        groups = np.zeros(mujoco.mjNGROUP, bool)
        groups[: len(cfg.ray_geomgroup)] = np.asarray(cfg.ray_geomgroup, bool)
        can &= groups[np.clip(np.asarray(m.geom_group), 0, mujoco.mjNGROUP - 1)]
    return camera.raycast_geoms(m, np.nonzero(can)[0])


def _taxel_axes(cfg: GelConfig, half: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Taxel-centre coordinates: columns along local x (left to right), rows along local y (top = +sy)."""
    u = (-1 + (2 * jnp.arange(cfg.width) + 1) / cfg.width) * half[0]
    v = (1 - (2 * jnp.arange(cfg.height) + 1) / cfg.height) * half[1]
    return u, v


def _blur_matrix(coords: jax.Array, sigma: float) -> jax.Array:
    """[n, n] column-normalised Gaussian: each source taxel's load is shared, none is created or lost."""
    diff = coords[:, None] - coords[None, :]
    k = jnp.exp(-0.5 * (diff / jnp.maximum(sigma, 1e-12)) ** 2)
    return k / k.sum(0, keepdims=True)


def _indentation(cfg: GelConfig, rel_gap: jax.Array, load: jax.Array, area: jax.Array) -> jax.Array:
    """Winkler indentation [G, H, W] (m) of G rigid indenters with height maps rel_gap and normal loads."""
    k = cfg.stiffness / cfg.thickness  # foundation stiffness, N/m^3
    target = load / (k * area)  # required sum of indentations over the grid (m)
    lo = jnp.zeros_like(load)
    hi = target + 1e-12  # the lowest taxel alone indents by delta, so delta <= target

    def body(_, bounds):
        lo, hi = bounds
        mid = 0.5 * (lo + hi)
        too_deep = jnp.sum(jnp.maximum(mid[:, None, None] - rel_gap, 0.0), axis=(1, 2)) > target
        return jnp.where(too_deep, lo, mid), jnp.where(too_deep, mid, hi)

    lo, hi = jax.lax.fori_loop(0, cfg.solver_iters, body, (lo, hi))
    delta = 0.5 * (lo + hi)
    return jnp.maximum(delta[:, None, None] - rel_gap, 0.0)


def _pad_field(cfg: GelConfig, m: mjx.Model, d: mjx.Data, forces: jax.Array, pad: int) -> jax.Array:
    h_gel = cfg.thickness
    half = m.geom_size[pad]
    u, v = _taxel_axes(cfg, half)
    area = (2 * half[0] / cfg.width) * (2 * half[1] / cfg.height)
    cand = felt_geoms(cfg, m, pad)
    if cand.size == 0:
        return jnp.zeros((cfg.height, cfg.width, 3))

    f_pad, other, active = _pad_loads(m, d, forces, pad)
    onehot = ((other[:, None] == jnp.asarray(cand)[None, :]) & active[:, None]).astype(f_pad.dtype)
    load = onehot.T @ f_pad  # [G, 3] force from each candidate geom, pad frame
    normal_load = jnp.maximum(-load[:, 2], 0.0)

    rot, pos = d.geom_xmat[pad], d.geom_xpos[pad]
    local = jnp.stack(
        [jnp.broadcast_to(u[None, :], (cfg.height, cfg.width)),
         jnp.broadcast_to(v[:, None], (cfg.height, cfg.width)),
         jnp.full((cfg.height, cfg.width), half[2] - h_gel)],
        -1,
    )
    origins = pos + local @ rot.T
    dirs = jnp.broadcast_to(rot[:, 2], origins.shape)
    t, _ = camera.geom_ray_distances(m, d, origins, dirs, cand)  # [H, W, G]
    gap = jnp.moveaxis(t, -1, 0) - h_gel  # [G, H, W] height above the undeformed gel surface
    seen = jnp.isfinite(gap)
    low = jnp.min(jnp.where(seen, gap, jnp.inf), axis=(1, 2), keepdims=True)
    rel_gap = jnp.where(seen, gap - jnp.where(jnp.isfinite(low), low, 0.0), jnp.inf)

    w = _indentation(cfg, rel_gap, normal_load, area)  # [G, H, W], m
    share = w / jnp.maximum(w.sum(axis=(1, 2), keepdims=True), 1e-15)  # pressure share per taxel
    traction = load[:, None, None, :2] * share[..., None] / area  # [G, H, W, 2] Pa
    shear = (traction * h_gel / cfg.shear_stiffness).sum(0)
    normal = w.sum(0)

    field = jnp.concatenate([normal[..., None], shear], -1)  # [H, W, 3] m
    if cfg.spread > 0:
        sigma = cfg.spread * h_gel
        ky, kx = _blur_matrix(v, sigma), _blur_matrix(u, sigma)
        field = jnp.einsum("ij,jwc->iwc", ky, field)
        field = jnp.einsum("kw,hwc->hkc", kx, field)
    field = field.at[..., 0].set(jnp.clip(field[..., 0], 0.0, h_gel))
    return field * _MM


def tactile_fields(
    cfg: GelConfig, m: mjx.Model, d: mjx.Data, pad_geom_ids: tuple[int, int], key: jax.Array
) -> jax.Array:
    """[2, H, W, 3] float32 fields (normal, shear_x, shear_y in mm) for the (left, right) pads.

    `pad_geom_ids` are static Python ints. `d` must have been through `mjx.forward`/`mjx.step` (contacts,
    constraint forces and geom poses current). jittable; vmappable over (d, key) and over a batched m.
    """
    _check_config(cfg)
    pads = _check_pads(m, pad_geom_ids)
    ncon = _jax_impl(d).contact.dim.shape[0]
    if ncon:
        forces = contact_forces(m, d)
        fields = jnp.stack([_pad_field(cfg, m, d, forces, p) for p in pads])
    else:
        fields = jnp.zeros((2, cfg.height, cfg.width, 3))
    noise = cfg.noise_std * jax.random.normal(key, fields.shape)
    return (fields + noise).astype(jnp.float32)
