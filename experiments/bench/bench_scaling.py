"""Scaling benchmark over the devices of one host: the real stage-1 train step (data parallel, optional
FSDP) and the sharded synthesis program on 1, 2, 4 (8) devices with the SAME global batch (strong scaling).

    python -m experiments.bench.bench_scaling --devices 1,2,4,8 --size small --batch 64 \
        --synth-episodes 64 --out experiments/results/bench_scaling/bench_scaling_h100x8.json
    python -m experiments.bench.bench_scaling --fake-cpu-devices 4 --devices 1,2,4 --out experiments/results/bench_scaling/bench_scaling_cpu.json

`--devices 1,2,4` uses the first N devices for each run. Reported per device count: median step time,
samples/s (stage 1) or episode-steps/s (synthesis), scaling efficiency t_1 / (N · t_N), and for stage 1
the losses of the first steps from the same initial state, with their largest relative difference from
the one-device run (they must agree within rounding: the global batch and its keys are the same).
Synthesis also checks the per-episode success flags agree across device counts.

`--fake-cpu-devices K` sets `--xla_force_host_platform_device_count=K` before jax is imported: the
K "devices" share the host's CPU cores, so that run checks correctness of the sharded programs, NOT speed.
"""

# ruff: noqa: E402 (the fake device count must be set before jax is imported)
from __future__ import annotations

import os
import sys


def _early_flags(argv):
    # The device count must be fixed before jax is imported.
    from unitac_jax._xla import configure_cpu_flags

    configure_cpu_flags()
    for i, a in enumerate(argv):
        if a.startswith("--fake-cpu-devices"):
            n = a.split("=", 1)[1] if "=" in a else argv[i + 1]
            flags = os.environ.get("XLA_FLAGS", "")
            os.environ["XLA_FLAGS"] = f"{flags} --xla_force_host_platform_device_count={int(n)}".strip()
            os.environ["JAX_PLATFORMS"] = "cpu"


_early_flags(sys.argv[1:])

import argparse
import json
import statistics
import time

import jax
import numpy as np

from unitac_jax.data import episode as episode_lib
from unitac_jax.data.normstats import compute_norm_stats
from unitac_jax.models.unitac import init_params
from unitac_jax.models.variants import make_variant
from unitac_jax.pipeline.model_setup import fit_to_data
from unitac_jax.policy.text import build_tokenizer
from unitac_jax.schema import ObsSpec
from unitac_jax.training import batches as batches_lib
from unitac_jax.training import steps as steps_lib
from unitac_jax.training.config import OptimConfig
from unitac_jax.training.mesh import make_mesh, place_train_state, replicate

INSTRUCTION = "insert the usb plug into the port"


def _efficiency(rows, key="step_s"):
    base = next((r for r in rows if r["devices"] == 1 and key in r), None)
    for r in rows:
        if base is not None and key in r:
            r["speedup"] = base[key] / r[key]
            r["scaling_efficiency"] = r["speedup"] / r["devices"]


# ---- stage 1 ---------------------------------------------------------------------------------------------------
def stage1_setup(size: str, episodes: int, steps: int):
    base = make_variant("unitac", size)
    spec = ObsSpec(image_hw=tuple(base.image_hw), tactile_hw=tuple(base.vmae.image_hw))
    rng = np.random.default_rng(0)
    data = episode_lib.stack_episodes([episode_lib.random_episode(rng, steps, spec) for _ in range(episodes)])
    tok = build_tokenizer([INSTRUCTION])
    cfg = fit_to_data(base, spec.image_hw, spec.tactile_hw, tok.vocab_size, 15, instruction_len=16, tcot_len=72)
    ds = batches_lib.build_device_dataset(
        data,
        np.zeros(episodes, np.int32),
        np.arange(episodes) % 5 != 0,
        [INSTRUCTION],
        compute_norm_stats([data]),
        tok,
        cfg.instruction_len,
        cfg.tcot_len,
    )
    params = jax.device_get(init_params(cfg, jax.random.PRNGKey(0)))  # host copy: each run places its own
    return cfg, jax.device_get(ds), params


def bench_stage1(cfg, ds_host, params_host, devices, batch: int, fsdp: int, iters: int, loss_steps: int) -> dict:
    n = len(devices)
    mesh = make_mesh(fsdp if n % fsdp == 0 else 1, devices)
    tx = steps_lib.make_optimizer(OptimConfig(), 1000)
    state = place_train_state(steps_lib.init_state(params_host, tx, 0, ema=False), mesh)
    ds = replicate(ds_host, mesh)
    step = steps_lib.make_stage1_step(cfg, tx, batch, mesh=mesh)
    t0 = time.perf_counter()
    losses = []
    for i in range(loss_steps):  # the first one compiles
        state, m = step(state, ds, np.int32(i))
        losses.append(float(m["loss"]))
    compile_and_first = time.perf_counter() - t0
    times = []
    for i in range(iters):
        t0 = time.perf_counter()
        state, m = step(state, ds, np.int32(loss_steps + i))
        jax.block_until_ready(m)
        times.append(time.perf_counter() - t0)
    s = statistics.median(times)
    return {
        "devices": n,
        "mesh": dict(mesh.shape),
        "global_batch": batch,
        "per_device_batch": batch / n,
        "step_s": s,
        "samples_per_s": batch / s,
        "first_losses": losses,
        "wall_first_steps_incl_compile_s": compile_and_first,
    }


