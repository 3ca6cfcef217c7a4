"""Small differential IK for the TCP site: damped least squares on the site Jacobian.

Two flavours of the same math:
- `solve_ik_c(mj_model, target_pos, target_mat, q0)`: NumPy + MuJoCo C, iterated to convergence; used at
  scene build time (home poses) and by scripts.
- `ik_step(m, d, site_id, target_pos, target_mat, ...)`: one jittable, vmappable DLS step on an
  `mjx.Data` (Jacobian from `mjx` kinematics); returns new arm joint targets `q + dq` clipped to limits.
  A scripted expert calls it once per control step with the privileged goal pose (see `unitac_jax.sim`
  task `privileged(...)` accessors) and feeds the result as `action[:7]`.

Orientation error is the rotation vector of R_target · R_siteᵀ (world frame); `rot_weight` trades it
against position error in metres.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

N_ARM = 7


def _rotvec_np(r: np.ndarray) -> np.ndarray:
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, r.reshape(-1))
    v = np.zeros(3)
    mujoco.mju_quat2Vel(v, q, 1.0)
    return v


def solve_ik_c(
    m: mujoco.MjModel,
    target_pos,
    target_mat,
    q0,
    site: str = "tcp",
    iters: int = 300,
    damping: float = 1e-3,
    rot_weight: float = 0.3,
    tol: float = 1e-5,
) -> np.ndarray:
    """Arm joint angles (7,) putting `site` at the target pose; raises if it does not converge."""
    d = mujoco.MjData(m)
    sid = m.site(site).id
    q = np.array(q0, dtype=np.float64)
    lo, hi = m.jnt_range[:N_ARM, 0], m.jnt_range[:N_ARM, 1]
    target_pos = np.asarray(target_pos, float)
    target_mat = np.asarray(target_mat, float).reshape(3, 3)
    err = np.inf
    for _ in range(iters):
        d.qpos[:N_ARM] = q
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        jp = np.zeros((3, m.nv))
        jr = np.zeros((3, m.nv))
        mujoco.mj_jacSite(m, d, jp, jr, sid)
        e_pos = target_pos - d.site_xpos[sid]
        e_rot = _rotvec_np(target_mat @ d.site_xmat[sid].reshape(3, 3).T)
        e = np.concatenate([e_pos, rot_weight * e_rot])
        err = np.linalg.norm(e)
        if err < tol:
            return q
        j = np.concatenate([jp[:, :N_ARM], rot_weight * jr[:, :N_ARM]])
        dq = j.T @ np.linalg.solve(j @ j.T + damping * np.eye(6), e)
        q = np.clip(q + np.clip(dq, -0.2, 0.2), lo, hi)
    raise RuntimeError(
        f"solve_ik_c: no convergence (residual {err:.2e}) for target {target_pos}; "
        "the pose may be out of reach or the seed q0 poor"
    )


def rotvec(r: jax.Array) -> jax.Array:
    # Rotation vector of a rotation matrix (angle·axis), stable near 0; adequate below ~170°.
    cos = jnp.clip((jnp.trace(r) - 1.0) / 2.0, -1.0, 1.0)
    angle = jnp.arccos(cos)
    w = jnp.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]])
    s = jnp.sin(angle)
    scale = jnp.where(s > 1e-6, angle / (2.0 * jnp.where(s > 1e-6, s, 1.0)), 0.5)
    return w * scale


def site_jacobian(m: mjx.Model, d: mjx.Data, site_id: int) -> tuple[jax.Array, jax.Array]:
    """(3, nv) translational and rotational Jacobians of a site; needs kinematics computed in `d`."""
    from mujoco.mjx._src import support

    return support.jac(m, d, d.site_xpos[site_id], m.site_bodyid[site_id])


def ik_step(
    m: mjx.Model,
    d: mjx.Data,
    site_id: int,
    target_pos: jax.Array,
    target_mat: jax.Array,
    damping: float = 1e-3,
    rot_weight: float = 0.3,
    max_step: float = 0.1,
) -> jax.Array:
    """One DLS step: arm joint targets (7,) moving the site toward the target pose, clipped to limits."""
    jp, jr = site_jacobian(m, d, site_id)
    e_pos = target_pos - d.site_xpos[site_id]
    e_rot = rotvec(target_mat @ d.site_xmat[site_id].T)
    e = jnp.concatenate([e_pos, rot_weight * e_rot])
    j = jnp.concatenate([jp[:N_ARM].T, rot_weight * jr[:N_ARM].T])  # (6, 7)
    dq = j.T @ jnp.linalg.solve(j @ j.T + damping * jnp.eye(6), e)
    q = d.qpos[:N_ARM] + jnp.clip(dq, -max_step, max_step)
    return jnp.clip(q, m.jnt_range[:N_ARM, 0], m.jnt_range[:N_ARM, 1])
