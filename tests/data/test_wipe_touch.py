"""Touch-necessary wiping: the surface's height and the vase's radius are randomised, the observable expert
holds the force band from the gel fields without privileged state."""

import functools

import jax
import numpy as np
import pytest

from unitac_jax.data.experts import make_observable_expert
from unitac_jax.sim import make_env
from unitac_jax.sim.tactile import GelConfig

STEPS = 200
SEEDS = 3
# A coarse gel keeps the compile small; the expert's force weights follow the gel's own constants.
GEL = GelConfig(height=6, width=8, solve_scale=1.0)


def _env(task="wipe_board", **kw):
    return make_env(task, episode_steps=STEPS, cameras=False, gel=GEL, **kw)


def test_surface_height_is_drawn_per_episode_and_zero_range_fixes_it():
    keys = jax.random.split(jax.random.PRNGKey(0), 16)
    env = make_env("wipe_board", tactile=False, cameras=False)
    # jitted: an eager vmapped reset dispatches MJX's forward op by op (several times the one compile)
    priv = jax.jit(lambda k: jax.vmap(env.privileged)(jax.vmap(env.reset)(k)))(keys)
    h = np.asarray(priv["surface_height"])
    half = env.task.surface_height_range
    assert half > 0 and np.all(np.abs(h) <= half) and np.ptp(h) > half  # spread over the range
    top = np.asarray(priv["waypoints"][:, 0, 2])
    np.testing.assert_allclose(top - h, top[0] - h[0], atol=1e-6)  # the path rides on the surface
    fixed = make_env("wipe_board", tactile=False, cameras=False, **{"task.surface_height_range": 0.0})
    priv0 = jax.jit(lambda k: jax.vmap(fixed.privileged)(jax.vmap(fixed.reset)(k)))(keys)
    assert np.all(np.asarray(priv0["surface_height"]) == 0.0)


def test_vase_radius_is_a_randomised_model_field_the_path_follows():
    env = make_env("wipe_vase", tactile=False, cameras=False)
    models, in_axes = env.randomized_models(jax.random.PRNGKey(1), 8)
    keys = jax.random.split(jax.random.PRNGKey(2), 8)
    priv = jax.jit(
        lambda k, m: jax.vmap(env.privileged, in_axes=(0, in_axes))(jax.vmap(env.reset, in_axes=(0, in_axes))(k, m), m)
    )(keys, models)
    r = np.asarray(priv["surface_radius"])
    g = env.ids["surface_geom"]
    np.testing.assert_allclose(r, np.asarray(models.geom_size[:, g, 0]), atol=1e-7)
    assert np.all(np.abs(r - env.task.radius) <= env.task.radius_range) and np.ptp(r) > 0.002
    dist = np.linalg.norm(np.asarray(priv["waypoints"]) - np.asarray(priv["target_pos"])[:, None], axis=-1)
    np.testing.assert_allclose(dist, np.broadcast_to(r[:, None], dist.shape), atol=1e-5)


def test_observable_expert_reads_no_privileged_state():
    env = _env()
    expert = make_observable_expert("wipe_board", env)
    state = jax.jit(env.reset)(jax.random.PRNGKey(0))
    es = jax.jit(expert.init)(state)  # the camera-grade estimate is drawn here, once

    def refuse(*_, **__):
        raise AssertionError("the observable expert read privileged state in act")

    env.privileged = refuse
    object.__setattr__(env.task, "privileged", refuse)
    try:
        jax.eval_shape(expert.act, es, state)
        with pytest.raises(AssertionError, match="privileged"):  # the guard itself works
            jax.eval_shape(make_expert_privileged(env).act, es, state)
    finally:
        del env.privileged
        object.__delattr__(env.task, "privileged")


def make_expert_privileged(env):
    from unitac_jax.data.experts import make_expert

    return make_expert(env.task.name, env)


@functools.cache
def _rollout(task: str, stiction: bool, vision_only: bool = False):
    env = _env(task, **{"physics.stiction": stiction})
    expert = make_observable_expert(task, env, vision_only=vision_only)

    def episode(key):
        s = env.reset(key)
        es = expert.init(s)

        def body(c, _):
            s, es = c
            es, a = expert.act(es, s)
            s = env.step(s, a)
            f = s.info["surface_force"]
            return (s, es), (f, es.phase)

        (s, es), (force, phase) = jax.lax.scan(body, (s, es), None, STEPS)
        return s.success, force, phase

    keys = jax.random.split(jax.random.PRNGKey(7), SEEDS)
    return jax.device_get(jax.jit(jax.vmap(episode))(keys))


def test_observable_expert_holds_the_force_band_on_board():
    """In the default world (static friction in the grasp); the creeping one is not re-run here."""
    success, force, phase = _rollout("wipe_board", True)
    assert success.all(), success  # the task's coverage, which the expert cannot read
    assert (phase[:, -1] >= 2).all(), phase[:, -1]  # it found the surface by touch and wiped
    assert force.max() < 40.0, force.max()  # it never rams the surface
