"""Where the in-process 30 Hz controller step's host time goes: the jitted step called with the whole model's
parameters, with the controller's own parameters only, as a pre-compiled executable, and dispatched without
waiting (the host's per-call cost alone). `small` preset (the controller and tactile encoder are the pi05 ones),
inference layout, inputs on the device.

    python experiments/tools/controller_dispatch.py [--size small] [--iters 3000]

Recorded in experiments/results/gpu_runs/gpu_h100_2026-12-22e.md (section 3).
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp

from experiments.bench.bench_models import latency
from unitac_jax.models import inference as inf
from unitac_jax.models.unitac import dummy_batch, random_params
from unitac_jax.models.variants import make_variant


def _blocking(fn, n: int) -> str:
    r = latency(fn, n, warmup=50)
    return f"p50 {r['p50_ms']:.3f} p99 {r['p99_ms']:.3f} ms"


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", default="small")
    ap.add_argument("--iters", type=int, default=3000)
    args = ap.parse_args(argv)
    cfg = make_variant("unitac", args.size)
    b = cfg.backbone
    params, icfg = inf.per_layer_inference(inf.inference_params(random_params(cfg), cfg), cfg)
    one = dummy_batch(cfg, 1)
    x = jax.device_put(
        (
            jnp.zeros((1, b.action_horizon, b.action_dim)),
            jnp.zeros((1, b.tactile_horizon, cfg.vmae.latent_dim)),
            one["obs"]["tactile"],
            jnp.zeros((1,), jnp.int32),
        )
    )
    sub = {"params": {k: params["params"][k] for k in ("tactile_encoder", "controller")}}
    step = jax.jit(inf.controller_step, static_argnames=("cfg",))
    own = jax.jit(lambda p, *a: inf.controller_step(p, icfg, *a))
    compiled = own.lower(sub, *x).compile()
    print(
        f"{jax.devices()[0].device_kind}: parameter leaves, whole model {len(jax.tree.leaves(params))}, "
        f"controller + tactile encoder {len(jax.tree.leaves(sub))}"
    )
    print("whole model's params, static cfg:", _blocking(lambda: step(params, icfg, *x), args.iters))
    print("controller's params only:        ", _blocking(lambda: own(sub, *x), args.iters))
    print("pre-compiled executable:         ", _blocking(lambda: compiled(sub, *x), args.iters))
    t = time.perf_counter()
    for _ in range(1000):
        compiled(sub, *x)
    dispatch_ms = time.perf_counter() - t  # 1000 calls: seconds == ms per call
    jax.block_until_ready(compiled(sub, *x))
    print(f"dispatch alone (no wait), per call: {dispatch_ms:.3f} ms")


if __name__ == "__main__":
    main()
