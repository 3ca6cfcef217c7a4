"""Does a trained policy's first action chunk depend on the images? A counterfactual at reset.

For `--episodes` evaluation scenes of a task, at reset, this plans the first 2 Hz chunk as the closed loop
does (`policy.plan.plan_chunk`), then plans it again with one thing changed:
- the flow noise (another key): how far two samples of the same policy on the same input lie apart;
- the wrist image, the first-person image or both, taken from another scene (the batch rolled by one);
- the tactile fields, or the proprio (joint state), taken from another scene.
The script reports the mean |change| of the 7 arm joint targets over the chunk's first `--steps` steps, in
mrad. It also gives what the scripted expert's own motion over those steps differs by between the same
pairs of scenes: what an input that matters should move. If an image swap moves the chunk no more than the
noise does, the policy does not read that image.

It also compares the planned motion with the expert's from the same state ("policy vs expert"), next to the
error of a scene-blind plan, the expert's mean motion over the scenes ("scene-blind vs expert").
`--scenes train` replays the reset scenes of the run's own demonstrations (the synth stage's episode keys)
instead of fresh evaluation scenes: a policy that plans well there but not on new scenes, and follows a
proprio swap, has memorised its demonstrations by their joint states (each scene's grasp gives it a
unique one) instead of reading the scene from the images.

    python -m experiments.probes.probe_image_sensitivity --run runs/study_touch/vision_only --task insert_usb
"""

from __future__ import annotations

import argparse
import json
import os
import sys

import jax
import jax.numpy as jnp
import numpy as np

from experiments.studies.diagnose_touch import open_run
from unitac_jax.data.experts import make_expert
from unitac_jax.pipeline import context as context_lib
from unitac_jax.pipeline.task_setup import env_overrides
from unitac_jax.policy.plan import actions_from_unit, initial_tactile_history, plan_chunk, policy_stats
from unitac_jax.policy.text import encode_texts
from unitac_jax.sim import make_env

ARM = slice(0, 7)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--run", required=True, help="a run dir made by python -m unitac_jax.train")
    p.add_argument("--task", default="insert_usb")
    p.add_argument("--episodes", type=int, default=64)
    p.add_argument("--steps", type=int, default=12, help="chunk steps compared (default 12: the expert's alignment)")
    p.add_argument("--seed", type=int, default=1000, help="evaluation scenes' key (--scenes eval)")
    p.add_argument(
        "--scenes",
        default="eval",
        choices=("eval", "train"),
        help="fresh scenes, or the reset scenes of the run's first demonstrations of the task",
    )
    p.add_argument("--out", default="")
    args = p.parse_args(argv)

    ctx = open_run(args.run)
    mcfg = ctx.model_config()
    stage, params = context_lib.final_params(ctx, mcfg)
    norm = ctx.load_norm()
    if args.task not in ctx.tasks:
        raise SystemExit(f"{args.run} was trained on {list(ctx.tasks)}, not {args.task!r}")
    tok = ctx.load_tokenizer()
    ids, mask = encode_texts(tok, ctx.instructions(), mcfg.instruction_len, "instruction")
    ti = list(ctx.tasks).index(args.task)
    n = args.episodes
    instruction = {
        "ids": jnp.broadcast_to(jnp.asarray(ids[ti]), (n,) + ids[ti].shape),
        "mask": jnp.broadcast_to(jnp.asarray(mask[ti]), (n,) + mask[ti].shape),
    }
    env = make_env(args.task, **env_overrides(ctx.cfg.data))
    expert = make_expert(args.task, env)
    stats = policy_stats(norm, mcfg.action_space, mcfg.backbone.action_horizon)
    scale = stats["tactile_scale"]
    hist_len = mcfg.history_len if mcfg.tactile_history == "ssm" else 0

    def plan(obs_raw, key):
        history = initial_tactile_history(obs_raw["tactile"], scale, hist_len) if hist_len else None
        # at reset, as the closed loop's first plan
        chunk = plan_chunk(params, mcfg, stats, obs_raw, instruction, key, ctx.cfg.eval.num_flow_steps, history)
        return actions_from_unit(chunk["actions"][:, : args.steps], stats)[..., ARM]  # rad

    if args.scenes == "train":  # the synth stage's keys: episode i of task ti is fold_in(fold_in(seed, ti), i)
        task_key = jax.random.fold_in(jax.random.PRNGKey(ctx.cfg.seed), ti)
        reset_keys = jax.vmap(lambda i: jax.random.fold_in(task_key, i))(jnp.arange(n))
    else:
        reset_keys = jax.random.split(jax.random.split(jax.random.PRNGKey(args.seed), 3)[0], n)

    @jax.jit
    def run(key, reset_keys):
        _, k1, k2 = jax.random.split(key, 3)
        states = jax.vmap(env.reset)(reset_keys)
        obs = states.obs
        rolled = jax.tree.map(lambda x: jnp.roll(x, 1, axis=0), obs)
        base = plan(obs, k1)
        variants = {
            "flow noise": plan(obs, k2),
            "wrist image": plan(dict(obs, images=obs["images"].at[:, 0].set(rolled["images"][:, 0])), k1),
            "first-person image": plan(dict(obs, images=obs["images"].at[:, 1].set(rolled["images"][:, 1])), k1),
            "both images": plan(dict(obs, images=rolled["images"]), k1),
            "tactile": plan(dict(obs, tactile=rolled["tactile"]), k1),
            "proprio": plan(dict(obs, proprio=rolled["proprio"]), k1),
        }

        # the expert's motion over the same steps, and how much it differs between the same pairs of scenes
        def expert_steps(carry, _):
            s, es = carry
            es, a = jax.vmap(expert.act)(es, s)
            s = jax.vmap(env.step)(s, a)
            return (s, es), a[:, ARM]

        _, expert_actions = jax.lax.scan(expert_steps, (states, jax.vmap(expert.init)(states)), None, length=args.steps)
        expert_actions = jnp.swapaxes(expert_actions, 0, 1)  # [n, steps, 7]
        q0 = obs["proprio"][:, None, ARM]
        expert_motion = expert_actions - q0
        return base, variants, expert_motion, q0

    base, variants, expert_motion, q0 = jax.device_get(run(jax.random.PRNGKey(args.seed), reset_keys))
    mrad = lambda a, b: float(1e3 * np.mean(np.abs(a - b)))
    rows = {name: mrad(v, base) for name, v in variants.items()}
    rows["expert motion, scene vs another scene"] = mrad(expert_motion, np.roll(expert_motion, 1, axis=0))
    rows["policy motion, scene vs another scene"] = mrad(base - q0, np.roll(base - q0, 1, axis=0))
    rows["policy vs expert"] = mrad(base - q0, expert_motion)
    rows["scene-blind vs expert"] = mrad(np.broadcast_to(expert_motion.mean(0), expert_motion.shape), expert_motion)
    result = {
        "run": os.path.abspath(args.run),
        "stage": stage,
        "task": args.task,
        "scenes": args.scenes,
        "episodes": n,
        "steps": args.steps,
        "mean_abs_change_mrad": rows,
        "device": str(jax.devices()[0]),
    }
    for name, v in rows.items():
        print(f"{name:40s} {v:7.3f} mrad")
    if args.out:
        with open(args.out, "w") as f:
            json.dump(result, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
