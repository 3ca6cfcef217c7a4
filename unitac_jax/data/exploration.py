"""Exploration noise on the expert's executed actions (DART: Laskey et al., "DART: Noise Injection for
Robust Imitation Learning", CoRL 2017).

A scripted expert that never errs demonstrates only its own nominal path. The policy trained on it never sees
a state a little off that path, nor the correction from there, so its first small error compounds; and the
quantities that only the cameras show (where the socket is) explain the demonstrated actions only in the
few steps before the expert has removed them. In insert_usb the alignment is a few per cent of
the samples, and policies trained on such data ignore the images (docs/STATUS.md).

With exploration noise, synthesis executes `expert action + noise` on the seven arm joints while the
dataset records the expert's clean action as the label. The expert is closed-loop (it replans from the
privileged state every step), so every label is the correction from wherever the noise has taken the arm.
The noise is an Ornstein–Uhlenbeck process per joint: stationary std `std_rad`, correlation time
`tau_steps` control steps, so it drifts the arm millimetres away rather than jittering it in place (a PD
servo filters white noise out). `steps > 0` limits it to the first `steps` control steps, e.g. the
approach of an insertion, where the expert's alignment tolerance would otherwise turn a noisy descent into
endless retries. The gripper command is never perturbed.

Everything here is pure and per episode: `init(noise, key)` draws the start of the process from its
stationary law, `advance(noise, state, t)` returns the next state and the joint-target offset [8] for
control step t.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

NUM_ARM_JOINTS = 7


@dataclasses.dataclass(frozen=True)
class ExplorationNoise:
    std_rad: float = 0.0  # stationary std of each arm joint's target offset (0: no noise)
    tau_steps: float = 10.0  # correlation time of the OU process, control steps
    steps: int = 0  # noise only in the first `steps` control steps of an episode (0: all of it)

    def __post_init__(self):
        if not np.isfinite(self.std_rad) or self.std_rad < 0:
            raise ValueError(f"ExplorationNoise.std_rad must be a finite number >= 0 (rad), got {self.std_rad}")
        if not np.isfinite(self.tau_steps) or self.tau_steps <= 0:
            raise ValueError(f"ExplorationNoise.tau_steps must be > 0 control steps, got {self.tau_steps}")
        if self.steps < 0:
            raise ValueError(f"ExplorationNoise.steps must be >= 0 (0: the whole episode), got {self.steps}")

    @property
    def enabled(self) -> bool:
        return self.std_rad > 0

    def describe(self) -> str:
        if not self.enabled:
            return "none"
        window = f"first {self.steps} steps" if self.steps else "whole episode"
        return f"OU std {self.std_rad:g} rad, tau {self.tau_steps:g} steps, {window}"


def init(noise: ExplorationNoise, key: jax.Array) -> dict:
    k_next, k_start = jax.random.split(key)
    value = noise.std_rad * jax.random.normal(k_start, (NUM_ARM_JOINTS,), jnp.float32)
    return {"key": k_next, "value": value}


def advance(noise: ExplorationNoise, state: dict, t: jax.Array) -> tuple[dict, jax.Array]:
    """(next state, offset [8] to add to the action executed at control step t; gripper entry 0)."""
    decay = float(np.exp(-1.0 / noise.tau_steps))
    key, k = jax.random.split(state["key"])
    value = decay * state["value"] + noise.std_rad * float(np.sqrt(1.0 - decay**2)) * jax.random.normal(
        k, (NUM_ARM_JOINTS,), jnp.float32
    )
    active = (t < noise.steps) if noise.steps else jnp.ones((), bool)
    offset = jnp.where(active, state["value"], 0.0)
    return {"key": key, "value": value}, jnp.concatenate([offset, jnp.zeros((1,), jnp.float32)])
