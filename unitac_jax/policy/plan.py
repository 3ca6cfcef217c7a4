"""The chunk plan (every `execute_steps` control steps; 2 Hz by default), written once: raw observation →
normalised observation → `infer_chunk` → a delta chunk turned into absolute targets → VLA-Touch's bridge →
(optionally) raw joint targets.

The closed-loop evaluation, the exporter's chunk function and any other rollout (a DAgger student) call
`plan_chunk`, so what the robot executes is what evaluation measured. The normalisation statistics come as
a small pytree of arrays (`policy_stats`), not as constants: the exporter stores them in its parameters and
a jitted caller may pass them as arguments.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from unitac_jax.config import ConfigError
from unitac_jax.data.normstats import NormStats
from unitac_jax.models import inference
from unitac_jax.policy.transforms import (
    DELTA_SPACES,
    action_anchor,
    check_action_space,
    contact_from_tactile,
    delta_stats_arrays,
    delta_to_absolute_unit,
    from_unit,
    quantile_arrays,
    tactile_scale,
    to_unit,
)


def check_execute_steps(execute_steps: int, action_horizon: int) -> int:
    """`execute_steps` (control steps executed per chunk before replanning) if it is in 1 .. `action_horizon`:
    past the chunk's end there is no planned action to execute."""
    if not isinstance(execute_steps, (int, np.integer)) or not 1 <= execute_steps <= action_horizon:
        raise ConfigError(
            f"model.execute_steps={execute_steps!r}: must be an integer from 1 to the action horizon "
            f"{action_horizon} (set --model.execute_steps=N with 1 <= N <= {action_horizon})"
        )
    return int(execute_steps)


# The keys of `policy_stats`: every quantile pair is {"q01", "q99"}; "action_delta" only for delta spaces.
STATS_KEYS = ("proprio", "action", "tactile_scale", "action_delta")


def policy_stats(norm: NormStats, action_space: str, action_horizon: int) -> dict[str, Any]:
    """The statistics a policy reads, as float32 arrays: {"proprio", "action"} quantiles, "tactile_scale" [3]
    and, for a delta action space, "action_delta" (`delta_stats_arrays`). Checks the action space first."""
    stats = {
        "proprio": quantile_arrays(norm, "proprio"),
        "action": quantile_arrays(norm, "action"),
        "tactile_scale": jnp.asarray(tactile_scale(norm)),
    }
    if action_space in DELTA_SPACES:
        stats["action_delta"] = delta_stats_arrays(norm, action_space, action_horizon)
    else:  # an absolute space has no delta statistics; the name is still checked
        check_action_space(action_space, norm, action_horizon)
    return stats


def normalize_obs(obs: dict, stats: dict) -> dict:
    """What the model was trained on: quantile-normalised proprio, gel fields over the dataset's scale."""
    proprio = stats["proprio"]
    return dict(
        obs,
        proprio=to_unit(obs["proprio"].astype(jnp.float32), proprio["q01"], proprio["q99"]),
        tactile=obs["tactile"] / stats["tactile_scale"],
    )


def actions_to_unit(actions, stats: dict):
    """Raw joint targets [..., 8] → absolute-normalised units."""
    return to_unit(actions, stats["action"]["q01"], stats["action"]["q99"])


def actions_from_unit(actions, stats: dict):
    """Absolute-normalised actions [..., 8] → raw joint targets (rad) and gripper command."""
    return from_unit(actions, stats["action"]["q01"], stats["action"]["q99"])


def chunk_extras(raw_tactile, history=None) -> dict:
    """The extra model inputs a 2 Hz plan takes besides the observation: the contact flag from the raw gel
    fields and, for the SSM tactile-history variants, the history of normalised fields [B, L, ...]."""
    out = {"contact": contact_from_tactile(raw_tactile)}
    if history is not None:
        out["tactile_history"] = history
    return out


def initial_tactile_history(raw_tactile, scale, hist_len: int):
    """The SSM variants' tactile history at reset: the first normalised field repeated `hist_len` times
    ([B, 0] when none)."""
    if not hist_len:
        return jnp.zeros((raw_tactile.shape[0], 0))
    return jnp.repeat(raw_tactile[:, None] / scale, hist_len, axis=1)


# Real-time chunking's cap on the guidance weight (Black et al. 2025 use 5): the uncapped weight grows without
# bound at the start of the flow, where the denoised estimate is mostly noise.
RTC_MAX_GUIDANCE = 5.0


def rtc_weights(horizon: int, executed: int, frozen: int) -> jax.Array:
    """[H] how strongly row j of the next chunk is pulled toward row `executed` + j of the previous one (Black et
    al. 2025's soft mask): 1 for the first `frozen` rows (the steps in flight while the next chunk computes),
    then decaying exponentially to 0 at the previous chunk's end, 0 past it (nothing there to agree with)."""
    j = jnp.arange(horizon, dtype=jnp.float32)
    overlap = horizon - executed
    c = (overlap - j) / (overlap - frozen + 1)
    soft = c * jnp.expm1(c) / jnp.expm1(1.0)
    return jnp.where(j < frozen, 1.0, jnp.where(j < overlap, soft, 0.0))


