"""Flow-matching utilities in openpi's convention (shared by the action expert and the fine tactile DiT).

Convention (openpi `models/pi0.py`): t = 1 is pure noise, t = 0 is data.
- training time  t ~ Beta(1.5, 1) * 0.999 + 0.001  (more weight near the noisy end, never exactly 0)
- interpolant    x_t = t * noise + (1 - t) * x
- target         u = d x_t / dt = noise - x;   loss = mean (v_pred - u)^2
- sampling       start at noise (t = 1) and take `num_steps` Euler steps with dt = -1/num_steps down to t = 0.
"""

from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp

BETA_A, BETA_B = 1.5, 1.0
T_MIN = 0.001


def sample_time(key: jax.Array, shape: tuple[int, ...]) -> jax.Array:
    """Flow times for training, fp32, in [0.001, 1]."""
    return jax.random.beta(key, BETA_A, BETA_B, shape, dtype=jnp.float32) * (1.0 - T_MIN) + T_MIN


def _expand_time(t: jax.Array, ndim: int) -> jax.Array:
    t = jnp.asarray(t, jnp.float32)
    return t.reshape(t.shape + (1,) * (ndim - t.ndim))


def interpolate(x: jax.Array, noise: jax.Array, t: jax.Array) -> jax.Array:
    """x_t = t * noise + (1 - t) * x, with t [B] (or any leading prefix of x's shape) broadcast over the rest."""
    if x.shape != noise.shape:
        raise ValueError(f"interpolate: x {x.shape} and noise {noise.shape} must have the same shape")
    te = _expand_time(t, x.ndim)
    return (te * noise + (1.0 - te) * x).astype(x.dtype)


def target_velocity(x: jax.Array, noise: jax.Array) -> jax.Array:
    return noise - x


def flow_loss(v_pred: jax.Array, x: jax.Array, noise: jax.Array, mask: jax.Array | None = None) -> jax.Array:
    """Mean squared error between the predicted velocity and noise - x (fp32 scalar).

    `mask` (broadcastable to x, 1 = counts) lets padded elements drop out of the mean.
    """
    if v_pred.shape != x.shape:
        raise ValueError(f"flow_loss: v_pred {v_pred.shape} must match x {x.shape}")
    err = jnp.square(v_pred.astype(jnp.float32) - target_velocity(x, noise).astype(jnp.float32))
    if mask is None:
        return jnp.mean(err)
    m = jnp.broadcast_to(jnp.asarray(mask, jnp.float32), err.shape)
    return jnp.sum(err * m) / jnp.maximum(jnp.sum(m), 1.0)


def euler_times(num_steps: int) -> jax.Array:
    """The flow times [num_steps] (fp32) at which `euler_sample` evaluates the velocity, in step order."""
    return 1.0 + jnp.arange(num_steps, dtype=jnp.int32) * (-1.0 / num_steps)


def euler_sample(
    velocity_fn: Callable[..., jax.Array],
    noise: jax.Array,
    num_steps: int = 10,
    unroll: bool | int = 1,
    pass_step: bool = False,
) -> jax.Array:
    """Integrate dx/dt = velocity_fn(x, t) from t = 1 (noise) to t = 0 with `num_steps` Euler steps.

    `velocity_fn(x [B,...], t [B]) -> [B,...]`; the loop is a `lax.fori_loop`, so the velocity function is
    traced once whatever `num_steps` is.  The state is carried in fp32 so low-precision networks do not
    accumulate rounding across steps. `unroll` (True: all steps) lets the compiler see several steps at
    once: at batch 1 the loop body is many small kernels, and a while loop's per-iteration launch overhead
    is what an unrolled body avoids. `pass_step`: call
    `velocity_fn(x, t, i)` with the step index i as well (to read per-step precomputed values).
    """
    if num_steps < 1:
        raise ValueError(f"euler_sample: num_steps must be >= 1, got {num_steps}")
    dt = -1.0 / num_steps
    batch = noise.shape[0]
    times = euler_times(num_steps)

    def step(i, x):
        t = jnp.full((batch,), times[i], jnp.float32)
        v = velocity_fn(x.astype(noise.dtype), t, i) if pass_step else velocity_fn(x.astype(noise.dtype), t)
        return x + dt * v.astype(jnp.float32)

    return jax.lax.fori_loop(0, num_steps, step, noise.astype(jnp.float32), unroll=unroll).astype(noise.dtype)
