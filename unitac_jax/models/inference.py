"""Inference entry points: jittable, batch-first, `cfg` static (configs are frozen, hashable dataclasses).

- `sample_actions`: the prefix (cameras, instruction, state, tactile) and the unified queries run once
  through the VLM expert and their keys/values are cached; then `num_steps` (10) Euler steps of the flow
  from noise (t = 1) to actions (t = 0) run the action expert alone against that cache.
- `predict_tactile`: coarse per-step latents, the T-CoT text (greedy, from the query-token prefix) and the
  fine DiT's spatial latents sampled with 10 Euler steps conditioned on both.
- `infer_chunk`: both of the above from one context pass (what the 2 Hz loop calls).
- `controller_step`: the 30 Hz correction of one action of the current chunk.

`obs` is the schema's observation dict (images uint8 [B, 2, H, W, 3], tactile f32 [B, 2, Ht, Wt, 3],
proprio f32 [B, 16], normalised); `instruction` is {"ids": int32 [B, L], "mask": bool [B, L]}; `extras`
holds what some variants need: "contact" (TacVLA), "tactile_history" (TacMamba).
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any, Mapping

import jax
import jax.numpy as jnp

from unitac_jax.models import flow
from unitac_jax.models.bridge import tactile_force_estimate
from unitac_jax.models.gemma import adarms_modulations, fuse_projection_params, unstack_layer_params
from unitac_jax.models.layers import fuse_block_params, resolve_dtype
from unitac_jax.models.qwen3 import Qwen3, generate
from unitac_jax.models.siglip import fuse_attention_params
from unitac_jax.models.unitac import UniTacVLA, UniTacVLAConfig


def _batch(obs: Mapping[str, jax.Array], instruction: Mapping[str, jax.Array], extras: Mapping[str, Any] | None):
    return {"obs": obs, "instruction": instruction, **(extras or {})}


def _action_noise(cfg: UniTacVLAConfig, rng: jax.Array, batch_size: int) -> jax.Array:
    return jax.random.normal(rng, (batch_size, cfg.backbone.action_horizon, cfg.backbone.action_dim), jnp.float32)


def align_kv_cache(kv_cache, context_mask: jax.Array, suffix_len: int, multiple: int):
    """(kv_cache, context_mask) with masked zero keys/values appended to the context so that its length plus
    `suffix_len` is a multiple of `multiple` (BackboneConfig.kv_cache_align). Either kv_cache layout (stacked
    [depth, B, S, K, H] arrays or per-layer tuples of [B, S, K, H]): S is the third axis from the end. The
    suffix's positions count the mask's True entries, so they do not move; the padded keys are masked."""
    extra = (-(context_mask.shape[1] + suffix_len)) % multiple
    if extra == 0:
        return kv_cache, context_mask
    pad = lambda x: jnp.pad(x, [(0, 0)] * (x.ndim - 3) + [(0, extra), (0, 0), (0, 0)])
    return jax.tree_util.tree_map(pad, kv_cache), jnp.pad(context_mask, [(0, 0), (0, extra)])


def _sample_from_context(
    params,
    cfg: UniTacVLAConfig,
    ctx,
    noise: jax.Array,
    num_steps: int,
    unroll: bool | int | None = None,
    guide: Mapping[str, Any] | None = None,
) -> jax.Array:
    """`unroll` of the Euler loop; None: the config's (BackboneConfig.flow_unroll). `guide`: see
    `guided_velocity` (real-time chunking's inpainting of the rows that overlap the previous chunk)."""
    model = UniTacVLA(cfg)
    unroll = cfg.backbone.flow_unroll if unroll is None else unroll
    kv_cache, context_mask = align_kv_cache(
        ctx["kv_cache"], ctx["context_mask"], noise.shape[1], cfg.backbone.kv_cache_align
    )
    # The action expert's adaptive-norm modulations depend on the flow time alone: those of all the Euler steps
    # come from one matmul per norm here, not from re-reading the modulation weights in every step.
    times = jnp.broadcast_to(flow.euler_times(num_steps)[:, None], (num_steps, noise.shape[0]))
    cond = model.apply(params, times, method=UniTacVLA.action_time_condition)  # [steps, B, Da]
    table = adarms_modulations(params["params"]["backbone"]["transformer"], cond, expert=1)

    def velocity(x, t, i):
        mod = {"attn": table["attn"][:, i], "ffw": table["ffw"][:, i], "final": table["final"][i]}
        return model.apply(params, kv_cache, context_mask, x, t, mod, method=UniTacVLA.action_velocity)

    if guide is not None:
        velocity = guided_velocity(velocity, guide["target"], guide["weights"], guide["max_guidance"])
    return flow.euler_sample(velocity, noise, num_steps, unroll=unroll, pass_step=True)


def guided_velocity(velocity, target: jax.Array, weights: jax.Array, max_guidance: float):
    """Real-time chunking's guidance (Black et al. 2025, pseudo-inverse guidance on the flow's velocity): the
    velocity `velocity(x, t, i)` plus a pull of the chunk's denoised estimate toward `target` [B, H, A] on the
    rows `weights` [B, H] (or [H]) weight, so the new chunk agrees with the previous one where they overlap.

    Here x_t = t * noise + (1 - t) * actions and v ≈ noise - actions, so the denoised estimate is x - t v; its
    weighted error to the target, pulled back through d(x - t v)/dx (one VJP), is the direction that moves the
    estimate toward the target, scaled by min(max_guidance, (1 - τ) / (τ r²)) with τ = 1 - t the paper's time
    and r² = (1 - τ)² / (τ² + (1 - τ)²). The Euler step integrates toward t = 0, so the pull is subtracted."""
    w = jnp.broadcast_to(jnp.asarray(weights, jnp.float32), target.shape[:2])[..., None]

    def guided(x, t, i):
        def denoised(x_):
            v = velocity(x_, t, i)
            return x_ - t[:, None, None] * v.astype(jnp.float32), v

        estimate, pull_back, v = jax.vjp(denoised, x, has_aux=True)
        (g,) = pull_back((target - estimate) * w)
        tau = 1.0 - t
        r2 = jnp.square(1.0 - tau) / (jnp.square(tau) + jnp.square(1.0 - tau))
        scale = jnp.minimum(max_guidance, (1.0 - tau) / (tau * r2))  # inf at τ = 0 → the cap
        return v.astype(jnp.float32) - scale[:, None, None] * g

    return guided


@functools.partial(jax.jit, static_argnames=("cfg", "num_steps", "unroll"))
def sample_actions(
    params,
    cfg: UniTacVLAConfig,
    obs,
    instruction,
    rng,
    num_steps: int = 10,
    extras=None,
    noise=None,
    unroll: bool | int | None = None,
):
    """Action chunk [B, H, A] (fp32, normalised units). `noise` [B, H, A] overrides the draw from `rng`;
    `unroll` unrolls the Euler loop (see flow.euler_sample; None: BackboneConfig.flow_unroll)."""
    model = UniTacVLA(cfg)
    batch = _batch(obs, instruction, extras)
    ctx = model.apply(params, batch, True, method=UniTacVLA.encode_context)
    noise = _action_noise(cfg, rng, obs["proprio"].shape[0]) if noise is None else noise
    return _sample_from_context(params, cfg, ctx, noise, num_steps, unroll)


@functools.partial(jax.jit, static_argnames=("cfg", "num_steps"))
def sample_actions_uncached(
    params, cfg: UniTacVLAConfig, obs, instruction, rng, num_steps: int = 10, extras=None, noise=None
):
    """The same chunk, recomputing the whole sequence at every Euler step (reference for tests/benchmarks)."""
    model = UniTacVLA(cfg)
    batch = _batch(obs, instruction, extras)
    noise = _action_noise(cfg, rng, obs["proprio"].shape[0]) if noise is None else noise

    def velocity(x, t):
        return model.apply(params, batch, x, t, method=UniTacVLA.full_velocity)

    return flow.euler_sample(velocity, noise, num_steps)


def _valid_until_eos(tokens: jax.Array, eos_id: int) -> jax.Array:
    """True for generated tokens up to and including the first <eos>."""
    is_eos = (tokens == eos_id).astype(jnp.int32)
    seen_before = jnp.cumsum(is_eos, axis=1) - is_eos
    return seen_before == 0


def _predict_from_context(params, cfg: UniTacVLAConfig, ctx, rng, num_steps: int) -> dict[str, jax.Array]:
    model = UniTacVLA(cfg)
    if not cfg.use_coarse:
        raise ValueError("predict_tactile: this variant has no tactile predictor (use_coarse=false)")
    queries = ctx["queries"]
    b = queries.shape[0]
    out: dict[str, jax.Array] = {"coarse": model.apply(params, queries, method=UniTacVLA.coarse_prediction)}
    hidden = tcot_mask = None
    if cfg.use_tcot:
        prefix = model.apply(params, queries, method=UniTacVLA.tcot_prefix)
        bos = jnp.full((b, 1), cfg.tcot_bos_id, jnp.int32)
        qwen = Qwen3(cfg.tcot, dtype=resolve_dtype(cfg.dtype))
        generated = generate(
            qwen,
            {"params": params["params"]["tcot"]},
            prefix,
            bos,
            cfg.tcot_max_new_tokens,
            eos_id=cfg.tcot_eos_id,
            pad_id=cfg.tcot_pad_id,
            stop_at_eos=True,
        )
        ids = jnp.concatenate([bos, generated], axis=1)
        tcot_mask = jnp.concatenate([jnp.ones((b, 1), bool), _valid_until_eos(generated, cfg.tcot_eos_id)], axis=1)
        _, hidden = model.apply(params, queries, ids, tcot_mask, method=UniTacVLA.tcot_forward)
        out["tcot_ids"], out["tcot_mask"] = ids, tcot_mask
    if cfg.use_fine:
        context, context_mask = model.apply(params, queries, hidden, tcot_mask, method=UniTacVLA.fine_context)
        coarse = out["coarse"]
        noise = jax.random.normal(rng, (b, cfg.backbone.tactile_horizon, cfg.fine_num_patches, cfg.vmae.latent_dim))

        def velocity(x, t):
            return model.apply(params, x, t, coarse, context, context_mask, method=UniTacVLA.fine_velocity)

        out["fine"] = flow.euler_sample(velocity, noise, num_steps)
    return out


@functools.partial(jax.jit, static_argnames=("cfg", "num_steps"))
def predict_tactile(params, cfg: UniTacVLAConfig, obs, instruction, rng, num_steps: int = 10, extras=None):
    """dict(coarse [B, K, latent]; with T-CoT tcot_ids/tcot_mask [B, 1 + max_new]; with the DiT
    fine [B, K, 2P, latent])."""
    model = UniTacVLA(cfg)
    ctx = model.apply(params, _batch(obs, instruction, extras), True, method=UniTacVLA.encode_context)
    return _predict_from_context(params, cfg, ctx, rng, num_steps)


@functools.partial(jax.jit, static_argnames=("cfg", "num_steps"))
def infer_chunk(params, cfg: UniTacVLAConfig, obs, instruction, rng, num_steps: int = 10, extras=None, guide=None):
    """One 2 Hz planning call: dict(actions [B, H, A], future_latents [B, K, latent] for the controller,
    plus predict_tactile's outputs when the variant has them), from a single context pass. `guide`
    {"target", "weights", "max_guidance"}: the action flow guided toward a previous chunk (`guided_velocity`)."""
    model = UniTacVLA(cfg)
    ctx = model.apply(params, _batch(obs, instruction, extras), True, method=UniTacVLA.encode_context)
    k_act, k_tac = jax.random.split(rng)
    noise = _action_noise(cfg, k_act, obs["proprio"].shape[0])
    out = {"actions": _sample_from_context(params, cfg, ctx, noise, num_steps, guide=guide)}
    if cfg.use_coarse:
        out.update(_predict_from_context(params, cfg, ctx, k_tac, num_steps))
        out["future_latents"] = out["coarse"]
    else:
        b = obs["proprio"].shape[0]
        out["future_latents"] = jnp.zeros((b, cfg.backbone.tactile_horizon, cfg.vmae.latent_dim), jnp.float32)
    return out


@functools.partial(jax.jit, static_argnames=("cfg",))
def controller_step(params, cfg: UniTacVLAConfig, base_chunk, future_latents, realtime_tactile, step_idx):
    """The corrected action [B, A] for control step `step_idx` (scalar or [B], clipped to the chunk).

    Mixed controller: base_chunk[:, i] + residual[:, i] from (chunk, predicted future latents [B, K, latent],
    the real-time tactile fields [B, 2, Ht, Wt, 3]). VLA-Touch bridge: the chunk refined toward the expert,
    conditioned on the force estimate of the real-time fields. Variants without either pass the base action
    through unchanged.
    """
    model = UniTacVLA(cfg)
    base = jnp.asarray(base_chunk, jnp.float32)
    b, h = base.shape[:2]
    idx = jnp.clip(jnp.broadcast_to(jnp.asarray(step_idx, jnp.int32), (b,)), 0, h - 1)
    if cfg.use_controller:
        # Only the current step's row is read: the VMAE's last block computes the class token alone and the
        # controller's last block the one action token (both still attend everything): controller_step_reference
        # is the full computation, equal to rounding (tested).
        residual = model.apply(
            params, base, future_latents, realtime_tactile, idx[:, None], method=UniTacVLA.controller_residual
        )[:, 0]
        return jnp.take_along_axis(base, idx[:, None, None], axis=1)[:, 0] + residual
    return _pick_step(params, cfg, base, realtime_tactile, idx)


@functools.partial(jax.jit, static_argnames=("cfg",))
def controller_step_reference(params, cfg: UniTacVLAConfig, base_chunk, future_latents, realtime_tactile, step_idx):
    """`controller_step` computed in full: the VMAE's every token and the residual of every step of the chunk,
    then one picked (the reference the optimised step is tested against)."""
    model = UniTacVLA(cfg)
    base = jnp.asarray(base_chunk, jnp.float32)
    b, h = base.shape[:2]
    idx = jnp.clip(jnp.broadcast_to(jnp.asarray(step_idx, jnp.int32), (b,)), 0, h - 1)
    if cfg.use_controller:
        drop = cfg.drop_tactile_at_inference

        def full(m, base, future, tactile):
            latents = jax.lax.stop_gradient(m.encode_tactile(tactile)["global_mean"])
            if drop:
                latents = jnp.zeros_like(latents)
            return m.controller(base, future, latents)

        corrected = base + model.apply(params, base, future_latents, realtime_tactile, method=full)
        return jnp.take_along_axis(corrected, idx[:, None, None], axis=1)[:, 0]
    return _pick_step(params, cfg, base, realtime_tactile, idx)


def _pick_step(params, cfg: UniTacVLAConfig, base, realtime_tactile, idx):
    if cfg.bridge is not None:
        corrected = refine_chunk(params, cfg, base, realtime_tactile)
    else:
        corrected = base
    return jnp.take_along_axis(corrected, idx[:, None, None], axis=1)[:, 0]


@functools.partial(jax.jit, static_argnames=("cfg",))
def refine_chunk(params, cfg: UniTacVLAConfig, base_chunk, realtime_tactile):
    """VLA-Touch: the whole chunk refined once (call per chunk; `controller_step` indexes into it)."""
    if cfg.bridge is None:
        raise ValueError("refine_chunk: this variant has no bridge refiner (cfg.bridge is None)")
    model = UniTacVLA(cfg)
    x0 = jnp.asarray(base_chunk, jnp.float32)
    force = tactile_force_estimate(realtime_tactile)
    if cfg.drop_tactile_at_inference:
        force = jnp.zeros_like(force)
    if cfg.bridge.kind != "interpolant":
        return model.apply(params, x0, force, method=UniTacVLA.bridge_direct)
    n = cfg.bridge.num_steps
    dt = 1.0 / n

    def step(i, x):
        t = jnp.full((x0.shape[0],), i * dt, jnp.float32)
        return x + dt * model.apply(params, x, t, x0, force, method=UniTacVLA.bridge_drift)

    return jax.lax.fori_loop(0, n, step, x0)


# ---- parameters at rest in the compute dtype ------------------------------------------------------------------------
# The bf16 presets keep fp32 parameters (training needs them) and cast each weight to bf16 where it is used, so
# every inference call re-reads the fp32 weights and writes bf16 copies (at pi05 size ~13 GB of fp32 per chunk,
# and the action expert's weights once per Euler step). `inference_params` stores in the compute dtype exactly
# the leaves whose every use in the inference functions is that cast (found in their jaxprs), so the cast
# becomes a no-op and the outputs are bit-identical; leaves read in fp32 anywhere (norm scales, the fp32
# heads, the adaRMS modulation, the embedding table that is scaled before its cast) stay fp32.

_LAYOUT_PRIMS = {
    "slice",
    "dynamic_slice",
    "reshape",
    "squeeze",
    "expand_dims",
    "broadcast_in_dim",
    "transpose",
    "copy",
    "copy_p",
}


def _scan_consts_carry(params) -> tuple[int, int] | None:
    """(number of constant operands, number of carried operands) of a scan equation, or None if unknown.
    jax <= 0.10 names them num_consts/num_carry; jax 0.11 has a flat tree `ft_in` = (consts, carry, xs)."""
    if "num_consts" in params and "num_carry" in params:
        return params["num_consts"], params["num_carry"]
    ft_in = params.get("ft_in")
    if ft_in is not None and hasattr(ft_in, "unpack"):
        try:
            consts, carry, _ = ft_in.unpack()
            return len(consts), len(carry)
        except (TypeError, ValueError):
            return None
    return None


def _only_cast(jaxpr, var, dtype) -> bool:
    """True when every use of `var` in `jaxpr` (through layout-only ops and nested jaxprs) is a cast to `dtype`."""
    from jax.extend import core as jcore

    if any(v is var for v in jaxpr.outvars):
        return False
    for eqn in jaxpr.eqns:
        positions = [i for i, v in enumerate(eqn.invars) if not isinstance(v, jcore.Literal) and v is var]
        if not positions:
            continue
        name = eqn.primitive.name
        for pos in positions:
            if name == "convert_element_type":
                if jnp.dtype(eqn.params["new_dtype"]) != jnp.dtype(dtype):
                    return False
            elif name in _LAYOUT_PRIMS and pos == 0:
                if not all(_only_cast(jaxpr, o, dtype) for o in eqn.outvars):
                    return False
            elif name in (
                "pjit",
                "jit",
                "closed_call",
                "core_call",
                "remat",
                "remat2",
                "checkpoint",
                "custom_jvp_call",
                "custom_vjp_call",
                "custom_vjp_call_jaxpr",
            ):
                inner = eqn.params.get("jaxpr", eqn.params.get("call_jaxpr", eqn.params.get("fun_jaxpr")))
                inner = getattr(inner, "jaxpr", inner)
                if inner is None or pos >= len(inner.invars) or not _only_cast(inner, inner.invars[pos], dtype):
                    return False
            elif name == "scan":
                body = eqn.params["jaxpr"].jaxpr
                if len(body.invars) != len(eqn.invars):
                    return False
                split = _scan_consts_carry(eqn.params)
                if split is None or split[0] <= pos < split[0] + split[1]:  # a carried operand is rewritten
                    return False
                if not _only_cast(body, body.invars[pos], dtype):
                    return False
            elif name == "while":
                cn, bn = eqn.params["cond_nconsts"], eqn.params["body_nconsts"]
                if pos < cn:
                    inner = eqn.params["cond_jaxpr"].jaxpr
                    if not _only_cast(inner, inner.invars[pos], dtype):
                        return False
                elif pos < cn + bn:
                    inner = eqn.params["body_jaxpr"].jaxpr
                    if not _only_cast(inner, inner.invars[pos - cn], dtype):
                        return False
                else:
                    return False
            elif name == "cond":
                if pos == 0:
                    return False
                for br in eqn.params["branches"]:
                    if not _only_cast(br.jaxpr, br.jaxpr.invars[pos - 1], dtype):
                        return False
            else:
                return False
    return True


def _abstract_inputs(cfg: UniTacVLAConfig):
    from unitac_jax.models.unitac import dummy_batch

    one = jax.eval_shape(lambda: dummy_batch(cfg, 1))
    b = cfg.backbone
    chunk = jax.ShapeDtypeStruct((1, b.action_horizon, b.action_dim), jnp.float32)
    future = jax.ShapeDtypeStruct((1, b.tactile_horizon, cfg.vmae.latent_dim), jnp.float32)
    extras = {k: one[k] for k in ("contact", "tactile_history") if k in one}
    return one["obs"], one["instruction"], extras, chunk, future


@functools.lru_cache(maxsize=16)
def _castable_paths(cfg: UniTacVLAConfig, tree_sig) -> frozenset:
    treedef, shapes = tree_sig
    leaves = [jax.ShapeDtypeStruct(s, d) for s, d in shapes]
    params = jax.tree_util.tree_unflatten(treedef, leaves)
    obs, ins, extras, chunk, future = _abstract_inputs(cfg)
    dtype = resolve_dtype(cfg.dtype)
    key = jax.eval_shape(lambda: jax.random.key(0))

    def every_entry_point(p, obs, ins, extras, rng, chunk, future):
        outs = [controller_step(p, cfg, chunk, future, obs["tactile"], 0)]
        if cfg.use_coarse:
            outs.append(infer_chunk(p, cfg, obs, ins, rng, cfg.num_flow_steps, extras))
        outs.append(sample_actions(p, cfg, obs, ins, rng, cfg.num_flow_steps, extras))
        if cfg.bridge is not None:
            outs.append(refine_chunk(p, cfg, chunk, obs["tactile"]))
        return outs

    closed = jax.make_jaxpr(every_entry_point)(params, obs, ins, extras, key, chunk, future)
    n = len(leaves)
    invars = closed.jaxpr.invars[:n]
    used = [
        any(v is iv for e in closed.jaxpr.eqns for iv in e.invars) or any(v is o for o in closed.jaxpr.outvars)
        for v in invars
    ]
    paths = [jax.tree_util.keystr(p) for p, _ in jax.tree_util.tree_flatten_with_path(params)[0]]
    return frozenset(
        path
        for path, v, u, leaf in zip(paths, invars, used, leaves)
        if u and leaf.dtype == jnp.float32 and _only_cast(closed.jaxpr, v, dtype)
    )


def inference_params(params, cfg: UniTacVLAConfig):
    """`params` with every leaf that the inference functions only ever use cast to the compute dtype stored in
    that dtype (bf16 presets; fp32 configs get `params` back unchanged). Pass the result to `sample_actions`,
    `infer_chunk`, `controller_step`, `refine_chunk`: outputs are bit-identical to the fp32 parameters' (the
    casts they skip are exact), with half the weight bytes read per call and no cast kernels. Not for training
    (the optimiser needs the fp32 masters)."""
    dtype = resolve_dtype(cfg.dtype)
    if dtype == jnp.float32:
        return params
    flat, treedef = jax.tree_util.tree_flatten_with_path(params)
    sig = (treedef, tuple((tuple(x.shape), jnp.dtype(x.dtype)) for _, x in flat))
    castable = _castable_paths(cfg, sig)
    leaves = [x.astype(dtype) if jax.tree_util.keystr(p) in castable else x for p, x in flat]
    return jax.tree_util.tree_unflatten(treedef, leaves)


def per_layer_inference(params, cfg: UniTacVLAConfig, fuse_projections: bool = True):
    """(params, cfg) in the inference layout, with the config saying so, for every inference function here.
    The outputs are those of the stacked model (the same products; rounding-level differences in bf16).

    - The backbone transformer's and SigLIP tower's layer-stacked parameters split into one set per layer
      (BackboneConfig.per_layer_params): no slicing of the stacked weights at every call, which XLA:GPU copies
      before each matmul.
    - `fuse_projections` (BackboneConfig.fused_projections): per layer, q/k/v in one matrix and the GeGLU's two
      input halves in one matrix, laid out so that no weight is transposed or sliced at call time (XLA:GPU
      otherwise copies the GeGLU halves in every layer and Euler step). Also q/k/v as one matmul in the tactile
      encoder's and the mixed controller's blocks (VMAEConfig / ControllerConfig.fused_qkv): two kernels fewer
      per block in the 30 Hz controller step, which is a string of tiny kernels at batch 1.

    Apply after `inference_params`; not for training (the optimiser state is stacked)."""
    b = cfg.backbone
    small_fused = cfg.vmae.fused_qkv and cfg.controller.fused_qkv
    if b.per_layer_params and ((b.fused_projections and small_fused) or not fuse_projections):
        return params, cfg
    inner = dict(params["params"])
    backbone = dict(inner["backbone"])
    transformer, vision = backbone["transformer"], backbone["image_encoder"]
    if not b.per_layer_params:
        transformer = unstack_layer_params(transformer, "layers")
        vision = unstack_layer_params(vision, "blocks")
    if fuse_projections and not b.fused_projections:
        transformer = {k: fuse_projection_params(v) if k.startswith("layers_") else v for k, v in transformer.items()}
        vision = {k: fuse_attention_params(v) if k.startswith("blocks_") else v for k, v in vision.items()}
    backbone["transformer"], backbone["image_encoder"] = transformer, vision
    inner["backbone"] = backbone
    cfg = dataclasses.replace(
        cfg, backbone=dataclasses.replace(b, per_layer_params=True, fused_projections=bool(fuse_projections))
    )
    if fuse_projections:
        for name in ("tactile_encoder", "controller"):  # fuse_block_params leaves a fused module as it is
            if name in inner:
                inner[name] = fuse_block_params(inner[name])
        cfg = dataclasses.replace(
            cfg,
            vmae=dataclasses.replace(cfg.vmae, fused_qkv=True),
            controller=dataclasses.replace(cfg.controller, fused_qkv=True),
        )
    return {**params, "params": inner}, cfg
