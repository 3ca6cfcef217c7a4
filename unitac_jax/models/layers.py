"""Shared Flax (linen) building blocks: norms, MLP, attention, transformer blocks, patch embedding, time embedding.

Every module computes in `dtype` (bf16 on GPU if asked) while parameters stay fp32 and the numerically
touchy parts (normalisation statistics, softmax) run in fp32.  Parameter shapes are plain and documented so
the hand-derived parameter counts in tests/models/test_param_counts_a.py stay easy to check:

- `Dense(d_in -> d_out)`: d_in*d_out + d_out
- `LayerNorm(d)`: 2*d (scale + bias); `RMSNorm(d)`: d
- `Attention(d)`: q, k, v, out projections, each d*d + d  -> 4*(d*d + d)
- `MLP(d, hidden h)`: d*h + h + h*d + d
- `TransformerBlock(d, mlp_ratio r)`: 2 LayerNorms + Attention + MLP(d, r*d)
"""

from __future__ import annotations

import math
from typing import Any, Callable

import flax.linen as nn
import jax
import jax.numpy as jnp

Dtype = Any

_NEG_INF = -1e30  # large but finite, so a fully-masked row gives a uniform softmax instead of NaN


def resolve_dtype(name: str) -> Dtype:
    """Map a config string ('float32' | 'bfloat16' | 'float16') to a jnp dtype, with a clear error."""
    table = {"float32": jnp.float32, "bfloat16": jnp.bfloat16, "float16": jnp.float16}
    if name not in table:
        raise ValueError(f"unknown compute dtype {name!r}; use one of {sorted(table)}")
    return table[name]


class RMSNorm(nn.Module):
    """Root-mean-square norm with a learned scale (initialised to 1); statistics in fp32."""

    eps: float = 1e-6
    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        scale = self.param("scale", nn.initializers.ones, (x.shape[-1],), jnp.float32)
        x32 = x.astype(jnp.float32)
        var = jnp.mean(jnp.square(x32), axis=-1, keepdims=True)
        return (x32 * jax.lax.rsqrt(var + self.eps) * scale).astype(self.dtype)


class LayerNorm(nn.Module):
    """LayerNorm whose statistics run in fp32 whatever the compute dtype."""

    use_scale: bool = True
    use_bias: bool = True
    eps: float = 1e-6
    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        y = nn.LayerNorm(
            epsilon=self.eps, use_scale=self.use_scale, use_bias=self.use_bias, dtype=jnp.float32, name="ln"
        )(x.astype(jnp.float32))
        return y.astype(self.dtype)


class MLP(nn.Module):
    """Two-layer perceptron d -> hidden -> out (out defaults to d)."""

    hidden: int
    out: int | None = None
    activation: Callable[[jax.Array], jax.Array] = nn.gelu
    zero_init_out: bool = False
    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        out = self.out if self.out is not None else x.shape[-1]
        h = nn.Dense(self.hidden, dtype=self.dtype, name="fc1")(x)
        h = self.activation(h)
        kernel_init = nn.initializers.zeros if self.zero_init_out else nn.initializers.lecun_normal()
        return nn.Dense(out, dtype=self.dtype, kernel_init=kernel_init, name="fc2")(h)


# Above this many query x key scores per (batch, head), attention runs over blocks of queries, each block
# rematerialised in the backward pass: the paper DiT's joint attention over K*P = 12 * 600 tokens would otherwise
# keep 7200^2 fp32 scores per head and block for the backward pass (tens of GiB per sample over 8 blocks).  Every query row still sees all keys, so the
# result is the same softmax, only computed a block of rows at a time.
ATTENTION_BLOCK_SCORES = 1 << 21
# ... and above this many bytes of fp32 scores over the whole batch and all heads.  The per-sample cap alone
# leaves a wide batch of mid-length attention one shot: the sim-small DiT (K*P = 12 * 96 = 1152 tokens, 4 heads)
# at batch 64 holds 1.27 GiB of scores per tensor, several per block alive in the backward pass, too much for
# one GPU.  512 MiB leaves the paper DiT at batch 8 to the per-sample cap.
ATTENTION_BLOCK_BYTES = 1 << 29


