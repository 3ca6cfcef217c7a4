"""Fine future-tactile predictor: a Diffusion Transformer with adaLN-Zero blocks, trained by flow matching
(docs/CONTRACT.md).

It denoises spatial tactile latents for K future steps, x [B, K, P, latent] (P = patch latents per step,
both pads concatenated), conditioned on
- the flow time t and the coarse prediction of each step: c[b, k] = TimeEmb(t[b]) + MLP(coarse[b, k]);
  c modulates (shift / scale / gate) every token of step k, so step k's coarse estimate steers its own
  tokens; the modulation layers are zero-initialised, so every block starts as the identity (adaLN-Zero);
- context tokens [B, N, D_ctx] (unified tactile tokens and T-CoT hidden states), read by a cross-attention
  in every block.

Self-attention is joint over all K*P tokens; its cost grows with (K*P)^2.
"""

from __future__ import annotations

import dataclasses

import flax.linen as nn
import jax
import jax.numpy as jnp

from unitac_jax.config import ConfigError
from unitac_jax.models import flow
from unitac_jax.models.layers import MLP, Attention, LayerNorm, TimeEmbedding, resolve_dtype


@dataclasses.dataclass(frozen=True)
class DiTConfig:
    depth: int = 8
    width: int = 384
    num_heads: int = 6
    mlp_ratio: float = 4.0
    latent_dim: int = 32
    num_patches: int = 96  # P: patch latents per future step (both pads), e.g. 2 * vmae.num_patches(cfg)
    horizon: int = 12  # K: the most future steps the positional table covers
    context_dim: int = 256  # width of the context tokens (the backbone's width)
    compute_dtype: str = "float32"
    # Recompute each block in the backward pass.  At paper size a block's activations over K*P = 7200 tokens are
    # hundreds of MB per sample, and the 8 blocks' residuals set the stage-1 step's memory.
    remat: bool = False

    def __post_init__(self):
        if self.width % self.num_heads:
            raise ConfigError(f"DiTConfig: width {self.width} must be divisible by num_heads {self.num_heads}")


DIT_PRESETS: dict[str, DiTConfig] = {
    "tiny": DiTConfig(depth=2, width=32, num_heads=2, num_patches=24, horizon=4, context_dim=32),
    "small": DiTConfig(depth=4, width=128, num_heads=4, num_patches=96, horizon=12, context_dim=256),
    # paper: 8 blocks; DiT-S width; 2 pads x 300 patches of the paper VMAE; context at pi0.5 width
    "paper": DiTConfig(depth=8, width=384, num_heads=6, num_patches=600, horizon=12, context_dim=2048, remat=True),
}


def modulate(x: jax.Array, shift: jax.Array, scale: jax.Array) -> jax.Array:
    return x * (1.0 + scale) + shift


class AdaLNZeroBlock(nn.Module):
    """x [B, K, P, D], cond [B, K, D], context [B, N, D] -> x + gated(self-attn, cross-attn, MLP).

    One Dense(D -> 9D), zero-initialised, gives shift/scale/gate for the three sub-layers, so at init all
    gates are 0 and the block returns its input exactly.
    """

    num_heads: int
    mlp_ratio: float = 4.0
    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(
        self, x: jax.Array, cond: jax.Array, context: jax.Array, context_mask: jax.Array | None = None
    ) -> jax.Array:
        b, k, p, d = x.shape
        mod = nn.Dense(9 * d, dtype=self.dtype, kernel_init=nn.initializers.zeros, name="adaLN")(nn.silu(cond))
        mod = mod[:, :, None, :]  # broadcast each step's modulation over its P tokens
        s1, c1, g1, s2, c2, g2, s3, c3, g3 = jnp.split(mod, 9, axis=-1)
        norm = lambda name: LayerNorm(use_scale=False, use_bias=False, dtype=self.dtype, name=name)
        flat = lambda y: y.reshape(b, k * p, d)
        h = flat(modulate(norm("norm1")(x), s1, c1))
        x = x + g1 * Attention(self.num_heads, dtype=self.dtype, name="self_attn")(h).reshape(x.shape)
        h = flat(modulate(norm("norm2")(x), s2, c2))
        mask = None if context_mask is None else context_mask[:, None, None, :]
        x = x + g2 * Attention(self.num_heads, dtype=self.dtype, name="cross_attn")(h, kv=context, mask=mask).reshape(
            x.shape
        )
        h = modulate(norm("norm3")(x), s3, c3)
        return x + g3 * MLP(int(d * self.mlp_ratio), dtype=self.dtype, name="mlp")(h)


