"""VLA-Touch-style bridge controller: interpolant path facts, a short fit that carries x0 to x1, alternatives."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from unitac_jax.models import bridge
from unitac_jax.models.bridge import BRIDGE_PRESETS, BridgeConfig

from . import fit

# Small chunks for speed: 4 steps x 2 action dims.
CFG = dataclasses.replace(BRIDGE_PRESETS["tiny"], horizon=4, action_dim=2, width=128)
W_FORCE = jnp.array([[0.8, -0.5, 0.3], [-0.4, 0.6, 0.7]])  # expert correction = a linear function of the force


def _pairs(key, b):
    k1, k2 = jax.random.split(key)
    x0 = jax.random.normal(k1, (b, CFG.horizon, CFG.action_dim))
    force = jax.random.normal(k2, (b, 3))
    ramp = jnp.linspace(0.5, 1.5, CFG.horizon)[None, :, None]  # correction grows along the chunk
    x1 = x0 + ramp * (force @ W_FORCE.T)[:, None, :]
    return x0, x1, force


def test_gamma_pins_the_bridge_at_both_ends():
    assert float(bridge.gamma(jnp.array(0.0))) == 0.0 and float(bridge.gamma(jnp.array(1.0))) == 0.0
    assert float(bridge.gamma(jnp.array(0.5))) == pytest.approx(np.sqrt(2) / 4)
    # gamma_dot is its derivative
    t = jnp.array(0.3)
    assert float(bridge.gamma_dot(t)) == pytest.approx(float(jax.grad(bridge.gamma)(t)), rel=1e-6)


def test_force_estimate_integrates_both_pads():
    fields = jnp.zeros((1, 2, 4, 4, 3)).at[:, 0, ..., 0].set(1.0).at[:, 1, ..., 2].set(-0.5)
    np.testing.assert_allclose(bridge.tactile_force_estimate(fields, stiffness=2.0), [[2.0, 0.0, -1.0]])


@pytest.fixture(scope="module")
def trained_interpolant():
    model, params = bridge.init_bridge(CFG, jax.random.key(0))

    def loss_fn(p, key):
        k_data, k_loss = jax.random.split(key)
        return bridge.bridge_loss(model, p, k_loss, *_pairs(k_data, 128))[0]

    params, _ = fit(loss_fn, params, steps=500, lr=2e-3)
    return model, params


def test_interpolant_moves_source_toward_target(trained_interpolant):
    model, params = trained_interpolant
    x0, x1, force = _pairs(jax.random.key(123), 256)
    refined = jax.jit(lambda a, f: bridge.bridge_refine(model, params, a, f))(x0, force)
    before = float(jnp.mean(jnp.linalg.norm(x0 - x1, axis=-1)))
    after = float(jnp.mean(jnp.linalg.norm(refined - x1, axis=-1)))
    print(f"interpolant: |x0 - x1| {before:.3f} -> |refined - x1| {after:.3f}")
    assert after < 0.2 * before


@pytest.mark.parametrize("kind", ["mlp", "lstm"])
def test_alternatives_start_as_identity_and_learn(kind):
    cfg = dataclasses.replace(CFG, kind=kind)
    model, params = bridge.init_bridge(cfg, jax.random.key(0))
    x0, x1, force = _pairs(jax.random.key(5), 64)
    refine = jax.jit(lambda p, a, f: bridge.bridge_refine(model, p, a, f))
    np.testing.assert_array_equal(refine(params, x0, force), x0)

    def loss_fn(p, key):
        return bridge.bridge_loss(model, p, key, *_pairs(key, 64))[0]

    params, _ = fit(loss_fn, params, steps=200, lr=3e-3)
    refined = refine(params, x0, force)
    assert float(jnp.mean(jnp.abs(refined - x1))) < 0.5 * float(jnp.mean(jnp.abs(x0 - x1)))


def test_bridge_rejects_wrong_shapes():
    model, params = bridge.init_bridge(CFG, jax.random.key(0))
    with pytest.raises(ValueError, match="force"):
        bridge.bridge_refine(model, params, jnp.zeros((2, CFG.horizon, CFG.action_dim)), jnp.zeros((2, 2)))
    with pytest.raises(Exception, match="kind"):
        BridgeConfig(kind="gru")
