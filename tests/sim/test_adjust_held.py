"""The adjust tasks' "still held" test: a part pressed by both pads counts as held wherever its axis
crosses the pad faces (a pencil that has crept a few mm down the fingers is still in the grasp); a part
below the pads or out of an opened gripper does not. Physics through MuJoCo C on the env's own model; the
predicate through the task's jitted `held` on MJX data."""

import functools

import jax
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from unitac_jax.sim import make_env
from unitac_jax.sim.tasks import base


@functools.lru_cache(maxsize=None)
def _env(task, held_test="grasp"):
    return make_env(task, tactile=False, cameras=False, **{"task.held_test": held_test})


def _settled(env, down: float, opening: float | None = None, seconds: float = 0.15) -> mujoco.MjData:
    """Home pose, the part placed `down` m along the fingers (TCP +z) from the grasp centre, then
    `seconds` of C physics with the home grip (or the gripper commanded to `opening`)."""
    m = env.mj_model
    d = mujoco.MjData(m)
    d.qpos[:] = np.asarray(env.ctx.qpos0)
    pos, quat = base.place_in_grasp(
        env.ctx, np.array([0.0, 0.0, down]), np.asarray(env.task._start_offset(jax.random.PRNGKey(0))[1])
    )
    a = env.ids["object_qadr"]
    d.qpos[a : a + 3], d.qpos[a + 3 : a + 7] = np.asarray(pos), np.asarray(quat)
    d.ctrl[:] = np.asarray(env.home_ctrl)
    if opening is not None:
        d.ctrl[7] = opening
    for _ in range(int(round(seconds / m.opt.timestep))):
        mujoco.mj_step(m, d)
    return d


def _held(env, d) -> bool:
    md = mjx.put_data(env.mj_model, d)
    return bool(jax.jit(lambda dd: env.task.held(env.ids, env.mjx_model, dd))(md))


def _pad_forces(env, d):
    forces = []
    for pad in env.ids["pad_geoms"]:
        total = 0.0
        for i in range(d.ncon):
            c = d.contact[i]
            if {int(c.geom1), int(c.geom2)} == {pad, env.ids["object_geom"]}:
                f = np.zeros(6)
                mujoco.mj_contactForce(env.mj_model, d, i, f)
                total += f[0]
        forces.append(total)
    return np.array(forces)


@pytest.mark.parametrize("task", ["adjust_pencil", "adjust_tube"])
def test_a_part_crept_down_the_pads_is_still_held_but_the_old_radius_said_dropped(task):
    env = _env(task)
    d = _settled(env, down=0.006)
    assert _pad_forces(env, d).min() > 1.0, "both pads press on the part"
    assert _held(env, d)
    assert not _held(_env(task, "radius"), d), "the pre-2026-12-17 radius test read this grasp as lost"
    centred = _settled(env, down=0.0)
    assert _held(env, centred) and _held(_env(task, "radius"), centred)


@pytest.mark.parametrize("task", ["adjust_pencil", "adjust_tube"])
def test_a_part_below_the_pads_or_in_an_opened_gripper_is_not_held(task):
    env = _env(task)
    half_along_finger = float(env.mj_model.geom_size[env.ids["pad_geoms"][0]][1])
    below = _settled(env, down=half_along_finger + env.task.radius + 0.003, seconds=0.02)
    assert not _held(env, below)
    dropped = _settled(env, down=0.0, opening=float(env.ctrl_hi[7]))
    assert _pad_forces(env, dropped).max() < env.task.held_min_force
    assert not _held(env, dropped)


def test_an_unknown_held_test_is_refused():
    env = _env("adjust_pencil", "nearby")
    with pytest.raises(ValueError, match="held_test must be 'grasp' or 'radius'"):
        env.task.held(env.ids, env.mjx_model, env._data0)
