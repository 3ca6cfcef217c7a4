"""Is the plug's lateral offset on the port face in the gel fields at first contact, and not in the images?

An insertion policy aiming by a camera-grade estimate brings the plug down beside the mouth. For touch to be
what finishes the task, the offset it landed at must be readable from the two pads' fields the moment the
pin meets the port face, and not (to the same degree) from the two cameras at the training resolution.

Per episode the privileged insertion expert aims its first descent at a deliberate, known offset from the
mouth (`InsertParams.miss_*`, here drawn per episode uniformly in the socket-frame square ±`--max-offset`,
outside the clearance), so the pin lands on the port face. At the first control step where the pins press
on the socket with more than `--contact-force` (privileged; the expert's jam threshold is 4 N), it keeps both pads' gel fields and both
camera images; then a ridge regression (alpha chosen on a validation split of the training episodes) maps
each modality to the offset, scored by held-out R² per axis.

    python -m experiments.probes.tactile_decodability --task insert_usb --episodes 256 --image-hw 32 \
        --out experiments/results/tactile_decodability/tactile_decodability_insert_usb_h100.json
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import sys
import time

os.environ.setdefault("XLA_FLAGS", "--xla_cpu_use_fusion_emitters=false")

import jax
import jax.numpy as jnp
import numpy as np

from unitac_jax.data.experts import insert as insert_expert
from unitac_jax.sim import make_env


def offset_expert(env, max_offset: float, clearance: float):
    """The privileged insertion expert whose first descent aims at a per-episode offset [2] (socket frame),
    uniform in the square ±max_offset with both axes outside ±clearance of the mouth (so the pin meets the
    face, never the mouth); kept in its memory as "miss"."""
    expert = insert_expert.make_insert_expert(env, insert_expert.InsertParams())

    def init_memory(env, priv, key):
        k_mag, k_sign = jax.random.split(key)
        mag = jax.random.uniform(k_mag, (2,), jnp.float32, clearance, max_offset)
        sign = jnp.where(jax.random.bernoulli(k_sign, 0.5, (2,)), 1.0, -1.0)
        return {"miss": mag * sign}

    return dataclasses.replace(expert, init_memory=init_memory)


def collect(
    task: str,
    episodes: int,
    steps: int,
    image_hw: int,
    gel_hw: tuple[int, int],
    contact_force: float,
    max_offset: float,
    seed: int,
    chunk: int,
):
    """(tactile [N, 2, Ht, Wt, 3], images [N, 2, H, W, 3], offsets [N, 2] mm, touched [N] bool)."""
    env = make_env(
        task,
        episode_steps=steps,
        **{"camera.height": image_hw, "camera.width": image_hw, "gel.height": gel_hw[0], "gel.width": gel_hw[1]},
    )
    clearance = 2 * 0.0003  # both axes off the mouth by more than the play: the pin lands on the face
    expert = offset_expert(env, max_offset, clearance)

    def episode(key):
        state = env.reset(key)
        es = expert.init(state)
        keep = (state.obs["tactile"], state.obs["images"], jnp.zeros(2), jnp.zeros((), bool))

        def body(carry, _):
            state, es, (tac, img, off, touched) = carry
            priv = env.privileged(state)
            first = (~touched) & (priv["contact_force"] > contact_force)
            tac = jnp.where(first, state.obs["tactile"], tac)
            img = jnp.where(first, state.obs["images"], img)
            # The offset where the pins actually landed (socket frame, mean over pins), not the aimed one.
            off = jnp.where(first, 1e3 * jnp.mean(priv["pins_in_slots"][:, :2], axis=0), off)
            touched = touched | first
            es, action = expert.act(es, state)
            return (env.step(state, action), es, (tac, img, off, touched)), None

        (_, _, kept), _ = jax.lax.scan(body, (state, es, keep), None, length=steps)
        return kept

    run = jax.jit(jax.vmap(episode))
    keys = jax.random.split(jax.random.PRNGKey(seed), episodes)
    out = [jax.device_get(run(keys[i : i + chunk])) for i in range(0, episodes, chunk)]
    return tuple(np.concatenate([o[j] for o in out])[:episodes] for j in range(4))


def ridge_r2(x: np.ndarray, y: np.ndarray, n_train: int, alphas=(1e-3, 1e-2, 1e-1, 1.0, 10.0, 100.0)) -> dict:
    """Held-out R² per target column of ridge x → y (dual form; alpha picked on the training part's last fifth)."""
    x = x.reshape(len(x), -1).astype(np.float64)
    mu, sd = x[:n_train].mean(0), x[:n_train].std(0) + 1e-6
    x = (x - mu) / sd
    y_mu = y[:n_train].mean(0)
    yc = y - y_mu
    n_fit = int(0.8 * n_train)

    def fit_predict(xa, ya, xb, alpha):
        k = xa @ xa.T
        w = np.linalg.solve(k + alpha * np.mean(np.diag(k)) * np.eye(len(k)) + 1e-9 * np.eye(len(k)), ya)
        return (xb @ xa.T) @ w

    def r2(pred, true):
        return 1.0 - np.sum((pred - true) ** 2, axis=0) / np.maximum(np.sum((true - true.mean(0)) ** 2, axis=0), 1e-12)

    val = {
        a: float(np.mean(r2(fit_predict(x[:n_fit], yc[:n_fit], x[n_fit:n_train], a), yc[n_fit:n_train])))
        for a in alphas
    }
    best = max(val, key=val.get)
    pred = fit_predict(x[:n_train], yc[:n_train], x[n_train:], best)
    per_axis = r2(pred, yc[n_train:])
    return {"r2_x": float(per_axis[0]), "r2_y": float(per_axis[1]), "r2_min": float(per_axis.min()), "alpha": best}


def field_features(tactile: np.ndarray) -> np.ndarray:
    """[N, 2 pads × 9] summary of each pad's field: net shear (x, y), total normal, the normal imprint's
    centroid (u, v), the shear's moment about the pressure centre (the twist), and the net shear and the
    twist per unit of net shear magnitude. Where the face supports the pin sets the lever arm of its load:
    about the pad normal (an offset along the pads, seen as a twist) and between the two pads (an offset
    toward one pad, seen as their different shares of the load), ratios a linear map of the raw field
    cannot form."""
    t = tactile.astype(np.float64)
    n, pads, h, w, _ = t.shape
    v, u = np.meshgrid(np.linspace(-1, 1, h), np.linspace(-1, 1, w), indexing="ij")
    normal, sx, sy = t[..., 0], t[..., 1], t[..., 2]
    total = normal.sum(axis=(2, 3))
    cu = (normal * u).sum(axis=(2, 3)) / np.maximum(total, 1e-9)
    cv = (normal * v).sum(axis=(2, 3)) / np.maximum(total, 1e-9)
    net_x, net_y = sx.mean(axis=(2, 3)), sy.mean(axis=(2, 3))
    du, dv = u - cu[..., None, None], v - cv[..., None, None]
    twist = (du * sy - dv * sx).mean(axis=(2, 3))
    mag = np.maximum(np.hypot(net_x, net_y), 1e-4)
    feats = [net_x, net_y, total, cu, cv, twist, net_x / mag, net_y / mag, twist / mag]
    return np.stack(feats, axis=-1).reshape(n, -1)


def probe(
    task, episodes, steps, image_hw, gel_hw, contact_force, max_offset, seed, chunk, test_fraction, save=""
) -> dict:
    t0 = time.perf_counter()
    tactile, images, offsets, touched = collect(
        task, episodes, steps, image_hw, gel_hw, contact_force, max_offset, seed, chunk
    )
    if save:
        np.savez_compressed(save, tactile=tactile, images=images, offsets=offsets, touched=touched)
    keep = touched.astype(bool)
    tactile, images, offsets = tactile[keep], images[keep], offsets[keep]
    n = int(keep.sum())
    n_train = int(round(n * (1 - test_fraction)))
    row = {
        "task": task,
        "episodes": episodes,
        "touched": n,
        "test_episodes": n - n_train,
        "image_hw": image_hw,
        "gel_hw": list(gel_hw),
        "max_offset_mm": 1e3 * max_offset,
        "collect_s": round(time.perf_counter() - t0, 1),
    }
    if n_train < 16 or n - n_train < 8:
        row["error"] = f"only {n} of {episodes} episodes touched the face: too few to fit"
        return row
    row["tactile"] = ridge_r2(tactile, offsets, n_train)
    row["tactile_features"] = ridge_r2(field_features(tactile), offsets, n_train)
    row["tactile_normal_only"] = ridge_r2(tactile[..., :1], offsets, n_train)
    row["tactile_shear_only"] = ridge_r2(tactile[..., 1:], offsets, n_train)
    row["images"] = ridge_r2(images.astype(np.float32) / 255.0, offsets, n_train)
    row["wrist_image"] = ridge_r2(images[:, :1].astype(np.float32) / 255.0, offsets, n_train)
    return row


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--task", default="insert_usb", choices=("insert_usb", "insert_plug"))
    p.add_argument("--episodes", type=int, default=256)
    p.add_argument("--steps", type=int, default=60, help="control steps per episode (first contact comes by ~30)")
    p.add_argument(
        "--image-hw", type=int, default=32, help="square image size (the quickstart / sim-small presets: 32)"
    )
    p.add_argument("--gel-hw", default="24,32", help="gel field rows,columns (the small preset: 24,32)")
    p.add_argument(
        "--contact-force",
        type=float,
        default=2.0,
        help="N on the pins at which the fields are read (the load builds over a step or two)",
    )
    p.add_argument("--max-offset", type=float, default=0.003, help="m: the landing offset's range per axis")
    p.add_argument("--test-fraction", type=float, default=0.25)
    p.add_argument("--chunk", type=int, default=32)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="")
    p.add_argument("--save", default="", help="also keep the collected fields / images / offsets (.npz) for refits")
    args = p.parse_args(argv)
    gel_hw = tuple(int(v) for v in args.gel_hw.split(","))
    row = probe(
        args.task,
        args.episodes,
        args.steps,
        args.image_hw,
        gel_hw,
        args.contact_force,
        args.max_offset,
        args.seed,
        args.chunk,
        args.test_fraction,
        args.save,
    )
    result = {
        "host": platform.node(),
        "device": str(jax.devices()[0]),
        "jax": jax.__version__,
        "command": " ".join(
            [os.path.basename(sys.executable), "-m", "experiments.probes.tactile_decodability"] + sys.argv[1:]
        ),
        **row,
    }
    print(json.dumps(result), flush=True)
    if args.out:
        os.makedirs(os.path.dirname(args.out) or ".", exist_ok=True)
        with open(args.out, "w") as f:
            json.dump(result, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
