"""How well do the cameras place the wiping surface? A ridge probe from rendered pixels to its height and curvature.

wipe_board and wipe_vase hold a contact force band that is a fraction of a millimetre of press on the rigid
sponge. The tasks draw the surface's height (`task.surface_height_range`, at reset) and the vase's radius
(`task.radius_range`, a model field) per episode; this probe asks how much of that the cameras resolve at a
given image size, so the randomisation can be set beyond it and the observable expert's camera-grade
estimate can carry the camera's error as noise.

For `--episodes` scenes (domain-randomised models, the sponge grasped above the surface at reset) it renders
both cameras at each `--resolutions` and fits a ridge regression (`probe_socket_localisation.ridge_rmse`,
held-out split) from
  - rgb: the colour images, what the policies observe;
  - depth: the planar depth images (`sim.camera.render_depth`), noise-free, a bound for an ideal depth camera
    the policies do not have;
to the surface height offset, (wipe_vase) the radius offset and the fixture's horizontal offsets, in mm. It reports the held-out RMSE next to
the target's own spread (the error of guessing the mean) and R² = 1 - (RMSE / spread)². A linear probe bounds
from above what a network reads from the same pixels; read a small error as "the pixels carry the height".

    python -m experiments.probes.surface_localisation --episodes 256 --resolutions 32,96 \
        --out experiments/results/surface_localisation/surface_localisation_cpu.json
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
import numpy as np

from experiments.probes.probe_socket_localisation import ridge_rmse
from unitac_jax.sim import camera as camera_lib
from unitac_jax.sim import make_env
from unitac_jax.sim.camera import CameraConfig

TASKS = ("wipe_board", "wipe_vase")


def render_scenes(task: str, hw: int, episodes: int, seed: int, chunk: int, overrides: dict | None = None):
    """(rgb uint8 [N, 2, hw, hw, 3], depth float32 [N, 2, hw, hw], targets mm [N, 4]: height offset, radius
    offset, fixture x and y offsets) at reset, each scene with its own domain-randomised model."""
    env = make_env(task, tactile=False, camera=CameraConfig(height=hw, width=hw), **(overrides or {}))
    keys = jax.random.split(jax.random.PRNGKey(seed), episodes)
    _, in_axes = env.randomized_models(keys[0], 1)
    nominal_r = getattr(env.task, "radius", 0.0)
    nominal_xy = np.asarray(env.ctx.mocap_pos0)[env.ids["fixture_mocap"], :2]

    @jax.jit
    def one_chunk(k):
        models, _ = env.randomized_models(jax.random.fold_in(k[0], 1), k.shape[0])
        states = jax.vmap(env.reset, in_axes=(0, in_axes))(k, models)
        priv = jax.vmap(env.privileged, in_axes=(0, in_axes))(states, models)
        depth = jax.vmap(lambda m, d: camera_lib.render_depth(env.cfg.camera, m, d, env.cam_ids), in_axes=(in_axes, 0))(
            models, states.data
        )
        radius = jax.numpy.where(priv["surface_radius"] > 0, priv["surface_radius"] - nominal_r, 0.0)
        xy = priv["target_pos"][:, :2] - nominal_xy
        targets = 1e3 * jax.numpy.concatenate([priv["surface_height"][:, None], radius[:, None], xy], axis=-1)
        return states.obs["images"], depth, targets

    rgb, depth, targets = [], [], []
    for i in range(0, episodes, chunk):
        im, dp, tg = jax.device_get(one_chunk(keys[i : i + chunk]))
        rgb.append(im)
        depth.append(dp)
        targets.append(tg)
    return np.concatenate(rgb), np.concatenate(depth), np.concatenate(targets)


def probe(x: np.ndarray, y: np.ndarray, n_train: int, scale: float) -> dict:
    """Held-out RMSE (mm) and R² of ridge x -> y (one target); `scale` maps x to the unit ridge_rmse expects."""
    spread = float(np.sqrt(np.mean((y[n_train:] - y[:n_train].mean()) ** 2)))
    fit = ridge_rmse(x * scale, y[:, None], n_train)
    return {"rmse_mm": fit["rmse_mm"], "r2": 1.0 - (fit["rmse_mm"] / max(spread, 1e-12)) ** 2, "alpha": fit["alpha"]}


def run_task(task: str, hw: int, args) -> dict:
    n_train = int(round(args.episodes * (1 - args.test_fraction)))
    t0 = time.perf_counter()
    rgb, depth, targets = render_scenes(task, hw, args.episodes, args.seed, args.chunk)
    # ridge_rmse divides by 255 (pixels); depth in m is scaled so the division leaves it in mm.
    feats = {"rgb": (rgb, 1.0), "depth": (depth, 255.0 * 1e3)}
    names = {"height": 0, "x": 2, "y": 3} if task == "wipe_board" else {"height": 0, "radius": 1, "x": 2, "y": 3}
    row = {"task": task, "resolution": hw, "episodes": args.episodes, "test_episodes": args.episodes - n_train}
    for name, j in names.items():
        y = targets[:, j]
        row[f"{name}_rmse_of_mean_guess_mm"] = float(np.sqrt(np.mean((y[n_train:] - y[:n_train].mean()) ** 2)))
        for kind, (x, scale) in feats.items():
            for ci, cam in enumerate(("wrist", "first_person")):
                row[f"{name}_{kind}_{cam}"] = probe(x[:, ci], y, n_train, scale)
            row[f"{name}_{kind}_both"] = probe(x, y, n_train, scale)
    row["render_s"] = round(time.perf_counter() - t0, 1)
    return row


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--tasks", default=",".join(TASKS))
    p.add_argument("--episodes", type=int, default=256)
    p.add_argument("--resolutions", default="32,96", help="square image sizes, comma-separated (presets: 32, 96, 224)")
    p.add_argument("--test-fraction", type=float, default=0.25)
    p.add_argument("--chunk", type=int, default=32, help="scenes rendered per jitted call")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="")
    args = p.parse_args(argv)
    if args.episodes < 32:
        p.error("--episodes: at least 32, or the held-out split is too small to mean anything")
    tasks = [t for t in args.tasks.split(",") if t]
    bad = [t for t in tasks if t not in TASKS]
    if bad:
        p.error(f"--tasks: {bad} are not wiping tasks; use some of {list(TASKS)}")
    done = {}
    if args.out and os.path.exists(args.out):  # resume: keep the rows already measured
        with open(args.out) as f:
            done = {(r["task"], r["resolution"], r["episodes"]): r for r in json.load(f)["rows"]}
    rows = list(done.values())
    for task in tasks:
        for hw in [int(r) for r in args.resolutions.split(",")]:
            if (task, hw, args.episodes) in done:
                continue
            row = run_task(task, hw, args)
            rows.append(row)
            print(json.dumps(row), flush=True)
            if args.out:
                result = {
                    "host": platform.node(),
                    "device": str(jax.devices()[0]),
                    "jax": jax.__version__,
                    "command": " ".join([os.path.basename(sys.executable)] + sys.argv),
                    "rows": rows,
                }
                with open(args.out, "w") as f:
                    json.dump(result, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
