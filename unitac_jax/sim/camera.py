"""Ray-cast cameras inside the JAX program (SPEC §3), plus the ray/geom intersection core they share
with the gel sensor (`unitac_jax.sim.tactile`).

Why our own ray caster rather than `mujoco.mjx.ray`: `mjx.ray` returns only the nearest hit of one ray,
indexes the material table (so it crashes on a model with no materials, SPEC §7), drops transparent
geoms (collision-only geoms are often transparent, yet the gel must feel them) and has no cylinder.
`geom_ray_distances` returns the distance to *every* candidate geom at once, with analytic surface
normals on request, for plane, sphere, capsule, ellipsoid, cylinder, box and (convex or not) mesh
geoms. Height fields are not ray-cast: they are invisible to cameras and to the gel (a warning says so
when a rendered/felt group contains one).

Camera model: MuJoCo's pinhole camera. A camera looks along its local -z with +y up; `m.cam_fovy` is
the vertical field of view in degrees and the horizontal one follows from the image aspect ratio.
Cameras defined by physical intrinsics (`sensorsize`/`focal`) are refused with a clear error.

Outputs (per call, n = len(cam_ids)):
  render_cameras      uint8   [n, H, W, 3]  Lambert-shaded geom colours, background where nothing is hit
  render_depth        float32 [n, H, W]     planar depth along the optical axis (m); 0 = no return,
                                            as D405/L515 depth cameras report invalid pixels
  render_segmentation int32   [n, H, W]     geom id of the visible surface, -1 for background
  render_rgbd         (rgb, depth, segmentation) from one set of rays
"""

from __future__ import annotations

import dataclasses
import warnings
from typing import Optional, Sequence

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from unitac_jax.config import ConfigError

_EPS = 1e-9
_GT = mujoco.mjtGeom
_RAYCAST_TYPES = (
    int(_GT.mjGEOM_PLANE),
    int(_GT.mjGEOM_SPHERE),
    int(_GT.mjGEOM_CAPSULE),
    int(_GT.mjGEOM_ELLIPSOID),
    int(_GT.mjGEOM_CYLINDER),
    int(_GT.mjGEOM_BOX),
    int(_GT.mjGEOM_MESH),
)
# MuJoCo's compiled default geom colour: a geom with a material and this rgba shows the material colour.
_DEFAULT_GEOM_RGBA = (0.5, 0.5, 0.5, 1.0)


# ----------------------------------------------------------------------------------------------------
# Ray / primitive intersection, all in the geom's local frame.
# Every function takes p, v [..., G, 3] (ray origin and direction in the local frame of each of G geoms)
# and size [G, 3]; it returns t [..., G] (first intersection at t >= 0 along v, inf for none) and the
# outward unit normal at that point in the local frame [..., G, 3].
# ----------------------------------------------------------------------------------------------------


def _safe_div(a, b):
    return a / jnp.where(jnp.abs(b) < _EPS, jnp.where(b < 0, -_EPS, _EPS), b)


def _first_root(a, b, c):
    """Smallest t >= 0 with a t^2 + 2 b t + c = 0 (inf if none)."""
    disc = b * b - a * c
    sq = jnp.sqrt(jnp.maximum(disc, 0.0))
    ok = (disc >= 0) & (jnp.abs(a) > _EPS)
    t0 = _safe_div(-b - sq, a)
    t1 = _safe_div(-b + sq, a)
    t = jnp.where(t0 >= 0, t0, jnp.where(t1 >= 0, t1, jnp.inf))
    return jnp.where(ok, t, jnp.inf)


def _unit(x):
    return x / jnp.maximum(jnp.linalg.norm(x, axis=-1, keepdims=True), _EPS)


def _hit(p, v, t):
    return p + jnp.where(jnp.isfinite(t), t, 0.0)[..., None] * v


