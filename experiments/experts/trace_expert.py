"""The scripted expert's closed-loop traces, in the same measures and plot as a trained policy's evaluation
traces (`eval/trace_<task>.{npz,png}`, `--eval.trace_episodes`), so the two can be put side by side.

    python -m experiments.experts.trace_expert --task insert_usb --episodes 6 --conditions clean,default \
        --out experiments/results/trace_expert/trace_expert_insert_usb_cpu_2026-12-18

writes OUT.npz and OUT.png. The episodes use evaluation's seeds (`--seed`, default 1000 + the task's index
0, as `eval.seed` for a run's first task): the same scenes the policies are evaluated on.
"""

from __future__ import annotations

import argparse
import os
import sys

os.environ.setdefault("XLA_FLAGS", "--xla_cpu_use_fusion_emitters=false")

import jax
import jax.numpy as jnp
import numpy as np

from unitac_jax import schema
from unitac_jax.data.experts import make_expert
from unitac_jax.data.synth import reset_episode
from unitac_jax.evaluation.closed_loop import eval_reset_keys, progress_measures, target_offset
from unitac_jax.evaluation.plots import plot_traces
from unitac_jax.sim import make_env
from unitac_jax.sim import perturb as perturb_lib


def expert_traces(task: str, episodes: int, conditions: tuple[str, ...], seed: int, steps: int | None) -> dict:
    env = make_env(task, tactile=False, cameras=False)  # the expert reads privileged state only
    expert = make_expert(task, env)
    profiles = tuple(perturb_lib.get_profile(c) for c in conditions)
    steps = steps or env.cfg.episode_steps
    n = len(conditions) * episodes
    keys, profile_index, _ = eval_reset_keys(jax.random.PRNGKey(seed), episodes, len(conditions))  # eval's scenes

    @jax.jit
    def run(keys, profile_index):
        states = jax.vmap(lambda k, p: reset_episode(env, profiles, k, None, p))(keys, profile_index)
        es = jax.vmap(expert.init)(states)

        def body(carry, _):
            states, es = carry
            es, action = jax.vmap(expert.act)(es, states)
            states = jax.vmap(env.step)(states, action)
            priv = jax.vmap(env.privileged)(states)
            out = {k.removeprefix("final_"): v for k, v in progress_measures(env, states, priv).items()}
            out["perturbed"] = perturb_lib.pushed(states.perturb)
            offset = target_offset(env, priv)
            if offset is not None:
                out["offset_mm"] = 1e3 * offset
            return (states, es), out

        (states, _), trace = jax.lax.scan(body, (states, es), None, length=steps)
        return {k: jnp.swapaxes(v, 0, 1) for k, v in trace.items()}, states.success

    trace, success = jax.device_get(run(keys, profile_index))
    arrays = {k: np.asarray(v).reshape((len(conditions), episodes) + np.shape(v)[1:]) for k, v in trace.items()}
    arrays["success"] = np.asarray(success).reshape(len(conditions), episodes)
    assert n == arrays["success"].size
    return arrays


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--task", default="insert_usb")
    p.add_argument("--episodes", type=int, default=6, help="per condition")
    p.add_argument("--conditions", default="clean,default", help="perturbation profiles, comma-separated")
    p.add_argument("--seed", type=int, default=1000)
    p.add_argument("--steps", type=int, default=0, help="control steps (default: the env's episode length)")
    p.add_argument("--out", required=True, help="path prefix: writes OUT.npz and OUT.png")
    args = p.parse_args(argv)
    conditions = tuple(c for c in args.conditions.split(",") if c)
    arrays = expert_traces(args.task, args.episodes, conditions, args.seed, args.steps or None)
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    np.savez_compressed(args.out + ".npz", conditions=np.array(conditions), **arrays)
    plot_traces(
        arrays,
        conditions,
        args.out + ".png",
        title=f"scripted expert {args.task}: {args.episodes} episodes per condition",
        dt=1.0 / schema.CONTROL_HZ,
    )
    for ci, c in enumerate(conditions):
        print(f"{args.task} {c}: expert success {int(arrays['success'][ci].sum())}/{args.episodes}")
    print(f"wrote {args.out}.npz and {args.out}.png")
    return 0


if __name__ == "__main__":
    sys.exit(main())