def _attend(q: jax.Array, k: jax.Array, v: jax.Array, mask: jax.Array | None) -> jax.Array:
    scale = 1.0 / math.sqrt(q.shape[-1])
    logits = jnp.einsum("bqhd,bkhd->bhqk", q, k).astype(jnp.float32) * scale
    if mask is not None:
        logits = jnp.where(mask, logits, _NEG_INF)
    weights = jax.nn.softmax(logits, axis=-1).astype(v.dtype)
    return jnp.einsum("bhqk,bkhd->bqhd", weights, v)


def query_block_size(
    tq: int, tk: int, max_scores: int | None = None, batch_heads: int = 1, max_bytes: int | None = None
) -> int:
    """Rows per query block so that one block holds at most `max_scores` (default ATTENTION_BLOCK_SCORES)
    scores per (sample, head) and at most `max_bytes` (default ATTENTION_BLOCK_BYTES) bytes of fp32 scores
    over `batch_heads` = batch * heads; tq if all fit.

    Of the fewest blocks that fit, it returns the smallest equal size: the largest size that fits would pad
    the last block (the sim-small DiT's 1152 rows in blocks of 455 computed 1365 rows, 18% wasted; three
    blocks of 384 compute exactly 1152)."""
    max_scores = ATTENTION_BLOCK_SCORES if max_scores is None else max_scores
    max_bytes = ATTENTION_BLOCK_BYTES if max_bytes is None else max_bytes
    max_scores = min(max_scores, max_bytes // (4 * max(1, batch_heads)))
    if tq * tk <= max_scores:
        return tq
    largest = max(1, min(tq, max_scores // tk))
    blocks = -(-tq // largest)
    return -(-tq // blocks)


def dot_product_attention(
    q: jax.Array, k: jax.Array, v: jax.Array, mask: jax.Array | None, q_block: int | None = None
) -> jax.Array:
    """q [B,Tq,H,d], k/v [B,Tk,H,d], mask broadcastable to [B,H,Tq,Tk] (True = may attend); softmax in fp32.

    Long attention runs `q_block` query rows at a time (default: `query_block_size`), each block recomputed
    in the backward pass, so memory grows with q_block * Tk instead of Tq * Tk."""
    b, tq, h, d = q.shape
    # Block sizes are static shapes, so a symbolic batch (a batch-polymorphic export) cannot enter them: the
    # byte cap then counts one sample's heads.
    batch_heads = b * h if isinstance(b, int) else h
    q_block = query_block_size(tq, k.shape[1], batch_heads=batch_heads) if q_block is None else min(q_block, tq)
    if q_block >= tq:
        return _attend(q, k, v, mask)
    pad = -tq % q_block
    n = (tq + pad) // q_block
    blocks = jnp.pad(q, ((0, 0), (0, pad), (0, 0), (0, 0))).reshape(b, n, q_block, h, d).swapaxes(0, 1)
    row_masks = None  # a mask with a query axis is cut into the same blocks; one without applies to every block
    if mask is not None and mask.ndim == 4 and mask.shape[-2] > 1:
        m = jnp.pad(mask, ((0, 0), (0, 0), (0, pad), (0, 0)), constant_values=True)
        row_masks = m.reshape(m.shape[0], m.shape[1], n, q_block, m.shape[-1]).transpose(2, 0, 1, 3, 4)
    attend = jax.checkpoint(lambda xs: _attend(xs[0], k, v, mask if xs[1] is None else xs[1]), prevent_cse=False)
    out = jax.lax.map(attend, (blocks, row_masks))
    return out.swapaxes(0, 1).reshape(b, n * q_block, h, d)[:, :tq]


class Attention(nn.Module):
    """Multi-head attention; self-attention when `kv` is None, cross-attention to `kv` otherwise.

    `kv` may have a different width than `x`; keys/values are projected to x's width.

    `fused` (the inference layout, `fuse_attention_params` converts): the projections that read one input
    are one matmul: self-attention's q, k, v from a `qkv` Dense [d, 3d], cross-attention's k, v from a `kv`
    Dense [d_kv, 2d] (q stays `query`). At batch 1 a ViT block is a string of tiny kernels and each
    projection is one of them. With `query_rows` (self-attention only), only those rows query (every row
    is still a key): an int n (the first n rows) or an int array [B, R] of row indices.
    """

    num_heads: int
    dtype: Dtype = jnp.float32
    fused: bool = False

    @nn.compact
    def __call__(
        self,
        x: jax.Array,
        kv: jax.Array | None = None,
        mask: jax.Array | None = None,
        query_rows: int | jax.Array | None = None,
    ) -> jax.Array:
        d = x.shape[-1]
        if d % self.num_heads:
            raise ValueError(f"attention width {d} is not divisible by num_heads={self.num_heads}")
        if query_rows is not None and kv is not None:
            raise ValueError("Attention: query_rows selects rows of a self-attention; pass kv=None with it")
        head_dim = d // self.num_heads
        heads = lambda a: a.reshape(a.shape[:-1] + (self.num_heads, head_dim))
        dense = lambda name: nn.DenseGeneral((self.num_heads, head_dim), dtype=self.dtype, name=name)
        if self.fused and kv is None:
            q, k, v = (heads(a) for a in jnp.split(nn.Dense(3 * d, dtype=self.dtype, name="qkv")(x), 3, axis=-1))
        elif self.fused:
            q = dense("query")(x)
            k, v = (heads(a) for a in jnp.split(nn.Dense(2 * d, dtype=self.dtype, name="kv")(kv), 2, axis=-1))
        else:
            src = x if kv is None else kv
            q, k, v = dense("query")(x), dense("key")(src), dense("value")(src)
        q = _select_rows(q, query_rows)
        o = dot_product_attention(q, k, v, mask)
        return nn.DenseGeneral(d, axis=(-2, -1), dtype=self.dtype, name="out")(o)


def _select_rows(x: jax.Array, rows: int | jax.Array | None) -> jax.Array:
    """x [B, T, ...] -> its rows: all (None), the first n (int), or per-sample indices (int array [B, R])."""
    if rows is None:
        return x
    if isinstance(rows, int):
        return x[:, :rows]
    return jnp.take_along_axis(x, rows.reshape(rows.shape + (1,) * (x.ndim - 2)), axis=1)


def fuse_attention_params(attn_params, cross: bool = False) -> dict:
    """One `Attention`'s params in the fused layout: `query`, `key`, `value` DenseGeneral kernels [d, N, H]
    (biases [N, H]) -> one `qkv` Dense [d, 3·N·H] (or, `cross`, `query` kept and `key`, `value` -> `kv`
    [d_kv, 2·N·H]): the same products, done once at load time. A fused tree comes back unchanged."""
    names = ("key", "value") if cross else ("query", "key", "value")
    if not all(n in attn_params for n in names):
        return attn_params
    attn = dict(attn_params)
    parts = [attn.pop(n) for n in names]
    d = parts[0]["kernel"].shape[0]
    attn["kv" if cross else "qkv"] = {
        "kernel": jnp.concatenate([p["kernel"].reshape(d, -1) for p in parts], axis=1),
        "bias": jnp.concatenate([p["bias"].reshape(-1) for p in parts]),
    }
    return attn


def fuse_block_params(module_params) -> dict:
    """`fuse_attention_params` applied to the `attn` of every `block_<i>` (TransformerBlock) in a module's
    params (the VMAE encoder, the mixed controller)."""
    return {
        k: dict(v, attn=fuse_attention_params(v["attn"])) if k.startswith("block_") and "attn" in v else v
        for k, v in module_params.items()
    }


class TransformerBlock(nn.Module):
    """Pre-norm transformer block: x + Attn(LN(x)); x + MLP(LN(x)). `fused`: Attention's fused layout."""

    num_heads: int
    mlp_ratio: float = 4.0
    dtype: Dtype = jnp.float32
    fused: bool = False

    @nn.compact
    def __call__(self, x: jax.Array, mask: jax.Array | None = None, rows: int | jax.Array | None = None) -> jax.Array:
        """x [B, T, d] -> [B, T, d]; with `rows`, only those output rows: an int n (the first n rows) or an
        int array [B, R] of row indices -> [B, R, d]. Every row still attends all T keys, so a selected
        row equals the same row of the full output (to rounding): a last block whose other rows nobody
        reads (the VMAE class token, the controller's current step) need not compute them."""
        d = x.shape[-1]
        if rows is not None and mask is not None and mask.shape[-2] != 1:
            raise ValueError("TransformerBlock: `rows` with a per-query mask is not supported (select its rows too)")
        h = LayerNorm(dtype=self.dtype, name="norm1")(x)
        attn = Attention(self.num_heads, dtype=self.dtype, fused=self.fused, name="attn")
        if rows is None:
            x = x + attn(h, mask=mask)
        elif self.fused:  # q, k, v of every row from the one matmul, then the query rows
            x = _select_rows(x, rows) + attn(h, mask=mask, query_rows=rows)
        else:
            x = _select_rows(x, rows) + attn(_select_rows(h, rows), kv=h, mask=mask)
        h = LayerNorm(dtype=self.dtype, name="norm2")(x)
        return x + MLP(int(d * self.mlp_ratio), dtype=self.dtype, name="mlp")(h)


class PatchEmbed(nn.Module):
    """Non-overlapping p×p patches of an image [B,H,W,C] -> tokens [B, (H/p)(W/p), width], row-major."""

    patch_size: int
    width: int
    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, images: jax.Array) -> jax.Array:
        return nn.Dense(self.width, dtype=self.dtype, name="proj")(patchify(images, self.patch_size))


def patchify(images: jax.Array, p: int) -> jax.Array:
    """[..., H, W, C] -> [..., (H/p)(W/p), p*p*C] (row-major patches, channels last within a patch)."""
    *lead, h, w, c = images.shape
    if h % p or w % p:
        raise ValueError(f"image {h}x{w} is not divisible by patch size {p}; pick a patch size dividing both")
    x = images.reshape(*lead, h // p, p, w // p, p, c)
    x = jnp.moveaxis(x, -4, -3)  # [..., H/p, W/p, p, p, C]
    return x.reshape(*lead, (h // p) * (w // p), p * p * c)


def unpatchify(patches: jax.Array, p: int, hw: tuple[int, int], channels: int) -> jax.Array:
    """Inverse of `patchify`: [..., P, p*p*C] -> [..., H, W, C]."""
    h, w = hw
    *lead, n, _ = patches.shape
    x = patches.reshape(*lead, h // p, w // p, p, p, channels)
    x = jnp.moveaxis(x, -3, -4)
    return x.reshape(*lead, h, w, channels)


def sinusoidal_embedding(t: jax.Array, dim: int, min_period: float = 4e-3, max_period: float = 4.0) -> jax.Array:
    """Sine-cosine embedding of a scalar in [0, 1] per batch element: t [...] -> [..., dim] (fp32).

    Periods span [min_period, max_period] geometrically (openpi's flow-time convention), so time in
    [0, 1] is resolved at both coarse and fine scales.
    """
    if dim % 2:
        raise ValueError(f"sinusoidal embedding dim must be even, got {dim}")
    fraction = jnp.linspace(0.0, 1.0, dim // 2, dtype=jnp.float32)
    period = min_period * (max_period / min_period) ** fraction
    angle = jnp.asarray(t, jnp.float32)[..., None] * (2.0 * jnp.pi / period)
    return jnp.concatenate([jnp.sin(angle), jnp.cos(angle)], axis=-1)


class TimeEmbedding(nn.Module):
    """Flow time t [B] -> conditioning vector [B, width]: sinusoid -> Dense -> SiLU -> Dense."""

    width: int
    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, t: jax.Array) -> jax.Array:
        e = sinusoidal_embedding(t, self.width).astype(self.dtype)
        e = nn.Dense(self.width, dtype=self.dtype, name="fc1")(e)
        return nn.Dense(self.width, dtype=self.dtype, name="fc2")(nn.silu(e))


def count_params(params: Any) -> int:
    """Number of scalar parameters in a pytree (works on `jax.eval_shape` output too)."""
    return int(sum(math.prod(x.shape) for x in jax.tree_util.tree_leaves(params)))
