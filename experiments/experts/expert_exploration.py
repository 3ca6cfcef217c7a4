"""How much DART exploration noise can the scripted expert take? Success and phase shares per noise setting.

Exploration noise (unitac_jax.data.exploration) perturbs the executed arm targets while the dataset keeps the
expert's labels. Too much, or at the wrong time, and the expert stops succeeding (an insertion that needs
0.15 mm alignment never descends under noise), and failed episodes are dropped from training. This runs the
expert (sensors off) for `--episodes` clean episodes per setting and reports its success, the share of steps
in each phase and the median first step of the second phase.

    python -m experiments.experts.expert_exploration --task insert_usb --episodes 32 \\
        --settings 0:0,0.003:0,0.003:60,0.006:60,0.01:60 --out experiments/results/expert_exploration/expert_exploration_cpu.json

`--task-params field=value,…` changes the scene's randomisation as `--data.task_params` does for training
(e.g. `socket_xy_range=0:0,socket_yaw_range=0`, the fixed socket). Per setting it also reports the median
first step of every later phase and how often a phase went back to the first (for insertion: descents
aborted back to ALIGN, the expert's retry).

`--executor-params field=value,…` executes a second, changed expert while the labels stay the unchanged
expert's (`synth.make_program(executor=...)`), e.g. `miss_offset=0.003` (the insertion expert's first
descent aims 3 mm beside the mouth, lands on the socket's face and retries). The phases and success are
then the executed expert's; `label_phase_share` is the labelling expert's view of the same states, and
`peak_task_force_n` the median over episodes of the largest task contact force (the miss's landing).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time

os.environ.setdefault("XLA_FLAGS", "--xla_cpu_use_fusion_emitters=false")

import jax
import numpy as np

from unitac_jax.data import synth as synth_lib
from unitac_jax.data.experts import make_expert
from unitac_jax.data.exploration import ExplorationNoise
from unitac_jax.pipeline.task_setup import single_task_fields
from unitac_jax.sim import make_env


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--task", default="insert_usb")
    p.add_argument("--episodes", type=int, default=32)
    p.add_argument("--steps", type=int, default=None, help="control steps per episode (default: the task's)")
    p.add_argument(
        "--settings",
        default="0:0,0.003:0,0.003:60,0.006:60,0.01:60",
        help="comma-separated STD_RAD:STEPS pairs (STEPS 0 = noise over the whole episode)",
    )
    p.add_argument("--tau", type=float, default=10.0, help="correlation time, control steps")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--task-params", default="", help="field=value,… as --data.task_params without the task")
    p.add_argument(
        "--executor-params",
        default="",
        help="field=value,… of the expert's parameters for an executing expert (labels stay the default "
        "expert's), e.g. miss_offset=0.003",
    )
    p.add_argument("--out", default="")
    args = p.parse_args(argv)
    try:
        settings = [
            ExplorationNoise(float(s.split(":")[0]), args.tau, int(s.split(":")[1])) for s in args.settings.split(",")
        ]
    except (ValueError, IndexError) as e:
        p.error(f"--settings: STD_RAD:STEPS pairs, e.g. 0.006:60 ({e})")
    task_params = single_task_fields(args.task, args.task_params)
    env = make_env(args.task, tactile=False, cameras=False, **{f"task.{k}": v for k, v in task_params.items()})
    expert = make_expert(args.task, env)
    executor_params = single_task_fields(args.task, args.executor_params, option="--executor-params")
    executor = make_expert(args.task, env, **executor_params) if executor_params else None
    rows = []
    for noise in settings:
        prog = synth_lib.make_program(
            env, expert, args.episodes, args.steps, "clean", record=False, exploration=noise, executor=executor
        )
        t0 = time.perf_counter()
        out = jax.device_get(prog(jax.random.PRNGKey(args.seed)))
        phase = np.asarray(out.trace["executor_phase" if executor else "phase"])
        row = {
            "noise": noise.describe(),
            "std_rad": noise.std_rad,
            "noise_steps": noise.steps,
            "executor_params": executor_params,
            "success": int(np.sum(out.success)),
            "episodes": args.episodes,
            "phase_share": {name: float(np.mean(phase == i)) for i, name in enumerate(expert.phases)},
            "wall_s": round(time.perf_counter() - t0, 1),
        }
        for i in range(1, len(expert.phases)):
            reached = phase >= i
            row[f"median_first_step_of_phase_{i}"] = (
                float(np.median(np.argmax(reached, axis=1)[reached.any(1)])) if reached.any() else None
            )
        row["back_to_phase_0_per_episode"] = [int(n) for n in np.sum((phase[:, :-1] > 0) & (phase[:, 1:] == 0), axis=1)]
        if executor is not None:
            label_phase = np.asarray(out.trace["phase"])
            row["label_phase_share"] = {name: float(np.mean(label_phase == i)) for i, name in enumerate(expert.phases)}
        row["peak_task_force_n"] = float(np.median(np.max(np.asarray(out.trace["task_force"]), axis=1)))
        if noise.enabled:
            row["executed_noise_rms_rad"] = float(np.sqrt(np.mean(np.asarray(out.trace["exploration"]) ** 2)))
        rows.append(row)
        print(json.dumps(row), flush=True)
    if args.out:
        with open(args.out, "w") as f:
            json.dump(
                {
                    "task": args.task,
                    "task_params": task_params,
                    "phases": list(expert.phases),
                    "tau_steps": args.tau,
                    "seed": args.seed,
                    "host": platform.node(),
                    "device": str(jax.devices()[0]),
                    "jax": jax.__version__,
                    "command": " ".join([os.path.basename(sys.executable)] + sys.argv),
                    "rows": rows,
                },
                f,
                indent=1,
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())
