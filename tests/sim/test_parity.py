"""MJX vs MuJoCo C: every task scene, same initial state and controls, 10 control steps.

Tolerance: max |qpos_mjx - qpos_c| <= 2e-3 (rad for hinges, m for slides / free-body positions,
quaternion components for orientations) after 10 control steps (1/3 s). Measured on insert_usb:
~1e-4 (float32 MJX vs float64 C, same Newton solver settings).
Also checks contact headroom: active contacts never reach the allocated capacity in MJX, and MuJoCo
C's contact count stays within it too (no silent overflow).
"""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from tests.sim.env_fixtures import physics_only
from unitac_jax.sim import TASKS

N_CONTROL = 10
QPOS_TOL = 2e-3


def _initial_c_data(env, seed: int) -> mujoco.MjData:
    m = env.mj_model
    d = mujoco.MjData(m)
    qpos, mocap_pos, mocap_quat, _ = env.task.reset(env.ids, env.ctx, jax.random.PRNGKey(seed))
    d.qpos[:] = np.asarray(qpos)
    d.mocap_pos[:] = np.asarray(mocap_pos)
    d.mocap_quat[:] = np.asarray(mocap_quat)
    d.ctrl[:] = env.home_ctrl
    mujoco.mj_forward(m, d)
    return d


def _controls(env) -> np.ndarray:
    # A small shoulder motion with a tightening grip: the arm moves, the grasp is loaded.
    a = np.tile(env.home_ctrl, (N_CONTROL, 1))
    a[:, 1] += np.linspace(0.0, 0.04, N_CONTROL)
    a[:, 3] -= np.linspace(0.0, 0.03, N_CONTROL)
    a[:, 7] -= 0.002
    return np.clip(a, env.ctrl_lo, env.ctrl_hi).astype(np.float32)


@pytest.mark.parametrize("task", TASKS)
def test_mjx_matches_c_and_contacts_have_headroom(task):
    env = physics_only(task)
    m, mx = env.mj_model, env.mjx_model
    n_sub = env.cfg.physics.substeps
    d_c = _initial_c_data(env, seed=3)
    d_x = mjx.put_data(m, d_c)
    controls = _controls(env)

    @jax.jit
    def control_step(d, ctrl):
        d = d.replace(ctrl=ctrl)
        d = jax.lax.fori_loop(0, n_sub, lambda _, dd: mjx.step(mx, dd), d)
        return d, jnp.sum(d._impl.contact.dist <= 0)

    worst, max_active_x, max_ncon_c = 0.0, 0, 0
    for ctrl in controls:
        d_x, active = control_step(d_x, jnp.asarray(ctrl))
        d_c.ctrl[:] = ctrl
        for _ in range(n_sub):
            mujoco.mj_step(m, d_c)
            max_ncon_c = max(max_ncon_c, d_c.ncon)
        max_active_x = max(max_active_x, int(active))
        worst = max(worst, float(np.max(np.abs(np.asarray(d_x.qpos) - d_c.qpos))))
    assert np.all(np.isfinite(np.asarray(d_x.qpos)))
    assert worst <= QPOS_TOL, f"{task}: MJX and C qpos differ by {worst:.2e} (> {QPOS_TOL})"
    cap = env.contact_capacity
    assert max_active_x > 0, f"{task}: no contact at all (the grasp should touch)"
    assert max_active_x < cap, f"{task}: {max_active_x} active contacts reached MJX capacity {cap}"
    assert max_ncon_c <= cap, f"{task}: MuJoCo C found {max_ncon_c} contacts, more than MJX's {cap} slots"
