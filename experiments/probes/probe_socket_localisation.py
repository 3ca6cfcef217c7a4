"""How well can the cameras place the socket? A linear probe from rendered pixels to the plug-to-socket offset.

insert_usb needs the plug's pins within 1 mm of the slot axes (0.3 mm clearance per side), and the socket
is shifted by up to ±12 mm per episode. The learned policies of the CPU touch studies descend but end
~20 mm aside. One suspect is the image resolution: at the quickstart's (and sim-small's) 32 × 32 a pixel
of the first-person camera covers ~3 cm of the table, one of the wrist camera several millimetres.

This renders the scene at reset (plug grasped above the socket, randomised socket pose and grasp) for
`--episodes` seeds at each `--resolutions`, and fits a ridge regression from the pixels of each camera
(and of both) to the horizontal offset from the tip to the socket mouth, the quantity the policy has to
correct. It reports the held-out RMSE in mm next to the offset's own spread (the error of guessing the
mean). A linear probe bounds from above what a network could read from the same pixels, so read a small
error as "the pixels carry the position" and a large one as "not linearly, at least".

    python -m experiments.probes.probe_socket_localisation --episodes 512 --resolutions 32,64,128 \
        --out experiments/results/probe_socket_localisation/probe_socket_localisation_cpu.json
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

from unitac_jax.data.experts import common
from unitac_jax.sim import make_env
from unitac_jax.sim.camera import CameraConfig

CAMERAS = ("wrist", "first_person")  # the order of obs["images"] (schema: wrist first)


def relative_yaw(priv) -> jax.Array:
    """The turn (rad) that brings the plug's heading onto the socket's, modulo π (the plugs are
    180°-symmetric): what the insertion expert's ALIGN phase removes with the wrist joint."""
    r_sock = jax.vmap(common.quat_to_mat)(priv["target_quat"])
    r_obj = jax.vmap(common.quat_to_mat)(priv["object_quat"])
    return common.wrap_angle(jax.vmap(common.heading)(r_sock) - jax.vmap(common.heading)(r_obj), np.pi)


def render_resets(
    task: str, hw: int, episodes: int, seed: int, chunk: int, with_yaw: bool = False
) -> tuple[np.ndarray, np.ndarray]:
    """Images [N, 2, hw, hw, 3] uint8 and the tip-to-mouth horizontal offset [N, 2] in mm, at reset;
    `with_yaw`: [N, 3], the third column the plug-to-socket yaw in mrad (`relative_yaw`)."""
    env = make_env(task, tactile=False, camera=CameraConfig(height=hw, width=hw))
    keys = jax.random.split(jax.random.PRNGKey(seed), episodes)

    @jax.jit
    def one_chunk(k):
        states = jax.vmap(env.reset)(k)
        priv = jax.vmap(env.privileged)(states)
        target = 1e3 * (priv["target_pos"] - priv["tip_pos"])[:, :2]
        if with_yaw:
            target = jnp.concatenate([target, 1e3 * relative_yaw(priv)[:, None]], axis=-1)
        return states.obs["images"], target

    images, offsets = [], []
    for i in range(0, episodes, chunk):
        im, off = jax.device_get(one_chunk(keys[i : i + chunk]))
        images.append(im)
        offsets.append(off)
    return np.concatenate(images), np.concatenate(offsets)


def ridge_rmse(x: np.ndarray, y: np.ndarray, n_train: int, alphas=(1e-4, 1e-3, 1e-2, 1e-1, 1.0, 10.0)) -> dict:
    """Held-out RMSE (mm, both axes pooled) of ridge regression x -> y; alpha picked on a validation split
    of the training part, as a fraction of the kernel's mean diagonal. Solved in the dual (samples ≪ pixels)."""
    x = x.reshape(len(x), -1).astype(np.float64) / 255.0
    mu, sd = x[:n_train].mean(0), x[:n_train].std(0) + 1e-3
    x = (x - mu) / sd
    y_mu = y[:n_train].mean(0)
    y = y - y_mu
    n_fit = int(0.8 * n_train)

    def fit_predict(xa, ya, xb, alpha):
        k = xa @ xa.T
        w = np.linalg.solve(k + alpha * np.mean(np.diag(k)) * np.eye(len(k)), ya)
        return (xb @ xa.T) @ w

    val = {
        a: float(np.sqrt(np.mean((fit_predict(x[:n_fit], y[:n_fit], x[n_fit:n_train], a) - y[n_fit:n_train]) ** 2)))
        for a in alphas
    }
    best = min(val, key=val.get)
    pred = fit_predict(x[:n_train], y[:n_train], x[n_train:], best)
    return {"rmse_mm": float(np.sqrt(np.mean((pred - y[n_train:]) ** 2))), "alpha": best}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--task", default="insert_usb")
    p.add_argument("--episodes", type=int, default=512)
    p.add_argument("--resolutions", default="32,64,128", help="square image sizes, comma-separated")
    p.add_argument("--test-fraction", type=float, default=0.25)
    p.add_argument("--chunk", type=int, default=64, help="resets rendered per jitted call")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="")
    args = p.parse_args(argv)
    if args.episodes < 32:
        p.error("--episodes: at least 32, or the held-out split is too small to mean anything")
    n_train = int(round(args.episodes * (1 - args.test_fraction)))
    rows = []
    for hw in [int(r) for r in args.resolutions.split(",")]:
        t0 = time.perf_counter()
        images, targets = render_resets(args.task, hw, args.episodes, args.seed, args.chunk, with_yaw=True)
        offsets, yaw = targets[:, :2], targets[:, 2:]
        spread = float(np.sqrt(np.mean((offsets[n_train:] - offsets[:n_train].mean(0)) ** 2)))
        row = {
            "resolution": hw,
            "episodes": args.episodes,
            "test_episodes": args.episodes - n_train,
            "offset_rmse_of_mean_guess_mm": spread,
            "render_s": round(time.perf_counter() - t0, 1),
            "yaw_rmse_of_mean_guess_mrad": float(np.sqrt(np.mean((yaw[n_train:] - yaw[:n_train].mean(0)) ** 2))),
        }
        for ci, cam in enumerate(CAMERAS):
            row[cam] = ridge_rmse(images[:, ci], offsets, n_train)
        row["both"] = ridge_rmse(images, offsets, n_train)
        # The same ridge probe for the socket's yaw relative to the plug (mrad; the key names keep "mm"
        # for the offset rows above): the expert removes it in its first two steps with the wrist joint.
        row["yaw_mrad"] = {cam: ridge_rmse(images[:, ci], yaw, n_train)["rmse_mm"] for ci, cam in enumerate(CAMERAS)}
        row["yaw_mrad"]["both"] = ridge_rmse(images, yaw, n_train)["rmse_mm"]
        rows.append(row)
        print(json.dumps(row), flush=True)
    result = {
        "task": args.task,
        "host": platform.node(),
        "device": str(jax.devices()[0]),
        "jax": jax.__version__,
        "command": " ".join([os.path.basename(sys.executable)] + sys.argv),
        "rows": rows,
    }
    if args.out:
        with open(args.out, "w") as f:
            json.dump(result, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
