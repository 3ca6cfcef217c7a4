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
) -> dict[str, jax.Array]:
    """`plan_chunk` from an already normalised observation (a training batch's, say): `infer_chunk`; a delta
    chunk turned into absolute-normalised targets from the raw joint state [B, >=7] at the chunk's start;
    VLA-Touch's bridge refinement of the whole chunk. -> {"actions" [B, H, 8], "future_latents"}."""
    chunk = inference.infer_chunk(params, cfg, obs_n, instruction, key, num_steps=num_flow_steps, extras=extras)
    actions = chunk["actions"]
    if cfg.action_space in DELTA_SPACES:
        actions = delta_to_absolute_unit(actions, joint_state, stats["action_delta"], stats["action"])
    if cfg.bridge is not None:  # VLA-Touch refines the whole chunk once, from the tactile force estimate
        actions = inference.refine_chunk(params, cfg, actions, obs_n["tactile"])
    return {"actions": actions, "future_latents": chunk["future_latents"]}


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
) -> dict[str, jax.Array]:
    """The 2 Hz plan of a raw observation batch (images uint8, tactile mm, proprio with the joint state first):
    a pure, jittable function of (model params, model config, `policy_stats` arrays, obs, instruction
    {"ids", "mask"} [B, L], key). `history`: the SSM variants' normalised tactile history [B, L, ...].
    -> {"actions" [B, H, 8]: absolute-normalised (the controller's units), raw targets with `raw_actions`;
    "future_latents" [B, K, latent]}."""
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
    )
    if raw_actions:
        chunk = dict(chunk, actions=actions_from_unit(chunk["actions"], stats))
    return chunk
