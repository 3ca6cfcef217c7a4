"""The policy interface the exporter serialises: two pure functions, their parameters and their schema.

The model side (``unitac_jax.export.model_policy.make_policy_functions``) builds one of these from a trained
checkpoint; the exporter turns it into a runtime artefact. Keeping this contract small and explicit lets the
export/runtime machinery be built and tested independently of the model's internals.

Normalisation contract: both functions take observations and return actions in *raw physical units*
(radians, metres, raw tactile fields, uint8 pixels). Normalisation happens inside the functions, with the
statistics carried as arrays in ``params`` (so they are arguments of the exported function, not constants
baked into it). ``norm_stats`` is the same information as JSON, kept in the artefact for audit, for the
session logger and for retraining; the runtime never normalises anything itself. This keeps one source of
truth for the maths (the traced function) and makes a runtime that forgets to normalise impossible.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable

import numpy as np

from unitac_jax.schema import ACTION_DIM, ObsSpec, SchemaError

LATENT_DIM = 32  # global tactile latent per future step (the VMAE latent, docs/CONTRACT.md)


@dataclasses.dataclass(frozen=True)
class PolicyFunctions:
    """What a checkpoint becomes before export.

    chunk_fn(chunk_params, obs, instruction_ids, rng) -> {"actions": f32[B,H,8], "future_latents": f32[B,K,32]}
        obs = {"images": u8[B,2,Hi,Wi,3], "tactile": f32[B,2,Ht,Wt,3], "proprio": f32[B,16]},
        instruction_ids i32[B,L], rng u32[2] (raw threefry key data). Runs at 2 Hz.
    controller_fn(controller_params, base_chunk f32[B,H,8], future_latents f32[B,K,32],
                  tactile f32[B,2,Ht,Wt,3], step_idx i32[B]) -> action f32[B,8]. Runs at 30 Hz.

    The two functions take separate parameter pytrees so the 30 Hz path never moves the backbone's weights.
    """

    chunk_fn: Callable
    controller_fn: Callable
    chunk_params: Any
    controller_params: Any
    norm_stats: dict
    obs_spec: ObsSpec
    action_horizon: int
    tactile_horizon: int
    instruction_len: int
    latent_dim: int = LATENT_DIM
    model_name: str = "unknown"  # written to the manifest so a benchmark says what it timed
    # how the functions compute where a choice was made at export (e.g. {"num_flow_steps": 10}): the manifest's
    # "inference" section, so a latency or a success rate can be traced to it
    inference: dict = dataclasses.field(default_factory=dict)

    def __post_init__(self):
        for name in ("action_horizon", "tactile_horizon", "instruction_len", "latent_dim"):
            v = getattr(self, name)
            if not isinstance(v, (int, np.integer)) or v <= 0:
                raise ValueError(f"PolicyFunctions.{name} must be a positive int, got {v!r}")
        if not isinstance(self.obs_spec, ObsSpec):
            raise ValueError(
                f"PolicyFunctions.obs_spec must be a unitac_jax.schema.ObsSpec, got {type(self.obs_spec).__name__}"
            )
        if not callable(self.chunk_fn) or not callable(self.controller_fn):
            raise ValueError("PolicyFunctions.chunk_fn and controller_fn must be callables")

    def example_inputs(self, batch: int = 1, seed: int = 0) -> dict[str, Any]:
        """Random inputs that satisfy the schema (for export checks, tests and benchmarks)."""
        return example_inputs(
            self.obs_spec,
            self.action_horizon,
            self.tactile_horizon,
            self.instruction_len,
            self.latent_dim,
            batch=batch,
            seed=seed,
        )


def example_inputs(
    obs_spec: ObsSpec,
    action_horizon: int,
    tactile_horizon: int,
    instruction_len: int,
    latent_dim: int = LATENT_DIM,
    batch: int = 1,
    seed: int = 0,
) -> dict[str, Any]:
    rs = np.random.default_rng(seed)
    shapes = obs_spec.shapes()
    obs = {
        "images": rs.integers(0, 256, (batch, *shapes["images"][0]), dtype=np.uint8),
        "tactile": rs.normal(0.0, 0.5, (batch, *shapes["tactile"][0])).astype(np.float32),
        "proprio": rs.normal(0.0, 0.5, (batch, *shapes["proprio"][0])).astype(np.float32),
    }
    return {
        "obs": obs,
        "instruction_ids": rs.integers(1, 100, (batch, instruction_len), dtype=np.int32),
        "rng": rs.integers(0, 2**32, (2,), dtype=np.uint32),
        "base_chunk": rs.normal(0.0, 0.3, (batch, action_horizon, ACTION_DIM)).astype(np.float32),
        "future_latents": rs.normal(0.0, 1.0, (batch, tactile_horizon, latent_dim)).astype(np.float32),
        "tactile": obs["tactile"],
        "step_idx": rs.integers(0, action_horizon, (batch,), dtype=np.int32),
    }


def check_policy_outputs(
    out: Any, batch: int, action_horizon: int, tactile_horizon: int, latent_dim: int, where: str = "chunk_fn"
) -> None:
    """The chunk function's outputs must match the contract the controller and runtime rely on."""
    if not isinstance(out, dict) or set(out) != {"actions", "future_latents"}:
        keys = sorted(out) if isinstance(out, dict) else type(out).__name__
        raise SchemaError(f"{where} must return a dict with keys ['actions', 'future_latents'], got {keys}")
    want = {"actions": (batch, action_horizon, ACTION_DIM), "future_latents": (batch, tactile_horizon, latent_dim)}
    for k, shape in want.items():
        got = tuple(out[k].shape)
        if got != shape:
            raise SchemaError(f"{where} output {k!r} has shape {got}, expected {shape}")
        if np.dtype(out[k].dtype) != np.float32:
            raise SchemaError(f"{where} output {k!r} has dtype {out[k].dtype}, expected float32")
