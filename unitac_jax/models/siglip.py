"""A small ViT image encoder in the SigLIP layout (patch conv, learned position embedding, pre-LN blocks).

Images come in as uint8 and are scaled to [-1, 1] here, so callers hand over the camera frames untouched.
Tokens leave through a linear head into the VLM's width (`out_dim`), as π0's SigLIP does (no pooling).
At the `So400m/14` preset the dimensions are SigLIP-So400m/14's (width 1152, 27 layers, MLP 4304, 16 heads).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from unitac_jax.models import layers


@dataclasses.dataclass(frozen=True)
class SigLIPConfig:
    patch_size: int
    width: int
    depth: int
    mlp_dim: int
    num_heads: int

    def __post_init__(self):
        if self.width % self.num_heads:
            raise ValueError(f"SigLIPConfig: width {self.width} is not divisible by num_heads {self.num_heads}")


SIGLIP_PRESETS: dict[str, SigLIPConfig] = {
    "tiny": SigLIPConfig(patch_size=8, width=32, depth=1, mlp_dim=64, num_heads=2),
    "small": SigLIPConfig(patch_size=8, width=192, depth=4, mlp_dim=768, num_heads=3),
    "So400m/14": SigLIPConfig(patch_size=14, width=1152, depth=27, mlp_dim=4304, num_heads=16),
}


class _FusedSelfAttention(nn.Module):
    """nn.MultiHeadDotProductAttention's self-attention with q, k and v from one matmul: `qkv` kernel
    [D, 3 * D] (query, key, value columns side by side; `fuse_attention_params` converts), `out` as MHA's."""

    num_heads: int
    dtype: Any

    @nn.compact
    def __call__(self, x):
        d = x.shape[-1]
        y = nn.Dense(3 * d, dtype=self.dtype, name="qkv")(x)
        q, k, v = (a.reshape(a.shape[:-1] + (self.num_heads, d // self.num_heads)) for a in jnp.split(y, 3, axis=-1))
        out = _fp32_softmax_attention(q, k, v)
        return nn.DenseGeneral(d, axis=(-2, -1), dtype=self.dtype, name="out")(out)


class _EncoderBlock(nn.Module):
    cfg: SigLIPConfig
    dtype: Any
    fused: bool = False

    @nn.compact
    def __call__(self, x, _):
        # LayerNorms in fp32; attention logits/softmax in fp32 via the float32 softmax below.
        h = nn.LayerNorm(dtype=jnp.float32, name="ln_attn")(x).astype(self.dtype)
        if self.fused:
            h = _FusedSelfAttention(self.cfg.num_heads, self.dtype, name="attn")(h)
        else:
            h = nn.MultiHeadDotProductAttention(
                num_heads=self.cfg.num_heads,
                dtype=self.dtype,
                param_dtype=jnp.float32,
                name="attn",
                attention_fn=_fp32_softmax_attention,
            )(h, h)
        x = x + h
        h = nn.LayerNorm(dtype=jnp.float32, name="ln_mlp")(x).astype(self.dtype)
        h = nn.Dense(self.cfg.mlp_dim, dtype=self.dtype, name="mlp_in")(h)
        h = nn.Dense(self.cfg.width, dtype=self.dtype, name="mlp_out")(nn.gelu(h, approximate=True))
        return x + h, None


def _fp32_softmax_attention(query, key, value, bias=None, mask=None, **kwargs):
    logits = jnp.einsum("...qhd,...khd->...hqk", query, key, preferred_element_type=jnp.float32)
    logits = logits / jnp.sqrt(jnp.float32(query.shape[-1]))
    probs = jax.nn.softmax(logits, axis=-1).astype(value.dtype)
    return jnp.einsum("...hqk,...khd->...qhd", probs, value)


class SigLIP(nn.Module):
    """uint8 images [..., H, W, 3] -> tokens [..., (H/p)·(W/p), out_dim]."""

    cfg: SigLIPConfig
    out_dim: int
    dtype: Any = jnp.float32
    # one parameter set per block ("blocks_0", ...) instead of arrays stacked over blocks ("blocks"); the
    # inference layout, see gemma.MultiExpertTransformer.per_layer and inference.per_layer_inference
    per_layer: bool = False
    fused: bool = False  # with per_layer: `_FusedSelfAttention` (see fuse_attention_params)

    @nn.compact
    def __call__(self, images: jax.Array) -> jax.Array:
        p = self.cfg.patch_size
        lead, (h, w, c) = images.shape[:-3], images.shape[-3:]
        if c != 3 or h % p or w % p:
            raise ValueError(
                f"SigLIP: images must be [..., H, W, 3] with H and W multiples of patch_size={p}; got {images.shape}"
            )
        x = images.reshape((-1, h, w, c)).astype(jnp.float32) / 127.5 - 1.0
        x = nn.Conv(self.cfg.width, (p, p), strides=(p, p), padding="VALID", dtype=self.dtype, name="embedding")(
            x.astype(self.dtype)
        )
        x = x.reshape(x.shape[0], -1, self.cfg.width)
        pos = self.param("pos_embedding", nn.initializers.normal(stddev=1 / self.cfg.width**0.5), x.shape[1:])
        x = x + pos.astype(self.dtype)
        if self.per_layer:
            for i in range(self.cfg.depth):
                x, _ = _EncoderBlock(self.cfg, self.dtype, self.fused, name=f"blocks_{i}")(x, None)
        elif self.fused:
            raise ValueError("SigLIP(fused=True) needs per_layer=True (the inference layout)")
        else:
            x, _ = nn.scan(
                _EncoderBlock, variable_axes={"params": 0}, split_rngs={"params": True}, length=self.cfg.depth
            )(self.cfg, self.dtype, name="blocks")(x, None)
        x = nn.LayerNorm(dtype=jnp.float32, name="encoder_norm")(x).astype(self.dtype)
        x = nn.Dense(self.out_dim, dtype=self.dtype, name="head")(x)
        return x.reshape(lead + x.shape[1:])


def fuse_attention_params(block_params) -> dict:
    """One block's params (the per-layer layout's `blocks_<i>`) with the attention's `query`, `key` and
    `value` DenseGeneral kernels [D, N, H] (biases [N, H]) replaced by one `qkv` Dense [D, 3 * N * H]: what
    `_FusedSelfAttention` reads, with the same products. Done once, at load time."""
    return {**block_params, "attn": layers.fuse_attention_params(block_params["attn"])}
