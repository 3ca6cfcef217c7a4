"""Coarse future-tactile predictor: per future step, the step's 16 unified tactile tokens -> the
global tactile latent of that step, through a 2-layer MLP width -> 512 -> 32, trained with L1.

The fine predictor (`dit.FineDiT`) then refines this coarse estimate into spatial latents.
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from unitac_jax.models.layers import resolve_dtype


class CoarsePredictor(nn.Module):
    """tokens [B, K, Q, D] (Q queries per future step, 16 in the paper) -> [B, K, latent_dim].

    The Q queries of a step are mean-pooled, then Dense(D -> width_hidden) -> GELU -> Dense(-> latent_dim):
    D*width_hidden + width_hidden + width_hidden*latent_dim + latent_dim parameters.
    """

    width_hidden: int = 512
    latent_dim: int = 32
    compute_dtype: str = "float32"

    @nn.compact
    def __call__(self, tokens: jax.Array) -> jax.Array:
        if tokens.ndim != 4:
            raise ValueError(
                f"CoarsePredictor expects tokens [B, K, Q, D] (future steps, queries per step, width); got "
                f"{tuple(tokens.shape)}. Reshape the backbone's 16*K query outputs to [B, K, 16, D] first."
            )
        dtype = resolve_dtype(self.compute_dtype)
        pooled = jnp.mean(tokens.astype(jnp.float32), axis=2).astype(dtype)
        h = nn.gelu(nn.Dense(self.width_hidden, dtype=dtype, name="fc1")(pooled))
        return nn.Dense(self.latent_dim, dtype=jnp.float32, name="fc2")(h)


def coarse_loss(pred: jax.Array, target: jax.Array, mask: jax.Array | None = None) -> jax.Array:
    """L1 between predicted and true global latents [B, K, latent]; `mask` [B, K] drops padded steps."""
    if pred.shape != target.shape:
        raise ValueError(f"coarse_loss: pred {pred.shape} and target {target.shape} must match")
    err = jnp.abs(pred.astype(jnp.float32) - target.astype(jnp.float32))
    if mask is None:
        return jnp.mean(err)
    m = jnp.broadcast_to(jnp.asarray(mask, jnp.float32)[..., None], err.shape)
    return jnp.sum(err * m) / jnp.maximum(jnp.sum(m), 1.0)
