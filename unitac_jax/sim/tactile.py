"""Gel tactile sensor model : per pad an H x W taxel field of (normal, shear_x, shear_y) in mm.

Pad convention (shared with the scene builder): each gel pad is a `box` geom with half-sizes (sx, sy, sz);
the gel surface is its local +z face. Taxel columns span local x in [-sx, sx] (W columns), rows span
local y from +sy (row 0) to -sy, so an image of the field shows the pad upright.
  channel 0: normal deformation, indentation of the gel surface along local -z, >= 0 (mm)
  channel 1, 2: shear displacement of the gel surface along local +x, +y (mm), positive where the
             object drags the surface that way (the tangential force on the pad points there).

Why not the solver's penetration: MJX contacts penetrate ~0.5 mm whatever the force, so the
field is built from the contact *forces* and the object's *geometry* instead:

1. Forces. Per contact, the 6-D force is decoded from the constraint forces (`contact_forces`), moved
   to the pad frame and summed per touching geom g: normal load F_g (pressing into the gel) and tangential
   load T_g.
2. Footprint. Rays cast from inside the pad (one gel thickness h below the surface) along local +z give
   every candidate geom's height above the undeformed gel, gap_g(x). Relative to its lowest point,
   g_g(x) = gap_g(x) - min gap_g, this is the shape the gel must take where the object presses in.
3. Winkler contact. The gel is a layer of thickness h and Young's modulus E on a rigid backing, so a
   pressure p indents it by w = p h / E. A rigid object pushed in by delta_g indents
   w_g = max(0, delta_g - g_g(x)); delta_g solves (E / h) * sum_x w_g(x) * A_taxel = F_g (Newton's method,
   monotone from above). A flat face gives a uniform imprint of the overlap, a sphere a growing disc, an
   edge or a lying capsule a line: the footprint grows with force the way a real gel's does.
4. Shear. Traction follows pressure (the tangential load is shared like the normal load), and a traction
   tau shears the layer by tau h / G (G = shear modulus). A twist adds a rotational pattern: per geom, the
   contacts' torque about the pad normal, taken about their centre of pressure (their positions x their
   tangential forces, plus the torsional friction of condim >= 4 contacts), becomes a traction
   alpha_g p(x) z x (x - c_g) about the imprint's pressure centre c_g, with alpha_g chosen so that its
   moment about c_g equals that torque. It adds no net force (c_g is the pressure centroid), so the
   translational part still carries the tangential load alone; a real gel under torsion shears in
   proportion to the distance from the centre the same way (`torsion=False` drops the pattern).
5. Spread. The elastic layer couples neighbours over ~ its thickness: the fields are spread with a
   normalised Gaussian of width `spread * h` (mass-conserving, separable, two small matrix products).
   The same step maps the solve grid (`solve_scale` x the output grid) onto the output: the small preset
   supersamples 2x so that a taxel averages partial contact instead of point-sampling an edge; the DM-Tac
   preset solves on 60 x 80 (indentation volume identical, pointwise within ~5% of peak of a 240 x 320
   solve).
6. The normal channel saturates at the gel thickness; seeded Gaussian noise (`noise_std`, mm) is added to
   all channels last (the noise floor of a real sensor).

Integrals hold exactly (before saturation and noise): sum(normal) * A_taxel = F_n h / E and
sum(shear) * A_taxel = F_t h / G per pad, in consistent units; with one geom on the pad, the shear's moment
about the pressure centre, (G / h) * A_taxel * sum (x - c) x shear, is the contacts' torque about the pad
normal (up to the spread's truncation at the pad's edges).

Limits (documented, not hidden): several geoms on one pad are independent rigid indenters (each its own
delta_g, no interaction through the gel); load from a contact the rays cannot see (e.g. on the pad's side
face) is in `pad_wrenches` but not in the field; height fields are not ray-cast.

Cost: rays = 2 pads x solve grid x (candidate geoms that can collide with the pad); the Newton solve is
`solver_iters` pairs of reductions over the grid; the twist pattern is a few more; the spread is two small
matrix products. All shapes are static; everything is jittable and vmappable (over data, keys and a batched model).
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
    solver_iters: int = 12  # Newton steps for the indentation depth (exact for flat faces in 1)
    ray_geomgroup: tuple[int, ...] = ()  # geom groups the gel can feel (1 = yes); () = every colliding geom
    # Contact geometry and indentation are solved on the output grid scaled by this factor, then the spread
    # maps them onto the output. > 1 supersamples coarse grids (a taxel then averages partial contact
    # instead of point-sampling an edge); < 1 saves work on fine grids, since the layer's response is
    # band-limited by its spread (spread * thickness = 1 mm by default).
    solve_scale: float = 2.0
    # Add the rotational shear pattern of a twist about the pad normal (see the module docstring); off, a
    # twisted part leaves only the translational shear, whose moment about the pressure centre is zero.
    torsion: bool = True


GEL_PRESETS = {
    "small": GelConfig(),
    # DM-Tac W: 240 x 320 field, solved on 60 x 80 (0.3-0.5 mm pitch on a 2-3 cm pad, under
    # the 1 mm spread) and spread onto the full grid.
    "dmtac": GelConfig(height=240, width=320, solve_scale=0.25),
    # TacVLA's 15 x 8 taxel array; a coarse grid wants a slightly wider spread.
    "tacvla": GelConfig(height=15, width=8, spread=0.7, solve_scale=4.0),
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
    if cfg.solve_scale <= 0:
        raise ConfigError(f"GelConfig.solve_scale must be > 0, got {cfg.solve_scale}")
    if cfg.spread == 0 and _solve_grid(cfg) != (cfg.height, cfg.width):
        raise ConfigError("GelConfig: solve_scale != 1 needs spread > 0 to map the solve grid onto the output grid")


def _solve_grid(cfg: GelConfig) -> tuple[int, int]:
    return max(1, round(cfg.height * cfg.solve_scale)), max(1, round(cfg.width * cfg.solve_scale))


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


def _pad_twist(d: mjx.Data, forces: jax.Array, pad: int) -> tuple[jax.Array, jax.Array]:
    """Per contact slot: position in the pad frame [ncon, 2] (local x, y) and the contact's own torque on
    the pad about the pad normal [ncon] (its torsional friction; zero below condim 4)."""
    con = _jax_impl(d).contact
    rot = d.geom_xmat[pad]
    r_pad = (con.pos - d.geom_xpos[pad]) @ rot  # world -> pad frame
    t_world = jnp.einsum("ci,cij->cj", forces[:, 3:], con.frame.reshape(-1, 3, 3))  # on geom[1]
    sign = jnp.where(con.geom[:, 1] == pad, 1.0, -1.0)
    return r_pad[:, :2], sign * (t_world @ rot[:, 2])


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


def pad_torques(m: mjx.Model, d: mjx.Data, pad_geom_ids: Sequence[int]) -> jax.Array:
    """[2] torque of all contacts on each pad about the pad's normal (local +z) through their centre of
    pressure (N m): positions x tangential forces plus the torsional friction of condim >= 4 contacts.

    Taken about the centre of pressure, it is the twist alone: a tangential load shared like the normal
    load (a pull, the part's weight) adds none. The gel field's shear moment about its own pressure centre
    shows it (`GelConfig.torsion`).
    """
    pads = _check_pads(m, pad_geom_ids)
    if _jax_impl(d).contact.dim.shape[0] == 0:
        return jnp.zeros((2,))
    forces = contact_forces(m, d)
    out = []
    for pad in pads:
        f_pad, _, active = _pad_loads(m, d, forces, pad)
        out.append(_twist_torque(d, forces, pad, f_pad, active[:, None].astype(f_pad.dtype))[0])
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


def _taxel_axes(height: int, width: int, half: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Taxel-centre coordinates: columns along local x (left to right), rows along local y (top = +sy)."""
    u = (-1 + (2 * jnp.arange(width) + 1) / width) * half[0]
    v = (1 - (2 * jnp.arange(height) + 1) / height) * half[1]
    return u, v


def _spread_matrix(target: jax.Array, source: jax.Array, sigma: float) -> jax.Array:
    """[n_target, n_source] Gaussian spread from one taxel line onto another (same span).

    Columns are normalised so that each source taxel's load is shared, none created or lost: a source
    value w over its (n_target / n_source times larger) cell becomes values over target cells with the
    same integral.
    """
    diff = target[:, None] - source[None, :]
    k = jnp.exp(-0.5 * (diff / jnp.maximum(sigma, 1e-12)) ** 2)
    return k / k.sum(0, keepdims=True) * (target.shape[0] / source.shape[0])


def _indentation(cfg: GelConfig, rel_gap: jax.Array, load: jax.Array, area: jax.Array) -> jax.Array:
    """Winkler indentation [G, H, W] (m) of G rigid indenters with height maps rel_gap and normal loads [G].

    Solves S(delta) = sum_x max(0, delta - rel_gap(x)) = load / (k * area) for delta by Newton's method
    from above: S is convex, increasing and piecewise linear, so the iterates decrease monotonically to
    the root and land on it exactly once inside its linear piece (one step for a flat face).
    """
    k = cfg.stiffness / cfg.thickness  # foundation stiffness, N/m^3
    target = load / (k * area)  # required sum of indentations over the grid (m)
    # The lowest taxel alone indents by delta, so delta <= target; the gel cannot take more than a few
    # thicknesses either (the field saturates at one thickness anyway).
    hi = jnp.minimum(target, 4.0 * cfg.thickness)

    def newton(_, delta):
        depth = jnp.maximum(delta[:, None, None] - rel_gap, 0.0)
        excess = jnp.sum(depth, axis=(1, 2)) - target
        slope = jnp.sum((depth > 0).astype(depth.dtype), axis=(1, 2))
        return jnp.clip(delta - excess / jnp.maximum(slope, 1.0), 0.0, hi)

    delta = jax.lax.fori_loop(0, cfg.solver_iters, newton, hi)
    return jnp.maximum(delta[:, None, None] - rel_gap, 0.0)


def _twist_torque(d: mjx.Data, forces: jax.Array, pad: int, f_pad: jax.Array, onehot: jax.Array) -> jax.Array:
    """[G] torque on the pad about its normal from the contacts of each group (`onehot` [ncon, G]), taken
    about the group's own centre of pressure (the normal-load-weighted mean contact position)."""
    r, t_own = _pad_twist(d, forces, pad)
    fn = jnp.maximum(-f_pad[:, 2], 0.0)[:, None] * onehot  # [ncon, G] normal load per contact and group
    cop = (fn.T @ r) / jnp.maximum(fn.sum(0), 1e-12)[:, None]  # [G, 2]
    arm = r[:, None, :] - cop[None]  # [ncon, G, 2]
    lever = arm[..., 0] * f_pad[:, None, 1] - arm[..., 1] * f_pad[:, None, 0]  # (r - c) x f, about +z
    return jnp.sum(onehot * (lever + t_own[:, None]), axis=0)


def _twist_traction(
    d: mjx.Data,
    forces: jax.Array,
    pad: int,
    f_pad: jax.Array,
    onehot: jax.Array,
    share: jax.Array,
    u: jax.Array,
    v: jax.Array,
) -> jax.Array:
    """[sh, sw, 2] rotational traction (N per taxel) carrying each geom's torque about the pad normal.

    The torque is taken about the contacts' centre of pressure, so that a tangential load alone (a pull)
    adds none; the pattern turns about the imprint's own pressure centre, so that it adds no net force.
    """
    torque = _twist_torque(d, forces, pad, f_pad, onehot)
    # Pressure-weighted polar moment of the imprint about its centroid: the rotational traction
    # alpha * share * z x (x - c) has moment alpha * polar about c.
    cu = jnp.einsum("ghw,w->g", share, u)
    cv = jnp.einsum("ghw,h->g", share, v)
    du = u[None, None, :] - cu[:, None, None]  # [G, 1, sw]
    dv = v[None, :, None] - cv[:, None, None]  # [G, sh, 1]
    polar = jnp.sum(share * (du**2 + dv**2), axis=(1, 2))
    # A one-taxel imprint has no lever arm to show a twist on.
    alpha = jnp.where(polar > 1e-14, torque / jnp.maximum(polar, 1e-14), 0.0)
    # sum_g alpha_g share_g (x - c_g), as products over the (few) geoms, without [G, sh, sw] temporaries.
    s = jnp.einsum("g,ghw->hw", alpha, share)
    s_cu = jnp.einsum("g,ghw->hw", alpha * cu, share)
    s_cv = jnp.einsum("g,ghw->hw", alpha * cv, share)
    return jnp.stack([s_cv - s * v[:, None], s * u[None, :] - s_cu], -1)


def _pad_field(
    cfg: GelConfig, m: mjx.Model, d: mjx.Data, forces: jax.Array, pad: int, extra: jax.Array | None = None
) -> jax.Array:
    h_gel = cfg.thickness
    half = m.geom_size[pad]
    sh, sw = _solve_grid(cfg)
    u, v = _taxel_axes(sh, sw, half)
    area = (2 * half[0] / sw) * (2 * half[1] / sh)
    cand = felt_geoms(cfg, m, pad)
    if cand.size == 0:
        return jnp.zeros((cfg.height, cfg.width, 3))

    f_pad, other, active = _pad_loads(m, d, forces, pad)
    onehot = ((other[:, None] == jnp.asarray(cand)[None, :]) & active[:, None]).astype(f_pad.dtype)
    load = onehot.T @ f_pad  # [G, 3] force from each candidate geom, pad frame
    normal_load = jnp.maximum(-load[:, 2], 0.0)
    if extra is not None:  # a tangential force on the pad beyond the contacts' (pad frame), shared like pressure
        load = load.at[:, :2].add(normal_load[:, None] / jnp.maximum(normal_load.sum(), 1e-12) * extra[None, :2])

    # Parallel rays along the pad's +z from one gel thickness below the surface, one per taxel centre.
    rot, pos = d.geom_xmat[pad], d.geom_xpos[pad]
    uu, vv, depth = u[None, :], v[:, None], half[2] - h_gel
    origins = tuple(pos[k] + uu * rot[k, 0] + vv * rot[k, 1] + depth * rot[k, 2] for k in range(3))  # [sh, sw]
    t, _ = camera.geom_ray_distances(m, d, origins, (rot[0, 2], rot[1, 2], rot[2, 2]), cand)  # [sh, sw, G]
    gap = jnp.moveaxis(t, -1, 0) - h_gel  # [G, sh, sw] height of each geom above the undeformed gel surface
    seen = jnp.isfinite(gap)
    low = jnp.min(jnp.where(seen, gap, jnp.inf), axis=(1, 2), keepdims=True)
    rel_gap = jnp.where(seen, gap - jnp.where(jnp.isfinite(low), low, 0.0), jnp.inf)

    w = _indentation(cfg, rel_gap, normal_load, area)  # [G, sh, sw], m
    # Traction follows pressure: each geom's tangential load is shared like its normal load.
    share = w / jnp.maximum(w.sum(axis=(1, 2), keepdims=True), 1e-15)
    traction = jnp.einsum("ghw,gc->hwc", share, load[:, :2])  # [sh, sw, 2] N per taxel
    if cfg.torsion:
        traction = traction + _twist_traction(d, forces, pad, f_pad, onehot, share, u, v)
    shear = traction * (h_gel / (cfg.shear_stiffness * area))
    field = jnp.concatenate([w.sum(0)[..., None], shear], -1)  # [sh, sw, 3] m

    if cfg.spread > 0:
        sigma = cfg.spread * h_gel
        u_out, v_out = _taxel_axes(cfg.height, cfg.width, half)
        field = jnp.einsum("ij,jwc->iwc", _spread_matrix(v_out, v, sigma), field)
        field = jnp.einsum("kw,hwc->hkc", _spread_matrix(u_out, u, sigma), field)
    field = jnp.concatenate([jnp.clip(field[..., :1], 0.0, h_gel), field[..., 1:]], -1)  # gel bottoms out
    return field * _MM


def tactile_fields(
    cfg: GelConfig,
    m: mjx.Model,
    d: mjx.Data,
    pad_geom_ids: tuple[int, int],
    key: jax.Array,
    extra_shear: jax.Array | None = None,
) -> jax.Array:
    """[2, H, W, 3] float32 fields (normal, shear_x, shear_y in mm) for the (left, right) pads.

    `extra_shear` [2, 2]: a tangential force per pad (pad frame, N) that the contacts do not carry (the
    stick–slip element's static friction); it shows in the shear as the contacts' own load does.

    `pad_geom_ids` are static Python ints. `d` must have been through `mjx.forward`/`mjx.step` (contacts,
    constraint forces and geom poses current). jittable; vmappable over (d, key) and over a batched m.
    """
    _check_config(cfg)
    pads = _check_pads(m, pad_geom_ids)
    ncon = _jax_impl(d).contact.dim.shape[0]
    if ncon:
        forces = contact_forces(m, d)
        extra = (None, None) if extra_shear is None else tuple(extra_shear)
        fields = jnp.stack([_pad_field(cfg, m, d, forces, p, e) for p, e in zip(pads, extra)])
    else:
        fields = jnp.zeros((2, cfg.height, cfg.width, 3))
    noise = cfg.noise_std * jax.random.normal(key, fields.shape)
    return (fields + noise).astype(jnp.float32)
