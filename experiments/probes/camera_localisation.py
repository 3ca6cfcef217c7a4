"""How well do the cameras, at each training preset's resolution, place the port? A geometric probe.

`probe_socket_localisation` fits a ridge regression from raw pixels; this one gives the cameras an ideal
segmenter instead (the visible geom ids of `render_rgbd`, so every socket pixel and every plug pixel is
known) and reads the port's pose off the masks the way a calibrated vision pipeline would: per camera the
pixel count, centroid and second moments of the socket mask and of the plug mask, and the socket's mean
depth. A quadratic ridge map from those features to the target is fitted on training scenes (the
calibration) and scored on held-out scenes. Targets, at reset (plug grasped above the socket, randomised
socket pose and grasp): the tip-to-mouth horizontal offset (mm), the quantity the insertion has to remove,
and the socket's yaw relative to the plug (mrad, modulo π: the plugs are 180°-symmetric).

An ideal mask is an upper bound on what a segmenter recovers, and the centroid of a mask is what a
learned policy at that resolution can at best locate the port by, so read the held-out error as the floor
of the camera's localisation error: a port placed (or a plug aimed) with less error than that needs touch.

    python -m experiments.probes.camera_localisation --task insert_usb --scenes 256 \
        --out experiments/results/camera_localisation/camera_localisation_insert_usb_cpu.json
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

from unitac_jax.sim import camera as camera_lib
from unitac_jax.sim import make_env
from unitac_jax.sim.camera import CameraConfig
from unitac_jax.training.config import TRAIN_PRESETS

CAMERAS = ("wrist", "first_person")  # the order of env.cam_ids (schema: wrist first)


def preset_resolutions() -> dict[str, int]:
    """Image side per training preset (the data config's `image_hw`; the presets use square images)."""
    out = {}
    for name, cfg in TRAIN_PRESETS.items():
        h, w = cfg.data.image_hw
        if h != w:
            raise ValueError(f"preset {name!r}: image_hw {cfg.data.image_hw} is not square")
        out[name] = int(h)
    return out


def geom_groups(env) -> tuple[np.ndarray, np.ndarray]:
    """Geom ids of the socket (its body's geoms) and of the plug (the held body's geoms)."""
    m = env.mj_model
    socket = np.flatnonzero(m.geom_bodyid == env.ids["socket_body"])
    plug = np.flatnonzero(m.geom_bodyid == env.ids["object_body"])
    return socket, plug


def mask_features(mask: jax.Array, depth: jax.Array) -> jax.Array:
    """[10] of one boolean mask [H, W]: pixel fraction, centroid (u, v) and central second moments (uu, vv,
    uv) in image-normalised coordinates, the mean depth over the mask (m), whether it is empty, and the
    principal axis' angle as (cos 2φ, sin 2φ) (a division of moments the quadratic map cannot form)."""
    h, w = mask.shape
    v, u = jnp.meshgrid(jnp.linspace(-1, 1, h), jnp.linspace(-1, 1, w), indexing="ij")
    m = mask.astype(jnp.float32)
    n = jnp.sum(m)
    safe = jnp.maximum(n, 1.0)
    cu, cv = jnp.sum(m * u) / safe, jnp.sum(m * v) / safe
    du, dv = u - cu, v - cv
    uu, vv, uv = (jnp.sum(m * a * b) / safe for a, b in ((du, du), (dv, dv), (du, dv)))
    phi2 = jnp.arctan2(2 * uv, uu - vv)
    return jnp.stack(
        [n / (h * w), cu, cv, uu, vv, uv, jnp.sum(m * depth) / safe, (n == 0).astype(jnp.float32)]
        + [jnp.cos(phi2), jnp.sin(phi2)]
    )


def relative_yaw_mrad(priv) -> jax.Array:
    """Socket yaw relative to the plug's, folded modulo π (mrad)."""

    def heading(q):
        w, x, y, z = q[0], q[1], q[2], q[3]
        return jnp.arctan2(2 * (x * y + z * w), 1 - 2 * (y * y + z * z))  # local x axis projected on xy

    a = heading(priv["target_quat"]) - heading(priv["object_quat"])
    return 1e3 * ((a + np.pi / 2) % np.pi - np.pi / 2)


def scene_features(task: str, hw: int, scenes: int, seed: int, chunk: int) -> tuple[np.ndarray, np.ndarray]:
    """Features [N, 2 cameras, 2 masks, 10] and targets [N, 3] (offset x, y in mm; yaw in mrad) at reset."""
    env = make_env(task, tactile=False, cameras=False, camera=CameraConfig(height=hw, width=hw))
    socket, plug = geom_groups(env)
    socket, plug = jnp.asarray(socket), jnp.asarray(plug)
    cfg = env.cfg.camera
    keys = jax.random.split(jax.random.PRNGKey(seed), scenes)

    def one(key):
        state = env.reset(key)
        _, depth, seg = camera_lib.render_rgbd(cfg, env.mjx_model, state.data, env.cam_ids)
        feats = jnp.stack(
            [
                jnp.stack(
                    [mask_features(jnp.isin(seg[c], g), depth[c]) for g in (socket, plug)],
                )
                for c in range(len(env.cam_ids))
            ]
        )
        priv = env.privileged(state)
        offset = 1e3 * (priv["target_pos"] - priv["tip_pos"])[:2]
        return feats, jnp.concatenate([offset, relative_yaw_mrad(priv)[None]])

    batched = jax.jit(jax.vmap(one))
    feats, targets = [], []
    for i in range(0, scenes, chunk):
        f, t = jax.device_get(batched(keys[i : i + chunk]))
        feats.append(f)
        targets.append(t)
    return np.concatenate(feats)[:scenes], np.concatenate(targets)[:scenes]


def quadratic(x: np.ndarray) -> np.ndarray:
    """[N, F] → [N, F + F(F+1)/2]: the features and their pairwise products (a pinhole's projection is
    smooth, so second order covers the table-plane homography over the socket's range)."""
    iu = np.triu_indices(x.shape[1])
    return np.concatenate([x, (x[:, :, None] * x[:, None, :])[:, iu[0], iu[1]]], axis=1)


def ridge_rmse(
    x: np.ndarray, y: np.ndarray, n_train: int, order: int = 2, alphas=(1e-6, 1e-5, 1e-4, 1e-3, 1e-2, 1e-1)
) -> dict:
    """Held-out RMSE of ridge x → y (y [N] one target) on the features (`order` 1) or with their pairwise
    products (2), alpha chosen on the last fifth of the training part."""
    x = x.reshape(len(x), -1).astype(np.float64)
    x = quadratic(x) if order == 2 else x
    mu, sd = x[:n_train].mean(0), x[:n_train].std(0) + 1e-9
    x = np.concatenate([(x - mu) / sd, np.ones((len(x), 1))], axis=1)
    n_fit = int(0.8 * n_train)

    def fit_predict(xa, ya, xb, alpha):
        a = xa.T @ xa
        w = np.linalg.solve(a + alpha * len(xa) * np.eye(len(a)), xa.T @ ya)
        return xb @ w

    val = {
        a: float(np.sqrt(np.mean((fit_predict(x[:n_fit], y[:n_fit], x[n_fit:n_train], a) - y[n_fit:n_train]) ** 2)))
        for a in alphas
    }
    best = min(val, key=val.get)
    err = fit_predict(x[:n_train], y[:n_train], x[n_train:], best) - y[n_train:]
    return {"rmse": float(np.sqrt(np.mean(err**2))), "p90_abs": float(np.quantile(np.abs(err), 0.9)), "alpha": best}


def probe(task: str, hw: int, scenes: int, seed: int, chunk: int, test_fraction: float) -> dict:
    t0 = time.perf_counter()
    feats, targets = scene_features(task, hw, scenes, seed, chunk)
    n_train = int(round(scenes * (1 - test_fraction)))
    views = {"wrist": feats[:, :1], "first_person": feats[:, 1:], "both": feats}
    row = {
        "resolution": hw,
        "scenes": scenes,
        "test_scenes": scenes - n_train,
        "render_s": round(time.perf_counter() - t0, 1),
        "spread": {
            "offset_mm": float(np.sqrt(np.mean((targets[n_train:, :2] - targets[:n_train, :2].mean(0)) ** 2))),
            "yaw_mrad": float(np.sqrt(np.mean((targets[n_train:, 2] - targets[:n_train, 2].mean()) ** 2))),
        },
        "socket_visible_fraction": {c: float(np.mean(feats[:, i, 0, 7] == 0)) for i, c in enumerate(CAMERAS)},
    }
    for view, x in views.items():
        row[view] = {f"order{k}": _scores(x, targets, n_train, k) for k in (1, 2)}
    return row


def _scores(x, targets, n_train, order) -> dict:
    ex, ey = (ridge_rmse(x, targets[:, j], n_train, order) for j in (0, 1))
    yaw = ridge_rmse(x, targets[:, 2], n_train, order)
    return {
        # Both axes pooled: the RMS of the two axes' held-out RMSEs.
        "offset_rmse_mm": float(np.sqrt((ex["rmse"] ** 2 + ey["rmse"] ** 2) / 2)),
        "offset_p90_abs_mm": max(ex["p90_abs"], ey["p90_abs"]),
        "yaw_rmse_mrad": yaw["rmse"],
        "yaw_p90_abs_mrad": yaw["p90_abs"],
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--task", default="insert_usb")
    p.add_argument("--scenes", type=int, default=256)
    p.add_argument("--presets", default=",".join(TRAIN_PRESETS), help="training presets whose image size to probe")
    p.add_argument("--test-fraction", type=float, default=0.25)
    p.add_argument("--chunk", type=int, default=32, help="scenes rendered per jitted call")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="")
    args = p.parse_args(argv)
    if args.scenes < 64:
        p.error("--scenes: at least 64 (a quadratic map of 16-32 features needs the calibration scenes)")
    sizes = preset_resolutions()
    unknown = [n for n in args.presets.split(",") if n not in sizes]
    if unknown:
        p.error(f"--presets: unknown {unknown}; known: {sorted(sizes)}")
    by_size: dict[int, list[str]] = {}
    for name in args.presets.split(","):
        by_size.setdefault(sizes[name], []).append(name)
    result = {
        "task": args.task,
        "host": platform.node(),
        "device": str(jax.devices()[0]),
        "jax": jax.__version__,
        "command": " ".join(
            [os.path.basename(sys.executable), "-m", "experiments.probes.camera_localisation"] + sys.argv[1:]
        ),
        "rows": [],
    }
    for hw, names in sorted(by_size.items()):
        row = {
            "presets": names,
            **probe(args.task, hw, args.scenes, args.seed, args.chunk, args.test_fraction),
        }
        result["rows"].append(row)
        print(json.dumps(row), flush=True)
        if args.out:  # rewritten after every resolution, so a long run leaves its finished rows
            os.makedirs(os.path.dirname(args.out) or ".", exist_ok=True)
            with open(args.out, "w") as f:
                json.dump(result, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