def _ray_plane(p, v, size):
    # One-sided, as in MuJoCo: only a ray travelling against the +z normal hits; size[:2] > 0 bounds it.
    t = -_safe_div(p[..., 2], v[..., 2])
    q = p[..., :2] + t[..., None] * v[..., :2]
    inside = jnp.all((size[:, :2] <= 0) | (jnp.abs(q) <= size[:, :2]), axis=-1)
    ok = (v[..., 2] < -_EPS) & (t >= 0) & inside
    n = jnp.broadcast_to(jnp.array([0.0, 0.0, 1.0], p.dtype), p.shape)
    return jnp.where(ok, t, jnp.inf), n


def _ray_sphere(p, v, size):
    r = size[:, 0]
    t = _first_root(jnp.sum(v * v, -1), jnp.sum(v * p, -1), jnp.sum(p * p, -1) - r * r)
    return t, _unit(_hit(p, v, t))


def _ray_ellipsoid(p, v, size):
    s = 1.0 / jnp.maximum(size * size, _EPS)
    t = _first_root(jnp.sum(s * v * v, -1), jnp.sum(s * v * p, -1), jnp.sum(s * p * p, -1) - 1.0)
    return t, _unit(_hit(p, v, t) * s)


def _ray_capsule(p, v, size):
    r, h = size[:, 0], size[:, 1]
    t_side = _first_root(
        jnp.sum(v[..., :2] ** 2, -1), jnp.sum(v[..., :2] * p[..., :2], -1), jnp.sum(p[..., :2] ** 2, -1) - r * r
    )
    z = p[..., 2] + jnp.where(jnp.isfinite(t_side), t_side, 0.0) * v[..., 2]
    t = jnp.where(jnp.abs(z) <= h, t_side, jnp.inf)
    for sign in (1.0, -1.0):
        c = jnp.zeros_like(p).at[..., 2].set(sign * h)
        q = p - c
        a = jnp.sum(v * v, -1)
        b = jnp.sum(v * q, -1)
        cc = jnp.sum(q * q, -1) - r * r
        disc = b * b - a * cc
        sq = jnp.sqrt(jnp.maximum(disc, 0.0))
        for root in (_safe_div(-b - sq, a), _safe_div(-b + sq, a)):
            zc = p[..., 2] + root * v[..., 2]
            ok = (disc >= 0) & (root >= 0) & (sign * zc >= h) & (root < t)
            t = jnp.where(ok, root, t)
    q = _hit(p, v, t)
    axis_pt = jnp.clip(q[..., 2], -h, h)
    n = _unit(q - jnp.zeros_like(q).at[..., 2].set(axis_pt))
    return t, n


def _ray_cylinder(p, v, size):
    r, h = size[:, 0], size[:, 1]
    t_side = _first_root(
        jnp.sum(v[..., :2] ** 2, -1), jnp.sum(v[..., :2] * p[..., :2], -1), jnp.sum(p[..., :2] ** 2, -1) - r * r
    )
    z = p[..., 2] + jnp.where(jnp.isfinite(t_side), t_side, 0.0) * v[..., 2]
    t_side = jnp.where(jnp.abs(z) <= h, t_side, jnp.inf)
    t, on_cap = t_side, jnp.zeros(t_side.shape, bool)
    for sign in (1.0, -1.0):
        tc = _safe_div(sign * h - p[..., 2], v[..., 2])
        xy = p[..., :2] + tc[..., None] * v[..., :2]
        ok = (tc >= 0) & (jnp.sum(xy * xy, -1) <= r * r) & (jnp.abs(v[..., 2]) > _EPS) & (tc < t)
        t = jnp.where(ok, tc, t)
        on_cap = jnp.where(ok, True, on_cap)
    q = _hit(p, v, t)
    n_side = _unit(q.at[..., 2].set(0.0))
    n_cap = jnp.zeros_like(q).at[..., 2].set(jnp.sign(q[..., 2]))
    return t, jnp.where(on_cap[..., None], n_cap, n_side)


