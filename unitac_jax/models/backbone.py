"""The π0.5-style backbone with UniTacVLA's unified tactile query tokens.

Token sequence (see masks.py for who sees whom):

    prefix  = [ camera tokens (both cameras) | instruction ids | discretised state | tactile | soft prompt ]
    queries = 16 × K learnable unified tactile tokens (16 per future tactile step)
    actions = H noisy action tokens (the flow-matching chunk)

The VLM expert (expert 0) processes prefix + queries; the action expert (expert 1: same depth and head_dim,
its own, smaller weights) processes the action tokens with adaptive RMSNorm conditioned on the flow time
(π0.5). Both share one attention per layer (gemma.MultiExpertTransformer).

State (π0.5): the normalised proprio vector, each entry clipped to [-1, 1] and cut into `state_bins` equal
bins, is written as tokens whose ids sit after the text vocabulary in the one embedding table.

Inputs are a `BackboneInputs` dict (all batch-first):
    images       uint8 [B, 2, H, W, 3]      both cameras (schema.CAMERAS order)
    text_ids     int32 [B, L]               instruction ids (SimTokenizer vocabulary)
    text_mask    bool  [B, L]               True for real tokens, False for padding
    proprio      f32   [B, PROPRIO_DIM]     normalised joint state
    tactile      f32   [B, Nt, F] | None    tactile features (projected to width here), e.g. VMAE patch latents
    tactile_mask bool  [B, Nt]    | None    False hides a token from everyone (TacVLA's contact gate)
    soft_prompt  f32   [B, Ns, D] | None    tokens already at VLM width (TacMamba's history prompt)
"""

from __future__ import annotations

import dataclasses
from typing import Literal, Mapping

import flax.linen as nn
import jax
import jax.numpy as jnp

from unitac_jax.models import masks
from unitac_jax.models.gemma import GEMMA_PRESETS, Embedder, GemmaConfig, MultiExpertTransformer, check_compatible
from unitac_jax.models.layers import resolve_dtype, sinusoidal_embedding
from unitac_jax.models.siglip import SIGLIP_PRESETS, SigLIP, SigLIPConfig
from unitac_jax.schema import ACTION_DIM, ACTION_HORIZON, PROPRIO_DIM, TACTILE_HORIZON

BackboneInputs = Mapping[str, jax.Array | None]


