"""Ray-cast cameras inside the JAX program, plus the ray/geom intersection core they share
with the gel sensor (`unitac_jax.sim.tactile`).

Why our own ray caster rather than `mujoco.mjx.ray`: `mjx.ray` returns only the nearest hit of one ray,
indexes the material table (so it crashes on a model with no materials), drops transparent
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
# Ray / primitive intersection, all in the geom's local frame, written structure-of-arrays: a vector is a
# tuple (x, y, z) of arrays [..., G] (G geoms), so that every step is a plain elementwise op (no scatters,
# no reductions over a minor axis of 3, which are slow on CPU). Every function takes the ray origin p and
# direction v in each geom's frame and the geom sizes (s0, s1, s2), each [G]; it returns t [..., G] (the
# first intersection at t >= 0 along v, inf for none) and the outward unit normal there, local frame.
# ----------------------------------------------------------------------------------------------------


def _safe_div(a, b):
    return a / jnp.where(jnp.abs(b) < _EPS, jnp.where(b < 0, -_EPS, _EPS), b)


def _dot(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _unit(a):
    inv = 1.0 / jnp.maximum(jnp.sqrt(_dot(a, a)), _EPS)
    return a[0] * inv, a[1] * inv, a[2] * inv


def _hit(p, v, t):
    tf = jnp.where(jnp.isfinite(t), t, 0.0)
    return p[0] + tf * v[0], p[1] + tf * v[1], p[2] + tf * v[2]


def _unit_sphere_roots(p, v):
    """Both t with |p + t v| = 1 (p, v: tuples of 2 or 3 components, already scaled to the unit sphere).

    Closest-approach form: solving from the point nearest the centre avoids the cancellation of the
    textbook b^2 - ac when the sphere is small against its distance (float32).
    """
    a = sum(x * x for x in v)
    tc = -_safe_div(sum(x * y for x, y in zip(p, v)), a)
    h2 = 1.0 - sum((x + tc * y) ** 2 for x, y in zip(p, v))
    half = jnp.sqrt(_safe_div(jnp.maximum(h2, 0.0), a))
    return tc - half, tc + half, (h2 >= 0) & (a > _EPS)


def _first_root(roots):
    """Smallest of the roots that is >= 0 (inf if none)."""
    t0, t1, ok = roots
    t = jnp.where(t0 >= 0, t0, jnp.where(t1 >= 0, t1, jnp.inf))
    return jnp.where(ok, t, jnp.inf)


def _ray_plane(p, v, size):
    # One-sided, as in MuJoCo: only a ray travelling against the +z normal hits; size[:2] > 0 bounds it.
    t = -_safe_div(p[2], v[2])
    qx, qy = p[0] + t * v[0], p[1] + t * v[1]
    inside = ((size[0] <= 0) | (jnp.abs(qx) <= size[0])) & ((size[1] <= 0) | (jnp.abs(qy) <= size[1]))
    ok = (v[2] < -_EPS) & (t >= 0) & inside
    zero = jnp.zeros_like(t)
    return jnp.where(ok, t, jnp.inf), (zero, zero, zero + 1.0)


def _ray_sphere(p, v, size):
    r = size[0]
    t = _first_root(_unit_sphere_roots(tuple(x / r for x in p), tuple(x / r for x in v)))
    return t, _unit(_hit(p, v, t))


def _ray_ellipsoid(p, v, size):
    t = _first_root(_unit_sphere_roots(tuple(x / s for x, s in zip(p, size)), tuple(x / s for x, s in zip(v, size))))
    q = _hit(p, v, t)
    return t, _unit(tuple(x / (s * s) for x, s in zip(q, size)))


def _side_root(p, v, r, h):
    """Ray vs the round side of a z-axis cylinder of radius r, half-length h."""
    t = _first_root(_unit_sphere_roots((p[0] / r, p[1] / r), (v[0] / r, v[1] / r)))
    z = p[2] + jnp.where(jnp.isfinite(t), t, 0.0) * v[2]
    return jnp.where(jnp.abs(z) <= h, t, jnp.inf)


def _ray_capsule(p, v, size):
    r, h = size[0], size[1]
    t = _side_root(p, v, r, h)
    vr = tuple(x / r for x in v)
    for sign in (1.0, -1.0):  # the two hemispherical caps
        t0, t1, ok = _unit_sphere_roots((p[0] / r, p[1] / r, (p[2] - sign * h) / r), vr)
        for root in (t0, t1):
            keep = ok & (root >= 0) & (sign * (p[2] + root * v[2]) >= h) & (root < t)
            t = jnp.where(keep, root, t)
    q = _hit(p, v, t)
    return t, _unit((q[0], q[1], q[2] - jnp.clip(q[2], -h, h)))


def _ray_cylinder(p, v, size):
    r, h = size[0], size[1]
    t = _side_root(p, v, r, h)
    on_cap = jnp.zeros(t.shape, bool)
    for sign in (1.0, -1.0):  # the two flat caps
        tc = _safe_div(sign * h - p[2], v[2])
        x, y = p[0] + tc * v[0], p[1] + tc * v[1]
        keep = (tc >= 0) & (x * x + y * y <= r * r) & (jnp.abs(v[2]) > _EPS) & (tc < t)
        t = jnp.where(keep, tc, t)
        on_cap = on_cap | keep
    q = _hit(p, v, t)
    side = _unit((q[0], q[1], jnp.zeros_like(q[2])))
    zero = jnp.zeros_like(t)
    return t, tuple(jnp.where(on_cap, c, s) for c, s in zip((zero, zero, jnp.sign(q[2])), side))


def _ray_box(p, v, size):
    # Slab method: the ray is inside the box between its latest slab entry and its earliest slab exit.
    t_in3, t_out3 = [], []
    for i in range(3):
        inv = _safe_div(1.0, v[i])
        lo, hi = (-size[i] - p[i]) * inv, (size[i] - p[i]) * inv
        t_in3.append(jnp.minimum(lo, hi))
        t_out3.append(jnp.maximum(lo, hi))
    t_in = jnp.maximum(jnp.maximum(t_in3[0], t_in3[1]), t_in3[2])
    t_out = jnp.minimum(jnp.minimum(t_out3[0], t_out3[1]), t_out3[2])
    inside = t_in < 0  # origin inside the box: the hit is the exit point
    t = jnp.where(inside, t_out, t_in)
    t = jnp.where((t_in <= t_out) & (t_out >= 0), t, jnp.inf)
    # normal: the face of the slab crossed last on entry (first on exit)
    q = _hit(p, v, t)
    key = [jnp.where(inside, -t_out3[i], t_in3[i]) for i in range(3)]
    is0 = (key[0] >= key[1]) & (key[0] >= key[2])
    is1 = ~is0 & (key[1] >= key[2])
    is2 = ~is0 & ~is1
    return t, tuple(jnp.where(m, jnp.sign(q[i]), 0.0) for i, m in enumerate((is0, is1, is2)))


def _ray_triangles(p, v, tris):
    """One mesh: p, v tuples of [...]; tris [T, 3, 3] static -> nearest t [...] and its face normal."""
    tris = np.asarray(tris, np.float64)
    v0, e1, e2 = tris[:, 0], tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0]
    nrm = np.cross(e1, e2)
    nrm = nrm / np.maximum(np.linalg.norm(nrm, axis=-1, keepdims=True), 1e-12)
    c = lambda a, i: jnp.asarray(a[:, i], jnp.float32)  # [T] constants
    P = tuple(x[..., None] for x in p)  # [..., 1]
    V = tuple(x[..., None] for x in v)
    E1, E2, V0 = [tuple(c(a, i) for i in range(3)) for a in (e1, e2, v0)]
    pv = (V[1] * E2[2] - V[2] * E2[1], V[2] * E2[0] - V[0] * E2[2], V[0] * E2[1] - V[1] * E2[0])
    det = _dot(E1, pv)
    inv = _safe_div(1.0, det)
    tv = (P[0] - V0[0], P[1] - V0[1], P[2] - V0[2])
    u = _dot(tv, pv) * inv
    qv = (tv[1] * E1[2] - tv[2] * E1[1], tv[2] * E1[0] - tv[0] * E1[2], tv[0] * E1[1] - tv[1] * E1[0])
    w = _dot(V, qv) * inv
    t = _dot(E2, qv) * inv
    ok = (jnp.abs(det) > 1e-12) & (u >= 0) & (w >= 0) & (u + w <= 1) & (t >= 0)
    t = jnp.where(ok, t, jnp.inf)
    best = jnp.argmin(t, axis=-1)
    return jnp.min(t, axis=-1), tuple(jnp.asarray(nrm[:, i], jnp.float32)[best] for i in range(3))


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
    origins,
    dirs,
    geom_ids: np.ndarray,
    with_normals: bool = False,
) -> tuple[jax.Array, Optional[jax.Array]]:
    """Distance along each ray to each candidate geom.

    Args:
      origins, dirs: world-frame ray origins and directions, either arrays [..., 3] or (x, y, z) tuples
        of arrays that broadcast together (e.g. one shared direction for a grid of parallel rays, which
        is much cheaper). dirs need not be unit: t is in units of |dir|.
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
    as_soa = lambda x: tuple(
        jnp.asarray(c)[..., None] for c in (x if isinstance(x, tuple) else (x[..., 0], x[..., 1], x[..., 2]))
    )
    o, r = as_soa(origins), as_soa(dirs)  # components [..., 1]
    batch_shape = jnp.broadcast_shapes(*(c.shape[:-1] for c in o + r))
    ts, ns = [], []
    for typ in np.unique(gtype):
        ids = geom_ids[gtype == typ]
        xpos, xmat = d.geom_xpos[ids], d.geom_xmat[ids]  # [G, 3], [G, 3, 3]
        rel = tuple(o[k] - xpos[:, k] for k in range(3))
        # world -> local: local_j = sum_k world_k R_kj
        p = tuple(sum(rel[k] * xmat[:, k, j] for k in range(3)) for j in range(3))
        v = tuple(sum(r[k] * xmat[:, k, j] for k in range(3)) for j in range(3))
        if typ == int(_GT.mjGEOM_MESH):
            per_mesh = [
                _ray_triangles(tuple(x[..., j] for x in p), tuple(x[..., j] for x in v), _mesh_triangles(m, int(g)))
                for j, g in enumerate(ids)
            ]
            t = jnp.stack([jnp.broadcast_to(tm, batch_shape) for tm, _ in per_mesh], -1)
            n = tuple(jnp.stack([jnp.broadcast_to(nm[i], batch_shape) for _, nm in per_mesh], -1) for i in range(3))
        else:
            size = tuple(m.geom_size[ids, i] for i in range(3))
            t, n = _PRIMITIVE_FNS[int(typ)](p, v, size)
        full = batch_shape + (len(ids),)
        ts.append(jnp.broadcast_to(t, full))
        if with_normals:  # local -> world: world_k = sum_j R_kj n_j
            ns.append(
                jnp.stack([jnp.broadcast_to(sum(xmat[:, k, j] * n[j] for j in range(3)), full) for k in range(3)], -1)
            )
    if not ts:
        shape = batch_shape + (0,)
        return jnp.zeros(shape), (jnp.zeros(shape + (3,)) if with_normals else None)
    t = jnp.concatenate(ts, -1)
    return t, (jnp.concatenate(ns, -2) if with_normals else None)


