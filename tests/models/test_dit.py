"""Fine DiT: adaLN-Zero identity at init, input validation, and a brief flow-matching fit on toy latents."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from unitac_jax.models import dit
from unitac_jax.models.dit import DIT_PRESETS, AdaLNZeroBlock, FineDiT

from . import fit

# Toy problem: K=2 steps, P=4 patch slots, 2-D latents.  Given the coarse latent c_k of a step, patch p sits
# at c_k + s * m_p (fixed per-patch offsets m_p) with an independent random sign s: a two-mode distribution
# per patch slot whose location is set by the coarse conditioning.
TOY = dataclasses.replace(DIT_PRESETS["tiny"], latent_dim=2, num_patches=4, horizon=2, context_dim=8, width=64)
OFFSETS = 0.6 * jnp.array([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0], [0.0, -1.0]])


def _toy_batch(key, b):
    kc, ks, kn, kx = jax.random.split(key, 4)
    coarse = jax.random.uniform(kc, (b, 2, 2), minval=-2.0, maxval=2.0)
    sign = jnp.where(jax.random.bernoulli(ks, 0.5, (b, 2, 4, 1)), 1.0, -1.0)
    x = coarse[:, :, None, :] + sign * OFFSETS + 0.03 * jax.random.normal(kn, (b, 2, 4, 2))
    context = jax.random.normal(kx, (b, 3, TOY.context_dim))  # uninformative context tokens
    return x, coarse, context


def _mode_distance(x, coarse):
    """Mean distance of each patch latent to the nearer of its slot's two modes c_k +- m_p."""
    modes = coarse[:, :, None, None, :] + jnp.array([1.0, -1.0])[:, None, None] * OFFSETS  # [B,K,2,P,2]
    d = jnp.linalg.norm(x[:, :, None] - modes, axis=-1)  # [B,K,2,P]
    return float(jnp.mean(jnp.min(d, axis=2)))


def test_adaln_zero_block_is_identity_at_init():
    block = AdaLNZeroBlock(num_heads=2)
    kx, kc, kk, ki = jax.random.split(jax.random.key(0), 4)
    x = 3.0 * jax.random.normal(kx, (2, 3, 5, 16))
    cond = jax.random.normal(kc, (2, 3, 16))
    ctx = jax.random.normal(kk, (2, 7, 16))
    params = block.init(ki, x, cond, ctx)
    np.testing.assert_array_equal(np.asarray(block.apply(params, x, cond, ctx)), np.asarray(x))
    # ...and it is not the identity once the modulation is non-zero (so the check above means something).
    bumped = jax.tree_util.tree_map(lambda p: p + 0.1, params)
    assert not np.allclose(block.apply(bumped, x, cond, ctx), x)


def test_dit_velocity_zero_at_init_and_depends_on_inputs_after_perturbation():
    cfg = DIT_PRESETS["tiny"]
    model = FineDiT(cfg)
    x, t = jnp.ones((2, 3, cfg.num_patches, cfg.latent_dim)), jnp.array([0.2, 0.9])
    coarse, ctx = jnp.ones((2, 3, cfg.latent_dim)), jnp.ones((2, 5, cfg.context_dim))
    params = model.init(jax.random.key(0), x, t, coarse, ctx)
    assert float(jnp.abs(model.apply(params, x, t, coarse, ctx)).max()) == 0.0
    bumped = jax.tree_util.tree_map(lambda p: p + 0.05 * jax.random.normal(jax.random.key(1), p.shape), params)
    v1 = model.apply(bumped, x, t, coarse, ctx)
    v2 = model.apply(bumped, x, t, coarse, ctx.at[:, 0].set(jnp.linspace(-1.0, 1.0, cfg.context_dim)))
    assert not np.allclose(v1, v2), "the velocity ignores the context tokens"


def test_dit_rejects_mismatched_shapes():
    cfg = DIT_PRESETS["tiny"]
    model = FineDiT(cfg)
    x = jnp.ones((1, 2, cfg.num_patches + 1, cfg.latent_dim))
    with pytest.raises(ValueError, match="num_patches"):
        model.init(jax.random.key(0), x, jnp.ones(1), jnp.ones((1, 2, cfg.latent_dim)), jnp.ones((1, 2, cfg.context_dim)))


@pytest.fixture(scope="module")
def trained_toy_dit():
    model = FineDiT(TOY)
    x, coarse, ctx = _toy_batch(jax.random.key(0), 2)
    params = model.init(jax.random.key(1), x, jnp.ones(2), coarse, ctx)

    def loss_fn(p, key):
        k_data, k_flow = jax.random.split(key)
        x, coarse, ctx = _toy_batch(k_data, 64)
        return dit.fine_loss(model, p, k_flow, x, coarse, ctx)

    params, losses = fit(loss_fn, params, steps=400, lr=3e-3)
    return model, params, np.asarray(losses)


def test_dit_flow_samples_land_on_conditional_modes(trained_toy_dit):
    model, params, losses = trained_toy_dit
    x, coarse, ctx = _toy_batch(jax.random.key(7), 256)
    samples = jax.jit(lambda c, k: model.sample(params, jax.random.key(3), c, k, num_steps=10))(coarse, ctx)
    noise = jax.random.normal(jax.random.key(3), samples.shape)
    dist, noise_dist = _mode_distance(samples, coarse), _mode_distance(noise, coarse)
    print(f"DiT toy: sample distance {dist:.3f}, noise distance {noise_dist:.3f}, loss {losses[:50].mean():.3f} -> {losses[-50:].mean():.3f}")
    assert dist < 0.25 * noise_dist, f"DiT samples {dist:.3f} vs noise {noise_dist:.3f} from the modes"
    assert dist < 0.3  # well inside half the mode separation (0.6)
    # the coarse conditioning is used: the same samples scored against shuffled coarse latents are far off
    assert _mode_distance(samples, jnp.roll(coarse, 1, axis=0)) > 3 * dist