def _ray_box(p, v, size):
    # Slab method: the ray is inside the box between its latest slab entry and its earliest slab exit.
    inv = _safe_div(1.0, v)
    t_lo = (-size - p) * inv
    t_hi = (size - p) * inv
    t_in3, t_out3 = jnp.minimum(t_lo, t_hi), jnp.maximum(t_lo, t_hi)
    t_in, t_out = jnp.max(t_in3, -1), jnp.min(t_out3, -1)
    t = jnp.where(t_in >= 0, t_in, t_out)  # from inside, the exit point
    t = jnp.where((t_in <= t_out) & (t_out >= 0), t, jnp.inf)
    # normal: the face whose slab was crossed last on entry (first on exit)
    axis = jnp.where((t_in >= 0)[..., None], jnp.argmax(t_in3, -1)[..., None], jnp.argmin(t_out3, -1)[..., None])
    q = _hit(p, v, t)
    n = jax.nn.one_hot(axis[..., 0], 3, dtype=p.dtype) * jnp.sign(q)
    return t, n


def _ray_triangles(p, v, tris):
    """p, v [..., 3]; tris [T, 3, 3] -> nearest t [...] and its face normal [..., 3] (Moller-Trumbore)."""
    v0, e1, e2 = tris[:, 0], tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0]
    pv = jnp.cross(v[..., None, :], e2)  # [..., T, 3]
    det = jnp.sum(e1 * pv, -1)
    inv = _safe_div(1.0, det)
    tv = p[..., None, :] - v0
    u = jnp.sum(tv * pv, -1) * inv
    qv = jnp.cross(tv, e1)
    w = jnp.sum(v[..., None, :] * qv, -1) * inv
    t = jnp.sum(e2 * qv, -1) * inv
    ok = (jnp.abs(det) > 1e-12) & (u >= 0) & (w >= 0) & (u + w <= 1) & (t >= 0)
    t = jnp.where(ok, t, jnp.inf)
    best = jnp.argmin(t, axis=-1)
    face_n = _unit(jnp.cross(e1, e2))  # [T, 3]
    return jnp.min(t, axis=-1), face_n[best]


_PRIMITIVE_FNS = {
    int(_GT.mjGEOM_PLANE): _ray_plane,
    int(_GT.mjGEOM_SPHERE): _ray_sphere,
    int(_GT.mjGEOM_CAPSULE): _ray_capsule,
    int(_GT.mjGEOM_ELLIPSOID): _ray_ellipsoid,
    int(_GT.mjGEOM_CYLINDER): _ray_cylinder,
    int(_GT.mjGEOM_BOX): _ray_box,
}


def raycast_geoms(m: mjx.Model, geom_ids: Sequence[int] | np.ndarray) -> np.ndarray:
    """The geoms of `geom_ids` that can be ray-cast, ordered as `geom_ray_distances` returns them."""
    ids = np.asarray(geom_ids, dtype=np.int64).reshape(-1)
    ids = ids[np.isin(np.asarray(m.geom_type)[ids], _RAYCAST_TYPES)]
    order = np.argsort(np.asarray(m.geom_type)[ids], kind="stable")
    return ids[order]


