"""TacMamba-style tactile history encoder (arXiv 2603.01700): a stack of selective state-space
(Mamba S6) blocks runs over the 30 Hz history of both pads' tactile latents, and its last output becomes
`n_prompt` soft-prompt tokens for the VLA backbone.

Selective SSM per channel c and state n (diagonal A < 0, input-dependent step Δ_t, B_t, C_t):

    h_t = exp(Δ_t A) h_{t-1} + Δ_t B_t x_t,      y_t = C_t · h_t + D x_t

The recurrence is causal, so the runtime can run it one frame at a time (`TacMambaEncoder.step` with an
explicit state) and get the same prompt as the parallel pass over the whole history.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Literal

import flax.linen as nn
import jax
import jax.numpy as jnp

from unitac_jax.config import ConfigError
from unitac_jax.models.layers import RMSNorm, resolve_dtype
from unitac_jax.schema import PADS


@dataclasses.dataclass(frozen=True)
class SSMConfig:
    latent_dim: int = 32
    num_pads: int = len(PADS)
    d_model: int = 128
    d_state: int = 16
    expand: int = 2
    conv_kernel: int = 4
    n_layers: int = 2
    dt_rank: int = 8
    dt_min: float = 1e-3
    dt_max: float = 0.1
    n_prompt: int = 4
    d_out: int = 256  # the backbone width the prompt tokens are fed at
    scan_impl: Literal["sequential", "associative"] = "sequential"
    compute_dtype: str = "float32"

    def __post_init__(self):
        if self.scan_impl not in ("sequential", "associative"):
            raise ConfigError(f"SSMConfig.scan_impl must be 'sequential' or 'associative', got {self.scan_impl!r}")
        if not 0 < self.dt_min < self.dt_max:
            raise ConfigError(f"SSMConfig: need 0 < dt_min < dt_max, got {self.dt_min}, {self.dt_max}")

    @property
    def d_inner(self) -> int:
        return self.expand * self.d_model


SSM_PRESETS: dict[str, SSMConfig] = {
    "tiny": SSMConfig(d_model=16, d_state=4, n_layers=1, dt_rank=4, n_prompt=2, d_out=32),
    "small": SSMConfig(),
    "paper": SSMConfig(d_model=256, d_state=16, n_layers=4, dt_rank=16, n_prompt=8, d_out=2048),
}


def _discretise(x, delta, A, B):
    """exp(Δ A) and Δ B x for one or many steps: x, delta [..., Di], A [Di, N], B [..., N] -> [..., Di, N]."""
    dA = jnp.exp(delta[..., None] * A)
    dBx = (delta * x)[..., None] * B[..., None, :]
    return dA, dBx


def selective_scan(
    x: jax.Array,
    delta: jax.Array,
    A: jax.Array,
    B: jax.Array,
    C: jax.Array,
    D: jax.Array,
    h0: jax.Array | None = None,
    impl: str = "sequential",
) -> tuple[jax.Array, jax.Array]:
    """x, delta [B, T, Di]; A [Di, N]; B, C [B, T, N]; D [Di]; h0 [B, Di, N] or None.

    Returns y [B, T, Di] and the final state [B, Di, N], in fp32.  `impl="sequential"` is a `lax.scan`
    (memory O(B·Di·N)); `"associative"` is a parallel prefix scan (memory O(B·T·Di·N), log-depth).
    """
    x, delta, A, B, C, D = (jnp.asarray(a, jnp.float32) for a in (x, delta, A, B, C, D))
    bsz, _, di = x.shape
    h0 = jnp.zeros((bsz, di, A.shape[1]), jnp.float32) if h0 is None else h0.astype(jnp.float32)
    if impl == "sequential":

        def step(h, inputs):
            x_t, d_t, b_t, c_t = inputs
            dA, dBx = _discretise(x_t, d_t, A, b_t)
            h = dA * h + dBx
            return h, jnp.einsum("bdn,bn->bd", h, c_t)

        time_major = [jnp.moveaxis(a, 1, 0) for a in (x, delta, B, C)]
        h_last, ys = jax.lax.scan(step, h0, time_major)
        y = jnp.moveaxis(ys, 0, 1)
    elif impl == "associative":
        dA, dBx = _discretise(x, delta, A, B)
        dBx = dBx.at[:, 0].add(dA[:, 0] * h0)

        def combine(left, right):
            a_l, b_l = left
            a_r, b_r = right
            return a_l * a_r, a_r * b_l + b_r

        _, hs = jax.lax.associative_scan(combine, (dA, dBx), axis=1)
        y = jnp.einsum("btdn,btn->btd", hs, C)
        h_last = hs[:, -1]
    else:
        raise ValueError(f"selective_scan: impl must be 'sequential' or 'associative', got {impl!r}")
    return y + x * D, h_last


def _dt_bias_init(dt_min: float, dt_max: float):
    """Bias whose softplus is a log-uniform step in [dt_min, dt_max] (Mamba's init), so each channel starts
    with its own memory length."""

    def init(key, shape, dtype=jnp.float32):
        dt = jnp.exp(jax.random.uniform(key, shape, dtype) * (math.log(dt_max) - math.log(dt_min)) + math.log(dt_min))
        return dt + jnp.log(-jnp.expm1(-dt))  # inverse softplus

    return init


class MambaBlock(nn.Module):
    """x + out_proj(S6(silu(causal_conv(in_x))) * silu(in_z)) on RMSNorm(x)."""

    cfg: SSMConfig

    def setup(self):
        cfg = self.cfg
        dtype = resolve_dtype(cfg.compute_dtype)
        di, n = cfg.d_inner, cfg.d_state
        self.norm = RMSNorm(dtype=dtype)
        self.in_proj = nn.Dense(2 * di, use_bias=False, dtype=dtype)
        self.conv_w = self.param("conv_w", nn.initializers.lecun_normal(), (cfg.conv_kernel, di))
        self.conv_b = self.param("conv_b", nn.initializers.zeros, (di,))
        self.x_proj = nn.Dense(cfg.dt_rank + 2 * n, use_bias=False, dtype=dtype)
        self.dt_proj = nn.Dense(di, dtype=jnp.float32, bias_init=_dt_bias_init(cfg.dt_min, cfg.dt_max))
        # A_n = -(n + 1) per channel (S4D-real init): a spread of decay rates.
        self.A_log = self.param(
            "A_log", lambda k, s: jnp.log(jnp.broadcast_to(jnp.arange(1, n + 1, dtype=jnp.float32), s)), (di, n)
        )
        self.D = self.param("D", nn.initializers.ones, (di,))
        self.out_proj = nn.Dense(cfg.d_model, use_bias=False, dtype=dtype)

    def _ssm_inputs(self, xs):
        cfg = self.cfg
        dt, B, C = jnp.split(self.x_proj(xs), [cfg.dt_rank, cfg.dt_rank + cfg.d_state], axis=-1)
        delta = jax.nn.softplus(self.dt_proj(dt.astype(jnp.float32)))
        return delta, B.astype(jnp.float32), C.astype(jnp.float32), -jnp.exp(self.A_log)

    def __call__(self, x: jax.Array) -> jax.Array:
        """x [B, T, d_model] -> [B, T, d_model], causal in T."""
        cfg = self.cfg
        xs, z = jnp.split(self.in_proj(self.norm(x)), 2, axis=-1)
        t = x.shape[1]
        padded = jnp.pad(xs, ((0, 0), (cfg.conv_kernel - 1, 0), (0, 0)))
        conv = sum(padded[:, k : k + t] * self.conv_w[k].astype(xs.dtype) for k in range(cfg.conv_kernel))
        xs = nn.silu(conv + self.conv_b.astype(xs.dtype))
        delta, B, C, A = self._ssm_inputs(xs)
        y, _ = selective_scan(xs, delta, A, B, C, self.D, impl=cfg.scan_impl)
        y = y.astype(x.dtype) * nn.silu(z)
        return x + self.out_proj(y)

    def step(self, x: jax.Array, state: dict[str, jax.Array]) -> tuple[jax.Array, dict[str, jax.Array]]:
        """One time step: x [B, d_model], state {conv: [B, kernel-1, Di], h: [B, Di, N]}."""
        xs, z = jnp.split(self.in_proj(self.norm(x)), 2, axis=-1)
        window = jnp.concatenate([state["conv"], xs[:, None].astype(jnp.float32)], axis=1)  # [B, kernel, Di]
        xs = nn.silu(jnp.einsum("bkd,kd->bd", window, self.conv_w) + self.conv_b).astype(x.dtype)
        delta, B, C, A = self._ssm_inputs(xs)
        dA, dBx = _discretise(xs.astype(jnp.float32), delta, A, B)
        h = dA * state["h"] + dBx
        y = jnp.einsum("bdn,bn->bd", h, C) + xs.astype(jnp.float32) * self.D
        out = x + self.out_proj(y.astype(x.dtype) * nn.silu(z))
        return out, {"conv": window[:, 1:], "h": h}


class TacMambaEncoder(nn.Module):
    """Tactile history [B, T, pads, latent] -> soft-prompt tokens [B, n_prompt, d_out]."""

    cfg: SSMConfig

    def setup(self):
        cfg = self.cfg
        dtype = resolve_dtype(cfg.compute_dtype)
        self.in_proj = nn.Dense(cfg.d_model, dtype=dtype)
        self.layers = [MambaBlock(cfg) for _ in range(cfg.n_layers)]
        self.norm = RMSNorm(dtype=dtype)
        self.to_prompt = nn.Dense(cfg.n_prompt * cfg.d_out, dtype=jnp.float32)

    def _check(self, history: jax.Array, time_axis: bool) -> None:
        cfg = self.cfg
        want = (cfg.num_pads, cfg.latent_dim)
        nd = 4 if time_axis else 3
        if history.ndim != nd or tuple(history.shape[-2:]) != want:
            lead = "B, T" if time_axis else "B"
            raise ValueError(
                f"TacMambaEncoder: tactile history must be [{lead}, {want[0]}, {want[1]}] (pads, VMAE global "
                f"latent), got {tuple(history.shape)}"
            )

    def _embed(self, frames: jax.Array) -> jax.Array:
        return self.in_proj(frames.reshape(*frames.shape[:-2], -1).astype(resolve_dtype(self.cfg.compute_dtype)))

    def _prompt(self, last: jax.Array) -> jax.Array:
        cfg = self.cfg
        return self.to_prompt(self.norm(last)).reshape(last.shape[0], cfg.n_prompt, cfg.d_out)

    def sequence(self, history: jax.Array) -> jax.Array:
        """Per-step features [B, T, d_model] (causal: step t sees frames <= t)."""
        self._check(history, time_axis=True)
        x = self._embed(history)
        for layer in self.layers:
            x = layer(x)
        return x

    def __call__(self, history: jax.Array) -> jax.Array:
        return self._prompt(self.sequence(history)[:, -1])

    @nn.nowrap
    def init_state(self, batch: int) -> list[dict[str, jax.Array]]:
        cfg = self.cfg
        return [
            {
                "conv": jnp.zeros((batch, cfg.conv_kernel - 1, cfg.d_inner), jnp.float32),
                "h": jnp.zeros((batch, cfg.d_inner, cfg.d_state), jnp.float32),
            }
            for _ in range(cfg.n_layers)
        ]

    def step(self, frame: jax.Array, state: list[dict[str, jax.Array]]) -> tuple[jax.Array, list]:
        """Streaming update with one new frame [B, pads, latent] -> (prompt [B, n_prompt, d_out], new state).

        From `init_state`, stepping through a history gives the same prompt as `__call__` on it."""
        self._check(frame, time_axis=False)
        x = self._embed(frame)
        new_state = []
        for layer, s in zip(self.layers, state):
            x, s = layer.step(x, s)
            new_state.append(s)
        return self._prompt(x), new_state
