"""A multi-expert Gemma-style transformer: several weight sets ("experts") that share attention per layer.

This is the π0 / π0.5 pattern (openpi's gemma.py, learned from, not copied): the token sequence is split into
contiguous groups, each group is processed by its own expert (own norms, projections and MLP, own width), but
every layer runs a single attention over the concatenated keys/values of all groups, so the groups read each
other exactly as far as the attention mask allows. All experts must therefore share depth, head count,
kv-head count and head_dim; widths and MLP sizes may differ.

An expert may run with adaptive RMSNorm (π0.5's time conditioning): its norms take a conditioning vector and
produce scale/shift/gate from it (zero-initialised, so the expert's blocks start as the identity).

Precision: parameters are fp32; matmuls run in `dtype` (bf16 on the GPU); norms, RoPE and the softmax run in
fp32 and are cast back.

Einsum axis letters: B batch, T query length, S key length, N query heads, K kv heads, G query heads per kv
head, H head_dim, D width, F MLP hidden.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

# The softmax mask value Gemma uses: far below any logit but finite, so fully masked rows stay NaN-free.
_MASK_VALUE = -2.3819763e38


@dataclasses.dataclass(frozen=True)
class GemmaConfig:
    width: int
    depth: int
    mlp_dim: int
    num_heads: int
    num_kv_heads: int
    head_dim: int

    def __post_init__(self):
        if self.num_heads % self.num_kv_heads:
            raise ValueError(
                f"GemmaConfig: num_heads ({self.num_heads}) must be a multiple of num_kv_heads ({self.num_kv_heads})"
            )


GEMMA_PRESETS: dict[str, GemmaConfig] = {
    # Test-sized: tiny widths, 2 layers, 2 heads sharing 1 kv head (exercises grouped-query attention).
    "tiny": GemmaConfig(width=32, depth=2, mlp_dim=64, num_heads=2, num_kv_heads=1, head_dim=16),
    "tiny_action": GemmaConfig(width=24, depth=2, mlp_dim=48, num_heads=2, num_kv_heads=1, head_dim=16),
    # Sim default: trains on one GPU in hours, on CPU in a smoke run.
    "small": GemmaConfig(width=256, depth=6, mlp_dim=1024, num_heads=4, num_kv_heads=1, head_dim=64),
    "small_action": GemmaConfig(width=128, depth=6, mlp_dim=512, num_heads=4, num_kv_heads=1, head_dim=64),
    # openpi's gemma_2b (PaliGemma's LM) and gemma_300m (π0's action expert).
    "gemma_2b": GemmaConfig(width=2048, depth=18, mlp_dim=16_384, num_heads=8, num_kv_heads=1, head_dim=256),
    "gemma_300m": GemmaConfig(width=1024, depth=18, mlp_dim=4096, num_heads=8, num_kv_heads=1, head_dim=256),
}


def check_compatible(configs: Sequence[GemmaConfig]) -> None:
    """Experts share attention, so everything that shapes attention must agree."""
    first = configs[0]
    for i, c in enumerate(configs[1:], start=1):
        for name in ("depth", "num_heads", "num_kv_heads", "head_dim"):
            if getattr(c, name) != getattr(first, name):
                raise ValueError(
                    f"expert {i} has {name}={getattr(c, name)} but expert 0 has {getattr(first, name)}: experts share "
                    f"attention per layer, so depth/num_heads/num_kv_heads/head_dim must be equal (width and mlp_dim "
                    f"may differ)"
                )


def _weight(module: nn.Module, name: str, shape: tuple[int, ...], in_axis, out_axis, batch_axis=()) -> jax.Array:
    init = nn.initializers.lecun_normal(in_axis=in_axis, out_axis=out_axis, batch_axis=batch_axis)
    return module.param(name, init, shape, jnp.float32)


class RMSNorm(nn.Module):
    """RMSNorm in fp32; with `adaptive`, the conditioning vector sets scale, shift and a residual gate."""

    adaptive: bool = False

    @nn.compact
    def __call__(
        self, x: jax.Array, cond: jax.Array | None = None, mod: jax.Array | None = None
    ) -> tuple[jax.Array, jax.Array | None]:
        """`mod` [B, 3 * width] (fp32): the modulation Dense's output, precomputed (`adarms_modulations`);
        when given, `cond` is not used and the Dense's weights are not read."""
        dtype = x.dtype
        xf = x.astype(jnp.float32)
        normed = xf * jax.lax.rsqrt(jnp.mean(jnp.square(xf), axis=-1, keepdims=True) + 1e-6)
        width = x.shape[-1]
        if not self.adaptive:
            scale = self.param("scale", nn.initializers.zeros_init(), (width,), jnp.float32)
            return (normed * (1.0 + scale)).astype(dtype), None
        if mod is None:
            if cond is None:
                raise ValueError("adaptive RMSNorm needs a conditioning vector (adarms_cond) for this expert; got None")
            # Zero init: scale = shift = gate = 0, so a gated block adds nothing at init (adaLN-Zero behaviour).
            mod = nn.Dense(3 * width, kernel_init=nn.initializers.zeros_init(), name="modulation", dtype=jnp.float32)(
                cond.astype(jnp.float32)
            )
        scale, shift, gate = jnp.split(mod.astype(jnp.float32)[:, None, :], 3, axis=-1)
        return (normed * (1.0 + scale) + shift).astype(dtype), gate.astype(dtype)


