"""VLA-Touch-style action refinement (arXiv 2507.17294): the base VLA is left untouched and a small
controller refines each action chunk from the VLA's chunk x0 toward the expert's chunk x1, conditioned on a
tactile force estimate (a 3-vector).

`kind="interpolant"` (the paper's method) is a stochastic interpolant (bridge) between the two chunks:

    x_t = (1 - t) x0 + t x1 + gamma(t) z,   gamma(t) = sqrt(2) t (1 - t),   z ~ N(0, I),  t ~ U(0, 1)

A network b(x_t, t, x0, force) regresses the interpolant's velocity dx_t/dt = x1 - x0 + gamma'(t) z
(MSE).  Because gamma(0) = 0 the path starts at x0 exactly; refinement integrates dx/dt = b from t = 0 to
t = 1 with `num_steps` (10) Euler steps (the probability-flow ODE of the interpolant, deterministic).

Alternatives with the same inputs, for comparison: `kind="mlp"`, a residual MLP x0 + MLP(x0, force), and
`kind="lstm"`, an LSTM running along the chunk, x0[h] + Dense(LSTM(x0[h], force)); both trained with MSE to
x1 and zero-initialised so they start as the identity.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Literal

import flax.linen as nn
import jax
import jax.numpy as jnp

from unitac_jax.config import ConfigError
from unitac_jax.models.layers import resolve_dtype, sinusoidal_embedding
from unitac_jax.schema import ACTION_DIM, ACTION_HORIZON

FORCE_DIM = 3  # (normal, shear_x, shear_y), as VLA-Touch's marker-grid force estimate


@dataclasses.dataclass(frozen=True)
class BridgeConfig:
    kind: Literal["interpolant", "mlp", "lstm"] = "interpolant"
    horizon: int = ACTION_HORIZON
    action_dim: int = ACTION_DIM
    force_dim: int = FORCE_DIM
    width: int = 256
    depth: int = 3  # hidden layers of the drift / residual MLP
    time_embed_dim: int = 32
    lstm_hidden: int = 128
    num_steps: int = 10
    gamma_scale: float = math.sqrt(2.0)
    compute_dtype: str = "float32"

    def __post_init__(self):
        if self.kind not in ("interpolant", "mlp", "lstm"):
            raise ConfigError(f"BridgeConfig.kind must be 'interpolant', 'mlp' or 'lstm', got {self.kind!r}")
        if self.num_steps < 1 or self.depth < 1:
            raise ConfigError(f"BridgeConfig: num_steps ({self.num_steps}) and depth ({self.depth}) must be >= 1")


BRIDGE_PRESETS: dict[str, BridgeConfig] = {
    "tiny": BridgeConfig(width=64, depth=2, lstm_hidden=32),
    "paper": BridgeConfig(),
}


def gamma(t: jax.Array, scale: float = math.sqrt(2.0)) -> jax.Array:
    return scale * t * (1.0 - t)


def gamma_dot(t: jax.Array, scale: float = math.sqrt(2.0)) -> jax.Array:
    return scale * (1.0 - 2.0 * t)


def tactile_force_estimate(fields: jax.Array, stiffness: float = 1.0) -> jax.Array:
    """A 3-vector force proxy from both pads' fields [B, pads, H, W, 3] -> [B, 3].

    The gel is treated as a linear spring bed: the contact force is stiffness times the field-integrated
    deformation, so (normal, shear_x, shear_y) = stiffness * sum over pads of each channel's mean.
    """
    if fields.ndim != 5 or fields.shape[-1] != 3:
        raise ValueError(f"tactile_force_estimate: fields must be [B, pads, H, W, 3], got {tuple(fields.shape)}")
    return stiffness * jnp.sum(jnp.mean(fields.astype(jnp.float32), axis=(2, 3)), axis=1)


def _check_chunks(cfg: BridgeConfig, where: str, force: jax.Array, *chunks: jax.Array) -> None:
    for c in chunks:
        if c.ndim != 3 or c.shape[1:] != (cfg.horizon, cfg.action_dim):
            raise ValueError(
                f"{where}: action chunks must be [B, {cfg.horizon}, {cfg.action_dim}], got {tuple(c.shape)}"
            )
    if force.shape != (chunks[0].shape[0], cfg.force_dim):
        raise ValueError(f"{where}: force must be [B, {cfg.force_dim}], got {tuple(force.shape)}")


def _mlp_trunk(x: jax.Array, cfg: BridgeConfig, dtype) -> jax.Array:
    for i in range(cfg.depth):
        x = nn.silu(nn.Dense(cfg.width, dtype=dtype, name=f"hidden_{i}")(x))
    return x


class InterpolantDrift(nn.Module):
    """b(x_t, t, x0, force) -> drift [B, H, A]; x0 is an input because the bridge is pinned at it."""

    cfg: BridgeConfig

    @nn.compact
    def __call__(self, x_t: jax.Array, t: jax.Array, x0: jax.Array, force: jax.Array) -> jax.Array:
        cfg = self.cfg
        dtype = resolve_dtype(cfg.compute_dtype)
        b = x_t.shape[0]
        feats = jnp.concatenate(
            [x_t.reshape(b, -1), x0.reshape(b, -1), force, sinusoidal_embedding(t, cfg.time_embed_dim)], axis=-1
        )
        h = _mlp_trunk(feats.astype(dtype), cfg, dtype)
        out = nn.Dense(cfg.horizon * cfg.action_dim, dtype=jnp.float32, name="out")(h)
        return out.reshape(x_t.shape)


class ResidualMLPRefiner(nn.Module):
    """x0 + MLP([x0, force]); the output layer is zero-initialised, so it starts as the identity."""

    cfg: BridgeConfig

    @nn.compact
    def __call__(self, x0: jax.Array, force: jax.Array) -> jax.Array:
        cfg = self.cfg
        dtype = resolve_dtype(cfg.compute_dtype)
        b = x0.shape[0]
        h = _mlp_trunk(jnp.concatenate([x0.reshape(b, -1), force], -1).astype(dtype), cfg, dtype)
        out = nn.Dense(cfg.horizon * cfg.action_dim, dtype=jnp.float32, kernel_init=nn.initializers.zeros, name="out")(
            h
        )
        return x0.astype(jnp.float32) + out.reshape(x0.shape)


class LSTMRefiner(nn.Module):
    """An LSTM along the chunk's steps reading [x0[h], force]; x0[h] + Dense(state_h), zero-initialised."""

    cfg: BridgeConfig

    @nn.compact
    def __call__(self, x0: jax.Array, force: jax.Array) -> jax.Array:
        cfg = self.cfg
        dtype = resolve_dtype(cfg.compute_dtype)
        b, h, _ = x0.shape
        inputs = jnp.concatenate([x0, jnp.broadcast_to(force[:, None, :], (b, h, force.shape[-1]))], -1)
        states = nn.RNN(nn.OptimizedLSTMCell(cfg.lstm_hidden, dtype=dtype), name="lstm")(inputs.astype(dtype))
        out = nn.Dense(cfg.action_dim, dtype=jnp.float32, kernel_init=nn.initializers.zeros, name="out")(states)
        return x0.astype(jnp.float32) + out