# ---- synthesis -------------------------------------------------------------------------------------------------
def bench_synth(task: str, devices, episodes: int, steps: int, iters: int, cameras: bool, tactile: bool) -> dict:
    from unitac_jax.data.experts import make_expert
    from unitac_jax.data.sharded_synth import episode_mesh, host_local, make_sharded_program
    from unitac_jax.sim import make_env

    env = make_env(task, cameras=cameras, tactile=tactile, episode_steps=steps)
    expert = make_expert(task, env)
    prog = make_sharded_program(env, expert, episodes, mesh=episode_mesh(devices), record=cameras or tactile)
    key = jax.random.PRNGKey(0)
    t0 = time.perf_counter()
    out = jax.block_until_ready(prog(key))
    first = time.perf_counter() - t0
    times = []
    for i in range(iters):
        t0 = time.perf_counter()
        jax.block_until_ready(prog(key, 0))
        times.append(time.perf_counter() - t0)
    s = statistics.median(times)
    host = host_local(out)
    return {
        "devices": len(devices),
        "episodes": episodes,
        "steps": steps,
        "step_s": s,
        "episode_steps_per_s": episodes * steps / s,
        "wall_first_call_incl_compile_s": first,
        "success": np.asarray(host.success).astype(int).tolist(),
        "proprio_checksum": float(np.asarray(host.batch.episodes.proprio, np.float64).sum()),
    }


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--fake-cpu-devices", type=int, default=0, help="fake CPU devices (read before jax import)")
    ap.add_argument("--devices", default="1,2,4,8", help="device counts; counts above what is present are skipped")
    ap.add_argument("--size", default="tiny", help="model size preset (tiny | small | paper)")
    ap.add_argument("--batch", type=int, default=16, help="global stage-1 batch (same for every device count)")
    ap.add_argument("--fsdp", type=int, default=1, help="FSDP axis size (where it divides the device count)")
    ap.add_argument("--iters", type=int, default=5)
    ap.add_argument("--loss-steps", type=int, default=3, help="first steps whose losses are compared")
    ap.add_argument("--episodes", type=int, default=16, help="random episodes in the stage-1 dataset")
    ap.add_argument("--episode-len", type=int, default=60)
    ap.add_argument("--synth-task", default="insert_usb")
    ap.add_argument("--synth-episodes", type=int, default=8, help="global synthesis batch; 0 skips synthesis")
    ap.add_argument("--synth-steps", type=int, default=30)
    ap.add_argument("--synth-iters", type=int, default=2)
    ap.add_argument("--synth-sensors", action="store_true", help="cameras and tactile on (the full program)")
    ap.add_argument("--skip-stage1", action="store_true")
    ap.add_argument("--out", default=None)
    args = ap.parse_args()

    all_devices = jax.devices()
    counts = [int(c) for c in args.devices.split(",")]
    present = [c for c in counts if c <= len(all_devices)]
    dev = all_devices[0]
    res = {
        "device": getattr(dev, "device_kind", dev.platform),
        "platform": dev.platform,
        "device_count": len(all_devices),
        "fake_cpu_devices": args.fake_cpu_devices,
        "jax": jax.__version__,
        "skipped_counts": [c for c in counts if c not in present],
        "args": vars(args),
    }
    if args.fake_cpu_devices:
        res["note"] = (
            "fake CPU devices share the host's CPU cores: this run checks that the sharded programs "
            "compute the same results; its times and efficiencies say nothing about GPU scaling"
        )
    if not args.skip_stage1:
        cfg, ds, params = stage1_setup(args.size, args.episodes, args.episode_len)
        rows = []
        for c in present:
            if args.batch % c:
                rows.append({"devices": c, "error": f"global batch {args.batch} not divisible by {c}"})
                continue
            rows.append(
                bench_stage1(cfg, ds, params, all_devices[:c], args.batch, args.fsdp, args.iters, args.loss_steps)
            )
            print(json.dumps(rows[-1]), flush=True)
        _efficiency(rows)
        ref = next((r["first_losses"] for r in rows if r["devices"] == 1 and "first_losses" in r), None)
        for r in rows:
            if ref is not None and "first_losses" in r:
                r["loss_max_rel_diff_vs_1"] = float(
                    np.max(np.abs(np.subtract(r["first_losses"], ref)) / np.maximum(np.abs(ref), 1e-12))
                )
        diffs = [r.get("loss_max_rel_diff_vs_1", 0.0) for r in rows]
        res["stage1"] = {"size": args.size, "rows": rows, "losses_agree_rtol_1e-4": bool(max(diffs or [0]) < 1e-4)}
    if args.synth_episodes:
        rows = []
        for c in present:
            if args.synth_episodes % c:
                rows.append({"devices": c, "error": f"{args.synth_episodes} episodes not divisible by {c}"})
                continue
            rows.append(
                bench_synth(
                    args.synth_task,
                    all_devices[:c],
                    args.synth_episodes,
                    args.synth_steps,
                    args.synth_iters,
                    args.synth_sensors,
                    args.synth_sensors,
                )
            )
            print(json.dumps(rows[-1]), flush=True)
        _efficiency(rows)
        ok = [r for r in rows if "success" in r]
        res["synth"] = {
            "task": args.synth_task,
            "sensors": args.synth_sensors,
            "rows": rows,
            "success_agrees": all(r["success"] == ok[0]["success"] for r in ok),
            "proprio_checksum_max_abs_diff": float(np.ptp([r["proprio_checksum"] for r in ok])) if ok else None,
        }
    print(json.dumps({k: v for k, v in res.items() if k not in ("stage1", "synth")}))
    if args.out:
        os.makedirs(os.path.dirname(args.out) or ".", exist_ok=True)
        with open(args.out, "w") as f:
            json.dump(res, f, indent=2)


if __name__ == "__main__":
    main()
