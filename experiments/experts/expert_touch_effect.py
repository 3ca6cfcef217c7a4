"""The touch effect of the observable experts: each against its vision-only version (and the privileged
expert for reference), clean and under each training push profile, on the same seeds.

The observable experts (`unitac_jax.data.experts.wipe_touch`, `insert_touch`) act on a camera-grade estimate,
the gel fields and the joint state; their vision-only versions replace what the pads feel by the camera
estimate (the wiper's predicted force; the inserter descends at the estimate with no search). The quantity
touch resolves (surface height and the vase's radius; the socket's position) is drawn per episode beyond
what the cameras resolve, so the gap between the two is what touch adds, the most a learned policy can
recover from the pads. Tactile is on (the observable expert needs it), cameras off (the estimate
stands in for them). Every (task, expert, condition) cell is written to `--out` when it finishes, and a rerun
skips the cells already there (resumable).

    python -m experiments.experts.expert_touch_effect --seeds 256 --batch 256 \
        --out experiments/results/expert_touch_effect/expert_touch_effect_<card>.json
"""

from __future__ import annotations

import argparse
import json
import os
import time

import jax
import numpy as np

from unitac_jax.data import synth as synth_lib
from unitac_jax.data.experts import make_expert, make_observable_expert
from unitac_jax.evaluation.stats import wilson_interval
from unitac_jax.sim import make_env
from unitac_jax.sim.perturb import PROFILES

# Episode lengths: the wiping experts' own; the insert search needs 450 (docs/EXPERTS.md, "Insert, observable").
TASK_STEPS = {"wipe_board": 180, "wipe_vase": 220, "insert_usb": 450, "insert_plug": 450}
KINDS = ("touch", "vision", "privileged")


def build(task: str, kind: str, env):
    if kind == "privileged":
        return make_expert(task, env)
    return make_observable_expert(task, env, vision_only=kind == "vision")


def run_cell(task: str, kind: str, profile: str, args, overrides: dict) -> dict:
    steps = args.steps or TASK_STEPS[task]
    env = make_env(task, episode_steps=steps, cameras=False, **overrides)
    prog = synth_lib.make_program(env, build(task, kind, env), args.batch, steps, profile, record=False)
    key = jax.random.PRNGKey(args.seed)
    success = ever = sim_err = episodes = 0
    per_seed = []
    t0 = time.perf_counter()
    for start in range(0, args.seeds, args.batch):
        out = jax.tree.map(np.asarray, prog(key, start))
        n = min(args.batch, args.seeds - start)
        success += int(out.success[:n].sum())
        per_seed += [int(x) for x in np.asarray(out.success[:n])]
        ever += int(out.ever_success[:n].sum())
        sim_err += int(out.trace["sim_error"][:n].any(axis=1).sum())
        episodes += n
    lo, hi = wilson_interval(success, episodes)
    return {
        "success": success,
        "ever": ever,
        "episodes": episodes,
        "rate": success / episodes,
        "wilson95": [lo, hi],
        "sim_error_episodes": sim_err,
        "steps": steps,
        "seconds": round(time.perf_counter() - t0, 1),
        # per seed, so cells on the same seeds can be compared scene by scene (McNemar)
        "success_per_seed": "".join(map(str, per_seed)),
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--tasks", default=",".join(TASK_STEPS))
    p.add_argument("--kinds", default=",".join(KINDS))
    p.add_argument("--profiles", default=",".join(PROFILES), help="clean and the training push profiles")
    p.add_argument("--seeds", type=int, default=256)
    p.add_argument("--batch", type=int, default=64)
    p.add_argument("--steps", type=int, default=0, help="episode length; 0: the task's (TASK_STEPS)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--env", action="append", default=[], metavar="KEY=VALUE", help="make_env override, repeatable")
    p.add_argument("--out", default="")
    args = p.parse_args(argv)
    overrides = dict(kv.split("=", 1) for kv in args.env)
    tasks, kinds, profiles = (x.split(",") for x in (args.tasks, args.kinds, args.profiles))
    for name, got, known in (
        ("--tasks", tasks, TASK_STEPS),
        ("--kinds", kinds, KINDS),
        ("--profiles", profiles, PROFILES),
    ):
        bad = [x for x in got if x not in known]
        if bad:
            p.error(f"{name}: {bad} unknown; use some of {list(known)}")
    data = {}
    if args.out and os.path.exists(args.out):
        with open(args.out) as f:
            data = json.load(f)
    data.setdefault("device", jax.devices()[0].device_kind)
    data.setdefault("env_overrides", overrides)
    cells = data.setdefault("cells", {})
    for task in tasks:
        for kind in kinds:
            for profile in profiles:
                name = f"{task}/{kind}/{profile}/seeds{args.seeds}"
                if name in cells:
                    continue
                cells[name] = run_cell(task, kind, profile, args, overrides)
                print(name, json.dumps(cells[name]), flush=True)
                if args.out:
                    os.makedirs(os.path.dirname(args.out) or ".", exist_ok=True)
                    with open(args.out, "w") as f:
                        json.dump(data, f, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
