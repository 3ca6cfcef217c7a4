"""Action-tactile mixed controller (docs/CONTRACT.md).

A small bidirectional transformer over three token groups:
- H base-action tokens (the backbone's chunk, one per control step),
- K predicted future tactile latents (global, or spatially pooled, per future step),
- 2 real-time tactile latents (the current global latent of each pad),
whose action-token outputs go through a zero-initialised head and `residual_bound * tanh`, so the residual
starts at exactly 0 and can never leave [-bound, bound].  Actions are in the model's normalised units.

At 30 Hz the runtime calls `controller_step` with the chunk, the prediction made with it and the newest
real-time latents, and gets the corrected action for the current step of the chunk.
"""

from __future__ import annotations

import dataclasses

import flax.linen as nn
import jax
import jax.numpy as jnp

from unitac_jax.config import ConfigError
from unitac_jax.models.layers import LayerNorm, TransformerBlock, resolve_dtype
from unitac_jax.schema import ACTION_DIM, ACTION_HORIZON, PADS, TACTILE_HORIZON


@dataclasses.dataclass(frozen=True)
class ControllerConfig:
    depth: int = 6
    width: int = 192
    num_heads: int = 3
    mlp_ratio: float = 4.0
    residual_bound: float = 0.1  # in normalised action units; |residual| <= bound elementwise
    action_dim: int = ACTION_DIM
    horizon: int = ACTION_HORIZON  # H: steps of the base action chunk
    tactile_horizon: int = TACTILE_HORIZON  # K: predicted future tactile steps
    latent_dim: int = 32
    num_pads: int = len(PADS)
    compute_dtype: str = "float32"
    # Inference layout: q/k/v as one matmul per block (layers.Attention `fused`; inference.per_layer_inference
    # converts a trained controller's params). Training keeps it off.
    fused_qkv: bool = False

    def __post_init__(self):
        if self.width % self.num_heads:
            raise ConfigError(f"ControllerConfig: width {self.width} must be divisible by num_heads {self.num_heads}")
        if not self.residual_bound > 0:
            raise ConfigError(f"ControllerConfig: residual_bound must be > 0, got {self.residual_bound}")


CONTROLLER_PRESETS: dict[str, ControllerConfig] = {
    "tiny": ControllerConfig(depth=2, width=32, num_heads=2),
    "paper": ControllerConfig(depth=6, width=192, num_heads=3),
}


