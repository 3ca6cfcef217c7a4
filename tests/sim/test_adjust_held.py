"""The adjust tasks' "still held" test: geometric by default (the part's centre within `held_radius` of the
grasp frame), since with static friction a gripped part no longer creeps and a part that far from the grasp
frame has slipped; the contact test (`held_test="grasp"`, both pads press and the axis crosses the pad faces)
still counts such a part as held. A part below the pads or out of an opened gripper is held by neither.
Physics through MuJoCo C on the env's own model; the predicate through the task's jitted `held` on MJX data."""

import functools

import jax
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from unitac_jax.config import ConfigError
from unitac_jax.sim import make_env
from unitac_jax.sim.tasks import base


@functools.lru_cache(maxsize=None)
def _env(task, held_test="radius"):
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
def test_a_part_slipped_down_the_pads_is_not_held_though_the_pads_still_press(task):
    env = _env(task)
    assert env.task.held_test == "radius", "the geometric test is the default"
    d = _settled(env, down=0.006)
    assert _pad_forces(env, d).min() > 1.0, "both pads press on the part"
    assert not _held(env, d), "6 mm down the fingers is out of the grasp frame"
    assert _held(_env(task, "grasp"), d), "the contact test counts it as held"
    centred = _settled(env, down=0.0)
    assert _held(env, centred) and _held(_env(task, "grasp"), centred)


@pytest.mark.parametrize("task", ["adjust_pencil", "adjust_tube"])
@pytest.mark.parametrize("held_test", ["radius", "grasp"])
def test_a_part_below_the_pads_or_in_an_opened_gripper_is_not_held(task, held_test):
    env = _env(task, held_test)
    half_along_finger = float(env.mj_model.geom_size[env.ids["pad_geoms"][0]][1])
    below = _settled(env, down=half_along_finger + env.task.radius + 0.003, seconds=0.02)
    assert not _held(env, below)
    dropped = _settled(env, down=0.0, opening=float(env.ctrl_hi[7]))
    assert _pad_forces(env, dropped).max() < env.task.held_min_force
    assert not _held(env, dropped)


def test_an_unknown_held_test_is_refused_when_the_env_is_built():
    with pytest.raises(ConfigError, match=r"'nearby' is not one of \['radius', 'grasp'\]"):
        make_env("adjust_pencil", tactile=False, cameras=False, **{"task.held_test": "nearby"})
