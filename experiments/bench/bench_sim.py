"""Simulation throughput: control steps/s and physics steps/s against batch size, per sensor setting.

For each task × sensor variant × batch size, one jitted function runs `--steps` control steps of a
vmapped batch inside `lax.scan` (targets jittered around the home pose so the arm moves and the grasp
is loaded); it is compiled and run once to warm up, then timed over `--repeats` runs (best kept).
Variants: physics (no sensors), tactile (gel fields only), cameras (ray-cast images only), all (both).
Comparing the variants says what costs the time (physics = collision + solver; tactile and cameras =
rays).

  python -m experiments.bench.bench_sim --batch-sizes 1,8,32 --out experiments/results/bench_sim/bench_sim_cpu.json
  python -m experiments.bench.bench_sim --batch-sizes 1024,4096,16384 --out experiments/results/bench_sim/bench_sim_h100.json
  python -m experiments.bench.bench_sim --physics.cone=pyramidal --physics.impratio=1 --physics.ls_iterations=6  # old physics
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from unitac_jax.sim import make_env

VARIANTS = {
    "physics": dict(tactile=False, cameras=False),
    "tactile": dict(tactile=True, cameras=False),
    "cameras": dict(tactile=False, cameras=True),
    "all": dict(tactile=True, cameras=True),
}


def bench_one(task: str, variant: str, batch: int, steps: int, repeats: int, overrides=None) -> dict:
    env = make_env(task, **VARIANTS[variant], **(overrides or {}))
    home = jnp.asarray(env.home_ctrl)

    @jax.jit
    def run(key):
        k_reset, k_act = jax.random.split(key)
        states = jax.vmap(env.reset)(jax.random.split(k_reset, batch))
        noise = 0.02 * jax.random.normal(k_act, (steps, batch, 8))
        noise = noise.at[..., 7].set(-0.002)

        def body(s, eps):
            s = jax.vmap(env.step)(s, home[None] + eps)
            return s, None

        states, _ = jax.lax.scan(body, states, noise)
        # Reduce to a scalar that depends on every sensor output, so nothing is dead-code eliminated.
        return (
            jnp.sum(states.data.qpos)
            + jnp.sum(states.obs["tactile"])
            + jnp.sum(states.obs["images"].astype(jnp.float32))
        )

    t0 = time.perf_counter()
    jax.block_until_ready(run(jax.random.PRNGKey(0)))
    compile_s = time.perf_counter() - t0
    # Reset is inside the timed function: time it alone and subtract it.
    reset = jax.jit(lambda k: jax.vmap(env.reset)(jax.random.split(k, batch)))
    jax.block_until_ready(reset(jax.random.PRNGKey(0)))
    best, best_reset = np.inf, np.inf
    for r in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(run(jax.random.PRNGKey(r + 1)))
        best = min(best, time.perf_counter() - t0)
        t0 = time.perf_counter()
        jax.block_until_ready(reset(jax.random.PRNGKey(r + 1)))
        best_reset = min(best_reset, time.perf_counter() - t0)
    step_s = max(best - best_reset, 1e-9)
    ctrl = batch * steps / step_s
    return {
        "task": task,
        "variant": variant,
        "batch": batch,
        "control_steps": steps,
        "seconds": step_s,
        "reset_seconds": best_reset,
        "compile_seconds": compile_s,
        "control_steps_per_s": ctrl,
        "physics_steps_per_s": ctrl * env.cfg.physics.substeps,
        "substeps": env.cfg.physics.substeps,
        "contact_slots": env.contact_capacity,
        "image_hw": list(env.obs_spec.image_hw),
        "tactile_hw": list(env.obs_spec.tactile_hw),
        "solver_iterations": env.cfg.physics.solver_iterations,
        "env_overrides": dict(overrides or {}),
    }


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--tasks", default="insert_usb,wipe_vase")
    p.add_argument("--variants", default="physics,tactile,cameras,all")
    p.add_argument("--batch-sizes", default="1,8,32")
    p.add_argument("--steps", type=int, default=30, help="control steps per timed run (30 = 1 s of sim)")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--out", default="experiments/results/bench_sim/bench_sim.json")
    p.add_argument(
        "--env",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="make_env override, repeatable (e.g. --env physics.solver_iterations=12)",
    )
    args, rest = p.parse_known_args(argv)
    overrides = dict(kv.split("=", 1) for kv in args.env)
    # EnvConfig fields also as --section.field=value (e.g. --physics.impratio=1), as the training CLI spells them.
    for arg in rest:
        key, eq, value = arg.removeprefix("--").partition("=")
        if not arg.startswith("--") or not eq or "." not in key:
            p.error(f"unrecognized argument {arg!r}; EnvConfig overrides look like --physics.impratio=1")
        overrides[key] = value
    variants = args.variants.split(",")
    for v in variants:
        if v not in VARIANTS:
            raise SystemExit(f"unknown variant {v!r}; choose from {sorted(VARIANTS)}")
    dev = jax.devices()[0]
    device = {
        "platform": dev.platform,
        "device_kind": dev.device_kind,
        "count": jax.device_count(),
        "host": platform.node(),
        "cpu_count": os.cpu_count(),
        # Other jobs on the machine slow CPU numbers down: recorded so a reader can judge them.
        "load_average_at_start": list(os.getloadavg()),
    }
    print(f"device: {dev.device_kind} ({dev.platform}) x{jax.device_count()}", flush=True)
    results = []
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)

    def write():
        # Rewritten after every configuration so a run cut off by a time limit keeps what it measured.
        with open(args.out, "w") as f:
            json.dump({"device": device, "jax": jax.__version__, "argv": sys.argv[1:], "results": results}, f, indent=2)

    for task in args.tasks.split(","):
        for v in variants:
            for b in (int(x) for x in args.batch_sizes.split(",")):
                r = bench_one(task, v, b, args.steps, args.repeats, overrides)
                results.append(r)
                print(
                    f"{task:12s} {v:8s} batch {b:6d}: {r['control_steps_per_s']:10.1f} control steps/s, "
                    f"{r['physics_steps_per_s']:11.1f} physics steps/s (compile {r['compile_seconds']:.1f} s)",
                    flush=True,
                )
                write()
    write()
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