@dataclasses.dataclass(frozen=True)
class BackboneConfig:
    vlm: GemmaConfig = GEMMA_PRESETS["small"]
    action_expert: GemmaConfig = GEMMA_PRESETS["small_action"]
    vision: SigLIPConfig = SIGLIP_PRESETS["small"]
    text_vocab_size: int = 512  # must cover the instruction tokenizer's ids
    state_bins: int = 256  # π0.5 discretises each normalised proprio entry into 256 bins
    state_dim: int = PROPRIO_DIM
    use_state_tokens: bool = True
    queries_per_step: int = 16  # paper: 16 unified tactile tokens per future step
    tactile_horizon: int = TACTILE_HORIZON  # K future steps (paper: 12)
    use_queries: bool = True  # False: no unified tactile tokens (vision-only π0.5, TacVLA)
    action_horizon: int = ACTION_HORIZON
    action_dim: int = ACTION_DIM
    dtype: Literal["float32", "bfloat16"] = "float32"  # compute dtype; params stay fp32
    remat: bool = False  # rematerialise transformer blocks in the backward pass
    # Unroll of the scan over transformer layers (1: a loop; depth: straight-line code). The parameter tree
    # is the same either way; at batch-1 inference a loop's per-layer overhead can dominate (bench_models).
    layer_unroll: int = 1
    # Inference layout of the transformer's and the SigLIP tower's parameters: one set per layer instead of
    # arrays stacked over layers (see gemma.MultiExpertTransformer.per_layer; `inference.per_layer_inference`
    # converts a stacked model's params and config). Training and checkpoints keep the stacked layout.
    per_layer_params: bool = False
    # With per_layer_params: the projections that read one input as several matmuls (q/k/v, the GeGLU's two
    # input halves, SigLIP's q/k/v) as one matmul over side-by-side weights that need no transpose at call time
    # (gemma.fuse_projection_params, siglip.fuse_attention_params; `inference.per_layer_inference` converts).
    fused_projections: bool = False
    # The transformer's attention kernel: "xla" (einsums and a softmax, every backend) or "cudnn" (cuDNN flash
    # attention, NVIDIA GPUs and bf16 only; an inference option, see gemma.Attention).
    attention_impl: Literal["xla", "cudnn"] = "xla"
    # Inference: the sampler pads the cached context with masked keys so that cache + action tokens is a
    # multiple of this (1: no padding). XLA:GPU pads a bf16 matmul's odd dimensions itself, inside every
    # Euler step and layer (pi05: 864 cached + 17 action keys = 881); padding once per chunk may save those pad kernels.
    kv_cache_align: int = 1
    # Inference: unroll of the action flow's Euler loop (1: a while loop; the step count: straight-line code,
    # no loop-carried buffers or per-iteration thunks).
    flow_unroll: int = 1

    def __post_init__(self):
        check_compatible([self.vlm, self.action_expert])
        if self.fused_projections and not self.per_layer_params:
            raise ValueError(
                "BackboneConfig.fused_projections needs per_layer_params=True (both are the inference "
                "layout that inference.per_layer_inference converts a trained model's params to)"
            )
        if self.attention_impl not in ("xla", "cudnn"):
            raise ValueError(f"BackboneConfig.attention_impl must be 'xla' or 'cudnn', got {self.attention_impl!r}")
        for name in (
            "state_bins",
            "queries_per_step",
            "tactile_horizon",
            "action_horizon",
            "action_dim",
            "layer_unroll",
            "kv_cache_align",
            "flow_unroll",
        ):
            if getattr(self, name) < 1:
                raise ValueError(f"BackboneConfig.{name} must be >= 1, got {getattr(self, name)}")

    @property
    def num_queries(self) -> int:
        return self.queries_per_step * self.tactile_horizon if self.use_queries else 0


def discretize_state(state: jax.Array, bins: int) -> jax.Array:
    """Normalised state [B, S] (≈[-1, 1]) -> bin indices int32 [B, S] in [0, bins)."""
    idx = jnp.floor((jnp.clip(state.astype(jnp.float32), -1.0, 1.0) + 1.0) * 0.5 * bins)
    return jnp.clip(idx, 0, bins - 1).astype(jnp.int32)


def _require(inputs: BackboneInputs, key: str, ndim: int) -> jax.Array:
    if key not in inputs or inputs[key] is None:
        raise ValueError(
            f"backbone inputs are missing {key!r}; got keys {sorted(k for k, v in inputs.items() if v is not None)}"
        )
    x = inputs[key]
    if x.ndim != ndim:
        raise ValueError(f"backbone input {key!r} must have {ndim} dims (batch first), got shape {x.shape}")
    return x


