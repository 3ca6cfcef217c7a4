"""The transforms between raw robot units and the units a UniTacVLA model reads and writes.

Action representation (`UniTacVLAConfig.action_space`): "absolute" chunks are the joint targets normalised
with the `action` statistics; "delta" chunks (the default, openpi's DeltaActions) are the arm targets minus
the joint state at the chunk's start, normalised with the `action_delta` statistics, so the backbone
predicts the motion from where the arm is, not where it is in the workspace. "delta_step" chunks are the same
targets normalised per chunk position (`action_delta_step`, [H, 8]): the first steps move far less than the
last, so pooled statistics would give them a fraction of the range. The mixed controller and the VLA-Touch
bridge always work on absolute-normalised chunks (`delta_to_absolute_unit` converts the backbone's output),
so the 30 Hz runtime step needs no joint state and its contract does not change.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from unitac_jax.data.normstats import ARM_DIMS, NormStats, from_unit, to_unit

__all__ = [
    "NORM_MODE",
    "CONTACT_INDENT_MM",
    "TACTILE_SCALE_FLOOR_MM",
    "ACTION_SPACES",
    "DELTA_SPACES",
    "tactile_scale",
    "contact_from_tactile",
    "to_unit",
    "from_unit",
    "action_anchor",
    "delta_to_absolute_unit",
    "quantile_arrays",
    "delta_stats_arrays",
    "check_action_space",
]

NORM_MODE = "quantile"  # actions and proprio to ≈[-1, 1] (openpi's quantile normalisation)
# A pad is "in contact" (TacVLA's binary mask) when its gel is indented this much somewhere: well above the
# noise floor (0.01 mm std; the max over a 24x32 field of noise alone stays < 0.05 mm), about 1 N of load.
CONTACT_INDENT_MM = 0.1
TACTILE_SCALE_FLOOR_MM = 1e-2  # keeps a dataset with almost no contact from blowing the noise up

ACTION_SPACES = ("absolute", "delta", "delta_step")
DELTA_SPACES = ("delta", "delta_step")  # chunks relative to the chunk-start joint state


def tactile_scale(norm: NormStats) -> np.ndarray:
    """Per-channel divisor of the gel fields [3]: the dataset's std (mm). The models see fields / scale; a
    pure scale (no mean shift) keeps "no contact" at zero. The VMAE's KL/reconstruction balance needs it."""
    return np.maximum(np.asarray(norm["tactile"].std, np.float32), TACTILE_SCALE_FLOOR_MM)


def contact_from_tactile(tactile):
    """bool [..., 2]: per-pad contact mask from the observed fields [..., 2, Ht, Wt, 3] (no privileged state,
    so training and the real robot compute it the same way)."""
    return tactile[..., 0].max(axis=(-2, -1)) > CONTACT_INDENT_MM


def action_anchor(joint_pos):
    """[..., 8] offset that turns delta targets into absolute ones: the arm joint state, 0 for the gripper."""
    joint_pos = jnp.asarray(joint_pos, jnp.float32)[..., :ARM_DIMS]
    return jnp.concatenate([joint_pos, jnp.zeros(joint_pos.shape[:-1] + (1,), joint_pos.dtype)], axis=-1)


def delta_to_absolute_unit(delta_unit, joint_pos, delta_stats, action_stats):
    """A delta chunk [B, H, 8] in delta-normalised units → the same targets in absolute-normalised units.
    `joint_pos` [B, ≥7] raw joint state at the chunk's start; stats are {"q01", "q99"} arrays."""
    absolute = from_unit(delta_unit, delta_stats["q01"], delta_stats["q99"]) + action_anchor(joint_pos)[:, None]
    return to_unit(absolute, action_stats["q01"], action_stats["q99"])


def quantile_arrays(norm: NormStats, name: str) -> dict:
    f = norm[name]
    return {"q01": jnp.asarray(f.q01, jnp.float32), "q99": jnp.asarray(f.q99, jnp.float32)}


def delta_stats_arrays(norm: NormStats, action_space: str, action_horizon: int) -> dict:
    """The quantiles that normalise a delta chunk: {"q01", "q99"} [8] pooled over the chunk ("delta") or
    [H, 8], one pair per chunk position ("delta_step"); they broadcast against chunks [B, H, 8]."""
    check_action_space(action_space, norm, action_horizon)
    if action_space == "delta_step":
        q = quantile_arrays(norm, "action_delta_step")
        return {k: v.reshape(action_horizon, -1) for k, v in q.items()}
    if action_space == "delta":
        return quantile_arrays(norm, "action_delta")
    raise ValueError(f"{action_space!r} chunks are not deltas; use quantile_arrays(norm, 'action')")


def check_action_space(action_space: str, norm: NormStats, action_horizon: int) -> None:
    if action_space not in ACTION_SPACES:
        raise ValueError(f"action_space must be one of {ACTION_SPACES}, got {action_space!r}")
    if action_space == "delta_step" and "action_delta_step" not in norm.fields:
        raise ValueError(
            "delta_step actions need the 'action_delta_step' norm statistics, which this "
            "norm_stats.json lacks (written before per-position statistics existed): delete the run's "
            "norm_stats.json to recompute it, or train with --model.action_space=delta"
        )
    if action_space in DELTA_SPACES:
        if "action_delta" not in norm.fields:
            raise ValueError(
                "delta actions need the 'action_delta' norm statistics, which this norm_stats.json "
                "lacks (written before delta actions existed): delete the run's norm_stats.json to "
                "recompute it, or train with --model.action_space=absolute"
            )
        if norm.action_horizon != action_horizon:
            raise ValueError(
                f"norm stats' action_delta covers chunks of {norm.action_horizon} steps, the model's "
                f"action_horizon is {action_horizon}: delete norm_stats.json to recompute it"
            )