class FineDiT(nn.Module):
    cfg: DiTConfig

    @nn.compact
    def __call__(
        self,
        x_t: jax.Array,
        t: jax.Array,
        coarse: jax.Array,
        context: jax.Array,
        context_mask: jax.Array | None = None,
    ) -> jax.Array:
        """x_t [B, K, P, latent], t [B], coarse [B, K, latent], context [B, N, D_ctx] (context_mask [B, N],
        True = real token) -> velocity [B, K, P, latent] (fp32)."""
        cfg = self.cfg
        self._check(x_t, t, coarse, context)
        dtype = resolve_dtype(cfg.compute_dtype)
        b, k, p, _ = x_t.shape
        d = cfg.width
        x = nn.Dense(d, dtype=dtype, name="in_proj")(x_t.astype(dtype))
        step_pos = self.param("step_pos", nn.initializers.normal(0.02), (cfg.horizon, d))
        patch_pos = self.param("patch_pos", nn.initializers.normal(0.02), (cfg.num_patches, d))
        x = x + step_pos[:k, None, :].astype(dtype) + patch_pos[None, :, :].astype(dtype)
        cond = TimeEmbedding(d, dtype=dtype, name="time_embed")(t)[:, None, :]
        cond = cond + MLP(d, out=d, activation=nn.silu, dtype=dtype, name="coarse_embed")(coarse.astype(dtype))
        ctx = LayerNorm(dtype=dtype, name="context_norm")(context.astype(dtype))
        ctx = nn.Dense(d, dtype=dtype, name="context_proj")(ctx)
        block = nn.remat(AdaLNZeroBlock) if cfg.remat else AdaLNZeroBlock
        for i in range(cfg.depth):
            x = block(cfg.num_heads, cfg.mlp_ratio, dtype=dtype, name=f"block_{i}")(x, cond, ctx, context_mask)
        shift, scale = jnp.split(
            nn.Dense(2 * d, dtype=dtype, kernel_init=nn.initializers.zeros, name="final_adaLN")(nn.silu(cond)), 2, -1
        )
        x = modulate(
            LayerNorm(use_scale=False, use_bias=False, dtype=dtype, name="final_norm")(x),
            shift[:, :, None],
            scale[:, :, None],
        )
        return nn.Dense(cfg.latent_dim, dtype=jnp.float32, kernel_init=nn.initializers.zeros, name="out_proj")(x)

    def _check(self, x_t, t, coarse, context) -> None:
        cfg = self.cfg
        if x_t.ndim != 4 or x_t.shape[2:] != (cfg.num_patches, cfg.latent_dim) or x_t.shape[1] > cfg.horizon:
            raise ValueError(
                f"FineDiT: x_t must be [B, K<={cfg.horizon}, P={cfg.num_patches}, latent={cfg.latent_dim}], got "
                f"{tuple(x_t.shape)}; set DiTConfig.num_patches / horizon / latent_dim to match the VMAE"
            )
        b, k = x_t.shape[:2]
        if tuple(t.shape) != (b,):
            raise ValueError(f"FineDiT: t must be [B={b}], got {tuple(t.shape)}")
        if tuple(coarse.shape) != (b, k, cfg.latent_dim):
            raise ValueError(f"FineDiT: coarse must be [B={b}, K={k}, {cfg.latent_dim}], got {tuple(coarse.shape)}")
        if context.ndim != 3 or context.shape[0] != b or context.shape[2] != cfg.context_dim:
            raise ValueError(
                f"FineDiT: context must be [B={b}, N, D_ctx={cfg.context_dim}], got {tuple(context.shape)}; "
                "set DiTConfig.context_dim to the backbone width"
            )

    @nn.nowrap
    def sample(
        self,
        params,
        rng: jax.Array,
        coarse: jax.Array,
        context: jax.Array,
        num_steps: int = 10,
        context_mask: jax.Array | None = None,
    ) -> jax.Array:
        """Spatial latents [B, K, P, latent] by `num_steps` Euler steps from noise (see `sample`)."""
        return sample(self, params, rng, coarse, context, num_steps, context_mask)


def fine_loss(
    model: FineDiT,
    params,
    rng: jax.Array,
    target: jax.Array,
    coarse: jax.Array,
    context: jax.Array,
    context_mask: jax.Array | None = None,
) -> jax.Array:
    """Flow-matching loss of the DiT on true future spatial latents `target` [B, K, P, latent]."""
    k_noise, k_time = jax.random.split(rng)
    noise = jax.random.normal(k_noise, target.shape, jnp.float32)
    t = flow.sample_time(k_time, (target.shape[0],))
    x_t = flow.interpolate(target.astype(jnp.float32), noise, t)
    v = model.apply(params, x_t, t, coarse, context, context_mask)
    return flow.flow_loss(v, target.astype(jnp.float32), noise)


def sample(
    model: FineDiT,
    params,
    rng: jax.Array,
    coarse: jax.Array,
    context: jax.Array,
    num_steps: int = 10,
    context_mask: jax.Array | None = None,
) -> jax.Array:
    """Sample future spatial latents [B, K, P, latent] given coarse [B, K, latent] and context."""
    cfg = model.cfg
    b, k = coarse.shape[:2]
    noise = jax.random.normal(rng, (b, k, cfg.num_patches, cfg.latent_dim), jnp.float32)
    velocity = lambda x, t: model.apply(params, x, t, coarse, context, context_mask)
    return flow.euler_sample(velocity, noise, num_steps)
