"""Benchmark of the whole synthesis program (reset → expert rollout → perturbation → labels, sensors on)
and of MCAP writing: episodes/s, control steps/s and hours of 30 Hz demonstration per minute.

    python -m experiments.bench.bench_synth --task insert_usb --batch 64 --steps 150 --out experiments/results/bench_synth/bench_synth_cpu.json
    python -m experiments.bench.bench_synth --task insert_usb --batch 2048 --steps 180 --mcap-episodes 64 --pipeline-batches 3 --out ...  # GPU

Figures: `synthesis` times the compiled program only (device arrays ready, the first call — compile —
excluded and reported separately); `to_host` the device → numpy copy; `mcap_one_process` writing the
episodes of one batch with `mcap.write_episodes` in this process, once per tactile encoding (T-CoT
rendering included: the per-core cost); `sequential_one_writer` synthesis + to_host + one writer back to
back; `pipeline` (with --pipeline-batches N) runs what `python -m unitac_jax.synth --workers W` runs —
`write_dataset`, double-buffered synthesis feeding a warm pool of W writer processes, norm stats and
index included — for N batches, end to end. The goal on one H100/H200: 100 hours of one task in
< 10 minutes with MCAP (= 10 h/min through the pipeline).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import tempfile
import time

import jax
import numpy as np

from unitac_jax.data import mcap
from unitac_jax.data import synth as synth_lib
from unitac_jax.data.episode import EpisodeMeta
from unitac_jax.data.experts import make_expert
from unitac_jax.schema import CONTROL_HZ
from unitac_jax.sim import make_env


def _device() -> dict:
    d = jax.devices()[0]
    return {
        "platform": d.platform,
        "device_kind": getattr(d, "device_kind", str(d)),
        "count": jax.device_count(),
        "host": platform.node(),
        "cpu_count": os.cpu_count(),
        "jax": jax.__version__,
    }


def _hours_per_minute(steps_per_s: float) -> float:
    return steps_per_s * 60.0 / CONTROL_HZ / 3600.0


def _ready(delay: float) -> int:
    time.sleep(delay)  # long enough that each worker takes one: all have imported the writer by the end
    return os.getpid()


def _pipeline(args, program) -> dict:
    """The synth CLI's loop (`unitac_jax.synth.write_dataset`) for `--pipeline-batches` batches on a warm
    writer pool: the production path, timed from the first dispatch to the rebuilt index."""
    from unitac_jax import synth as cli

    with tempfile.TemporaryDirectory() as tmp:
        episodes = args.pipeline_batches * args.batch
        clean, pushed = (episodes, 0) if args.profile == "clean" else (0, episodes)  # every episode under --profile
        cli_args = cli.parse_args(
            [
                f"--data.tasks={args.task}",
                f"--data.episodes_per_task={clean}",
                f"--data.recovery_episodes_per_task={pushed}",
                f"--data.perturb_profile={args.profile}",
                "--batch",
                str(args.batch),
                "--out",
                tmp,
                "--workers",
                str(args.mcap_workers),
                "--tactile-encoding",
                args.tactile_encoding,
            ]
        )
        pool = mcap.writer_pool(args.mcap_workers) if args.mcap_workers > 1 else None
        try:
            t0 = time.perf_counter()
            if pool is not None:
                pids = {f.result() for f in [pool.submit(_ready, 2.0) for _ in range(args.mcap_workers)]}
            pool_s = time.perf_counter() - t0
            t0 = time.perf_counter()
            summary = cli.write_dataset(cli_args, program, pool=pool)
            wall = time.perf_counter() - t0
        finally:
            if pool is not None:
                pool.shutdown()
        mcap_bytes = sum(os.path.getsize(p) for p in mcap.Dataset(tmp).paths)
    steps = summary["steps"]
    return {
        "batches": args.pipeline_batches,
        "episodes": episodes,
        "workers": args.mcap_workers,
        "tactile_encoding": args.tactile_encoding,
        "writer_pool_start_s": round(pool_s, 2),
        "workers_warm": len(pids) if pool is not None else 0,
        "seconds": round(wall, 2),
        "parts_s": summary["seconds"],
        "episodes_per_s": episodes / wall,
        "control_steps_per_s": steps / wall,
        "hours_per_minute": _hours_per_minute(steps / wall),
        "bytes_per_episode": mcap_bytes / episodes,
        "expert_success": summary["expert_success"],
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--task", default="insert_usb")
    p.add_argument("--batch", type=int, default=32)
    p.add_argument("--steps", type=int, default=150)
    p.add_argument("--reps", type=int, default=2, help="timed calls after the compile")
    p.add_argument("--profile", default="default")
    p.add_argument("--mcap-episodes", type=int, default=None, help="episodes of one batch to write (default: all)")
    p.add_argument(
        "--mcap-workers",
        type=int,
        default=max(1, (os.cpu_count() or 2) - 1),
        help="writer processes of the pipeline run (the CLI's --workers; default: all cores but one)",
    )
    p.add_argument(
        "--pipeline-batches",
        type=int,
        default=0,
        help="also run the synth CLI's own loop (`write_dataset`: double-buffered synthesis, writer pool, "
        "index, norm stats) for this many batches and time it end to end",
    )
    p.add_argument(
        "--tactile-encoding",
        default="float16le",
        choices=tuple(mcap.TACTILE_ENCODINGS),
        help="tactile encoding of the pipeline run and of the sequential figure",
    )
    p.add_argument("--no-sensors", action="store_true", help="cameras and tactile off (physics + expert + labels)")
    p.add_argument("--env", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--out", default=None, help="write the figures as JSON here")
    args = p.parse_args(argv)

    overrides = dict(kv.split("=", 1) for kv in args.env)
    if args.no_sensors:
        overrides.update(tactile="false", cameras="false")
    env = make_env(args.task, episode_steps=args.steps, **overrides)
    expert = make_expert(args.task, env)
    program = synth_lib.make_program(env, expert, args.batch, args.steps, args.profile)
    dev = _device()
    print(f"device: {dev['device_kind']} ({dev['platform']} x{dev['count']}), jax {dev['jax']}")
    print(
        f"task {args.task}: batch {args.batch} x {args.steps} steps, profile {args.profile}, "
        f"sensors {'off' if args.no_sensors else 'on'} (images {env.obs_spec.image_hw}, tactile {env.obs_spec.tactile_hw})"
    )

    key = jax.random.PRNGKey(0)
    t0 = time.perf_counter()
    out = program(key, 0)
    jax.block_until_ready(out)
    compile_s = time.perf_counter() - t0
    print(f"first call (compile + run): {compile_s:.1f} s")

    sim_s, host_s = [], []
    host = None
    for r in range(args.reps):
        t0 = time.perf_counter()
        out = program(key, (r + 1) * args.batch)
        jax.block_until_ready(out)
        t1 = time.perf_counter()
        host = synth_lib.to_host(out)
        t2 = time.perf_counter()
        sim_s.append(t1 - t0)
        host_s.append(t2 - t1)
    sim = float(np.median(sim_s))
    to_host = float(np.median(host_s))
    steps = args.batch * args.steps

    n_write = args.batch if args.mcap_episodes is None else min(args.mcap_episodes, args.batch)
    metas = [
        EpisodeMeta(
            task=args.task,
            instruction=env.task.instruction,
            seed=i,
            success=bool(host.success[i]),
            expert_success=bool(host.success[i]),
            perturbation_profile=args.profile,
            obs_spec=env.obs_spec,
        )
        for i in range(n_write)
    ]
    sub = jax.tree.map(lambda a: a[:n_write], host.batch)
    one_process = {}
    for encoding in mcap.TACTILE_ENCODINGS:  # one process: the per-core cost of each tactile encoding
        with tempfile.TemporaryDirectory() as tmp:
            t0 = time.perf_counter()
            paths = mcap.write_episodes(tmp, sub, metas, tactile_encoding=encoding)
            write_s = time.perf_counter() - t0
            mcap_bytes = sum(os.path.getsize(p) for p in paths)
        one_process[encoding] = {
            "episodes_written": n_write,
            "workers": 1,
            "seconds": round(write_s, 3),
            "episodes_per_s": n_write / write_s,
            "control_steps_per_s": n_write * args.steps / write_s,
            "hours_per_minute": _hours_per_minute(n_write * args.steps / write_s),
            "bytes_per_episode": mcap_bytes / n_write,
        }
    write_per_ep = one_process[args.tactile_encoding]["seconds"] / n_write
    combined_per_batch = sim + to_host + write_per_ep * args.batch
    pipeline = _pipeline(args, program) if args.pipeline_batches > 0 else None

    res = {
        "device": dev,
        "task": args.task,
        "batch": args.batch,
        "steps_per_episode": args.steps,
        "profile": args.profile,
        "sensors": not args.no_sensors,
        "image_hw": list(env.obs_spec.image_hw),
        "tactile_hw": list(env.obs_spec.tactile_hw),
        "physics_substeps": env.cfg.physics.substeps,
        "solver_iterations": env.cfg.physics.solver_iterations,
        "env_overrides": overrides,
        # what the timed batch did: a solver setting that runs faster by diverging is no faster
        "expert_success_rate": float(np.mean(host.success)),
        "sim_error_episodes": int(np.asarray(host.trace["sim_error"]).any(axis=1).sum()),
        "compile_plus_first_run_s": round(compile_s, 2),
        "synthesis": {
            "seconds_per_batch": round(sim, 4),
            "episodes_per_s": args.batch / sim,
            "control_steps_per_s": steps / sim,
            "hours_per_minute": _hours_per_minute(steps / sim),
        },
        "to_host_seconds_per_batch": round(to_host, 4),
        "mcap_one_process": one_process,
        # synthesis + host copy + one process writing, back to back: the floor any pipelining improves on
        "sequential_one_writer": {
            "seconds_per_batch": round(combined_per_batch, 4),
            "episodes_per_s": args.batch / combined_per_batch,
            "control_steps_per_s": steps / combined_per_batch,
            "hours_per_minute": _hours_per_minute(steps / combined_per_batch),
        },
        "expert_success_in_timed_batches": float(np.mean(host.success)),
    }
    rows = {
        "synthesis": res["synthesis"],
        **{f"mcap 1 proc {k}": v for k, v in one_process.items()},
        "sequential, 1 writer": res["sequential_one_writer"],
    }
    if pipeline is not None:
        res["pipeline"] = pipeline
        rows[f"synth CLI, {args.mcap_workers} writers"] = pipeline
    main_row = pipeline or res["sequential_one_writer"]
    res["minutes_for_100_hours_with_mcap"] = 100.0 / main_row["hours_per_minute"]
    for name, r in rows.items():
        print(
            f"{name:28s} {r['episodes_per_s']:9.2f} episodes/s {r['control_steps_per_s']:11.1f} steps/s "
            f"{r['hours_per_minute']:8.4f} h of 30 Hz demo per minute"
        )
    print(
        f"100 hours with MCAP would take {res['minutes_for_100_hours_with_mcap']:.1f} min "
        f"({'synth CLI pipeline' if pipeline else 'sequential, one writer'}) on this device"
    )
    if args.out:
        os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
        with open(args.out, "w") as f:
            json.dump(res, f, indent=1)
        print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