def geom_ray_distances(
    m: mjx.Model,
    d: mjx.Data,
    origins: jax.Array,
    dirs: jax.Array,
    geom_ids: np.ndarray,
    with_normals: bool = False,
) -> tuple[jax.Array, Optional[jax.Array]]:
    """Distance along each ray to each candidate geom.

    Args:
      origins, dirs: [..., 3] world-frame ray origins and directions (dirs need not be unit: t is in
        units of |dir|).
      geom_ids: static candidate geoms, as returned by `raycast_geoms` (types grouped, castable only).
      with_normals: also return the world-frame outward surface normal at each hit.
    Returns:
      t [..., G]: first intersection at t >= 0 (the exit point when the origin is inside a geom), inf for
      a miss; normals [..., G, 3] or None.
    """
    geom_ids = np.asarray(geom_ids, dtype=np.int64)
    gtype = np.asarray(m.geom_type)[geom_ids]
    if np.any(np.diff(gtype) < 0) or not np.all(np.isin(gtype, _RAYCAST_TYPES)):
        raise ValueError("geom_ids must come from raycast_geoms(m, ...) (castable types, grouped by type)")
    ts, ns = [], []
    for typ in np.unique(gtype):
        ids = geom_ids[gtype == typ]
        xpos, xmat = d.geom_xpos[ids], d.geom_xmat[ids]  # [G, 3], [G, 3, 3]
        # local = R^T (world - x): as row vectors, (world - x) @ R
        p = jnp.einsum("...gk,gkj->...gj", origins[..., None, :] - xpos, xmat)
        v = jnp.einsum("...k,gkj->...gj", dirs, xmat)
        if typ == int(_GT.mjGEOM_MESH):
            t_list, n_list = [], []
            for j, gid in enumerate(ids):
                tris = _mesh_triangles(m, int(gid))
                tj, nj = _ray_triangles(p[..., j, :], v[..., j, :], tris)
                t_list.append(tj)
                n_list.append(nj)
            t, n = jnp.stack(t_list, -1), jnp.stack(n_list, -2)
        else:
            t, n = _PRIMITIVE_FNS[int(typ)](p, v, m.geom_size[ids])
        ts.append(t)
        if with_normals:
            ns.append(jnp.einsum("...gj,gkj->...gk", n, xmat))
    if not ts:
        shape = origins.shape[:-1] + (0,)
        return jnp.zeros(shape, origins.dtype), (jnp.zeros(shape + (3,), origins.dtype) if with_normals else None)
    t = jnp.concatenate(ts, -1)
    return t, (jnp.concatenate(ns, -2) if with_normals else None)


def _mesh_triangles(m: mjx.Model, geom_id: int) -> jax.Array:
    mesh = int(np.asarray(m.geom_dataid)[geom_id])
    vadr, fadr = int(m.mesh_vertadr[mesh]), int(m.mesh_faceadr[mesh])
    nv, nf = int(m.mesh_vertnum[mesh]), _mesh_facenum(m, mesh)
    vert = np.asarray(m.mesh_vert)[vadr : vadr + nv]
    face = np.asarray(m.mesh_face)[fadr : fadr + nf]
    return jnp.asarray(vert[face], dtype=jnp.float32)


def _mesh_facenum(m: mjx.Model, mesh: int) -> int:
    adr = np.append(np.asarray(m.mesh_faceadr), np.asarray(m.mesh_face).shape[0])
    return int(adr[mesh + 1] - adr[mesh])


# ----------------------------------------------------------------------------------------------------
# Cameras
# ----------------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class CameraConfig:
    height: int = 32
    width: int = 32
    # geom groups 0..5 that cameras see (1 = visible); MuJoCo's viewer shows groups 0, 1, 2 by default.
    geomgroup: tuple[int, ...] = (1, 1, 1, 0, 0, 0)
    max_distance: float = 10.0  # m; hits farther than this are background / no depth return
    background: tuple[float, float, float] = (0.08, 0.08, 0.10)  # rgb in [0, 1]
    ambient: float = 0.30  # light every surface gets
    headlight: float = 0.40  # diffuse light from the camera itself (n . view), as MuJoCo's headlight
    light: float = 0.45  # diffuse light from a fixed world direction
    light_dir: tuple[float, float, float] = (0.3, 0.5, -1.0)  # world direction the light travels


CAMERA_PRESETS = {
    "small": CameraConfig(),
    "medium": CameraConfig(height=96, width=96),
    "paper": CameraConfig(height=224, width=224),  # π0.5-style backbone input size
}


