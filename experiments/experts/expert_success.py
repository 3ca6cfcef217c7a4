"""Measure each scripted expert's success over many seeds, clean and under a perturbation profile.

    python -m experiments.experts.expert_success --task insert_usb --seeds 256 --batch 64 --steps 180 \
        --out experiments/results/expert_success/expert_success_cpu.json
    # the observable expert and its vision-only version on the same seeds (the gel fields on):
    python -m experiments.experts.expert_success --task insert_usb --kind touch --steps 300 --out FILE.json
    python -m experiments.experts.expert_success --task insert_usb --kind vision --steps 300 --out FILE.json

The same seeds (episode indices) run under both conditions, so clean and perturbed differ only in the
pushes. Sensors are off (cameras and tactile do not change the physics or the expert); domain
randomisation is on. Results for several tasks accumulate in one JSON file (one entry per task, `task:kind` for an observable
expert, whose gel fields are on because it acts on them).
Success is the task predicate after the last step; `ever` also counts episodes that succeeded at some
step and were knocked out again; `nan` counts episodes whose physics went non-finite; `sim_error_episodes`
counts episodes in which the env rejected at least one diverged physics step (MJX's box–box collider can
fling a part at > 1000 m/s without a NaN; the env keeps the previous state then, see sim/env.py), and
`sim_error_steps` the rejected steps.
"""

from __future__ import annotations

import argparse
import json
import os
import time

import jax
import numpy as np

from unitac_jax.data import synth as synth_lib
from unitac_jax.data.experts import make_expert
from unitac_jax.evaluation.stats import wilson_interval
from unitac_jax.sim import make_env


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--task", required=True)
    p.add_argument("--seeds", type=int, default=256)
    p.add_argument("--batch", type=int, default=64)
    p.add_argument("--steps", type=int, default=180)
    p.add_argument("--profile", default="default")
    p.add_argument("--kind", default="privileged", choices=("privileged", "touch", "vision"), help="which expert")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=None)
    p.add_argument(
        "--env",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="EnvConfig override, repeatable (e.g. --env physics.impratio=10)",
    )
    p.add_argument(
        "--expert",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="expert parameter override, repeatable (e.g. --expert stop_early=0.001)",
    )
    args = p.parse_args(argv)
    overrides = dict(kv.split("=", 1) for kv in args.env)
    expert_params = {
        k: (int(v) if v.lstrip("-").isdigit() else float(v)) for k, v in (kv.split("=", 1) for kv in args.expert)
    }
    env = make_env(args.task, episode_steps=args.steps, tactile=args.kind == "touch", cameras=False, **overrides)
    expert = make_expert(args.task, env, kind=args.kind, **expert_params)
    prog = synth_lib.make_program(env, expert, args.batch, args.steps, ("clean", args.profile), record=False)
    key = jax.random.PRNGKey(args.seed)
    res = {
        c: {
            "success": 0,
            "ever": 0,
            "nan": 0,
            "sim_error_episodes": 0,
            "sim_error_steps": 0,
            "episodes": 0,
            "recovery_steps": 0,
            "perturbed_steps": 0,
        }
        for c in ("clean", args.profile)
    }
    t0 = time.perf_counter()
    first_call = None
    for start in range(0, args.seeds, args.batch):
        for k, cond in enumerate(("clean", args.profile)):
            out = jax.tree.map(np.asarray, prog(key, start, np.full(args.batch, k, np.int32)))
            if first_call is None:
                first_call = time.perf_counter() - t0
            n = min(args.batch, args.seeds - start)
            eps = out.batch.episodes
            r = res[cond]
            r["success"] += int(out.success[:n].sum())
            r["ever"] += int(out.ever_success[:n].sum())
            r["nan"] += int((~np.isfinite(eps.proprio[:n]).all(axis=(1, 2))).sum())
            r["sim_error_episodes"] += int(out.trace["sim_error"][:n].any(axis=1).sum())
            r["sim_error_steps"] += int(out.trace["sim_error"][:n].sum())
            r["episodes"] += n
            r["recovery_steps"] += int(eps.recovery[:n].sum())
            r["perturbed_steps"] += int(eps.perturbed[:n].sum())
        print(
            f"{args.task}: {start + n}/{args.seeds} seeds, "
            + ", ".join(f"{c} {v['success']}/{v['episodes']}" for c, v in res.items()),
            flush=True,
        )
    total = time.perf_counter() - t0
    for c, v in res.items():
        lo, hi = wilson_interval(v["success"], v["episodes"])
        v["rate"] = v["success"] / v["episodes"]
        v["wilson95"] = [lo, hi]
    entry = {
        "task": args.task,
        "seeds": args.seeds,
        "steps": args.steps,
        "profile": args.profile,
        "kind": args.kind,
        "sensors": "tactile" if args.kind == "touch" else False,
        "domain_randomized": True,
        "device": jax.devices()[0].device_kind,
        "env_overrides": overrides,
        "expert_params": expert_params,
        "batch": args.batch,
        "seconds_total": round(total, 1),
        "seconds_first_call_incl_compile": round(first_call, 1),
        "conditions": res,
    }
    print(json.dumps(entry, indent=1))
    if args.out:
        data = {}
        if os.path.exists(args.out):
            with open(args.out) as f:
                data = json.load(f)
        data[args.task if args.kind == "privileged" else f"{args.task}:{args.kind}"] = entry
        with open(args.out, "w") as f:
            json.dump(data, f, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
