"""UniTacVLA checkpoint → `PolicyFunctions` (the exporter's contract, see policy_fns.py).

The chunk function is the policy's `plan_chunk` (the closed-loop evaluation's plan, with raw targets out);
the controller function wraps the mixed controller's residual for one control step. Both take and return raw
units: proprio is normalised and actions unnormalised inside, with the statistics (`policy.plan.policy_stats`)
passed as parameter arrays (not constants), exactly as training normalises (`policy.transforms.NORM_MODE`).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax.numpy as jnp

from unitac_jax import config as config_lib
from unitac_jax.data.normstats import NormStats
from unitac_jax.export.policy_fns import PolicyFunctions
from unitac_jax.models import inference
from unitac_jax.models.unitac import UniTacVLA, UniTacVLAConfig
from unitac_jax.policy.plan import actions_from_unit, actions_to_unit, plan_chunk, policy_stats
from unitac_jax.policy.transforms import NORM_MODE
from unitac_jax.schema import ObsSpec


def model_config_from_asset(config: dict) -> UniTacVLAConfig:
    if "model" not in config:
        raise ValueError(
            "checkpoint config has no 'model' entry: it was written before model configs were saved "
            "with checkpoints; re-run the training stage"
        )
    model = dict(config["model"])
    # Checkpoints written before delta actions existed predicted absolute targets.
    model.setdefault("action_space", "absolute")
    return config_lib.from_dict(UniTacVLAConfig, model)


def make_policy_functions(
    config: dict,
    params: Any,
    norm_stats: dict,
    num_flow_steps: int | None = None,
    attention_impl: str = "xla",
    kv_cache_align: int = 1,
    flow_unroll: int = 1,
) -> PolicyFunctions:
    """`num_flow_steps`: Euler steps of the action flow in the chunk function (default: the model config's).
    `attention_impl`: the chunk transformer's attention kernel, "xla" (every platform) or "cudnn" (cuDNN flash
    attention: the artefact then runs on CUDA only; export it with platforms=("cuda",)).
    `kv_cache_align` (BackboneConfig.kv_cache_align) and `flow_unroll` (BackboneConfig.flow_unroll): how the
    chunk's Euler loop is compiled; the same actions to rounding. All four are recorded in the manifest."""
    if NORM_MODE != "quantile":
        raise NotImplementedError(f"export assumes quantile normalisation, training uses {NORM_MODE!r}")
    cfg = model_config_from_asset(config)
    # the chunk's attention kernel (BackboneConfig validates the name); the controller has no backbone
    chunk_base_cfg = dataclasses.replace(
        cfg,
        backbone=dataclasses.replace(
            cfg.backbone,
            attention_impl=attention_impl,
            kv_cache_align=int(kv_cache_align),
            flow_unroll=int(flow_unroll),
        ),
    )
    flow_steps = cfg.num_flow_steps if num_flow_steps is None else int(num_flow_steps)
    if flow_steps < 1:
        raise ValueError(f"num_flow_steps must be >= 1 (Euler steps of the action flow), got {num_flow_steps}")
    if cfg.tactile_history == "ssm":
        raise NotImplementedError(
            "TacMamba exports need the tactile history as a chunk-function input; the runtime's chunk function "
            "takes only the current observation (PolicyFunctions contract)"
        )
    norm = NormStats.from_dict(norm_stats)
    stats = policy_stats(norm, cfg.action_space, cfg.backbone.action_horizon)
    # bf16 presets: weights stored in the compute dtype where every use casts them (bit-identical outputs,
    # half the bytes in the artefact and per call, no cast kernels; see inference.inference_params).
    model_params = inference.inference_params(params, cfg)
    # Both functions in the inference layout (inference.per_layer_inference; same outputs): the chunk's
    # transformer and SigLIP with one parameter set per layer and fused projections, so no weight is sliced,
    # copied or transposed at call time; the tactile encoder's and the controller's q/k/v as one matmul.
    chunk_model_params, chunk_cfg = inference.per_layer_inference(model_params, chunk_base_cfg)
    inner = chunk_model_params["params"]
    ctrl_modules = {k: inner[k] for k in ("tactile_encoder", "controller") if k in inner}
    ctrl_cfg = dataclasses.replace(cfg, vmae=chunk_cfg.vmae, controller=chunk_cfg.controller)
    chunk_params = {"model": chunk_model_params, **stats}
    controller_params = {
        "model": {"params": ctrl_modules},
        "action": stats["action"],
        "tactile_scale": stats["tactile_scale"],
    }
    train = config.get("train", {})
    obs_spec = ObsSpec(image_hw=tuple(cfg.image_hw), tactile_hw=tuple(cfg.vmae.image_hw))

    def chunk_fn(p, obs, instruction_ids, rng):
        instruction = {"ids": instruction_ids, "mask": instruction_ids != cfg.tcot_pad_id}
        out = plan_chunk(
            p["model"],
            chunk_cfg,
            {k: v for k, v in p.items() if k != "model"},
            obs,
            instruction,
            rng,
            flow_steps,
            raw_actions=True,
        )
        return {"actions": out["actions"], "future_latents": out["future_latents"].astype(jnp.float32)}

    def controller_fn(p, base_chunk, future_latents, tactile, step_idx):
        base = actions_to_unit(base_chunk.astype(jnp.float32), p)
        b, h = base.shape[:2]
        idx = jnp.clip(jnp.broadcast_to(jnp.asarray(step_idx, jnp.int32), (b,)), 0, h - 1)
        a = jnp.take_along_axis(base, idx[:, None, None], axis=1)[:, 0]
        if cfg.use_controller:
            # only the current step's residual (the controller's and the VMAE's last blocks compute one row)
            a = (
                a
                + UniTacVLA(ctrl_cfg).apply(
                    p["model"],
                    base,
                    future_latents,
                    tactile / p["tactile_scale"],
                    idx[:, None],
                    method=UniTacVLA.controller_residual,
                )[:, 0]
            )
        return actions_from_unit(a, p)

    return PolicyFunctions(
        chunk_fn=chunk_fn,
        controller_fn=controller_fn,
        chunk_params=chunk_params,
        controller_params=controller_params,
        norm_stats=norm_stats,
        obs_spec=obs_spec,
        action_horizon=cfg.backbone.action_horizon,
        tactile_horizon=cfg.backbone.tactile_horizon,
        instruction_len=cfg.instruction_len,
        latent_dim=cfg.vmae.latent_dim,
        inference={
            "num_flow_steps": flow_steps,
            "attention_impl": attention_impl,
            "kv_cache_align": chunk_cfg.backbone.kv_cache_align,
            "flow_unroll": chunk_cfg.backbone.flow_unroll,
        },
        model_name=f"unitac_jax/{train.get('model', {}).get('variant', 'unitac')}/{train.get('model', {}).get('size', '?')}",
    )