def _check_camera_config(cfg: CameraConfig) -> None:
    if cfg.height < 1 or cfg.width < 1:
        raise ConfigError(f"CameraConfig: image size must be positive, got {cfg.height}x{cfg.width}")
    if len(cfg.geomgroup) > mujoco.mjNGROUP:
        raise ConfigError(f"CameraConfig.geomgroup has {len(cfg.geomgroup)} entries; MuJoCo has {mujoco.mjNGROUP} groups")
    if cfg.max_distance <= 0:
        raise ConfigError(f"CameraConfig.max_distance must be > 0 (m), got {cfg.max_distance}")


def _visible_geoms(cfg: CameraConfig, m: mjx.Model) -> np.ndarray:
    groups = np.zeros(mujoco.mjNGROUP, bool)
    groups[: len(cfg.geomgroup)] = np.asarray(cfg.geomgroup, bool)
    gg = np.clip(np.asarray(m.geom_group), 0, mujoco.mjNGROUP - 1)
    ids = np.nonzero(groups[gg])[0]
    skipped = ids[~np.isin(np.asarray(m.geom_type)[ids], _RAYCAST_TYPES)]
    if skipped.size:
        warnings.warn(
            f"camera: geoms {skipped.tolist()} (height fields / unsupported types) are not ray-cast and stay invisible",
            stacklevel=3,
        )
    return raycast_geoms(m, ids)


def _check_cams(m: mjx.Model, cam_ids: Sequence[int]) -> tuple[int, ...]:
    cam_ids = tuple(int(c) for c in cam_ids)
    if not cam_ids:
        raise ValueError("render: cam_ids is empty; pass the camera ids, e.g. (mjx.name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, 'wrist'),)")
    bad = [c for c in cam_ids if not 0 <= c < m.ncam]
    if bad:
        raise ValueError(f"render: camera ids {bad} out of range; the model has {m.ncam} cameras")
    sensor = np.asarray(m.cam_sensorsize)[list(cam_ids)]
    if np.any(sensor > 0):
        raise NotImplementedError(
            f"render: cameras {[c for c, s in zip(cam_ids, sensor) if np.any(s > 0)]} use physical intrinsics "
            "(sensorsize/focal); only fovy cameras are supported: give the camera a fovy instead"
        )
    return cam_ids


