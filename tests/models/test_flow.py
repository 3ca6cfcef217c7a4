"""Flow matching (openpi convention): conventions checked exactly, then a tiny MLP learns a 2-D mixture."""

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from unitac_jax.models import flow
from unitac_jax.models.layers import sinusoidal_embedding

from . import fit

MODES = jnp.array([[2.0, 2.0], [-2.0, 2.0], [-2.0, -2.0], [2.0, -2.0]])
MODE_STD = 0.1


def test_sample_time_range_and_beta_mean():
    t = jax.jit(flow.sample_time, static_argnums=1)(jax.random.key(0), (20000,))
    assert float(t.min()) >= 0.001 and float(t.max()) <= 1.0
    # Beta(1.5, 1) has mean 0.6: training leans toward the noisy end.
    assert abs(float(t.mean()) - (0.6 * 0.999 + 0.001)) < 0.01


def test_interpolate_endpoints_and_target():
    x = jnp.arange(6.0).reshape(2, 3)
    noise = -jnp.ones((2, 3))
    np.testing.assert_array_equal(flow.interpolate(x, noise, jnp.array([0.0, 1.0]))[0], x[0])
    np.testing.assert_array_equal(flow.interpolate(x, noise, jnp.array([0.0, 1.0]))[1], noise[1])
    assert float(flow.flow_loss(noise - x, x, noise)) == 0.0
    assert float(flow.flow_loss(jnp.zeros_like(x), x, noise)) == pytest.approx(float(jnp.mean((noise - x) ** 2)))


def test_euler_with_exact_velocity_lands_on_the_point():
    # For a single data point x*, the exact conditional velocity is (x_t - x*) / t; Euler integration from
    # t = 1 to 0 follows the straight path and must end on x* — this pins the direction and the dt sign.
    target = jnp.array([[0.7, -1.3]])
    noise = jnp.array([[3.0, 2.0]])
    out = flow.euler_sample(lambda x, t: (x - target) / t[:, None], noise, num_steps=10)
    np.testing.assert_allclose(out, target, atol=1e-5)


def test_unrolled_euler_equals_the_loop():
    # A nonlinear velocity, so that a wrong time grid or step order in the unrolled path would show.
    noise = jax.random.normal(jax.random.PRNGKey(0), (3, 5))
    v = lambda x, t: jnp.sin(3.0 * x) * t[:, None] + x * x
    looped = jax.jit(lambda n: flow.euler_sample(v, n, 7))(noise)
    unrolled = jax.jit(lambda n: flow.euler_sample(v, n, 7, unroll=True))(noise)
    np.testing.assert_allclose(unrolled, looped, rtol=1e-6, atol=1e-6)


class VelocityMLP(nn.Module):
    @nn.compact
    def __call__(self, x, t):
        h = jnp.concatenate([x, sinusoidal_embedding(t, 32)], axis=-1)
        for _ in range(3):
            h = nn.silu(nn.Dense(128)(h))
        return nn.Dense(2)(h)


def _sample_mixture(key, n):
    k1, k2 = jax.random.split(key)
    idx = jax.random.randint(k1, (n,), 0, len(MODES))
    return MODES[idx] + MODE_STD * jax.random.normal(k2, (n, 2))


def _mode_stats(samples):
    d = jnp.linalg.norm(samples[:, None, :] - MODES[None], axis=-1)
    share = jnp.bincount(jnp.argmin(d, axis=1), length=len(MODES)) / samples.shape[0]
    return float(jnp.mean(jnp.min(d, axis=1))), np.asarray(share)


@pytest.fixture(scope="module")
def trained_velocity():
    model = VelocityMLP()
    params = jax.jit(model.init)(jax.random.key(0), jnp.zeros((1, 2)), jnp.zeros((1,)))

    def loss_fn(p, key):
        kx, kn, kt = jax.random.split(key, 3)
        x = _sample_mixture(kx, 256)
        noise = jax.random.normal(kn, x.shape)
        t = flow.sample_time(kt, (x.shape[0],))
        return flow.flow_loss(model.apply(p, flow.interpolate(x, noise, t), t), x, noise)

    params, losses = fit(loss_fn, params, steps=1000, lr=2e-3)
    return model, params, np.asarray(losses)


def test_flow_matching_learns_gaussian_mixture(trained_velocity):
    model, params, losses = trained_velocity
    assert losses[-100:].mean() < 0.85 * losses[:100].mean()  # the FM loss has a high irreducible floor
    noise = jax.random.normal(jax.random.key(1), (2000, 2))
    samples = jax.jit(lambda n: flow.euler_sample(lambda x, t: model.apply(params, x, t), n, num_steps=10))(noise)
    dist, share = _mode_stats(samples)
    print(f"mixture: mean distance {dist:.3f}, shares {share}")
    noise_dist, _ = _mode_stats(noise)
    assert dist < 0.35, f"10-step samples are {dist:.3f} from the nearest mode on average"
    assert noise_dist > 1.0  # the same check fails for unlearned (pure-noise) samples
    assert share.min() > 0.15 and share.max() < 0.35, f"mode shares unbalanced: {share}"
