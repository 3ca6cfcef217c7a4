"""UniTacVLA composed from its parts, with the switches that turn it into each baseline and ablation rung.

    obs tactile ──VMAE──► patch latents ──► tactile tokens ─┐
    cameras, instruction, discretised state ────────────────┼─► backbone prefix ─► 16×K unified queries ─► action expert
    (TacMamba) tactile history ──VMAE──► SSM ──► soft prompt ┘                             │
                                                                                         ├─► T-CoT head (Qwen3, prefix = queries)
                                                                                         ├─► coarse: per-step global latent
                                                                                         └─► fine DiT (coarse + queries + T-CoT context)
    controller: base chunk + predicted future latents + real-time latents ─► bounded residual
    (VLA-Touch) bridge: base chunk ──interpolant, conditioned on force──► refined chunk

Stage 1 (`stage1_loss`): L = L_action + λ_sem L_sem + λ_coarse L_coarse + λ_fine L_fine.
Stage 2 (`stage2_loss`): the controller's L1 on the residual target (expert − base), or the bridge's loss; with
"row_tactile" in the batch every row of the chunk is corrected from the frame of its own step.

Conventions (see docs/MODELS.md for the batch pytree):
- Actions and proprio are in the dataset's normalised units (≈[-1, 1]); the model never sees raw radians.
- VMAE latents are the posterior means (deterministic), for the tactile input tokens and for the targets;
  future-tactile targets are encoded with the same encoder under stop_gradient.
- The coarse target of a future step is the pad-mean of the two pads' global latents (the paper's 32-d
  step latent, with two pads); the fine target is both pads' patch latents, concatenated: [B, K, 2P, 32].
- The fine DiT is conditioned on the coarse prediction under stop_gradient, so only L_coarse shapes the
  coarse head; its context is the unified query tokens followed by the T-CoT hidden states (projected to
  the VLM width).
- One `dtype` switch sets the compute dtype of every part; parameters stay fp32, and norms, softmax and
  losses run in fp32.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Literal, Mapping

import flax.linen as nn
import jax
import jax.numpy as jnp

from unitac_jax.config import ConfigError
from unitac_jax.models import flow
from unitac_jax.models.backbone import Backbone, BackboneConfig
from unitac_jax.models.bridge import BridgeConfig, gamma, gamma_dot, make_bridge, tactile_force_estimate
from unitac_jax.models.controller import ControllerConfig, MixedController, controller_loss
from unitac_jax.models.dit import DiTConfig, FineDiT
from unitac_jax.models.layers import resolve_dtype
from unitac_jax.models.predictors import CoarsePredictor, coarse_loss
from unitac_jax.models.qwen3 import Qwen3, Qwen3Config, next_token_targets, tcot_loss
from unitac_jax.models.ssm import SSMConfig, TacMambaEncoder
from unitac_jax.models.vmae import VMAEConfig, VMAEEncoder, num_patches
from unitac_jax.schema import CAMERAS, PADS

Batch = Mapping[str, Any]


@dataclasses.dataclass(frozen=True)
class UniTacVLAConfig:
    backbone: BackboneConfig = BackboneConfig()
    vmae: VMAEConfig = VMAEConfig()
    tcot: Qwen3Config = Qwen3Config()
    dit: DiTConfig = DiTConfig()
    controller: ControllerConfig = ControllerConfig()
    ssm: SSMConfig = SSMConfig()  # used only when tactile_history == "ssm"
    bridge: BridgeConfig | None = None  # VLA-Touch: an interpolant refiner instead of the mixed controller
    image_hw: tuple[int, int] = (32, 32)  # camera frame size (schema.ObsSpec.image_hw)
    coarse_hidden: int = 512  # paper: width -> 512 -> 32
    # component switches (ablation ladder and baselines)
    use_tactile_input: bool = True  # VMAE patch tokens in the prefix
    use_tcot: bool = True
    use_coarse: bool = True
    use_fine: bool = True
    use_controller: bool = True
    tactile_gate: Literal["none", "contact_mask"] = "none"  # TacVLA: hide a pad's tokens when it is not in contact
    drop_tactile_at_inference: bool = False  # UniTacVLA†: tactile input removed at inference
    tactile_history: Literal["none", "ssm"] = "none"  # TacMamba: SSM over the tactile history -> soft prompt
    # What the backbone's action chunk means (training.batches): "delta" = arm targets relative to the joint
    # state at the chunk's start (openpi's DeltaActions), "absolute" = the targets themselves. The
    # controller / bridge always see absolute-normalised chunks. The training CLI defaults to "delta"
    # (training.config.ModelSelect); "absolute" here keeps older checkpoints' configs meaning what they did.
    action_space: Literal["absolute", "delta", "delta_step"] = "absolute"  # delta_step: normalised per chunk position
    # losses
    lambda_sem: float = 0.1
    lambda_coarse: float = 0.1
    lambda_fine: float = 0.1
    # inference
    num_flow_steps: int = 10
    tcot_bos_id: int = 1  # SimTokenizer ids
    tcot_eos_id: int = 2
    tcot_pad_id: int = 0
    tcot_max_new_tokens: int = 64
    # shapes of a dummy batch (init, eval_shape, benchmarks); real batches may use other text lengths
    instruction_len: int = 16
    tcot_len: int = 64
    history_len: int = 8
    dtype: Literal["float32", "bfloat16"] = "float32"  # compute dtype of every part (overrides the sub-configs')

    def __post_init__(self):
        b = self.backbone
        needs_queries = self.use_tcot or self.use_coarse or self.use_fine
        if needs_queries and not b.use_queries:
            raise ConfigError(
                "use_tcot / use_coarse / use_fine read the unified tactile tokens: set --backbone.use_queries=true "
                "(or switch those heads off)"
            )
        if self.use_fine and not self.use_coarse:
            raise ConfigError("use_fine needs use_coarse: the fine DiT refines the coarse prediction")
        if self.tactile_gate not in ("none", "contact_mask"):
            raise ConfigError(f"tactile_gate must be 'none' or 'contact_mask', got {self.tactile_gate!r}")
        if self.tactile_gate == "contact_mask" and not self.use_tactile_input:
            raise ConfigError("tactile_gate='contact_mask' gates the tactile tokens: it needs use_tactile_input=true")
        if self.action_space not in ("absolute", "delta", "delta_step"):
            raise ConfigError(f"action_space must be 'absolute', 'delta' or 'delta_step', got {self.action_space!r}")
        if self.tactile_history not in ("none", "ssm"):
            raise ConfigError(f"tactile_history must be 'none' or 'ssm', got {self.tactile_history!r}")
        if self.use_controller and self.bridge is not None:
            raise ConfigError("choose one stage-2 refiner: use_controller=true or bridge=BridgeConfig(...), not both")
        p = len(PADS) * num_patches(self.vmae)
        lat = self.vmae.latent_dim
        if self.use_fine:
            d = self.dit
            if (
                d.num_patches != p
                or d.latent_dim != lat
                or d.horizon < b.tactile_horizon
                or d.context_dim != b.vlm.width
            ):
                raise ConfigError(
                    f"dit must match the rest: num_patches={p} (2 pads x VMAE patches), latent_dim={lat}, "
                    f"horizon>={b.tactile_horizon}, context_dim={b.vlm.width}; got num_patches={d.num_patches}, "
                    f"latent_dim={d.latent_dim}, horizon={d.horizon}, context_dim={d.context_dim}"
                )
        if self.use_controller:
            c = self.controller
            if (c.horizon, c.action_dim, c.latent_dim, c.num_pads) != (
                b.action_horizon,
                b.action_dim,
                lat,
                len(PADS),
            ) or c.tactile_horizon < b.tactile_horizon:
                raise ConfigError(
                    f"controller must match: horizon={b.action_horizon}, action_dim={b.action_dim}, latent_dim={lat}, "
                    f"tactile_horizon>={b.tactile_horizon}; got {c}"
                )
        if self.bridge is not None and (self.bridge.horizon, self.bridge.action_dim) != (
            b.action_horizon,
            b.action_dim,
        ):
            raise ConfigError(
                f"bridge.horizon/action_dim must be {b.action_horizon}/{b.action_dim}, got "
                f"{self.bridge.horizon}/{self.bridge.action_dim}"
            )
        if self.tactile_history == "ssm":
            if self.ssm.d_out != b.vlm.width or self.ssm.latent_dim != lat:
                raise ConfigError(f"ssm.d_out must be the VLM width {b.vlm.width} and ssm.latent_dim {lat}")
        if self.use_tcot and not self.tcot_max_new_tokens >= 1:
            raise ConfigError("tcot_max_new_tokens must be >= 1")
        for name in ("lambda_sem", "lambda_coarse", "lambda_fine"):
            if getattr(self, name) < 0:
                raise ConfigError(f"{name} must be >= 0, got {getattr(self, name)}")

    # ---- derived -------------------------------------------------------------------------------------------
    @property
    def uses_tactile(self) -> bool:
        """Whether any part reads tactile fields (and so the model owns a VMAE encoder)."""
        return (
            self.use_tactile_input
            or self.use_coarse
            or self.use_fine
            or self.use_controller
            or self.tactile_history == "ssm"
        )

    @property
    def has_stage2(self) -> bool:
        return self.use_controller or self.bridge is not None

    @property
    def fine_num_patches(self) -> int:
        return len(PADS) * num_patches(self.vmae)


def _with_dtype(cfg: UniTacVLAConfig) -> dict[str, Any]:
    """Sub-configs with the single compute dtype applied."""
    d = cfg.dtype
    out = dict(
        backbone=dataclasses.replace(cfg.backbone, dtype=d),
        vmae=dataclasses.replace(cfg.vmae, compute_dtype=d),
        dit=dataclasses.replace(cfg.dit, compute_dtype=d),
        controller=dataclasses.replace(cfg.controller, compute_dtype=d),
        ssm=dataclasses.replace(cfg.ssm, compute_dtype=d),
    )
    out["bridge"] = None if cfg.bridge is None else dataclasses.replace(cfg.bridge, compute_dtype=d)
    return out


def _obs(batch: Batch) -> Mapping[str, jax.Array]:
    if "obs" not in batch:
        raise ValueError(f"batch needs an 'obs' dict (images, tactile, proprio); got keys {sorted(batch)}")
    return batch["obs"]


def _instruction(batch: Batch) -> tuple[jax.Array, jax.Array | None]:
    ins = batch.get("instruction")
    if ins is None or "ids" not in ins:
        raise ValueError("batch needs 'instruction': {'ids': int32 [B, L], 'mask': bool [B, L]}")
    return ins["ids"], ins.get("mask")


class UniTacVLA(nn.Module):
    cfg: UniTacVLAConfig

    def setup(self):
        c = self.cfg
        sub = _with_dtype(c)
        dtype = resolve_dtype(c.dtype)
        self.backbone = Backbone(sub["backbone"])
        if c.uses_tactile:
            # Named so a pretrained TactileVMAE's params["encoder"] drops in as params["tactile_encoder"].
            self.tactile_encoder = VMAEEncoder(sub["vmae"])
        if c.use_tcot:
            self.tcot = Qwen3(c.tcot, dtype=dtype, remat=c.backbone.remat)
            self.tcot_in_proj = nn.Dense(c.tcot.hidden_size, dtype=dtype)
        if c.use_coarse:
            self.coarse = CoarsePredictor(c.coarse_hidden, c.vmae.latent_dim, c.dtype)
        if c.use_fine:
            self.fine_dit = FineDiT(sub["dit"])
            if c.use_tcot:
                self.tcot_context_proj = nn.Dense(c.backbone.vlm.width, dtype=dtype)
        if c.use_controller:
            self.controller = MixedController(sub["controller"])
        if c.bridge is not None:
            self.bridge = make_bridge(sub["bridge"])
        if c.tactile_history == "ssm":
            self.history_encoder = TacMambaEncoder(sub["ssm"])

    # ---- tactile encodings ---------------------------------------------------------------------------------
    def encode_tactile(self, fields: jax.Array, global_only: bool = False) -> dict[str, jax.Array]:
        """VMAE posterior means of fields [..., 2, Ht, Wt, 3] (any leading dims); `global_only`: just the
        global entries (VMAEEncoder's cheaper path, same values)."""
        lead = fields.shape[:-4]
        enc = self.tactile_encoder(fields.reshape((-1,) + fields.shape[-4:]), global_only=global_only)
        return {k: v.reshape(lead + v.shape[1:]) for k, v in enc.items()}

    def future_targets(self, future_tactile: jax.Array) -> dict[str, jax.Array]:
        """Stop-gradient latent targets of the future fields [B, K, 2, Ht, Wt, 3]:
        global [B, K, latent] (pad mean) and patches [B, K, 2P, latent]."""
        b, k = future_tactile.shape[:2]
        enc = jax.lax.stop_gradient(self.encode_tactile(future_tactile))
        glob = jnp.mean(enc["global_mean"], axis=2)
        patches = enc["patch_mean"].reshape(b, k, -1, enc["patch_mean"].shape[-1])
        return dict(global_latent=glob, patch_latents=patches)

    def realtime_latents(self, tactile: jax.Array, drop: bool = False, global_only: bool = False) -> jax.Array:
        """Current global latent of each pad [B, 2, latent] for the controller (zeros when tactile is dropped).
        `global_only` runs the VMAE's class-token-only last block (inference; same values to rounding)."""
        if drop:
            return jnp.zeros(tactile.shape[:1] + (len(PADS), self.cfg.vmae.latent_dim), jnp.float32)
        return jax.lax.stop_gradient(self.encode_tactile(tactile, global_only=global_only)["global_mean"])

    # ---- backbone inputs -----------------------------------------------------------------------------------
    def backbone_inputs(self, batch: Batch, inference: bool = False) -> dict[str, jax.Array | None]:
        c = self.cfg
        obs = _obs(batch)
        ids, mask = _instruction(batch)
        inputs: dict[str, jax.Array | None] = dict(
            images=obs["images"], text_ids=ids, text_mask=mask, proprio=obs["proprio"]
        )
        drop = inference and c.drop_tactile_at_inference
        if c.use_tactile_input:
            patches = self.encode_tactile(obs["tactile"])["patch_mean"]  # [B, 2, P, latent]
            b, pads, p, lat = patches.shape
            keep = jnp.ones((b, pads), bool)
            if c.tactile_gate == "contact_mask":
                if batch.get("contact") is None:
                    raise ValueError("tactile_gate='contact_mask' needs batch['contact']: bool [B] or [B, 2] (per pad)")
                keep = jnp.broadcast_to(jnp.asarray(batch["contact"], bool).reshape(b, -1), (b, pads))
            if drop:
                # Masked tokens neither attend nor are attended nor advance RoPE positions: the same as removed.
                keep = jnp.zeros((b, pads), bool)
            inputs["tactile"] = jnp.where(keep[:, :, None, None], patches, 0.0).reshape(b, pads * p, lat)
            inputs["tactile_mask"] = jnp.repeat(keep, p, axis=1)
        if c.tactile_history == "ssm":
            hist = batch.get("tactile_history")
            if hist is None:
                raise ValueError("tactile_history='ssm' needs batch['tactile_history']: f32 [B, T, 2, Ht, Wt, 3]")
            latents = self.encode_tactile(hist)["global_mean"]  # [B, T, 2, latent]
            if drop:
                latents = jnp.zeros_like(latents)
            inputs["soft_prompt"] = self.history_encoder(latents)
        return inputs

    # ---- heads ---------------------------------------------------------------------------------------------
    def tcot_prefix(self, queries: jax.Array) -> jax.Array:
        """The query tokens [B, K, 16, D] projected to the T-CoT decoder's width: its prefix [B, 16K, Dq]."""
        return self.tcot_in_proj(queries.reshape(queries.shape[0], -1, queries.shape[-1]))

    def tcot_forward(self, queries: jax.Array, ids: jax.Array, mask: jax.Array | None):
        """Teacher-forced T-CoT: (logits [B, L, V], hidden [B, L, Dq]) with the query tokens as prefix."""
        return self.tcot(ids, prefix_embeds=self.tcot_prefix(queries), attention_mask=mask, return_hidden=True)

    def fine_context(self, queries: jax.Array, tcot_hidden: jax.Array | None, tcot_mask: jax.Array | None):
        """Context tokens of the fine DiT: the queries, then the T-CoT hidden states at VLM width."""
        b = queries.shape[0]
        ctx = queries.reshape(b, -1, queries.shape[-1])
        mask = jnp.ones(ctx.shape[:2], bool)
        if tcot_hidden is not None:
            ctx = jnp.concatenate([ctx, self.tcot_context_proj(tcot_hidden).astype(ctx.dtype)], axis=1)
            tm = jnp.ones(tcot_hidden.shape[:2], bool) if tcot_mask is None else tcot_mask.astype(bool)
            mask = jnp.concatenate([mask, tm], axis=1)
        return ctx, mask

    def coarse_prediction(self, queries: jax.Array) -> jax.Array:
        return self.coarse(queries)

    def fine_velocity(self, x_t, t, coarse, context, context_mask):
        return self.fine_dit(x_t, t, coarse, context, context_mask)

    # ---- losses --------------------------------------------------------------------------------------------
    def stage1_loss(self, batch: Batch, rng: jax.Array):
        """(loss, metrics): L_action + λ_sem L_sem + λ_coarse L_coarse + λ_fine L_fine (fp32)."""
        c = self.cfg
        k_noise, k_time, k_fine_noise, k_fine_time = jax.random.split(rng, 4)
        actions = jnp.asarray(batch["actions"], jnp.float32)
        noise = jax.random.normal(k_noise, actions.shape, jnp.float32)
        t = flow.sample_time(k_time, actions.shape[:1])
        out = self.backbone(self.backbone_inputs(batch), flow.interpolate(actions, noise, t), t)
        action_mask = batch.get("action_mask")
        l_action = flow.flow_loss(
            out["velocity"], actions, noise, None if action_mask is None else action_mask[..., None]
        )
        loss = l_action
        metrics = {"l_action": l_action}
        queries = out["queries"]

        tcot_hidden = tcot_mask = None
        if c.use_tcot:
            ids, tcot_mask = batch["tcot"]["ids"], batch["tcot"].get("mask")
            logits, tcot_hidden = self.tcot_forward(queries, ids, tcot_mask)
            targets, tmask = next_token_targets(ids, tcot_mask)
            l_sem = tcot_loss(logits, targets, tmask)
            loss = loss + c.lambda_sem * l_sem
            metrics["l_sem"] = l_sem

        if c.use_coarse:
            tgt = self.future_targets(batch["future_tactile"])
            future_mask = batch.get("future_mask")
            coarse = self.coarse_prediction(queries)
            l_coarse = coarse_loss(coarse, tgt["global_latent"], future_mask)
            loss = loss + c.lambda_coarse * l_coarse
            metrics["l_coarse"] = l_coarse
            if c.use_fine:
                x = tgt["patch_latents"]
                fnoise = jax.random.normal(k_fine_noise, x.shape, jnp.float32)
                ft = flow.sample_time(k_fine_time, x.shape[:1])
                ctx, ctx_mask = self.fine_context(queries, tcot_hidden, tcot_mask)
                v = self.fine_velocity(
                    flow.interpolate(x, fnoise, ft), ft, jax.lax.stop_gradient(coarse), ctx, ctx_mask
                )
                fmask = None if future_mask is None else future_mask[:, :, None, None]
                l_fine = flow.flow_loss(v, x, fnoise, fmask)
                loss = loss + c.lambda_fine * l_fine
                metrics["l_fine"] = l_fine
        metrics["loss"] = loss
        return loss, metrics

    def stage2_loss(self, batch: Batch, rng: jax.Array):
        """(loss, metrics) of the stage-2 refiner: the mixed controller's L1 toward the expert chunk
        (residual target = expert − base), or the VLA-Touch bridge's loss. Everything upstream is
        stop-gradient; the trainer decides which parameters the optimizer updates."""
        c = self.cfg
        if not c.has_stage2:
            raise ConfigError(
                "this variant has no stage-2 component (use_controller=false and bridge=None); skip stage 2 "
                "(check cfg.has_stage2)"
            )
        base = jnp.asarray(batch["base_actions"], jnp.float32)
        expert = jnp.asarray(batch["expert_actions"], jnp.float32)
        obs = _obs(batch)
        if c.bridge is not None:
            force = batch.get("force")
            force = tactile_force_estimate(obs["tactile"]) if force is None else jnp.asarray(force, jnp.float32)
            loss = self.bridge_loss(base, expert, force, rng)
            return loss, {"loss": loss, "l_bridge": loss}
        future = jax.lax.stop_gradient(self.future_latents_for_controller(batch))
        if "row_tactile" in batch:  # every row corrected with its own step's frame, as the 30 Hz loop does
            residual = self.rowwise_residual(base, future, self.realtime_latents(batch["row_tactile"]))
        else:
            residual = self.controller(base, future, self.realtime_latents(obs["tactile"]))
        loss = controller_loss(residual, base, expert, batch.get("action_mask"))
        metrics = {"loss": loss, "l_controller": loss, "residual_abs_mean": jnp.mean(jnp.abs(residual))}
        return loss, metrics

    def rowwise_residual(self, base: jax.Array, future: jax.Array, row_latents: jax.Array) -> jax.Array:
        """The controller's residual [B, H, A] where row j sees the real-time latents of its own step,
        row_latents [B, H, pads, latent]: one controller call per (chunk, row) with `rows` = j, the call
        `controller_step` makes at step j of the chunk."""
        b, h = base.shape[:2]
        rep = lambda x: jnp.repeat(x, h, axis=0)  # [B, ...] -> [B * H, ...], chunk-major
        rows = jnp.tile(jnp.arange(h, dtype=jnp.int32), b)[:, None]
        flat = row_latents.reshape((b * h,) + row_latents.shape[2:])
        return self.controller(rep(base), rep(future), flat, rows=rows).reshape(base.shape)

    def future_latents_for_controller(self, batch: Batch, inference: bool = False) -> jax.Array:
        """The coarse future latents [B, K, latent] the controller reads (zeros without a coarse head)."""
        c = self.cfg
        b = batch["obs"]["proprio"].shape[0]
        if not c.use_coarse:
            return jnp.zeros((b, c.backbone.tactile_horizon, c.vmae.latent_dim), jnp.float32)
        ctx = self.encode_context(batch, inference=inference)
        return self.coarse_prediction(ctx["queries"])

    def bridge_loss(self, x0, x1, force, rng):
        """VLA-Touch refiner loss (see bridge.py): drift matching for the interpolant, chunk MSE otherwise."""
        bc = self.cfg.bridge
        if bc.kind != "interpolant":
            return jnp.mean(jnp.square(self.bridge(x0, force) - x1))
        k_t, k_z = jax.random.split(rng)
        t = jax.random.uniform(k_t, x0.shape[:1], jnp.float32)
        z = jax.random.normal(k_z, x0.shape, jnp.float32)
        te = t[:, None, None]
        x_t = (1.0 - te) * x0 + te * x1 + gamma(te, bc.gamma_scale) * z
        target = x1 - x0 + gamma_dot(te, bc.gamma_scale) * z
        return jnp.mean(jnp.square(self.bridge(x_t, t, x0, force) - target))

    def bridge_drift(self, x_t, t, x0, force):
        return self.bridge(x_t, t, x0, force)

    def bridge_direct(self, x0, force):
        return self.bridge(x0, force)

    # ---- inference pieces (used by inference.py) -------------------------------------------------------------
    def encode_context(self, batch: Batch, inference: bool = True):
        """Prefix + queries through the VLM expert once: kv_cache, context_mask, queries, context."""
        return self.backbone.encode_context(self.backbone_inputs(batch, inference=inference))

    def action_velocity(self, kv_cache, context_mask, x_t, t, adarms_mod=None):
        return self.backbone.velocity_from_cache(kv_cache, context_mask, x_t, t, adarms_mod)

    def action_time_condition(self, t):
        """The action expert's adaptive-norm condition [..., Da] of flow times t [...]."""
        return self.backbone.time_condition(t)

    def full_velocity(self, batch: Batch, x_t, t):
        """Velocity from one pass over the whole sequence (no cache): the reference for the cached path."""
        return self.backbone(self.backbone_inputs(batch, inference=True), x_t, t)["velocity"]

    def controller_residual(self, base_actions, future_latents, realtime_tactile, rows=None):
        """The controller's residual [B, H, A] on the real-time fields (VMAE class-token path); with `rows`
        int [B, R] only those steps' residuals [B, R, A] (see MixedController)."""
        drop = self.cfg.drop_tactile_at_inference
        latents = self.realtime_latents(realtime_tactile, drop=drop, global_only=True)
        return self.controller(base_actions, future_latents, latents, rows=rows)

    def __call__(self, batch: Batch, rng: jax.Array):
        """Touches every component once (so `init` creates all parameters) and returns the stage-1 loss.

        The stage-2 refiner is called on zero future latents rather than through `stage2_loss`, so init
        traces the backbone once.
        """
        loss, _ = self.stage1_loss(batch, rng)
        c = self.cfg
        base = jnp.asarray(batch["base_actions"], jnp.float32)
        if c.use_controller:
            future = jnp.zeros(base.shape[:1] + (c.backbone.tactile_horizon, c.vmae.latent_dim), jnp.float32)
            loss = loss + 0.0 * jnp.sum(self.controller(base, future, self.realtime_latents(_obs(batch)["tactile"])))
        if c.bridge is not None:
            loss = loss + 0.0 * self.bridge_loss(base, base, jnp.zeros(base.shape[:1] + (3,), jnp.float32), rng)
        return loss


# ---- batches and init ------------------------------------------------------------------------------------------
def dummy_batch(cfg: UniTacVLAConfig, batch_size: int = 1) -> dict[str, Any]:
    """A zero batch with every field the config reads (shapes per docs/MODELS.md), for init / eval_shape."""
    b, bc = batch_size, cfg.backbone
    h, w = cfg.image_hw
    th, tw = cfg.vmae.image_hw
    pads, ch = len(PADS), cfg.vmae.channels
    tactile = lambda *lead: jnp.zeros((b, *lead, pads, th, tw, ch), jnp.float32)
    ones = lambda n: jnp.ones((b, n), bool)
    batch = {
        "obs": {
            "images": jnp.zeros((b, len(CAMERAS), h, w, 3), jnp.uint8),
            "tactile": tactile(),
            "proprio": jnp.zeros((b, bc.state_dim), jnp.float32),
        },
        "instruction": {"ids": jnp.ones((b, cfg.instruction_len), jnp.int32), "mask": ones(cfg.instruction_len)},
        "actions": jnp.zeros((b, bc.action_horizon, bc.action_dim), jnp.float32),
        "future_tactile": tactile(bc.tactile_horizon),
        "future_mask": ones(bc.tactile_horizon),
        "tcot": {"ids": jnp.ones((b, cfg.tcot_len), jnp.int32), "mask": ones(cfg.tcot_len)},
        "contact": jnp.ones((b, pads), bool),
        "force": jnp.zeros((b, 3), jnp.float32),
        "base_actions": jnp.zeros((b, bc.action_horizon, bc.action_dim), jnp.float32),
        "expert_actions": jnp.zeros((b, bc.action_horizon, bc.action_dim), jnp.float32),
    }
    if cfg.tactile_history == "ssm":
        batch["tactile_history"] = tactile(cfg.history_len)
    return batch


def init_params(cfg: UniTacVLAConfig, rng: jax.Array, batch: Batch | None = None):
    """Parameters of every component, from `batch` (default: a dummy batch of 1). Jitted."""
    batch = dummy_batch(cfg, 1) if batch is None else batch
    model = UniTacVLA(cfg)
    k_params, k_loss = jax.random.split(rng)
    return jax.jit(model.init)(k_params, batch, k_loss)


def abstract_params(cfg: UniTacVLAConfig):
    """Parameter shapes without allocating them (jax.eval_shape of init)."""
    model = UniTacVLA(cfg)
    batch = dummy_batch(cfg, 1)
    return jax.eval_shape(lambda: model.init(jax.random.key(0), batch, jax.random.key(1)))


def random_params(cfg: UniTacVLAConfig, seed: int = 0, scale: float = 0.02):
    """Parameters of `init_params`' shapes drawn N(0, scale^2) leaf by leaf, without compiling init (which takes
    minutes at the large sizes): for benchmarks whose timings do not depend on the values."""
    leaves, treedef = jax.tree_util.tree_flatten(abstract_params(cfg))
    keys = jax.random.split(jax.random.key(seed), len(leaves))
    return jax.tree_util.tree_unflatten(
        treedef, [scale * jax.random.normal(k, s.shape, s.dtype) for k, s in zip(keys, leaves)]
    )


def load_pretrained_vmae(params, vmae_params):
    """Put a pretrained TactileVMAE's encoder (its params['params']['encoder']) into the composed model."""
    p = dict(params["params"])
    if "tactile_encoder" not in p:
        raise ValueError("this variant has no tactile encoder (it reads no tactile input); nothing to load")
    src = vmae_params["params"]["encoder"] if "params" in vmae_params else vmae_params["encoder"]
    want = jax.tree.map(jnp.shape, p["tactile_encoder"])
    got = jax.tree.map(jnp.shape, src)
    if want != got:
        raise ValueError("pretrained VMAE encoder does not match this model's VMAEConfig (different shapes)")
    p["tactile_encoder"] = src
    return {**params, "params": p}
