"""A stick–slip (Karnopp) element between the held part and the hand: static friction with position memory.

MuJoCo's friction rows only damp velocity, so a part held inside the friction cone creeps (docs/SIM.md
"Friction"). This element adds what they lack: while the part is *stuck*, a weld equality holds its pose in
the hand frame at the pose it had when it stuck; it *slips* (the weld is switched off) when the load the
grasp carries exceeds the Coulomb limit of the pad contacts, and it sticks again, with both pads pressing,
once the part moves slowly relative to the hand with the load inside the limit, or at any speed once the load
is back under `stick_load_fraction` of the limit (kinetic friction stops a slide within a substep then). The
decision is taken after every physics substep, so it reacts within one 1/(30·substeps) s step.

- Tangential limit: Σ μ·fn over the pad–part contacts (2μF for two pads at F). Torsional limit about the pad
  normal through the TCP: Σ fn·√((μ r)² + μ_t²) (the elliptic cone's bound, as the friction-law probe takes it).
- The grasp's load is what the hand must exert on the part to carry it along: the contacts' force on the
  part plus the weld's, minus m·a_rel (a_rel: the part's acceleration relative to the hand, by finite
  difference), in the pad plane; likewise the torque about the pad normal with the part's inertia about it.
- The weld does not carry the grip's normal load: the two pads squeeze the part with the one tendon
  actuator's force, so the weld's row along the pad normal carries only their difference (measured: the
  pads' normal forces with the element stuck match MuJoCo C's without it to 0.01%). A reference that
  followed the part along the normal instead left that sideways mode free and the part jittered along it.
- The force the weld carries is friction the pads exert. `pad_shares` splits it over the two pads in
  proportion to their normal force (what `Env` adds to `info["pad_wrench"]`).

State lives in the data's `userdata` (a pytree field, jit/vmap safe); the weld's reference pose is written
into the model's `eq_data` per substep (`mjx.Model.replace`).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from unitac_jax.sim import tactile as tactile_lib

WELD_NAME = "stiction_weld"
# userdata layout: stuck flag, reference position (hand frame) and relpose quaternion of the weld, the
# previous relative position / quaternion / velocity / spin (finite differences), and the weld's last load on
# the part (world force, world torque about the TCP) for sensing.
_STUCK, _REF_P, _REF_Q, _PREV_P, _PREV_Q, _PREV_V, _PREV_W, _WELD_F, _WELD_T, _LOAD = (
    slice(0, 1),
    slice(1, 4),
    slice(4, 8),
    slice(8, 11),
    slice(11, 15),
    slice(15, 18),
    slice(18, 21),
    slice(21, 24),
    slice(24, 27),
    slice(27, 29),
)
USERDATA = 29


def add_weld(spec: mujoco.MjSpec, part: str, hand: str, solref, solimp) -> None:
    """An inactive weld of body `part` to body `hand`, and the userdata the element keeps its state in."""
    eq = spec.add_equality(name=WELD_NAME)
    eq.type = mujoco.mjtEq.mjEQ_WELD
    eq.objtype = mujoco.mjtObj.mjOBJ_BODY
    eq.name1, eq.name2 = part, hand
    eq.active = False
    eq.solref = list(solref)
    eq.solimp = [*solimp, 0.5, 2.0]  # width, then MuJoCo's default midpoint and power
    spec.nuserdata = max(spec.nuserdata, USERDATA)


def resolve(m: mujoco.MjModel, part: int, hand: int, pads, tcp: int) -> dict:
    """Static indices of the element in the compiled model."""
    eq = int(m.equality(WELD_NAME).id)
    types = np.asarray(m.eq_type)
    n_connect = int(np.sum(types == mujoco.mjtEq.mjEQ_CONNECT))
    welds = np.nonzero(types == mujoco.mjtEq.mjEQ_WELD)[0]
    jnt = int(m.body_jntadr[part])
    if jnt < 0 or m.jnt_type[jnt] != mujoco.mjtJoint.mjJNT_FREE:
        raise ValueError(f"stiction: the held body {m.body(part).name!r} needs a free joint")
    return {
        "eq": eq,
        # MJX orders constraint rows connect (3 each), weld (6 each), ...: the weld's rows are static.
        "rows": 3 * n_connect + 6 * int(np.nonzero(welds == eq)[0][0]) + np.arange(6),
        "dof": int(m.jnt_dofadr[jnt]),
        "part": part,
        "hand": hand,
        "pads": tuple(int(p) for p in pads),
        "tcp": tcp,
    }


def _quat_inv(q):
    return q * jnp.array([1.0, -1.0, -1.0, -1.0], q.dtype)


def _quat_mul(a, b):
    w0, x0, y0, z0 = a
    w1, x1, y1, z1 = b
    return jnp.stack(
        [
            w0 * w1 - x0 * x1 - y0 * y1 - z0 * z1,
            w0 * x1 + x0 * w1 + y0 * z1 - z0 * y1,
            w0 * y1 - x0 * z1 + y0 * w1 + z0 * x1,
            w0 * z1 + x0 * y1 - y0 * x1 + z0 * w1,
        ]
    )


def _rel_pose(ids, d):
    h, b = ids["hand"], ids["part"]
    r_h = d.xmat[h]
    p = r_h.T @ (d.xpos[b] - d.xpos[h])
    q = _quat_mul(_quat_inv(d.xquat[h]), d.xquat[b])
    return p, q / jnp.linalg.norm(q)


def _spin(q0, q1, dt):
    """Angular velocity (in q0's frame) that turns q0 into q1 over dt."""
    dq = _quat_mul(_quat_inv(q0), q1)
    dq = dq * jnp.where(dq[0] < 0, -1.0, 1.0)
    return 2.0 * dq[1:] / dt


def _grasp(ids, m, d):
    """Pad–part contact loads on the part: force [3], torque about the TCP [3] (world), normal force per pad
    [2], tangential limit, torsional limit about the pad normal through the TCP, the normal (world)."""
    con = d._impl.contact  # pylint: disable=protected-access
    forces = tactile_lib.contact_forces(m, d)
    b, pads, tcp = ids["part"], ids["pads"], ids["tcp"]
    n = d.geom_xmat[pads[0]][:, 2]
    p_tcp = d.site_xpos[tcp]
    g0, g1 = con.geom[:, 0], con.geom[:, 1]
    bid = jnp.asarray(m.geom_bodyid)
    part0, part1 = bid[g0] == b, bid[g1] == b
    active = con.dist < con.includemargin
    frame = con.frame.reshape(-1, 3, 3)
    f_w = jnp.einsum("ci,cij->cj", forces[:, :3], frame)  # on geom1
    t_w = jnp.einsum("ci,cij->cj", forces[:, 3:], frame)
    fn_pad, on_any = [], jnp.zeros(g0.shape, bool)
    for pad in pads:
        on = active & (((g0 == pad) & part1) | ((g1 == pad) & part0))
        fn_pad.append(jnp.sum(jnp.where(on, forces[:, 0], 0.0)))
        on_any = on_any | on
    sign = jnp.where(part1, 1.0, -1.0) * on_any  # force on the part
    f_part = sign[:, None] * f_w
    arm = con.pos - p_tcp
    torque = jnp.sum(jnp.cross(arm, f_part) + sign[:, None] * t_w, axis=0)
    fn = jnp.where(on_any, forces[:, 0], 0.0)
    mu = con.friction[:, 0]
    mu_t = jnp.where(con.dim >= 4, con.friction[:, 2], 0.0)
    r = jnp.linalg.norm(arm - (arm @ n)[:, None] * n[None], axis=-1)
    return (
        jnp.sum(f_part, axis=0),
        torque,
        jnp.stack(fn_pad),
        jnp.sum(mu * fn),
        jnp.sum(fn * jnp.sqrt((mu * r) ** 2 + mu_t**2)),
        n,
    )


def _weld_load(ids, d):
    """The weld's force on the part (world) and its torque about the part's origin (world)."""
    impl = d._impl  # pylint: disable=protected-access
    rows = jnp.asarray(ids["rows"])
    qfrc = impl.efc_J[rows].T @ impl.efc_force[rows]
    da = ids["dof"]
    return qfrc[da : da + 3], d.xmat[ids["part"]] @ qfrc[da + 3 : da + 6]


def substep(ids, physics, m: mjx.Model, d: mjx.Data) -> mjx.Data:
    """One physics step with the element: weld the part at its stuck pose (if stuck), step, decide."""
    u = d.userdata
    stuck = u[_STUCK][0] > 0.5
    h, b = ids["hand"], ids["part"]
    # The weld holds all six rows, the pad normal included: the fingers share one tendon actuator, so the
    # grasp's sideways mode along the opening is unactuated and the part would jitter along it; holding it
    # leaves the pads' normal forces what the contacts give (the squeeze is internal to fingers and part).
    ref_p = u[_REF_P]
    # Weld orientation error is (q_hand⁻¹ · q_part · relpose): zero at relpose = (q_hand⁻¹ · q_part)⁻¹ at sticking.
    relpose = _quat_inv(u[_REF_Q])
    eq = ids["eq"]
    data = jnp.concatenate([ref_p, jnp.zeros(3, ref_p.dtype), relpose, jnp.ones(1, ref_p.dtype)])
    data = jnp.concatenate([data, m.eq_data[eq, data.shape[0] :]])
    mw = m.replace(eq_data=m.eq_data.at[eq].set(data))
    d = d.replace(eq_active=d.eq_active.at[eq].set(stuck))
    d = mjx.step(mw, d)

    dt = m.opt.timestep
    p, q = _rel_pose(ids, d)
    v = (p - u[_PREV_P]) / dt
    w = _spin(u[_PREV_Q], q, dt)
    r_h = d.xmat[h]
    a_rel = r_h @ ((v - u[_PREV_V]) / dt)
    alpha_rel = r_h @ ((w - u[_PREV_W]) / dt)
    f_c, t_c, fn_pad, lim_f, lim_t, n = _grasp(ids, mw, d)
    f_w, t_w_origin = _weld_load(ids, d)
    f_w, t_w_origin = f_w * stuck, t_w_origin * stuck
    t_w = t_w_origin + jnp.cross(d.xpos[b] - d.site_xpos[ids["tcp"]], f_w)
    mass = m.body_mass[b]
    n_i = d.ximat[b].T @ n
    inertia_n = jnp.sum(m.body_inertia[b] * n_i**2)
    load_f = f_c + f_w - mass * a_rel
    load_f = load_f - n * (n @ load_f)
    load_t = n @ (t_c + t_w) - inertia_n * (n @ alpha_rel)
    pressing = jnp.all(fn_pad > physics.stick_min_normal)
    inside = (jnp.linalg.norm(load_f) <= lim_f) & (jnp.abs(load_t) <= lim_t)
    slow = (jnp.linalg.norm(v) < physics.stick_speed) & (jnp.linalg.norm(w) < physics.stick_spin)
    frac = physics.stick_load_fraction
    under = (jnp.linalg.norm(load_f) <= frac * lim_f) & (jnp.abs(load_t) <= frac * lim_t)
    # A first substep after reset has no previous pose: its finite differences are meaningless.
    started = jnp.any(u[_PREV_Q] != 0)
    new_stuck = pressing & inside & jnp.where(stuck, True, (slow | under) & started)
    stick_now = new_stuck & ~stuck
    ref_p_new = jnp.where(stick_now, p, u[_REF_P])
    ref_q_new = jnp.where(stick_now, q, u[_REF_Q])
    u = jnp.concatenate(
        [
            new_stuck.astype(u.dtype)[None],
            ref_p_new,
            ref_q_new,
            p,
            q,
            jnp.where(started, v, 0.0),
            jnp.where(started, w, 0.0),
            f_w,
            t_w,
            jnp.stack(
                [jnp.linalg.norm(load_f) / jnp.maximum(lim_f, 1e-9), jnp.abs(load_t) / jnp.maximum(lim_t, 1e-12)]
            ),
        ]
    ).astype(u.dtype)
    return d.replace(userdata=u)


def weld_wrench(d: mjx.Data) -> tuple[jax.Array, jax.Array]:
    """The weld's last force on the part (world [3]) and torque about the TCP (world [3]); zero when slipping."""
    return d.userdata[_WELD_F], d.userdata[_WELD_T]


def load_fraction(d: mjx.Data) -> jax.Array:
    """[2] the grasp's last tangential and torsional load as fractions of their Coulomb limits."""
    return d.userdata[_LOAD]


def stuck(d: mjx.Data) -> jax.Array:
    """bool: the element holds the part."""
    return d.userdata[_STUCK][0] > 0.5


def pad_shares(ids, d: mjx.Data, fn_pad: jax.Array) -> jax.Array:
    """[2, 3] the weld's friction on each pad in the pad's frame (fx, fy, 0), split over the pads in
    proportion to their normal force `fn_pad` [2] (a pad's share is the reaction of the part on it)."""
    f_w, _ = weld_wrench(d)
    share = fn_pad / jnp.maximum(jnp.sum(fn_pad), 1e-9)
    out = []
    for i, pad in enumerate(ids["pads"]):
        f_pad = -share[i] * (d.geom_xmat[pad].T @ f_w)
        out.append(f_pad.at[2].set(0.0))
    return jnp.stack(out)
