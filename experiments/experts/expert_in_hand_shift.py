"""How far the scripted expert's held part moves in the hand over an episode: the baseline for the
evaluation's in-hand shift (`closed_loop.in_hand_offset`, `median_in_hand_shift_mm`) of trained policies.

    python -m experiments.experts.expert_in_hand_shift --task insert_usb --episodes 8 \
        --task-params socket_xy_range=0:0,socket_yaw_range=0

Uses evaluation's scenes (`eval_reset_keys`, seed 1000 = `eval.seed`), clean and `default` pushes.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

os.environ.setdefault("XLA_FLAGS", "--xla_cpu_use_fusion_emitters=false")

import jax
import numpy as np

from unitac_jax.data.experts import make_expert
from unitac_jax.data.synth import reset_episode
from unitac_jax.evaluation.closed_loop import eval_reset_keys, in_hand_offset
from unitac_jax.pipeline.task_setup import single_task_fields
from unitac_jax.sim import make_env
from unitac_jax.sim import perturb as perturb_lib


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--task", default="insert_usb")
    ap.add_argument("--episodes", type=int, default=8, help="per condition")
    ap.add_argument("--conditions", default="clean,default")
    ap.add_argument("--seed", type=int, default=1000)
    ap.add_argument("--task-params", default="", help="field=value,… as --data.task_params without the task")
    ap.add_argument("--out", default="")
    args = ap.parse_args(argv)
    params = single_task_fields(args.task, args.task_params)
    env = make_env(args.task, tactile=False, cameras=False, **{f"task.{k}": v for k, v in params.items()})
    expert = make_expert(args.task, env)
    conditions = tuple(args.conditions.split(","))
    profiles = tuple(perturb_lib.get_profile(c) for c in conditions)
    keys, profile_index, _ = eval_reset_keys(jax.random.PRNGKey(args.seed), args.episodes, len(conditions))

    @jax.jit
    def run(keys, profile_index):
        states = jax.vmap(lambda k, p: reset_episode(env, profiles, k, None, p))(keys, profile_index)
        grasp0 = in_hand_offset(jax.vmap(env.privileged)(states))

        def body(carry, _):
            states, es = carry
            es, action = jax.vmap(expert.act)(es, states)
            states = jax.vmap(env.step)(states, action)
            return (states, es), in_hand_offset(jax.vmap(env.privileged)(states))

        (states, _), offsets = jax.lax.scan(
            body, (states, jax.vmap(expert.init)(states)), None, length=env.cfg.episode_steps
        )
        return offsets[-1] - grasp0, states.success

    end_minus_start, success = jax.device_get(run(keys, profile_index))
    shift = 1e3 * np.linalg.norm(end_minus_start, axis=-1)
    result = {"task": args.task, "task_params": params, "device": str(jax.devices()[0]), "rows": []}
    for ci, c in enumerate(conditions):
        sl = slice(ci * args.episodes, (ci + 1) * args.episodes)
        row = {
            "condition": c,
            "successes": int(success[sl].sum()),
            "episodes": args.episodes,
            "in_hand_shift_mm": [round(float(x), 2) for x in shift[sl]],
            "median_in_hand_shift_mm": float(np.median(shift[sl])),
        }
        result["rows"].append(row)
        print(json.dumps(row))
    if args.out:
        with open(args.out, "w") as f:
            json.dump(result, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
