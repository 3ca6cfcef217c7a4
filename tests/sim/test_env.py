"""Env API: schema, NaN/shape/clip handling, sensing in a grasp, randomisation, config errors."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from unitac_jax import schema
from unitac_jax.config import ConfigError
from unitac_jax.sim import TASKS, make_env
from unitac_jax.sim.env import EnvConfig


@pytest.fixture(scope="module")
def rollout(usb_sensing):
    c = usb_sensing
    s0 = c.reset(c.keys(0))
    s = s0
    for _ in range(4):
        s = c.step(s, c.hold(s))
    return s0, s


def test_observation_follows_schema_and_proprio_is_the_joint_state(usb_sensing, rollout):
    env = usb_sensing.env
    s0, s = rollout
    schema.check_obs(s.obs, env.obs_spec, batch_dims=1, where="env obs")
    q = np.asarray(s.data.qpos)[:, env.arm_qadr]
    np.testing.assert_allclose(np.asarray(s.obs["proprio"])[:, :7], q, atol=1e-6)
    opening = np.asarray(s.data.qpos)[:, env.finger_qadr].sum(-1)
    np.testing.assert_allclose(np.asarray(s.obs["proprio"])[:, 7], opening, atol=1e-6)
    imgs = np.asarray(s.obs["images"])
    assert imgs.dtype == np.uint8 and imgs.std() > 5  # a scene, not a blank frame
    assert not np.array_equal(imgs[:, 0], imgs[:, 1])  # wrist and first-person views differ
    assert np.all(np.asarray(s.step) == 4)


def test_grasp_presses_both_pads_and_lights_the_tactile_fields(rollout):
    _, s = rollout
    wrench = np.asarray(s.info["pad_wrench"])  # [B, 2, 3]
    assert np.all(wrench[..., 2] > 2.0), f"grip normal force per pad too small: {wrench[..., 2]}"
    normal = np.asarray(s.obs["tactile"])[..., 0]  # [B, 2, H, W]
    assert np.all(normal.max(axis=(-1, -2)) > 0.05), "both pads should show an imprint of the plug (mm)"


def test_nan_action_holds_previous_targets_and_is_flagged(usb_sensing, rollout):
    c, env = usb_sensing, usb_sensing.env
    _, s = rollout
    act = c.hold(s).copy()
    act[0, 2] = np.nan
    act[1, 1] += 0.05
    act[1, 0] = 10.0  # beyond joint1's ±3.1 rad: clipped
    s2 = c.step(s, act)
    assert bool(s2.bad_action[0]) and not bool(s2.bad_action[1])
    assert int(s2.n_bad_actions[0]) == 1 and int(s2.n_bad_actions[1]) == 0
    np.testing.assert_array_equal(np.asarray(s2.target[0]), np.asarray(s.target[0]))
    assert float(s2.target[1, 0]) == pytest.approx(float(env.ctrl_hi[0]))
    assert float(s2.target[1, 1]) == pytest.approx(act[1, 1])
    assert np.all(np.isfinite(np.asarray(s2.data.qpos)))


def test_blown_up_step_is_not_committed(usb_sensing, rollout):
    # A finite blow-up (MJX's box–box collider once flung a jammed plug at ~1e8 m/s with no NaN) counts as
    # diverged: the previous state is kept at rest and flagged. Row 0's plug gets a 1e4 m/s velocity.
    c, env = usb_sensing, usb_sensing.env
    _, s = rollout
    dof = env.mj_model.jnt_dofadr[env.mj_model.body_jntadr[env.ids["object_body"]]]
    qvel = np.asarray(s.data.qvel).copy()
    qvel[0, dof] = 1e4
    kicked = s.replace(data=s.data.replace(qvel=jnp.asarray(qvel)))
    s2 = c.step(kicked, c.hold(s))
    assert bool(s2.sim_error[0]) and not bool(s2.sim_error[1])
    np.testing.assert_array_equal(np.asarray(s2.data.qpos[0]), np.asarray(s.data.qpos[0]))
    assert not np.any(np.asarray(s2.data.qvel[0]))


def test_wrong_action_shape_raises_at_trace_time(usb_sensing, rollout):
    env = usb_sensing.env
    _, s = rollout
    single = jax.tree_util.tree_map(lambda x: x[0], s)
    with pytest.raises(ValueError, match=r"expected \(8,\)"):
        jax.eval_shape(env.step, single, jnp.zeros((7,)))


def test_reset_randomises_fixture_from_the_key(usb_sensing):
    c = usb_sensing
    env = c.env
    mid = env.ids["socket_mocap"]
    a = jax.jit(jax.vmap(lambda k: env.task.reset(env.ids, env.ctx, k)[1]))(c.keys(0, 3))
    b = jax.jit(jax.vmap(lambda k: env.task.reset(env.ids, env.ctx, k)[1]))(c.keys(0, 3))
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    xy = np.asarray(a)[:, mid, :2]
    assert np.ptp(xy[:, 0]) > 1e-3 and np.all(np.abs(xy - env.ctx.mocap_pos0[mid, :2]) <= 0.0121)


def test_randomized_models_vmap(usb_sensing, rollout):
    env = usb_sensing.env
    models, in_axes = env.randomized_models(jax.random.PRNGKey(5), 2)
    fr = np.asarray(models.pair_friction)
    assert fr.shape[0] == 2 and not np.allclose(fr[0], fr[1])
    assert np.all(
        (fr / np.asarray(env.mjx_model.pair_friction)[None] > 0.79)
        & (fr / np.asarray(env.mjx_model.pair_friction)[None] < 1.21)
    )
    _, s = rollout
    out = jax.eval_shape(jax.vmap(env.step, in_axes=(0, 0, in_axes)), s, jnp.asarray(s.target), models)
    assert out.obs["tactile"].shape == s.obs["tactile"].shape


def test_unknown_task_and_override_get_suggestions():
    with pytest.raises(ConfigError, match="insert_usb"):
        make_env("insert_usbb")
    with pytest.raises(ConfigError, match="tactile"):
        make_env("insert_usb", tactle=False)
    with pytest.raises(ConfigError, match="perturbation profile"):
        make_env("insert_usb", perturbation="strnog")
    assert set(TASKS) <= set(schema.TASKS)


def test_overrides_reach_the_config_and_timestep():
    env = make_env("insert_usb", tactile=False, **{"physics.substeps": 8, "camera.height": 16})
    assert env.cfg.physics.substeps == 8 and env.cfg.camera.height == 16 and env.cfg.tactile is False
    assert env.mj_model.opt.timestep * 8 * schema.CONTROL_HZ == pytest.approx(1.0)
    assert env.obs_spec.image_hw == (16, env.cfg.camera.width)
    assert EnvConfig().physics.substeps * EnvConfig().physics.timestep * 30 == pytest.approx(1.0)
