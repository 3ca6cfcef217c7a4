"""Action-tactile mixed controller: zero residual at init, hard bound, step selection, loss, a short fit."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from unitac_jax.config import ConfigError
from unitac_jax.models import controller as ctl
from unitac_jax.models.controller import CONTROLLER_PRESETS, MixedController

from . import fit

CFG = CONTROLLER_PRESETS["tiny"]


def _inputs(key, b=4, scale=1.0):
    k1, k2, k3 = jax.random.split(key, 3)
    return (
        scale * jax.random.normal(k1, (b, CFG.horizon, CFG.action_dim)),
        scale * jax.random.normal(k2, (b, CFG.tactile_horizon, CFG.latent_dim)),
        scale * jax.random.normal(k3, (b, CFG.num_pads, CFG.latent_dim)),
    )


@pytest.fixture(scope="module")
def model_and_params():
    model = MixedController(CFG)
    return model, jax.jit(model.init)(jax.random.key(0), *_inputs(jax.random.key(1)))


def test_residual_is_zero_at_init(model_and_params):
    model, params = model_and_params
    assert float(jnp.abs(jax.jit(model.apply)(params, *_inputs(jax.random.key(2), scale=10.0))).max()) == 0.0


def test_residual_never_exceeds_bound(model_and_params):
    model, params = model_and_params
    apply = jax.jit(model.apply)
    worst = 0.0
    for seed in range(3):
        key = jax.random.key(10 + seed)
        leaves, tree = jax.tree_util.tree_flatten(params)
        keys = jax.random.split(key, len(leaves))
        wild = jax.tree_util.tree_unflatten(tree, [50.0 * jax.random.normal(k, x.shape) for k, x in zip(keys, leaves)])
        res = apply(wild, *_inputs(key, scale=1e4))
        assert bool(jnp.all(jnp.isfinite(res)))
        worst = max(worst, float(jnp.abs(res).max()))
        assert worst <= np.float32(CFG.residual_bound)  # the bound as the fp32 value the model multiplies by
    assert worst > 0.9 * CFG.residual_bound  # the inputs really did push it into saturation


def test_controller_step_picks_the_current_step(model_and_params):
    model, params = model_and_params
    bumped = jax.tree_util.tree_map(lambda p: p + 0.05, params)
    base, fut, rt = _inputs(jax.random.key(3))
    residual = jax.jit(model.apply)(bumped, base, fut, rt)
    step = jax.jit(lambda i: ctl.controller_step(model, bumped, base, fut, rt, i))
    for i in (0, 7, CFG.horizon - 1):
        np.testing.assert_allclose(step(i), base[:, i] + residual[:, i], rtol=1e-6, atol=1e-6)
    per_sample = jnp.array([0, 1, 2, 3])
    np.testing.assert_allclose(step(per_sample), (base + residual)[jnp.arange(4), per_sample], rtol=1e-6, atol=1e-6)


def test_loss_and_config_errors():
    base = jnp.zeros((1, 2, 3))
    assert float(ctl.controller_loss(jnp.full((1, 2, 3), 0.5), base, jnp.ones((1, 2, 3)))) == pytest.approx(0.5)
    assert float(ctl.controller_loss(jnp.zeros((1, 2, 3)), base, jnp.ones((1, 2, 3)), mask=jnp.array([[1, 0]]))) == 1.0
    with pytest.raises(ConfigError, match="residual_bound"):
        dataclasses.replace(CFG, residual_bound=0.0)
    with pytest.raises(ValueError, match="realtime_latents"):
        MixedController(CFG).init(jax.random.key(0), *_inputs(jax.random.key(0))[:2], jnp.zeros((4, 3, CFG.latent_dim)))


def test_controller_learns_a_tactile_dependent_correction(model_and_params):
    # Target: shift every action by 0.05 * tanh(2 * r) where r is the right pad's first real-time latent —
    # only reachable if the controller reads the real-time tactile tokens.
    model, params = model_and_params

    def batch(key):
        base, fut, rt = _inputs(key, b=32)
        target = base + 0.05 * jnp.tanh(2.0 * rt[:, 1, 0])[:, None, None]
        return base, fut, rt, target

    def loss_fn(p, key):
        base, fut, rt, target = batch(key)
        return ctl.controller_loss(model.apply(p, base, fut, rt), base, target)

    trained, losses = fit(loss_fn, params, steps=200, lr=3e-3)
    base, fut, rt, target = batch(jax.random.key(99))
    apply = jax.jit(model.apply)
    before = float(ctl.controller_loss(apply(params, base, fut, rt), base, target))
    after = float(ctl.controller_loss(apply(trained, base, fut, rt), base, target))
    print(f"controller held-out L1 {before:.4f} -> {after:.4f}")
    assert after < 0.4 * before