def camera_rays(cfg: CameraConfig, m: mjx.Model, d: mjx.Data, cam_ids: Sequence[int]) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Pinhole rays through pixel centres: origins [n, 3], unit world dirs [n, H, W, 3], optical axes [n, 3].

    Row 0 is the top of the image (camera +y), column 0 its left (camera -x).
    """
    cam_ids = list(_check_cams(m, cam_ids))
    h, w = cfg.height, cfg.width
    tan_y = jnp.tan(jnp.deg2rad(m.cam_fovy[jnp.array(cam_ids)]) / 2)  # [n]
    tan_x = tan_y * (w / h)
    xs = (jnp.arange(w) + 0.5) / w * 2 - 1  # -1 left .. +1 right
    ys = 1 - (jnp.arange(h) + 0.5) / h * 2  # +1 top .. -1 bottom
    local = jnp.stack(
        [
            jnp.broadcast_to(xs[None, None, :] * tan_x[:, None, None], (len(cam_ids), h, w)),
            jnp.broadcast_to(ys[None, :, None] * tan_y[:, None, None], (len(cam_ids), h, w)),
            -jnp.ones((len(cam_ids), h, w)),
        ],
        -1,
    )
    xmat = d.cam_xmat[jnp.array(cam_ids)]  # [n, 3, 3], columns = camera axes in world
    dirs = _unit(jnp.einsum("nij,nhwj->nhwi", xmat, local))
    return d.cam_xpos[jnp.array(cam_ids)], dirs, -xmat[:, :, 2]


def _geom_colors(m: mjx.Model, ids: np.ndarray) -> jax.Array:
    rgba = m.geom_rgba[ids]
    if m.mat_rgba.shape[0] == 0:
        return rgba
    matid = m.geom_matid[ids]
    is_default = jnp.all(jnp.abs(rgba - jnp.array(_DEFAULT_GEOM_RGBA)) < 1e-6, axis=-1)
    mat = m.mat_rgba[jnp.clip(matid, 0, m.mat_rgba.shape[0] - 1)]
    return jnp.where(((matid >= 0) & is_default)[:, None], mat, rgba)


def render_rgbd(cfg: CameraConfig, m: mjx.Model, d: mjx.Data, cam_ids: Sequence[int]) -> tuple[jax.Array, jax.Array, jax.Array]:
    """(rgb uint8 [n, H, W, 3], depth float32 [n, H, W], segmentation int32 [n, H, W]) from one ray set.

    Occlusion is the nearest hit; geoms with alpha 0 (geom or material) are invisible, as in MuJoCo.
    """
    _check_camera_config(cfg)
    origins, dirs, axes = camera_rays(cfg, m, d, cam_ids)
    ids = _visible_geoms(cfg, m)
    n, h, w = dirs.shape[:3]
    if ids.size == 0:
        bg = jnp.broadcast_to(jnp.asarray(cfg.background, jnp.float32), (n, h, w, 3))
        return (bg * 255).round().astype(jnp.uint8), jnp.zeros((n, h, w)), jnp.full((n, h, w), -1, jnp.int32)
    rgba = _geom_colors(m, ids)  # [G, 4]
    t, normals = geom_ray_distances(m, d, jnp.broadcast_to(origins[:, None, None, :], dirs.shape), dirs, ids, True)
    t = jnp.where((rgba[:, 3] > 0) & (t <= cfg.max_distance), t, jnp.inf)
    best = jnp.argmin(t, axis=-1)
    t_best = jnp.take_along_axis(t, best[..., None], -1)[..., 0]
    hit = jnp.isfinite(t_best)
    nrm = jnp.take_along_axis(normals, best[..., None, None], -2)[..., 0, :]
    # Surfaces are lit from the side the camera sees (a ray leaving a geom from inside sees its back face).
    nrm = jnp.where(jnp.sum(nrm * dirs, -1, keepdims=True) > 0, -nrm, nrm)
    light = -_unit(jnp.asarray(cfg.light_dir, jnp.float32))
    shade = (
        cfg.ambient
        + cfg.headlight * jnp.maximum(jnp.sum(nrm * -dirs, -1), 0.0)
        + cfg.light * jnp.maximum(jnp.sum(nrm * light, -1), 0.0)
    )
    color = rgba[best, :3] * jnp.clip(shade, 0.0, 1.0)[..., None]
    rgb = jnp.where(hit[..., None], color, jnp.asarray(cfg.background, jnp.float32))
    rgb = (jnp.clip(rgb, 0.0, 1.0) * 255).round().astype(jnp.uint8)
    depth = jnp.where(hit, t_best * jnp.sum(dirs * axes[:, None, None, :], -1), 0.0).astype(jnp.float32)
    seg = jnp.where(hit, jnp.asarray(ids, jnp.int32)[best], -1)
    return rgb, depth, seg


def render_cameras(cfg: CameraConfig, m: mjx.Model, d: mjx.Data, cam_ids: Sequence[int]) -> jax.Array:
    """uint8 [n, H, W, 3] images for the cameras `cam_ids` (static ints). jittable and vmappable over d."""
    return render_rgbd(cfg, m, d, cam_ids)[0]


def render_depth(cfg: CameraConfig, m: mjx.Model, d: mjx.Data, cam_ids: Sequence[int]) -> jax.Array:
    """float32 [n, H, W] planar depth (m) along each camera's optical axis; 0 where nothing is hit."""
    return render_rgbd(cfg, m, d, cam_ids)[1]


def render_segmentation(cfg: CameraConfig, m: mjx.Model, d: mjx.Data, cam_ids: Sequence[int]) -> jax.Array:
    """int32 [n, H, W] id of the visible geom, -1 for background (e.g. for contact-visibility labels)."""
    return render_rgbd(cfg, m, d, cam_ids)[2]