def _mesh_triangles(m: mjx.Model, geom_id: int) -> np.ndarray:
    """[T, 3, 3] triangle vertices of a mesh geom in the geom frame (static model data)."""
    mesh = int(np.asarray(m.geom_dataid)[geom_id])
    faceadr = np.append(np.asarray(m.mesh_faceadr), np.asarray(m.mesh_face).shape[0])
    vadr, nv = int(m.mesh_vertadr[mesh]), int(m.mesh_vertnum[mesh])
    vert = np.asarray(m.mesh_vert)[vadr : vadr + nv]
    face = np.asarray(m.mesh_face)[faceadr[mesh] : faceadr[mesh + 1]]
    return vert[face]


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
        raise ConfigError(
            f"CameraConfig.geomgroup has {len(cfg.geomgroup)} entries; MuJoCo has {mujoco.mjNGROUP} groups"
        )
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
        raise ValueError(
            "render: cam_ids is empty; pass the camera ids, e.g. (mjx.name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, 'wrist'),)"
        )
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


def camera_rays(
    cfg: CameraConfig, m: mjx.Model, d: mjx.Data, cam_ids: Sequence[int]
) -> tuple[jax.Array, jax.Array, jax.Array]:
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
    dirs = jnp.einsum("nij,nhwj->nhwi", xmat, local)
    dirs = dirs / jnp.linalg.norm(dirs, axis=-1, keepdims=True)
    return d.cam_xpos[jnp.array(cam_ids)], dirs, -xmat[:, :, 2]


def _geom_colors(m: mjx.Model, ids: np.ndarray) -> jax.Array:
    rgba = m.geom_rgba[ids]
    if m.mat_rgba.shape[0] == 0:
        return rgba
    matid = m.geom_matid[ids]
    is_default = jnp.all(jnp.abs(rgba - jnp.array(_DEFAULT_GEOM_RGBA)) < 1e-6, axis=-1)
    mat = m.mat_rgba[jnp.clip(matid, 0, m.mat_rgba.shape[0] - 1)]
    return jnp.where(((matid >= 0) & is_default)[:, None], mat, rgba)


def render_rgbd(
    cfg: CameraConfig, m: mjx.Model, d: mjx.Data, cam_ids: Sequence[int]
) -> tuple[jax.Array, jax.Array, jax.Array]:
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
    light = -np.asarray(cfg.light_dir, np.float32) / max(np.linalg.norm(cfg.light_dir), 1e-9)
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
