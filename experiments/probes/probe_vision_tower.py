"""Can the policy's own vision tower, trained from scratch, learn where the socket is? A supervised probe.

The insert_usb diagnosis (results/insert_usb_diagnosis_cpu_2026-12-18.md) found that the quickstart-size
policies do not read their camera images: swapping the images of two scenes moves the first chunk by
<= 0.2 mrad while the expert's motion differs by 28 mrad. Two explanations are left:
  (a) the tower cannot learn the position from so few scenes (the policies saw 192 or 256 of them), or
  (b) it could, but the flow-matching loss gives it too little reason to (the scene-dependent alignment is
      a few mrad per step over a few steps of a 50-step chunk).
This separates them. It takes the policy's SigLIP (same preset, same patch size, same image size), mean-pools
its tokens over both cameras and fits a linear head to the tip-to-socket-mouth horizontal offset (or, `--target yaw`, the socket's yaw relative to the plug), by plain
regression (MSE, Adam), on `--train-scenes` reset scenes, and reports the held-out RMSE against guessing the
mean and against a ridge regression on the raw pixels of the same scenes. If the tower gets well below the
mean guess with the policies' number of scenes, (a) is ruled out and the loss is the bottleneck; if it does
not, more scenes (or a pretrained tower) come first.

    python -m experiments.probes.probe_vision_tower --siglip tiny --train-scenes 192,768 --resolution 32 \
        --out experiments/results/probe_vision_tower/probe_vision_tower_insert_usb_cpu.json

(The JSON's "*_mm" keys hold mrad with `--target yaw`; its "units" says which.)
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time

os.environ.setdefault("XLA_FLAGS", "--xla_cpu_use_fusion_emitters=false")

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax

from experiments.probes.probe_socket_localisation import render_resets, ridge_rmse
from unitac_jax.models.siglip import SIGLIP_PRESETS, SigLIP


class OffsetProbe(nn.Module):
    """Both cameras through one shared tower (as in the policy), tokens mean-pooled, linear to [dx, dy]."""

    siglip: str
    token_dim: int
    outputs: int = 2

    @nn.compact
    def __call__(self, images):  # [B, 2, H, W, 3] uint8
        tokens = SigLIP(SIGLIP_PRESETS[self.siglip], out_dim=self.token_dim, name="siglip")(images)
        return nn.Dense(self.outputs, name="readout")(tokens.reshape(tokens.shape[0], -1, tokens.shape[-1]).mean(1))


def train_probe(images, offsets, n_train, args, seed) -> dict:
    model = OffsetProbe(args.siglip, args.token_dim, offsets.shape[-1])
    y_mu, y_sd = offsets[:n_train].mean(0), offsets[:n_train].std(0) + 1e-6
    y = ((offsets - y_mu) / y_sd).astype(np.float32)
    params = model.init(jax.random.PRNGKey(seed), images[:1])
    opt = optax.adamw(optax.cosine_decay_schedule(args.lr, args.steps), weight_decay=1e-4)
    opt_state = opt.init(params)

    @jax.jit
    def step(params, opt_state, key, images, y):  # data as arguments, not constants baked into the program
        idx = jax.random.randint(key, (args.batch,), 0, n_train)
        im = images[idx]
        if args.shift:  # random translation of both cameras' frames, the augmentation the diagnosis suggests
            sx, sy = jax.random.randint(jax.random.fold_in(key, 1), (2,), -args.shift, args.shift + 1)
            im = jnp.roll(im, (sy, sx), axis=(2, 3))

        def loss_fn(p):
            return jnp.mean((model.apply(p, im) - y[idx]) ** 2)

        loss, grads = jax.value_and_grad(loss_fn)(params)
        updates, opt_state = opt.update(grads, opt_state, params)
        return optax.apply_updates(params, updates), opt_state, loss

    predict = jax.jit(model.apply)

    def rmse_mm(lo, hi):
        pred = np.concatenate([np.asarray(predict(params, images[i : min(i + 256, hi)])) for i in range(lo, hi, 256)])
        return float(np.sqrt(np.mean((pred * y_sd + y_mu - offsets[lo:hi]) ** 2)))

    key = jax.random.PRNGKey(seed + 1)
    images_dev, y_dev = jnp.asarray(images), jnp.asarray(y)
    curve, t0 = [], time.perf_counter()
    for i in range(1, args.steps + 1):
        key, sub = jax.random.split(key)
        params, opt_state, loss = step(params, opt_state, sub, images_dev, y_dev)
        if i % args.log_every == 0 or i == args.steps:
            point = {
                "step": i,
                "train_loss": float(loss),
                "train_rmse_mm": rmse_mm(0, n_train),
                "test_rmse_mm": rmse_mm(len(images) - args.test_scenes, len(images)),
            }
            curve.append(point)
            print(json.dumps(point), flush=True)
    return {
        "curve": curve,
        "final_test_rmse_mm": curve[-1]["test_rmse_mm"],
        "final_train_rmse_mm": curve[-1]["train_rmse_mm"],
        "train_s": round(time.perf_counter() - t0, 1),
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--task", default="insert_usb")
    p.add_argument("--siglip", default="tiny", choices=sorted(SIGLIP_PRESETS))
    p.add_argument(
        "--token-dim",
        type=int,
        default=32,
        help="the tower's output width (the VLM width: 32 at the quickstart size, 384 at small)",
    )
    p.add_argument("--resolution", type=int, default=32)
    p.add_argument("--train-scenes", default="192,768", help="comma-separated; each uses the first N scenes")
    p.add_argument("--test-scenes", type=int, default=256)
    p.add_argument("--steps", type=int, default=3000)
    p.add_argument("--batch", type=int, default=64)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--shift", type=int, default=0, help="random image shift in pixels (0 = no augmentation)")
    p.add_argument("--log-every", type=int, default=500)
    p.add_argument(
        "--target",
        default="offset",
        choices=("offset", "yaw"),
        help="offset: tip-to-mouth [dx, dy] in mm; yaw: plug-to-socket yaw in mrad (the turn the "
        "expert makes with the wrist joint in its first two steps)",
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="")
    args = p.parse_args(argv)
    sizes = [int(s) for s in args.train_scenes.split(",")]
    total = max(sizes) + args.test_scenes
    t0 = time.perf_counter()
    images, targets = render_resets(args.task, args.resolution, total, args.seed, 64, with_yaw=True)
    offsets = targets[:, :2] if args.target == "offset" else targets[:, 2:]  # "mm" below reads mrad for yaw
    render_s = time.perf_counter() - t0
    test = slice(total - args.test_scenes, total)
    rows = []
    for n in sizes:
        # Train on the first n scenes, test on the last test_scenes (shared across sizes).
        sub_images = np.concatenate([images[:n], images[test]])
        sub_offsets = np.concatenate([offsets[:n], offsets[test]])
        mean_guess = float(np.sqrt(np.mean((offsets[test] - offsets[:n].mean(0)) ** 2)))
        row = {
            "train_scenes": n,
            "test_scenes": args.test_scenes,
            "mean_guess_rmse_mm": mean_guess,
            "ridge_pixels_rmse_mm": ridge_rmse(sub_images, sub_offsets, n)["rmse_mm"],
        }
        print(json.dumps(row), flush=True)
        row["tower"] = train_probe(sub_images, sub_offsets, n, args, args.seed)
        rows.append(row)
    result = {
        "task": args.task,
        "target": args.target,
        "units": "mm" if args.target == "offset" else "mrad",
        "siglip": args.siglip,
        "resolution": args.resolution,
        "steps": args.steps,
        "batch": args.batch,
        "lr": args.lr,
        "shift": args.shift,
        "render_s": round(render_s, 1),
        "host": platform.node(),
        "device": str(jax.devices()[0]),
        "jax": jax.__version__,
        "command": " ".join([os.path.basename(sys.executable)] + sys.argv),
        "rows": rows,
    }
    u = result["units"]
    for r in rows:
        print(
            f"{r['train_scenes']:5d} scenes: tower {r['tower']['final_test_rmse_mm']:.2f} {u} "
            f"(train {r['tower']['final_train_rmse_mm']:.2f}), ridge {r['ridge_pixels_rmse_mm']:.2f} {u}, "
            f"mean guess {r['mean_guess_rmse_mm']:.2f} {u}"
        )
    if args.out:
        with open(args.out, "w") as f:
            json.dump(result, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
