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

import functools
from typing import Any, Mapping

import jax
import jax.numpy as jnp

from unitac_jax.models import flow
from unitac_jax.models.bridge import tactile_force_estimate
from unitac_jax.models.layers import resolve_dtype
from unitac_jax.models.qwen3 import Qwen3, generate
from unitac_jax.models.unitac import UniTacVLA, UniTacVLAConfig


def _batch(obs: Mapping[str, jax.Array], instruction: Mapping[str, jax.Array], extras: Mapping[str, Any] | None):
    return {"obs": obs, "instruction": instruction, **(extras or {})}


def _action_noise(cfg: UniTacVLAConfig, rng: jax.Array, batch_size: int) -> jax.Array:
    return jax.random.normal(rng, (batch_size, cfg.backbone.action_horizon, cfg.backbone.action_dim), jnp.float32)


def _sample_from_context(params, cfg: UniTacVLAConfig, ctx, noise: jax.Array, num_steps: int) -> jax.Array:
    model = UniTacVLA(cfg)
    kv_cache, context_mask = ctx["kv_cache"], ctx["context_mask"]

    def velocity(x, t):
        return model.apply(params, kv_cache, context_mask, x, t, method=UniTacVLA.action_velocity)

    return flow.euler_sample(velocity, noise, num_steps)


@functools.partial(jax.jit, static_argnames=("cfg", "num_steps"))
def sample_actions(params, cfg: UniTacVLAConfig, obs, instruction, rng, num_steps: int = 10, extras=None, noise=None):
    """Action chunk [B, H, A] (fp32, normalised units). `noise` [B, H, A] overrides the draw from `rng`."""
    model = UniTacVLA(cfg)
    batch = _batch(obs, instruction, extras)
    ctx = model.apply(params, batch, True, method=UniTacVLA.encode_context)
    noise = _action_noise(cfg, rng, obs["proprio"].shape[0]) if noise is None else noise
    return _sample_from_context(params, cfg, ctx, noise, num_steps)


@functools.partial(jax.jit, static_argnames=("cfg", "num_steps"))
def sample_actions_uncached(params, cfg: UniTacVLAConfig, obs, instruction, rng, num_steps: int = 10, extras=None, noise=None):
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
            qwen, {"params": params["params"]["tcot"]}, prefix, bos, cfg.tcot_max_new_tokens,
            eos_id=cfg.tcot_eos_id, pad_id=cfg.tcot_pad_id,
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
def infer_chunk(params, cfg: UniTacVLAConfig, obs, instruction, rng, num_steps: int = 10, extras=None):
    """One 2 Hz planning call: dict(actions [B, H, A], future_latents [B, K, latent] for the controller,
    plus predict_tactile's outputs when the variant has them), from a single context pass."""
    model = UniTacVLA(cfg)
    ctx = model.apply(params, _batch(obs, instruction, extras), True, method=UniTacVLA.encode_context)
    k_act, k_tac = jax.random.split(rng)
    out = {"actions": _sample_from_context(params, cfg, ctx, _action_noise(cfg, k_act, obs["proprio"].shape[0]), num_steps)}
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
    if cfg.use_controller:
        residual = model.apply(params, base, future_latents, realtime_tactile, method=UniTacVLA.controller_residual)
        corrected = base + residual
    elif cfg.bridge is not None:
        corrected = refine_chunk(params, cfg, base, realtime_tactile)
    else:
        corrected = base
    idx = jnp.clip(jnp.broadcast_to(jnp.asarray(step_idx, jnp.int32), (b,)), 0, h - 1)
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
