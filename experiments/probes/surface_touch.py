"""Is the wiping surface's height at contact decodable from the gel fields, and not from the images?

The hand carries the grasped sponge over the surface's nominal contact point (the board's first waypoint,
the vase's top) and presses it straight down to a fixed depth below the *nominal* surface, deeper than the
randomised height range (`task.surface_height_range`, plus the vase's `task.radius_range`), so the sponge
touches in every scene. At the end of the press the surface's offset along its normal (the height the
cameras would have to see, in mm) sets how hard the sponge presses. A ridge probe
(`probe_socket_localisation.ridge_rmse`, held-out scenes) reads it from
  - tactile: the two pads' fields (all three channels), what the observable expert feels;
  - rgb: both cameras' images of the same moment, at `--resolution` (the small preset's 32 px by default).
It reports held-out RMSE (mm), R² and the target's spread. The observable expert needs tactile R² high and
rgb R² low: the height is felt, not seen.

    python -m experiments.probes.surface_touch --task wipe_board --episodes 256 \
        --out experiments/results/surface_touch/surface_touch_cpu.json
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time

os.environ.setdefault("XLA_FLAGS", "--xla_cpu_use_fusion_emitters=false")

import jax
import jax.numpy as jnp
import numpy as np

from experiments.probes.probe_socket_localisation import ridge_rmse
from unitac_jax.data.experts import common
from unitac_jax.sim import ik as ik_lib
from unitac_jax.sim import make_env
from unitac_jax.sim.camera import CameraConfig
from unitac_jax.sim.tactile import GelConfig

TASKS = ("wipe_board", "wipe_vase")


def press_scenes(task: str, episodes: int, seed: int, chunk: int, hw: int, steps: int, margin: float, overrides=None):
    """(tactile [N, 2, H, W, 3], rgb [N, 2, hw, hw, 3], offset mm [N]) after a scripted press to a fixed depth."""
    env = make_env(task, episode_steps=steps, camera=CameraConfig(height=hw, width=hw), **(overrides or {}))
    t = env.task
    keys = jax.random.split(jax.random.PRNGKey(seed), episodes)
    _, in_axes = env.randomized_models(keys[0], 1)
    vase = task == "wipe_vase"
    depth = t.surface_height_range + (t.radius_range if vase else 0.0) + margin
    tool_in_tcp = jnp.array([0.0, 0.0, t.sponge_offset_z + t.sponge_half[2]])
    r_goal = common.hand_down(jnp.float32(t.home_yaw))
    hover = 0.015

    def one(key, model):
        state = env.reset(key, model)
        priv = env.privileged(state, model)
        centre = priv["target_pos"] - jnp.array([0.0, 0.0, 1.0]) * priv["surface_height"]  # nominal fixture pose
        if vase:
            point = centre + jnp.array([0.0, 0.0, t.radius])
            offset = priv["surface_height"] + priv["surface_radius"] - t.radius
        else:
            point = priv["waypoints"][0] - jnp.array([0.0, 0.0, 1.0]) * priv["surface_height"]
            offset = priv["surface_height"]

        def body(s, i):
            tcp = s.data.site_xpos[env.tcp_site]
            down = jnp.clip((i - steps // 3) * 0.001, 0.0, hover + depth)  # approach, then press 1 mm a step
            goal = point + jnp.array([0.0, 0.0, hover - down]) - r_goal @ tool_in_tcp
            target = common.step_toward(tcp, goal, 0.006)
            q = ik_lib.ik_step(model, s.data, env.tcp_site, target, r_goal, rot_weight=0.3, max_step=0.15)
            a = jnp.concatenate([q, jnp.reshape(t.grasp_width - 0.010, (1,))]).astype(jnp.float32)
            return env.step(s, a, model), None

        state, _ = jax.lax.scan(body, state, jnp.arange(steps))
        return state.obs["tactile"], state.obs["images"], 1e3 * offset

    @jax.jit
    def one_chunk(k):
        models, _ = env.randomized_models(jax.random.fold_in(k[0], 1), k.shape[0])
        return jax.vmap(one, in_axes=(0, in_axes))(k, models)

    out = [jax.device_get(one_chunk(keys[i : i + chunk])) for i in range(0, episodes, chunk)]
    return tuple(np.concatenate([o[j] for o in out]) for j in range(3))


def fit(x: np.ndarray, y: np.ndarray, n_train: int, scale: float) -> dict:
    spread = float(np.sqrt(np.mean((y[n_train:] - y[:n_train].mean()) ** 2)))
    r = ridge_rmse(x * scale, y[:, None], n_train)
    return {"rmse_mm": r["rmse_mm"], "r2": 1.0 - (r["rmse_mm"] / max(spread, 1e-12)) ** 2, "alpha": r["alpha"]}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--task", default="wipe_board", choices=TASKS)
    p.add_argument("--episodes", type=int, default=256)
    p.add_argument("--resolution", type=int, default=32, help="camera image size (square)")
    p.add_argument("--steps", type=int, default=60, help="control steps of the scripted approach and press")
    p.add_argument("--margin", type=float, default=0.0015, help="m pressed below the deepest surface")
    p.add_argument("--test-fraction", type=float, default=0.25)
    p.add_argument("--chunk", type=int, default=16)
    p.add_argument("--gel-hw", default="", help="taxel rows,cols (solved on that grid); default: the small preset")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--env", action="append", default=[], metavar="KEY=VALUE", help="make_env override, repeatable")
    p.add_argument("--out", default="")
    args = p.parse_args(argv)
    if args.episodes < 32:
        p.error("--episodes: at least 32, or the held-out split is too small to mean anything")
    n_train = int(round(args.episodes * (1 - args.test_fraction)))
    overrides = dict(kv.split("=", 1) for kv in args.env)
    if args.gel_hw:
        rows, cols = (int(v) for v in args.gel_hw.split(","))
        overrides["gel"] = GelConfig(height=rows, width=cols, solve_scale=1.0)
    t0 = time.perf_counter()
    tactile, rgb, y = press_scenes(
        args.task, args.episodes, args.seed, args.chunk, args.resolution, args.steps, args.margin, overrides
    )
    row = {
        "task": args.task,
        "episodes": args.episodes,
        "test_episodes": args.episodes - n_train,
        "resolution": args.resolution,
        "gel_hw": args.gel_hw or "small preset",
        "steps": args.steps,
        "env_overrides": {k: v for k, v in overrides.items() if k != "gel"},
        "offset_rmse_of_mean_guess_mm": float(np.sqrt(np.mean((y[n_train:] - y[:n_train].mean()) ** 2))),
        # ridge_rmse divides by 255 (pixels); the fields (mm) are scaled so that leaves them in mm.
        "tactile": fit(tactile, y, n_train, 255.0),
        "tactile_shear_y": fit(tactile[..., 2], y, n_train, 255.0),
        "rgb": fit(rgb, y, n_train, 1.0),
        "seconds": round(time.perf_counter() - t0, 1),
    }
    print(json.dumps(row), flush=True)
    if args.out:
        os.makedirs(os.path.dirname(args.out) or ".", exist_ok=True)
        result = {
            "host": platform.node(),
            "device": str(jax.devices()[0]),
            "jax": jax.__version__,
            "command": " ".join([os.path.basename(sys.executable)] + sys.argv),
            "rows": [row],
        }
        with open(args.out, "w") as f:
            json.dump(result, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