def apply_rope(x: jax.Array, positions: jax.Array, max_wavelength: float = 10_000.0) -> jax.Array:
    """Rotary embedding of x [B, T, heads, H] at integer positions [B, T] (computed in fp32)."""
    half = x.shape[-1] // 2
    inv_freq = max_wavelength ** (-jnp.arange(half, dtype=jnp.float32) * 2.0 / x.shape[-1])
    angles = positions.astype(jnp.float32)[..., None, None] * inv_freq  # [B, T, 1, half]
    sin, cos = jnp.sin(angles), jnp.cos(angles)
    x1, x2 = jnp.split(x.astype(jnp.float32), 2, axis=-1)
    return jnp.concatenate([x1 * cos - x2 * sin, x2 * cos + x1 * sin], axis=-1).astype(x.dtype)


class Attention(nn.Module):
    """One attention over the concatenation of all present experts' tokens; per-expert projections.

    `fused`: the inference layout's projection weights (`fuse_projection_params`): per expert one
    `qkv_fused` [width, (num_heads + 2 * num_kv_heads) * head_dim] matrix, so q, k and v come from one matmul
    whose weight needs no transpose. The training layout's `q_einsum` [N, D, H] and `kv_einsum` [2, K, D, H]
    contract over a middle axis, which XLA:GPU transposes (a copy of the weight) before every matmul.
    `impl`: "xla" (einsums and a softmax, any backend) or "cudnn" (jax.nn.dot_product_attention's cuDNN flash
    attention: one kernel instead of about ten at batch 1; NVIDIA GPUs with bf16/fp16 only)."""

    configs: Sequence[GemmaConfig]
    dtype: Any = jnp.float32
    fused: bool = False
    impl: str = "xla"

    def _project(self, x, cfg: GemmaConfig, i: int):
        if self.fused:
            n, kh, h = cfg.num_heads * cfg.head_dim, cfg.num_kv_heads * cfg.head_dim, cfg.head_dim
            w = _weight(self, _name("qkv_fused", i), (cfg.width, n + 2 * kh), 0, 1)
            y = x @ w.astype(self.dtype)
            split = lambda a, heads: a.reshape(a.shape[:-1] + (heads, h))
            return (
                split(y[..., :n], cfg.num_heads),
                split(y[..., n : n + kh], cfg.num_kv_heads),
                split(y[..., n + kh :], cfg.num_kv_heads),
            )
        wq = _weight(self, _name("q_einsum", i), (cfg.num_heads, cfg.width, cfg.head_dim), -2, -1, (0,))
        wkv = _weight(self, _name("kv_einsum", i), (2, cfg.num_kv_heads, cfg.width, cfg.head_dim), -2, -1, (0, 1))
        k, v = jnp.einsum("BSD,CKDH->CBSKH", x, wkv.astype(self.dtype))
        return jnp.einsum("BTD,NDH->BTNH", x, wq.astype(self.dtype)), k, v

    @nn.compact
    def __call__(self, xs, positions, attn_mask, kv_cache):
        c0 = self.configs[0]
        qs, ks, vs = [], [], []
        for i, (x, cfg) in enumerate(zip(xs, self.configs)):
            if x is None:
                continue
            q, k, v = self._project(x, cfg, i)
            qs.append(q)
            ks.append(k)
            vs.append(v)
        q, k, v = (jnp.concatenate(parts, axis=1) for parts in (qs, ks, vs))
        q = apply_rope(q, positions) * jnp.asarray(c0.head_dim**-0.5, self.dtype)
        k = apply_rope(k, positions)
        if kv_cache is not None:
            cache_k, cache_v = kv_cache
            k = jnp.concatenate([cache_k.astype(k.dtype), k], axis=1)
            v = jnp.concatenate([cache_v.astype(v.dtype), v], axis=1)
        b, t = q.shape[:2]
        if attn_mask.shape != (b, 1, t, k.shape[1]):
            raise ValueError(
                f"attention mask has shape {attn_mask.shape}, expected {(b, 1, t, k.shape[1])} for {t} queries over "
                f"{k.shape[1]} keys (cached + new)"
            )
        if self.impl == "cudnn":
            # q is already scaled; the mask [B, 1, T, S] broadcasts over heads; grouped kv heads are native.
            try:
                encoded = jax.nn.dot_product_attention(q, k, v, mask=attn_mask, scale=1.0, implementation="cudnn")
            except (RuntimeError, NotImplementedError) as e:
                raise RuntimeError(
                    f"attention_impl='cudnn' (cuDNN flash attention) cannot run here: {str(e).rstrip('.')}. It needs an NVIDIA GPU "
                    f"with cuDNN, bf16/fp16 compute and head_dim <= 256; use attention_impl='xla' (the default)"
                ) from e
        elif self.impl == "xla":
            q = q.reshape(b, t, c0.num_kv_heads, c0.num_heads // c0.num_kv_heads, c0.head_dim)
            logits = jnp.einsum("BTKGH,BSKH->BKGTS", q, k, preferred_element_type=jnp.float32)
            logits = jnp.where(attn_mask[:, :, None, :, :], logits, _MASK_VALUE)
            probs = jax.nn.softmax(logits, axis=-1).astype(self.dtype)
            encoded = jnp.einsum("BKGTS,BSKH->BTKGH", probs, v).reshape(b, t, c0.num_heads, c0.head_dim)
        else:
            raise ValueError(f"attention impl must be 'xla' or 'cudnn', got {self.impl!r}")

        outs, start = [], 0
        for i, (x, cfg) in enumerate(zip(xs, self.configs)):
            if x is None:
                outs.append(None)
                continue
            end = start + x.shape[1]
            wo = _weight(self, _name("attn_vec_einsum", i), (cfg.num_heads, cfg.head_dim, cfg.width), (-3, -2), -1)
            outs.append(jnp.einsum("BTNH,NHD->BTD", encoded[:, start:end], wo.astype(self.dtype)))
            start = end
        return outs, (k, v)


class FeedForward(nn.Module):
    """Gemma's GeGLU MLP. `fused`: the inference layout's `gating_fused` [width, 2 * hidden] (both input
    projections side by side, one matmul) instead of `gating_einsum` [2, width, hidden], whose two halves
    XLA:GPU copies out before their matmuls (at pi05 64 MB each per VLM layer)."""

    hidden_dim: int
    dtype: Any = jnp.float32
    fused: bool = False

    @nn.compact
    def __call__(self, x):
        width = x.shape[-1]
        w_out = _weight(self, "linear", (self.hidden_dim, width), -2, -1).astype(self.dtype)
        if self.fused:
            y = x @ _weight(self, "gating_fused", (width, 2 * self.hidden_dim), 0, 1).astype(self.dtype)
            hidden = nn.gelu(y[..., : self.hidden_dim]) * y[..., self.hidden_dim :]
        else:
            w_in = _weight(self, "gating_einsum", (2, width, self.hidden_dim), -2, -1, (0,)).astype(self.dtype)
            hidden = nn.gelu(x @ w_in[0]) * (x @ w_in[1])
        return hidden @ w_out


def _gated_residual(x, y, gate):
    return x + y if gate is None else x + y * gate


class Block(nn.Module):
    configs: Sequence[GemmaConfig]
    adaptive: Sequence[bool]
    dtype: Any = jnp.float32
    fused: bool = False
    attention_impl: str = "xla"

    @nn.compact
    def __call__(self, xs, kv_cache, positions, attn_mask, adarms_cond, adarms_mod):
        normed, gates = [], []
        mods = [m if m is not None else {"attn": None, "ffw": None} for m in adarms_mod]
        for i, x in enumerate(xs):
            if x is None:
                normed.append(None)
                gates.append(None)
                continue
            n, g = RMSNorm(self.adaptive[i], name=_name("pre_attention_norm", i))(x, adarms_cond[i], mods[i]["attn"])
            normed.append(n)
            gates.append(g)
        attn_out, kv_cache = Attention(self.configs, self.dtype, self.fused, self.attention_impl, name="attn")(
            normed, positions, attn_mask, kv_cache
        )
        xs = [None if x is None else _gated_residual(x, y, g) for x, y, g in zip(xs, attn_out, gates)]

        out = []
        for i, (x, cfg) in enumerate(zip(xs, self.configs)):
            if x is None:
                out.append(None)
                continue
            n, g = RMSNorm(self.adaptive[i], name=_name("pre_ffw_norm", i))(x, adarms_cond[i], mods[i]["ffw"])
            y = FeedForward(cfg.mlp_dim, self.dtype, self.fused, name=_name("mlp", i))(n)
            out.append(_gated_residual(x, y, g))
        return out, kv_cache


class MultiExpertTransformer(nn.Module):
    """`depth` shared-attention blocks over a list of per-expert token groups, scanned over layers.

    Call with `xs`: one [B, T_i, width_i] array per expert, or None to skip that expert (e.g. the action
    expert while filling the prefix cache, or the VLM expert while denoising from the cache). Tokens are
    ordered expert 0's group first. Returns (per-expert final-normed outputs, kv_cache) where kv_cache =
    (k, v), each [depth, B, S, num_kv_heads, head_dim], covering the cached plus new keys.
    """

    configs: Sequence[GemmaConfig]
    adaptive: Sequence[bool]  # per expert: use adaptive RMSNorm conditioned on adarms_cond
    dtype: Any = jnp.float32
    remat: bool = False  # rematerialise each block in the backward pass (saves activation memory at pi05 size)
    unroll: int = 1  # scan unroll over layers (same parameters; see BackboneConfig.layer_unroll)
    # Inference layout: one parameter set per layer ("layers_0", "layers_1", ...) instead of arrays stacked
    # over layers ("layers", what training and checkpoints use; `unstack_layer_params` converts). A stacked
    # array is sliced per layer at every call, and XLA:GPU copies each slice before its matmul: at batch 1
    # those copies are a large share of an action-expert step. kv_cache is then
    # a pair of per-layer tuples, (k_0..k_{depth-1}), (v_0..), not stacked arrays.
    per_layer: bool = False
    # Inference layout's fused projection weights (see Attention, FeedForward; `fuse_projection_params`
    # converts). Only with `per_layer`: the converter works on one layer's params.
    fused_projections: bool = False
    attention_impl: str = "xla"  # "xla" | "cudnn" (see Attention)

    @nn.compact
    def __call__(self, xs, positions, attn_mask, adarms_cond=None, kv_cache=None, adarms_mod=None):
        """`adarms_mod`: per expert None or `adarms_modulations(...)`'s dict for this call (one condition),
        used instead of computing the adaptive norms' modulations from `adarms_cond`."""
        check_compatible(self.configs)
        if self.fused_projections and not self.per_layer:
            raise ValueError(
                "fused_projections needs per_layer=True (the inference layout; inference.per_layer_inference "
                "converts a trained model's params to it)"
            )
        if len(xs) != len(self.configs):
            raise ValueError(f"got {len(xs)} token groups for {len(self.configs)} experts; pass None for absent ones")
        adarms_cond = list(adarms_cond) if adarms_cond is not None else [None] * len(self.configs)
        adarms_mod = list(adarms_mod) if adarms_mod is not None else [None] * len(self.configs)
        layer_mod = [None if m is None else {"attn": m["attn"], "ffw": m["ffw"]} for m in adarms_mod]
        xs = [None if x is None else x.astype(self.dtype) for x in xs]
        if attn_mask.ndim == 3:
            attn_mask = attn_mask[:, None]
        block = Block
        if self.remat:
            block = nn.remat(Block, prevent_cse=False, policy=jax.checkpoint_policies.nothing_saveable)
        if self.per_layer:
            xs, kv_cache = self._per_layer(block, xs, kv_cache, positions, attn_mask, adarms_cond, layer_mod)
            return self._final_norms(xs, adarms_cond, adarms_mod), kv_cache
        layers = nn.scan(
            block,
            variable_axes={"params": 0},
            split_rngs={"params": True},
            in_axes=(0, nn.broadcast, nn.broadcast, nn.broadcast, 0),
            length=self.configs[0].depth,
            unroll=min(self.unroll, self.configs[0].depth),
        )(self.configs, tuple(self.adaptive), self.dtype, False, self.attention_impl, name="layers")
        xs, kv_cache = layers(xs, kv_cache, positions, attn_mask, adarms_cond, layer_mod)
        return self._final_norms(xs, adarms_cond, adarms_mod), kv_cache

    def _per_layer(self, block, xs, kv_cache, positions, attn_mask, adarms_cond, layer_mod):
        depth = self.configs[0].depth
        if kv_cache is not None and not (isinstance(kv_cache[0], (tuple, list)) and len(kv_cache[0]) == depth):
            raise ValueError(
                "per-layer transformer: kv_cache must be (k per layer, v per layer) as this layout's "
                "encode_context returns it, not stacked arrays"
            )
        ks, vs = [], []
        for i in range(depth):
            cache_i = None if kv_cache is None else (kv_cache[0][i], kv_cache[1][i])
            mod_i = [None if m is None else {"attn": m["attn"][i], "ffw": m["ffw"][i]} for m in layer_mod]
            xs, (k, v) = block(
                self.configs,
                tuple(self.adaptive),
                self.dtype,
                self.fused_projections,
                self.attention_impl,
                name=f"layers_{i}",
            )(xs, cache_i, positions, attn_mask, adarms_cond, mod_i)
            ks.append(k)
            vs.append(v)
        return xs, (tuple(ks), tuple(vs))

    def _final_norms(self, xs, adarms_cond, adarms_mod):
        outs = []
        for i, x in enumerate(xs):
            if x is None:
                outs.append(None)
                continue
            n, _ = RMSNorm(self.adaptive[i], name=_name("final_norm", i))(
                x, adarms_cond[i], None if adarms_mod[i] is None else adarms_mod[i]["final"]
            )
            outs.append(n)
        return outs


def unstack_layer_params(module_params, key: str = "layers") -> dict:
    """A module's params with the layer-stacked `key` subtree (nn.scan's layout) split into "<key>_0" ..
    "<key>_{depth-1}" (the per-layer layout; every other entry unchanged). Done once, at load time."""
    if key not in module_params:
        raise ValueError(f"no stacked {key!r} entry to split; these params have {sorted(module_params)}")
    stacked = module_params[key]
    depth = jax.tree_util.tree_leaves(stacked)[0].shape[0]
    out = {k: v for k, v in module_params.items() if k != key}
    for i in range(depth):
        out[f"{key}_{i}"] = jax.tree_util.tree_map(lambda x, i=i: x[i], stacked)
    return out


def fuse_projection_params(layer_params) -> dict:
    """One layer's params (the per-layer layout's `layers_<i>`) with every expert's `q_einsum` [N, D, H] and
    `kv_einsum` [2, K, D, H] replaced by `qkv_fused` [D, (N + 2K) * H] (columns: q heads, then k, then v),
    and every `gating_einsum` [2, D, F] by `gating_fused` [D, 2F] (gate half first): the weights the
    `fused` Attention and FeedForward read, with the same products. Done once, at load time."""
    out = {k: v for k, v in layer_params.items()}
    attn = dict(out["attn"])
    for key in [k for k in attn if k.startswith("q_einsum")]:
        suffix = key[len("q_einsum") :]
        wq, wkv = attn.pop(key), attn.pop("kv_einsum" + suffix)
        n, d, h = wq.shape
        two, kh = wkv.shape[:2]
        attn["qkv_fused" + suffix] = jnp.concatenate(
            [jnp.transpose(wq, (1, 0, 2)).reshape(d, n * h), jnp.transpose(wkv, (2, 0, 1, 3)).reshape(d, two * kh * h)],
            axis=1,
        )
    out["attn"] = attn
    for key in [k for k in out if k == "mlp" or k.startswith("mlp_")]:
        mlp = dict(out[key])
        w = mlp.pop("gating_einsum")
        two, d, f = w.shape
        mlp["gating_fused"] = jnp.transpose(w, (1, 0, 2)).reshape(d, two * f)
        out[key] = mlp
    return out


def adarms_modulations(transformer_params, cond: jax.Array, expert: int) -> dict:
    """The modulations that expert `expert`'s adaptive RMSNorms compute from `cond` [..., width], for every
    layer at once, read from the MultiExpertTransformer's params: {"attn": [depth, ..., 3 * width],
    "ffw": [depth, ..., 3 * width], "final": [..., 3 * width]} (fp32).

    They depend on the flow time alone, so the sampler computes those of all its Euler steps in one matmul
    per norm (`cond` [steps, B, width]) and passes each step's slice as `adarms_mod`, instead of reading the
    modulation weights (at pi05 0.11 B fp32 values) again in every step."""
    c = jnp.asarray(cond, jnp.float32)
    lead = (1,) * (c.ndim - 1)

    def per_layer(name):
        if "layers" in transformer_params:  # stacked: one einsum over every layer
            p = transformer_params["layers"][_name(name, expert)]["modulation"]
            k, b = p["kernel"], p["bias"]  # [depth, width, 3 * width], [depth, 3 * width]
            return jnp.einsum("...w,lwo->l...o", c, k) + b.reshape(b.shape[:1] + lead + b.shape[1:])
        depth = sum(1 for key in transformer_params if key.startswith("layers_"))
        mods = [transformer_params[f"layers_{i}"][_name(name, expert)]["modulation"] for i in range(depth)]
        return jnp.stack([c @ p["kernel"] + p["bias"] for p in mods])

    final = transformer_params[_name("final_norm", expert)]["modulation"]
    return {
        "attn": per_layer("pre_attention_norm"),
        "ffw": per_layer("pre_ffw_norm"),
        "final": c @ final["kernel"] + final["bias"],
    }


class Embedder(nn.Module):
    """Token-id embedding scaled by sqrt(width), as Gemma does."""

    vocab_size: int
    width: int
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, ids: jax.Array) -> jax.Array:
        table = self.param("input_embedding", nn.initializers.normal(), (self.vocab_size, self.width), jnp.float32)
        return (jnp.take(table, ids, axis=0) * jnp.sqrt(float(self.width))).astype(self.dtype)


def _name(name: str, i: int) -> str:
    # Expert 0 keeps the plain names (so a PaliGemma checkpoint's layout maps onto it); others get a suffix.
    return name if i == 0 else f"{name}_{i}"