def check_rtc(executed: int, frozen: int, horizon: int) -> None:
    """The rows in flight must lie in the previous chunk's unexecuted tail: executed + frozen <= horizon."""
    if not 0 <= frozen or executed + frozen > horizon:
        raise ConfigError(
            f"model.rtc_frozen_steps={frozen}: with execute_steps={executed} the previous chunk has "
            f"{horizon - executed} unexecuted rows, so at most that many are in flight (set "
            f"--model.rtc_frozen_steps to 0 .. {max(horizon - executed, 0)})"
        )


def absolute_unit_to_model(actions, cfg, stats: dict, joint_state):
    """Absolute-normalised actions [B, H, 8] → the backbone's action units (the inverse of the delta chunk's
    conversion in `plan_normalized_chunk`), relative to the raw joint state [B, >=7] at the new chunk's start."""
    if cfg.action_space not in DELTA_SPACES:
        return actions
    raw = from_unit(actions, stats["action"]["q01"], stats["action"]["q99"]) - action_anchor(joint_state)[:, None]
    return to_unit(raw, stats["action_delta"]["q01"], stats["action_delta"]["q99"])


def plan_normalized_chunk(
    params,
    cfg,
    stats: dict,
    obs_n: dict,
    instruction: dict,
    key: jax.Array,
    joint_state,
    num_flow_steps: int,
    extras: dict,
    previous: dict | None = None,
    executed: int = 0,
    frozen: int = 0,
) -> dict[str, jax.Array]:
    """`plan_chunk` from an already normalised observation (a training batch's, say): `infer_chunk`; a delta
    chunk turned into absolute-normalised targets from the raw joint state [B, >=7] at the chunk's start;
    VLA-Touch's bridge refinement of the whole chunk. -> {"actions" [B, H, 8], "future_latents"}.

    Real-time chunking: `previous` {"actions": the last plan's absolute-normalised chunk [B, H, 8], "valid":
    bool [B] (False before the first plan)} of which `executed` rows have run; the flow is guided so the new
    chunk agrees with its unexecuted rows (`rtc_weights`), and its first `frozen` rows are the previous chunk's
    exactly: they are the steps already in flight when the new chunk arrives."""
    guide, tail = None, None
    if previous is not None:
        h = cfg.backbone.action_horizon
        tail = jnp.take(previous["actions"], jnp.minimum(jnp.arange(h) + executed, h - 1), axis=1)
        valid = jnp.asarray(previous["valid"], jnp.float32)[:, None]
        guide = {
            "target": absolute_unit_to_model(tail, cfg, stats, joint_state),
            "weights": valid * rtc_weights(h, executed, frozen)[None],
            # an Euler step of 1 / num_flow_steps with a larger weight would carry the estimate past the target
            "max_guidance": min(RTC_MAX_GUIDANCE, float(num_flow_steps)),
        }
    chunk = inference.infer_chunk(
        params, cfg, obs_n, instruction, key, num_steps=num_flow_steps, extras=extras, guide=guide
    )
    actions = chunk["actions"]
    if cfg.action_space in DELTA_SPACES:
        actions = delta_to_absolute_unit(actions, joint_state, stats["action_delta"], stats["action"])
    if cfg.bridge is not None:  # VLA-Touch refines the whole chunk once, from the tactile force estimate
        actions = inference.refine_chunk(params, cfg, actions, obs_n["tactile"])
    if previous is not None and frozen:
        in_flight = (jnp.arange(actions.shape[1]) < frozen)[None, :, None] & previous["valid"][:, None, None]
        actions = jnp.where(in_flight, tail, actions)
    out = {"actions": actions, "future_latents": chunk["future_latents"]}
    if "tcot_ids" in chunk:  # the T-CoT text the plan was conditioned on, for scoring against the sim's labels
        out["tcot_ids"], out["tcot_mask"] = chunk["tcot_ids"], chunk["tcot_mask"]
    return out


def plan_chunk(
    params,
    cfg,
    stats: dict,
    obs: dict,
    instruction: dict,
    key: jax.Array,
    num_flow_steps: int,
    history=None,
    raw_actions: bool = False,
    previous: dict | None = None,
    executed: int = 0,
    frozen: int = 0,
) -> dict[str, jax.Array]:
    """The 2 Hz plan of a raw observation batch (images uint8, tactile mm, proprio with the joint state first):
    a pure, jittable function of (model params, model config, `policy_stats` arrays, obs, instruction
    {"ids", "mask"} [B, L], key). `history`: the SSM variants' normalised tactile history [B, L, ...].
    -> {"actions" [B, H, 8]: absolute-normalised (the controller's units), raw targets with `raw_actions`;
    "future_latents" [B, K, latent]}. `previous`, `executed`, `frozen`: real-time chunking, see
    `plan_normalized_chunk`."""
    joint_state = obs["proprio"].astype(jnp.float32)
    chunk = plan_normalized_chunk(
        params,
        cfg,
        stats,
        normalize_obs(obs, stats),
        instruction,
        key,
        joint_state,
        num_flow_steps,
        chunk_extras(obs["tactile"], history),
        previous,
        executed,
        frozen,
    )
    if raw_actions:
        chunk = dict(chunk, actions=actions_from_unit(chunk["actions"], stats))
    return chunk
