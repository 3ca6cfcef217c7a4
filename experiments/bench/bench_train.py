"""Training-step benchmark: the real stage-1 and stage-2 train steps of unitac_jax.training (on-device batch
drawing from a DeviceDataset, loss, gradients, AdamW update) at a model size, with samples/s and MFU.

    python -m experiments.bench.bench_train --sizes small,paper --batch 32 --out experiments/results/bench_train/bench_train_h100.json

The dataset is random episodes in the episode layout (no sim: this times training, not synthesis) at the
preset's camera / tactile resolution. MFU uses bench_models' formula FLOP count of the stage-1 forward
(×3 for forward + backward); stage 2's count adds the 10-step sampling of the frozen backbone's action
expert, which bench_models does not model, so stage 2 reports step time and samples/s only.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time

import jax
import numpy as np

from experiments.bench.bench_models import peak_flops, stage1_forward_flops
from unitac_jax.data import episode as episode_lib
from unitac_jax.data.normstats import compute_norm_stats
from unitac_jax.models.unitac import dummy_batch, init_params
from unitac_jax.models.variants import make_variant
from unitac_jax.pipeline.model_setup import fit_to_data
from unitac_jax.policy.text import build_tokenizer
from unitac_jax.schema import ACTION_HORIZON, ObsSpec
from unitac_jax.training import batches as batches_lib
from unitac_jax.training import steps as steps_lib
from unitac_jax.training.config import OptimConfig
from unitac_jax.training.loop import commit_to_device


def _time(fn, state, ds, iters):
    state, ds = commit_to_device((state, ds))  # else the second call compiles again (see training/loop.py)
    state, m = fn(state, ds, np.int32(0))  # compile
    jax.block_until_ready(m)
    times = []
    for i in range(iters):
        t0 = time.perf_counter()
        state, m = fn(state, ds, np.int32(i + 1))
        jax.block_until_ready(m)
        times.append(time.perf_counter() - t0)
    return statistics.median(times), state, {k: float(v) for k, v in jax.device_get(m).items()}


def _peak_bytes() -> int | None:
    """The device allocator's high-water mark so far (None where the backend keeps none, e.g. CPU): what the
    compile-time figures of probe_memory.py are checked against."""
    stats = jax.devices()[0].memory_stats() or {}
    return stats.get("peak_bytes_in_use")


def bench(size: str, batch: int, iters: int, episodes: int, steps: int) -> dict:
    base = make_variant("unitac", size)
    spec = ObsSpec(image_hw=tuple(base.image_hw), tactile_hw=tuple(base.vmae.image_hw))
    rng = np.random.default_rng(0)
    eps = [episode_lib.random_episode(rng, steps, spec) for _ in range(episodes)]
    data = episode_lib.stack_episodes(eps)
    norm = compute_norm_stats([data])
    tok = build_tokenizer(["insert the usb plug into the port"])
    cfg = fit_to_data(
        base, spec.image_hw, spec.tactile_hw, tok.vocab_size, ACTION_HORIZON, instruction_len=16, tcot_len=72
    )
    ds = batches_lib.build_device_dataset(
        data,
        np.zeros(episodes, np.int32),
        np.arange(episodes) % 5 != 0,
        ["insert the usb plug into the port"],
        norm,
        tok,
        cfg.instruction_len,
        cfg.tcot_len,
    )
    t0 = time.perf_counter()
    params = init_params(cfg, jax.random.PRNGKey(0))
    n_params = sum(int(np.prod(x.shape)) for x in jax.tree.leaves(params))
    out = {"size": size, "batch": batch, "params": n_params, "dtype": cfg.dtype, "init_s": time.perf_counter() - t0}
    tx1 = steps_lib.make_optimizer(OptimConfig(), 1000)
    state = steps_lib.init_state(params, tx1, 0, ema=False)
    t0 = time.perf_counter()
    # Donated as in the trainer (pipeline/train_stages.py): old and new state are never alive together.
    s1, state, m1 = _time(steps_lib.make_stage1_step(cfg, tx1, batch, donate=True), state, ds, iters)
    flops = 3.0 * stage1_forward_flops(cfg, dummy_batch(cfg, batch))
    peak = peak_flops(cfg.dtype, None)
    out["stage1"] = {
        "step_s": s1,
        "samples_per_s": batch / s1,
        "flops_per_step": flops,
        "mfu": None if peak is None else flops / s1 / peak,
        "loss": m1.get("loss"),
        "wall_incl_compile_s": time.perf_counter() - t0,
        "peak_bytes_in_use": _peak_bytes(),
    }
    params1 = state.params
    del state  # stage 1's optimiser moments (2x the parameters) need not stay alive through stage 2
    mask = steps_lib.stage2_trainable_mask(params1)
    tx2 = steps_lib.make_optimizer(OptimConfig(), 1000, trainable_mask=mask)
    state2 = steps_lib.init_state(params1, tx2, 0, ema=False)
    t0 = time.perf_counter()
    s2, _, m2 = _time(steps_lib.make_stage2_step(cfg, tx2, batch, 0.8), state2, ds, iters)
    out["stage2"] = {
        "step_s": s2,
        "samples_per_s": batch / s2,
        "loss": m2.get("loss"),
        "wall_incl_compile_s": time.perf_counter() - t0,
        "peak_bytes_in_use": _peak_bytes(),
    }
    print(json.dumps(out), flush=True)
    return out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--sizes", default="tiny")
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--iters", type=int, default=5)
    ap.add_argument("--episodes", type=int, default=16)
    ap.add_argument("--steps", type=int, default=60)
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    dev = jax.devices()[0]
    res = {
        "device": getattr(dev, "device_kind", dev.platform),
        "platform": dev.platform,
        "jax": jax.__version__,
        "results": [],
    }
    for size in args.sizes.split(","):
        try:
            res["results"].append(bench(size, args.batch, args.iters, args.episodes, args.steps))
        except Exception as e:  # record the failure (e.g. out of memory) and go on with the next size
            res["results"].append({"size": size, "error": f"{type(e).__name__}: {str(e)[:500]}"})
            print(res["results"][-1], flush=True)
        if args.out:  # after every size: a run stopped by a time limit keeps what it measured
            os.makedirs(os.path.dirname(args.out) or ".", exist_ok=True)
            with open(args.out, "w") as f:
                json.dump(res, f, indent=2)


if __name__ == "__main__":
    main()