def make_bridge(cfg: BridgeConfig) -> nn.Module:
    return {"interpolant": InterpolantDrift, "mlp": ResidualMLPRefiner, "lstm": LSTMRefiner}[cfg.kind](cfg)


def init_bridge(cfg: BridgeConfig, key: jax.Array, batch: int = 1):
    """(model, params) for `cfg.kind`, initialised on zero inputs of batch `batch`."""
    model = make_bridge(cfg)
    x0 = jnp.zeros((batch, cfg.horizon, cfg.action_dim), jnp.float32)
    force = jnp.zeros((batch, cfg.force_dim), jnp.float32)
    init = jax.jit(model.init)
    if cfg.kind == "interpolant":
        params = init(key, x0, jnp.zeros((batch,), jnp.float32), x0, force)
    else:
        params = init(key, x0, force)
    return model, params


def bridge_loss(model: nn.Module, params, rng: jax.Array, x0: jax.Array, x1: jax.Array, force: jax.Array):
    """(loss, metrics) for any kind: drift-matching MSE for the interpolant, chunk MSE for mlp / lstm."""
    cfg: BridgeConfig = model.cfg
    _check_chunks(cfg, "bridge_loss", force, x0, x1)
    x0 = x0.astype(jnp.float32)
    x1 = x1.astype(jnp.float32)
    if cfg.kind == "interpolant":
        k_t, k_z = jax.random.split(rng)
        t = jax.random.uniform(k_t, (x0.shape[0],), jnp.float32)
        z = jax.random.normal(k_z, x0.shape, jnp.float32)
        te = t[:, None, None]
        x_t = (1.0 - te) * x0 + te * x1 + gamma(te, cfg.gamma_scale) * z
        target = x1 - x0 + gamma_dot(te, cfg.gamma_scale) * z
        loss = jnp.mean(jnp.square(model.apply(params, x_t, t, x0, force) - target))
    else:
        loss = jnp.mean(jnp.square(model.apply(params, x0, force) - x1))
    return loss, {"loss": loss}


def bridge_refine(model: nn.Module, params, x0: jax.Array, force: jax.Array, num_steps: int | None = None) -> jax.Array:
    """The refined chunk [B, H, A] (fp32).  For the interpolant: Euler integration of dx/dt = b from x0 at
    t = 0 to t = 1 in `num_steps` (default cfg.num_steps) steps, as a `lax.fori_loop`."""
    cfg: BridgeConfig = model.cfg
    _check_chunks(cfg, "bridge_refine", force, x0)
    x0 = x0.astype(jnp.float32)
    if cfg.kind != "interpolant":
        return model.apply(params, x0, force)
    n = cfg.num_steps if num_steps is None else num_steps
    dt = 1.0 / n

    def step(i, x):
        t = jnp.full((x0.shape[0],), i * dt, jnp.float32)
        return x + dt * model.apply(params, x, t, x0, force)

    return jax.lax.fori_loop(0, n, step, x0)