class MixedController(nn.Module):
    cfg: ControllerConfig

    @nn.compact
    def __call__(
        self,
        base_actions: jax.Array,
        future_latents: jax.Array,
        realtime_latents: jax.Array,
        rows: jax.Array | None = None,
    ) -> jax.Array:
        """base_actions [B, H, A], future_latents [B, K, latent], realtime_latents [B, pads, latent]
        -> residual [B, H, A] (fp32), |residual| <= residual_bound.

        `rows` int [B, R] (action-token indices in [0, H)): only those steps' residuals, [B, R, A]. The last
        block then computes those rows alone (they still attend every token), so the 30 Hz step, which
        reads one action, does not pay for the others; the values equal the full call's rows."""
        cfg = self.cfg
        self._check(base_actions, future_latents, realtime_latents)
        dtype = resolve_dtype(cfg.compute_dtype)
        d = cfg.width
        h, k = base_actions.shape[1], future_latents.shape[1]
        action_pos = self.param("action_pos", nn.initializers.normal(0.02), (cfg.horizon, d))
        future_pos = self.param("future_pos", nn.initializers.normal(0.02), (cfg.tactile_horizon, d))
        pad_embed = self.param("pad_embed", nn.initializers.normal(0.02), (cfg.num_pads, d))
        a = nn.Dense(d, dtype=dtype, name="action_in")(base_actions.astype(dtype)) + action_pos[:h].astype(dtype)
        f = nn.Dense(d, dtype=dtype, name="future_in")(future_latents.astype(dtype)) + future_pos[:k].astype(dtype)
        r = nn.Dense(d, dtype=dtype, name="realtime_in")(realtime_latents.astype(dtype)) + pad_embed.astype(dtype)
        x = jnp.concatenate([a, f, r], axis=1)
        for i in range(cfg.depth):
            last_rows = rows if i == cfg.depth - 1 else None
            x = TransformerBlock(cfg.num_heads, cfg.mlp_ratio, dtype=dtype, fused=cfg.fused_qkv, name=f"block_{i}")(
                x, rows=last_rows
            )
        if rows is not None and cfg.depth == 0:
            x = jnp.take_along_axis(x, rows[..., None], axis=1)
        x = LayerNorm(dtype=dtype, name="norm")(x if rows is not None else x[:, :h])
        raw = nn.Dense(cfg.action_dim, dtype=jnp.float32, kernel_init=nn.initializers.zeros, name="head")(x)
        return cfg.residual_bound * jnp.tanh(raw.astype(jnp.float32))

    def _check(self, base_actions, future_latents, realtime_latents) -> None:
        cfg = self.cfg
        if base_actions.ndim != 3 or base_actions.shape[2] != cfg.action_dim or base_actions.shape[1] > cfg.horizon:
            raise ValueError(
                f"MixedController: base_actions must be [B, H<={cfg.horizon}, A={cfg.action_dim}], got "
                f"{tuple(base_actions.shape)}"
            )
        b = base_actions.shape[0]
        if (
            future_latents.ndim != 3
            or future_latents.shape[0] != b
            or future_latents.shape[1] > cfg.tactile_horizon
            or future_latents.shape[2] != cfg.latent_dim
        ):
            raise ValueError(
                f"MixedController: future_latents must be [B={b}, K<={cfg.tactile_horizon}, {cfg.latent_dim}] "
                f"(pool spatial latents over patches first), got {tuple(future_latents.shape)}"
            )
        if tuple(realtime_latents.shape) != (b, cfg.num_pads, cfg.latent_dim):
            raise ValueError(
                f"MixedController: realtime_latents must be [B={b}, pads={cfg.num_pads}, {cfg.latent_dim}] "
                f"(the VMAE global latent of each pad now), got {tuple(realtime_latents.shape)}"
            )

    @nn.nowrap
    def step(self, params, base_actions, future_latents, realtime_latents, step_index) -> jax.Array:
        """See `controller_step`."""
        return controller_step(self, params, base_actions, future_latents, realtime_latents, step_index)


def controller_step(
    model: MixedController,
    params,
    base_actions: jax.Array,
    future_latents: jax.Array,
    realtime_latents: jax.Array,
    step_index: jax.Array | int,
) -> jax.Array:
    """Corrected action for the current control step: base_actions[:, i] + residual[:, i] -> [B, A].

    `step_index` is a scalar or [B] int (steps since the chunk started), traced, so one compiled function
    serves every step; it is clipped to the chunk.
    """
    residual = model.apply(params, base_actions, future_latents, realtime_latents)
    b, h = base_actions.shape[:2]
    idx = jnp.clip(jnp.broadcast_to(jnp.asarray(step_index, jnp.int32), (b,)), 0, h - 1)
    corrected = base_actions.astype(jnp.float32) + residual
    return jnp.take_along_axis(corrected, idx[:, None, None], axis=1)[:, 0]


def controller_loss(
    residual: jax.Array, base_actions: jax.Array, target_actions: jax.Array, mask: jax.Array | None = None
) -> jax.Array:
    """L1 between the corrected chunk (base + residual) and the target (expert / recovery) chunk.

    `mask` [B, H] (1 = valid step) drops padding at episode ends.
    """
    if residual.shape != base_actions.shape or target_actions.shape != base_actions.shape:
        raise ValueError(
            f"controller_loss: residual {residual.shape}, base {base_actions.shape} and target "
            f"{target_actions.shape} must all be [B, H, A]"
        )
    err = jnp.abs(base_actions.astype(jnp.float32) + residual - target_actions.astype(jnp.float32))
    if mask is None:
        return jnp.mean(err)
    m = jnp.broadcast_to(jnp.asarray(mask, jnp.float32)[..., None], err.shape)
    return jnp.sum(err * m) / jnp.maximum(jnp.sum(m), 1.0)
