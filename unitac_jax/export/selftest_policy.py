"""A small but real Flax policy for exercising the export/runtime path — NOT the UniTacVLA model.

It exists so the exporter, the runtime, the server and the control loop can be tested and benchmarked
end to end before (and independently of) the real model: convolutions over both cameras and both gel
pads, an instruction embedding, proprio normalised with stats carried in the params, a three-step Euler
flow from rng noise to an action chunk (so the rng argument matters, as in the real flow-matching head),
and a tanh-bounded residual controller that reads the chunk at ``step_idx``. Anything timed on it is a
measurement of the machinery, not of the model; artefacts built from it say ``model_name`` =
"export-selftest" in their manifest.
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from unitac_jax.export.policy_fns import LATENT_DIM, PolicyFunctions, example_inputs
from unitac_jax.schema import ACTION_DIM, PROPRIO_DIM, ObsSpec

SELFTEST_MODEL_NAME = "export-selftest"
VOCAB_SIZE = 128
_EULER_STEPS = 3


class _ConvEncoder(nn.Module):
    features: int

    @nn.compact
    def __call__(self, x):  # x: [N, H, W, C] -> [N, features]
        x = nn.gelu(nn.Conv(self.features, (3, 3), strides=(2, 2))(x))
        x = nn.gelu(nn.Conv(self.features, (3, 3), strides=(2, 2))(x))
        return x.mean(axis=(1, 2))


class _ChunkNet(nn.Module):
    action_horizon: int
    tactile_horizon: int
    width: int = 32

    @nn.compact
    def __call__(self, obs, instruction_ids, noise, norm):
        b = obs["images"].shape[0]
        images = obs["images"].astype(jnp.float32) / 255.0
        img = _ConvEncoder(self.width, name="image_enc")(images.reshape(-1, *images.shape[2:])).reshape(b, -1)
        tac = obs["tactile"]
        tac_feat = _ConvEncoder(self.width, name="tactile_enc")(tac.reshape(-1, *tac.shape[2:])).reshape(b, -1)
        proprio = (obs["proprio"] - norm["proprio_mean"]) / norm["proprio_std"]
        text = nn.Embed(VOCAB_SIZE, self.width, name="embed")(instruction_ids % VOCAB_SIZE).mean(axis=1)
        ctx = nn.gelu(nn.Dense(self.width, name="fuse")(jnp.concatenate([img, tac_feat, proprio, text], -1)))
        latents = nn.Dense(self.tactile_horizon * LATENT_DIM, name="latent_head")(ctx)
        latents = latents.reshape(b, self.tactile_horizon, LATENT_DIM)

        # Euler integration of a learned velocity field from noise (t=0) to a normalised chunk (t=1).
        velocity = nn.Dense(self.action_horizon * ACTION_DIM, name="velocity")
        x = noise.reshape(b, -1)
        for i in range(_EULER_STEPS):
            t = jnp.full((b, 1), i / _EULER_STEPS, jnp.float32)
            x = x + velocity(jnp.concatenate([x, ctx, t], -1)) / _EULER_STEPS
        actions = x.reshape(b, self.action_horizon, ACTION_DIM) * norm["action_std"] + norm["action_mean"]
        return {"actions": actions, "future_latents": latents}


class _ControllerNet(nn.Module):
    width: int = 32
    max_residual: float = 0.05  # rad / m: the controller corrects, it does not replace the chunk

    @nn.compact
    def __call__(self, base_chunk, future_latents, tactile, step_idx, norm):
        b = base_chunk.shape[0]
        idx = jnp.clip(step_idx, 0, base_chunk.shape[1] - 1)
        base = jnp.take_along_axis(base_chunk, idx[:, None, None], axis=1)[:, 0]
        tac_feat = _ConvEncoder(self.width, name="tactile_enc")(tactile.reshape(-1, *tactile.shape[2:])).reshape(b, -1)
        base_n = (base - norm["action_mean"]) / norm["action_std"]
        h = jnp.concatenate([base_n, future_latents.mean(axis=1), tac_feat], -1)
        h = nn.gelu(nn.Dense(self.width, name="hidden")(h))
        residual = self.max_residual * jnp.tanh(nn.Dense(ACTION_DIM, name="residual")(h))
        return base + residual


def _norm_arrays(norm_stats: dict) -> dict:
    return {k: jnp.asarray(np.asarray(v, np.float32)) for k, v in norm_stats.items()}


def _numpy_init(shapes, rs: np.random.Generator):
    """LeCun-normal weights, zero biases, drawn on the host: Flax's eager init would compile every layer's
    initialiser separately (tens of seconds on a busy 2-core CI machine) for weights nobody trains."""

    def leaf(s):
        if len(s.shape) < 2:
            return jnp.zeros(s.shape, s.dtype)
        fan_in = int(np.prod(s.shape[:-1]))
        return jnp.asarray(rs.normal(0.0, 1.0 / np.sqrt(fan_in), s.shape).astype(s.dtype))

    return jax.tree_util.tree_map(leaf, shapes)


def make_selftest_policy_functions(
    obs_spec: ObsSpec = ObsSpec(),
    action_horizon: int = 15,
    tactile_horizon: int = 12,
    instruction_len: int = 16,
    seed: int = 0,
    width: int = 32,
    action_mean=None,
    action_std=None,
) -> PolicyFunctions:
    """Initialise the self-test network and wrap it in the PolicyFunctions contract.

    ``action_mean`` / ``action_std`` (8 values) set the action statistics, e.g. a robot's home pose and a
    small spread so the untrained network commands motions near it; by default they are random."""
    rs = np.random.default_rng(seed)
    norm_stats = {
        "proprio_mean": rs.normal(0, 0.1, PROPRIO_DIM).round(4).tolist(),
        "proprio_std": rs.uniform(0.5, 1.5, PROPRIO_DIM).round(4).tolist(),
        "action_mean": rs.normal(0, 0.1, ACTION_DIM).round(4).tolist(),
        "action_std": rs.uniform(0.2, 0.8, ACTION_DIM).round(4).tolist(),
    }
    if action_mean is not None:
        norm_stats["action_mean"] = [float(v) for v in np.asarray(action_mean, np.float64).reshape(ACTION_DIM)]
    if action_std is not None:
        norm_stats["action_std"] = [float(v) for v in np.asarray(action_std, np.float64).reshape(ACTION_DIM)]
    chunk_net = _ChunkNet(action_horizon, tactile_horizon, width)
    ctrl_net = _ControllerNet(width)
    ex = example_inputs(obs_spec, action_horizon, tactile_horizon, instruction_len, batch=1, seed=seed)
    norm = _norm_arrays(norm_stats)
    key = jax.random.PRNGKey(seed)
    noise = jnp.zeros((1, action_horizon, ACTION_DIM), jnp.float32)
    chunk_vars = _numpy_init(jax.eval_shape(chunk_net.init, key, ex["obs"], ex["instruction_ids"], noise, norm), rs)
    ctrl_vars = _numpy_init(
        jax.eval_shape(ctrl_net.init, key, ex["base_chunk"], ex["future_latents"], ex["tactile"], ex["step_idx"], norm),
        rs,
    )

    def chunk_fn(params, obs, instruction_ids, rng):
        b = obs["proprio"].shape[0]
        noise = jax.random.normal(jax.random.wrap_key_data(rng, impl="threefry2x32"), (b, action_horizon, ACTION_DIM))
        return chunk_net.apply(params["net"], obs, instruction_ids, noise, params["norm"])

    def controller_fn(params, base_chunk, future_latents, tactile, step_idx):
        return ctrl_net.apply(params["net"], base_chunk, future_latents, tactile, step_idx, params["norm"])

    return PolicyFunctions(
        chunk_fn=chunk_fn,
        controller_fn=controller_fn,
        chunk_params={"net": chunk_vars, "norm": norm},
        controller_params={"net": ctrl_vars, "norm": norm},
        norm_stats=norm_stats,
        obs_spec=obs_spec,
        action_horizon=action_horizon,
        tactile_horizon=tactile_horizon,
        instruction_len=instruction_len,
        model_name=SELFTEST_MODEL_NAME,
    )