class Backbone(nn.Module):
    cfg: BackboneConfig

    def setup(self):
        c = self.cfg
        dtype = resolve_dtype(c.dtype)
        self.image_encoder = SigLIP(
            c.vision, c.vlm.width, dtype, per_layer=c.per_layer_params, fused=c.fused_projections
        )
        self.embedder = Embedder(c.text_vocab_size + c.state_bins, c.vlm.width, dtype)
        self.tactile_in_proj = nn.Dense(c.vlm.width, dtype=dtype)
        if c.use_queries:
            self.tactile_queries = self.param(
                "tactile_queries", nn.initializers.normal(0.02), (c.num_queries, c.vlm.width), jnp.float32
            )
        self.transformer = MultiExpertTransformer(
            (c.vlm, c.action_expert),
            adaptive=(False, True),
            dtype=dtype,
            remat=c.remat,
            unroll=c.layer_unroll,
            per_layer=c.per_layer_params,
            fused_projections=c.fused_projections,
            attention_impl=c.attention_impl,
        )
        self.action_in_proj = nn.Dense(c.action_expert.width, dtype=dtype)
        self.time_mlp_in = nn.Dense(c.action_expert.width, dtype=jnp.float32)
        self.time_mlp_out = nn.Dense(c.action_expert.width, dtype=jnp.float32)
        self.action_out_proj = nn.Dense(c.action_dim, dtype=jnp.float32)

    # ---- embedding -------------------------------------------------------------------------------------------
    def embed_prefix(self, inputs: BackboneInputs):
        """-> tokens [B, Np, D], input_mask bool [B, Np]."""
        c = self.cfg
        images = _require(inputs, "images", 5)
        b = images.shape[0]
        tokens = [self.image_encoder(images).reshape(b, -1, c.vlm.width)]
        masks_ = [jnp.ones(tokens[0].shape[:2], bool)]

        text_ids = _require(inputs, "text_ids", 2)
        if not jnp.issubdtype(text_ids.dtype, jnp.integer):
            raise ValueError(f"text_ids must be integer token ids, got dtype {text_ids.dtype}")
        text_mask = inputs.get("text_mask")
        text_mask = jnp.ones(text_ids.shape, bool) if text_mask is None else text_mask.astype(bool)
        tokens.append(self.embedder(jnp.clip(text_ids, 0, c.text_vocab_size - 1)))
        masks_.append(text_mask)

        if c.use_state_tokens:
            proprio = _require(inputs, "proprio", 2)
            if proprio.shape[-1] != c.state_dim:
                raise ValueError(f"proprio has {proprio.shape[-1]} entries, BackboneConfig.state_dim is {c.state_dim}")
            tokens.append(self.embedder(c.text_vocab_size + discretize_state(proprio, c.state_bins)))
            masks_.append(jnp.ones(proprio.shape, bool))

        tactile = inputs.get("tactile")
        if tactile is not None:
            if tactile.ndim != 3:
                raise ValueError(f"backbone input 'tactile' must be [B, Nt, F], got shape {tactile.shape}")
            tokens.append(self.tactile_in_proj(tactile))
            tmask = inputs.get("tactile_mask")
            masks_.append(
                jnp.ones(tactile.shape[:2], bool)
                if tmask is None
                else jnp.broadcast_to(tmask.astype(bool), tactile.shape[:2])
            )

        soft = inputs.get("soft_prompt")
        if soft is not None:
            if soft.ndim != 3 or soft.shape[-1] != c.vlm.width:
                raise ValueError(f"soft_prompt must be [B, Ns, {c.vlm.width}] (VLM width), got {soft.shape}")
            tokens.append(soft)
            masks_.append(jnp.ones(soft.shape[:2], bool))

        dtype = resolve_dtype(c.dtype)
        return jnp.concatenate([t.astype(dtype) for t in tokens], axis=1), jnp.concatenate(masks_, axis=1)

    def embed_context(self, inputs: BackboneInputs):
        """Prefix followed by the unified tactile queries: tokens [B, Nc, D], input_mask [B, Nc], ar [Nc]."""
        tokens, mask = self.embed_prefix(inputs)
        n_prefix = tokens.shape[1]
        nq = self.cfg.num_queries
        if nq:
            q = jnp.broadcast_to(self.tactile_queries.astype(tokens.dtype), (tokens.shape[0], nq, tokens.shape[-1]))
            tokens = jnp.concatenate([tokens, q], axis=1)
            mask = jnp.concatenate([mask, jnp.ones((tokens.shape[0], nq), bool)], axis=1)
        ar = masks.sequence_ar(n_prefix, nq, 0)
        return tokens, mask, ar

    def embed_suffix(self, noisy_actions: jax.Array, t: jax.Array):
        """Action tokens [B, H, Da] and the adaptive-RMSNorm condition [B, Da] from the flow time t [B]."""
        c = self.cfg
        if noisy_actions.shape[1:] != (c.action_horizon, c.action_dim):
            raise ValueError(
                f"noisy actions must be [B, {c.action_horizon}, {c.action_dim}] (action_horizon, action_dim), got "
                f"{noisy_actions.shape}"
            )
        tokens = self.action_in_proj(noisy_actions.astype(resolve_dtype(c.dtype)))
        return tokens, self.time_condition(jnp.broadcast_to(jnp.asarray(t, jnp.float32), noisy_actions.shape[:1]))

    def time_condition(self, t: jax.Array) -> jax.Array:
        """The adaptive-RMSNorm condition [..., Da] (fp32) of flow times t [...]."""
        cond = sinusoidal_embedding(
            jnp.asarray(t, jnp.float32), self.cfg.action_expert.width, min_period=4e-3, max_period=4.0
        )
        return nn.swish(self.time_mlp_out(nn.swish(self.time_mlp_in(cond))))

    # ---- forward passes --------------------------------------------------------------------------------------
    def __call__(self, inputs: BackboneInputs, noisy_actions: jax.Array, t: jax.Array):
        """Training pass over the whole sequence at once.

        Returns dict(velocity [B, H, A] fp32, queries [B, K, 16, D] or None, context [B, Nc, D],
        context_mask [B, Nc]).
        """
        ctx, ctx_mask, ctx_ar = self.embed_context(inputs)
        act, cond = self.embed_suffix(noisy_actions, t)
        act_mask = jnp.ones(act.shape[:2], bool)
        ar = jnp.concatenate([jnp.asarray(ctx_ar), jnp.asarray(masks.block_ar(act.shape[1], True))])
        input_mask = jnp.concatenate([ctx_mask, act_mask], axis=1)
        attn = masks.make_attn_mask(input_mask, ar)
        (ctx_out, act_out), _ = self.transformer(
            [ctx, act], masks.positions_from_mask(input_mask), attn, adarms_cond=[None, cond]
        )
        return dict(
            velocity=self.action_out_proj(act_out).astype(jnp.float32),
            queries=self._queries_out(ctx_out),
            context=ctx_out,
            context_mask=ctx_mask,
        )

    def encode_context(self, inputs: BackboneInputs):
        """Run prefix + queries once through the VLM expert; returns what denoising needs.

        -> dict(kv_cache=(k, v) [depth, B, Nc, Kv, Hd], context_mask [B, Nc], queries, context).
        """
        ctx, ctx_mask, ctx_ar = self.embed_context(inputs)
        attn = masks.make_attn_mask(ctx_mask, ctx_ar)
        (ctx_out, _), kv_cache = self.transformer([ctx, None], masks.positions_from_mask(ctx_mask), attn)
        return dict(kv_cache=kv_cache, context_mask=ctx_mask, queries=self._queries_out(ctx_out), context=ctx_out)

    def velocity_from_cache(
        self, kv_cache, context_mask: jax.Array, noisy_actions: jax.Array, t: jax.Array, adarms_mod=None
    ):
        """One action-expert pass against the cached context: velocity [B, H, A] (fp32). `adarms_mod`: the
        action expert's norm modulations at t, precomputed (gemma.adarms_modulations); else computed from t."""
        act, cond = self.embed_suffix(noisy_actions, t)
        act_mask = jnp.ones(act.shape[:2], bool)
        attn = masks.suffix_attn_mask(context_mask, act_mask, masks.block_ar(act.shape[1], True))
        positions = masks.positions_from_mask(act_mask, offset=jnp.sum(context_mask.astype(jnp.int32), axis=1))
        (_, act_out), _ = self.transformer(
            [None, act], positions, attn, adarms_cond=[None, cond], kv_cache=kv_cache, adarms_mod=[None, adarms_mod]
        )
        return self.action_out_proj(act_out).astype(jnp.float32)

    def _queries_out(self, ctx_out: jax.Array) -> jax.Array | None:
        c = self.cfg
        if not c.num_queries:
            return None
        q = ctx_out[:, ctx_out.shape[1] - c.num_queries :]
        return q.reshape(q.shape[0], c.tactile_horizon, c.queries_per_step, q.shape[-1])
