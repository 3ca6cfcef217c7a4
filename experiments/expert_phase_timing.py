"""When the scripted expert descends, with and without DART exploration noise: per clean episode, the
first control step of each phase after the first, how often a descent was aborted back to the first
phase, and the success. What the demonstrations of a noisy run show the policy (insert_usb diagnosis,
section 7).

    python experiments/expert_phase_timing.py --task insert_usb --episodes 16 \
        --task-params socket_xy_range=0:0,socket_yaw_range=0 --noise 0.003:90

`--noise STD:STEPS` (repeatable) adds a row set per setting; the noiseless expert is always the first.
Same scenes for every setting (synthesis seed `--seed`, episodes 0..N-1).
"""

from __future__ import annotations

import argparse
import json
import os
import sys

os.environ.setdefault("XLA_FLAGS", "--xla_cpu_use_fusion_emitters=false")

import jax  # noqa: E402
import numpy as np  # noqa: E402

from unitac_jax.data.experts import make_expert  # noqa: E402
from unitac_jax.data.exploration import ExplorationNoise  # noqa: E402
from unitac_jax.data.synth import make_program  # noqa: E402
from unitac_jax.sim import make_env  # noqa: E402
from unitac_jax.training.stages import task_field_overrides  # noqa: E402


def _first_step(phase: np.ndarray, value: int) -> list[int | None]:
    hit = phase >= value
    return [int(np.argmax(h)) if h.any() else None for h in hit]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--task", default="insert_usb")
    ap.add_argument("--episodes", type=int, default=16)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--task-params", default="", help="field=value,… as --data.task_params without the task")
    ap.add_argument("--noise", action="append", default=[], help="STD_RAD:STEPS (STEPS 0: the whole episode)")
    ap.add_argument("--tau", type=float, default=10.0, help="noise correlation time, control steps")
    ap.add_argument("--out", default="")
    args = ap.parse_args(argv)
    entries = [f"{args.task}.{e}" for e in args.task_params.split(",") if e]
    params = task_field_overrides(entries, (args.task,), "--task-params", "socket_yaw_range=0").get(args.task, {})
    env = make_env(args.task, tactile=False, cameras=False, **{f"task.{k}": v for k, v in params.items()})
    expert = make_expert(args.task, env)
    settings = [ExplorationNoise()]
    for spec in args.noise:
        try:
            std, steps = spec.split(":")
            settings.append(ExplorationNoise(std_rad=float(std), tau_steps=args.tau, steps=int(steps)))
        except ValueError:
            ap.error(f"--noise {spec!r}: expected STD_RAD:STEPS, e.g. 0.003:90")
    result = {"task": args.task, "task_params": params, "phases": list(expert.phases), "device": str(jax.devices()[0]),
              "rows": []}
    for noise in settings:
        program = make_program(env, expert, args.episodes, profile="clean", record=False, exploration=noise)
        out = jax.device_get(program(jax.random.PRNGKey(args.seed)))
        phase = np.asarray(out.trace["phase"])  # [N, T]
        aborts = np.sum((phase[:, :-1] == 1) & (phase[:, 1:] == 0), axis=1)
        row = {"noise": f"OU std {noise.std_rad} rad, tau {noise.tau_steps} steps, first {noise.steps} steps"
               if noise.enabled else "none",
               "successes": int(np.sum(out.success)), "episodes": args.episodes,
               "aborted_descents_per_episode": [int(a) for a in aborts]}
        for value, name in enumerate(expert.phases[1:], start=1):
            firsts = _first_step(phase, value)
            row[f"first_{name}_step"] = firsts
            reached = [f for f in firsts if f is not None]
            row[f"median_first_{name}_step"] = float(np.median(reached)) if reached else None
        result["rows"].append(row)
        print(json.dumps({k: v for k, v in row.items() if not isinstance(v, list)}
                         | {"median_aborted_descents": float(np.median(aborts))}))
    if args.out:
        with open(args.out, "w") as f:
            json.dump(result, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
