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


@pytest.fixture(scope="module")
def toy_model_and_init():
    model = FineDiT(TOY)
    x, coarse, ctx = _toy_batch(jax.random.key(0), 2)
    return model, jax.jit(model.init)(jax.random.key(1), x, jnp.ones(2), coarse, ctx)


def test_adaln_zero_block_is_identity_at_init(toy_model_and_init):
    _, params = toy_model_and_init
    block = AdaLNZeroBlock(num_heads=TOY.num_heads)
    block_params = {"params": params["params"]["block_0"]}  # a freshly initialised block of the model
    kx, kc, kk = jax.random.split(jax.random.key(0), 3)
    x = 3.0 * jax.random.normal(kx, (2, 3, 5, TOY.width))
    cond = jax.random.normal(kc, (2, 3, TOY.width))
    ctx = jax.random.normal(kk, (2, 7, TOY.width))
    apply = jax.jit(block.apply)
    np.testing.assert_array_equal(np.asarray(apply(block_params, x, cond, ctx)), np.asarray(x))
    # ...and it is not the identity once the modulation is non-zero (so the check above means something).
    bumped = jax.tree_util.tree_map(lambda p: p + 0.1, block_params)
    assert not np.allclose(apply(bumped, x, cond, ctx), x)


def test_dit_velocity_zero_at_init_and_reads_the_context(toy_model_and_init):
    model, params = toy_model_and_init
    x, coarse, ctx = _toy_batch(jax.random.key(4), 2)
    t = jnp.array([0.2, 0.9])
    apply = jax.jit(model.apply)
    assert float(jnp.abs(apply(params, x, t, coarse, ctx)).max()) == 0.0
    bumped = jax.tree_util.tree_map(lambda p: p + 0.05 * jax.random.normal(jax.random.key(1), p.shape), params)
    v1 = apply(bumped, x, t, coarse, ctx)
    v2 = apply(bumped, x, t, coarse, ctx.at[:, 0].set(jnp.linspace(-1.0, 1.0, TOY.context_dim)))
    assert not np.allclose(v1, v2), "the velocity ignores the context tokens"


def test_dit_rejects_mismatched_shapes(toy_model_and_init):
    model, params = toy_model_and_init
    x = jnp.ones((1, 2, TOY.num_patches + 1, TOY.latent_dim))
    with pytest.raises(ValueError, match="num_patches"):
        model.apply(params, x, jnp.ones(1), jnp.ones((1, 2, TOY.latent_dim)), jnp.ones((1, 2, TOY.context_dim)))


def test_dit_remat_and_attention_blocks_change_memory_not_results(toy_model_and_init, monkeypatch):
    """The paper preset recomputes blocks and blocks its joint attention: same params, same loss and grads."""
    model, params = toy_model_and_init
    params = jax.tree_util.tree_map(lambda p: p + 0.05 * jax.random.normal(jax.random.key(2), p.shape), params)
    x, coarse, ctx = _toy_batch(jax.random.key(5), 2)

    def loss_and_grads(m):
        return jax.value_and_grad(lambda p: dit.fine_loss(m, p, jax.random.key(3), x, coarse, ctx))(params)

    ref_loss, ref_grads = loss_and_grads(model)
    monkeypatch.setattr("unitac_jax.models.layers.ATTENTION_BLOCK_SCORES", 16)  # 8 tokens: blocks of 2 rows
    loss, grads = loss_and_grads(FineDiT(dataclasses.replace(TOY, remat=True)))
    np.testing.assert_allclose(loss, ref_loss, rtol=1e-6)
    for a, b in zip(jax.tree.leaves(grads), jax.tree.leaves(ref_grads)):
        np.testing.assert_allclose(a, b, atol=1e-6)


@pytest.fixture(scope="module")
def trained_toy_dit(toy_model_and_init):
    model, params = toy_model_and_init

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
    print(
        f"DiT toy: sample distance {dist:.3f}, noise distance {noise_dist:.3f}, loss {losses[:50].mean():.3f} -> {losses[-50:].mean():.3f}"
    )
    assert dist < 0.25 * noise_dist, f"DiT samples {dist:.3f} vs noise {noise_dist:.3f} from the modes"
    assert dist < 0.3  # well inside half the mode separation (0.6)
    # the coarse conditioning is used: the same samples scored against shuffled coarse latents are far off
    assert _mode_distance(samples, jnp.roll(coarse, 1, axis=0)) > 3 * dist
