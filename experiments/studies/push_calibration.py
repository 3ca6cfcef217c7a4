"""Calibrate the training pushes per task: does only feedback survive them?

    python -m experiments.studies.push_calibration --tasks insert_usb,wipe_board --profiles default,contact \
        --scales 1,1.5,2,3 --seeds 256 --batch 128

For each task, training profile and magnitude scale (the profile's forces and torques × scale), over the same
N seeds (episode keys, domain-randomised models), in MJX, vectorised over seeds:
- closed loop: the scripted expert clean, and under the push (it sees the push's effect and corrects);
- open loop: the clean expert's own actions replayed under the push (same seed, same scene: only the push
  differs), and replayed clean, which must reproduce the clean closed loop exactly (the check that the
  replay is the same episode).
A profile tests feedback on a task where open-loop replay fails in >= 50% of seeds and the closed-loop expert
still succeeds in >= 80% ("meets" in the table). Sensors are off: cameras and the gel field do not change the
physics or the expert. Each (task, profile, scale) is written as soon as it is done and skipped when the
results already hold it with the same seeds and steps, so an interrupted sweep continues where it stopped.
Results: <out>/push_calibration.json and .md.

A scale multiplies the profile's own magnitudes (`perturb.PROFILES`), not its per-task size: the factor a task
needs is what goes into `perturb.TASK_SCALE`, which the env applies to a named profile at build time.
"""

from __future__ import annotations

import argparse
import json
import os
import time

import jax
import jax.numpy as jnp
import numpy as np

from unitac_jax.config import ConfigError
from unitac_jax.data import synth as synth_lib
from unitac_jax.data.experts import make_expert
from unitac_jax.data.labels import make_labeler
from unitac_jax.evaluation.stats import wilson_interval
from unitac_jax.sim import make_env
from unitac_jax.sim import perturb as perturb_lib

OUT = "experiments/results/push_calibration"
MODEL_KEY = 0x5EED  # folded into an episode key for its domain-randomised model (as data.synth does)
OPEN_LOOP_FAIL = 0.5  # open-loop replay must fail in at least this share of seeds ...
CLOSED_LOOP_SUCCESS = 0.8  # ... while the closed-loop expert succeeds in at least this share


def make_calibration(env, expert, batch: int, steps: int, pushes: tuple):
    """A jitted (key, first_index, push) -> per-seed outcomes [batch] of the four runs under `pushes[push]`:
    one program per task for every profile and scale (the push is chosen by a traced index)."""
    profiles = (perturb_lib.PROFILES["clean"],) + tuple(pushes)
    labeler = make_labeler(env)

    def run(key, first_index, push):
        index = first_index + jnp.arange(batch, dtype=jnp.int32)
        keys = jax.vmap(jax.random.fold_in, in_axes=(None, 0))(key, index)
        k_models = jax.vmap(lambda k: jax.random.fold_in(k, MODEL_KEY))(keys)
        fields = jax.vmap(lambda k: env.task.randomize(env.ids, env.mjx_model, k))(k_models)
        axes = jax.tree_util.tree_map(lambda _: None, env.mjx_model).tree_replace({k: 0 for k in fields})
        # Both conditions in one batch: rows [0, batch) clean, [batch, 2 batch) pushed, same seeds.
        keys2 = jnp.concatenate([keys, keys])
        models2 = env.mjx_model.tree_replace(jax.tree.map(lambda x: jnp.concatenate([x, x]), fields))
        which = jnp.concatenate([jnp.zeros((batch,), jnp.int32), jnp.full((batch,), 1 + push, jnp.int32)])
        rows, _, closed = synth_lib.rollout(
            env, expert, labeler, profiles, steps, keys2, models2, axes, record=False, profile_index=which
        )
        actions = jnp.concatenate([rows.action[:batch], rows.action[:batch]])  # the clean expert's, [2B, T, 8]
        states = jax.vmap(lambda k, m, p: synth_lib.reset_episode(env, profiles, k, m, p), in_axes=(0, axes, 0))(
            keys2, models2, which
        )
        step = jax.vmap(env.step, in_axes=(0, 0, axes))

        def body(s, a):
            s = step(s, a, models2)
            return s, perturb_lib.pushed(s.perturb)

        opened, pushed = jax.lax.scan(body, states, jnp.swapaxes(actions, 0, 1))
        pushed = pushed.T  # [2B, T]
        first_push = jnp.where(pushed.any(axis=1), jnp.argmax(pushed, axis=1), -1)
        return {
            "closed_clean": closed.success[:batch],
            "closed_push": closed.success[batch:],
            "open_clean": opened.success[:batch],
            "open_push": opened.success[batch:],
            "first_push_step": first_push[batch:],
            "sim_errors": opened.n_sim_errors[batch:] + closed.n_sim_errors[batch:],
        }

    return jax.jit(run)


def calibrate(fn, task: str, push_index: int, seeds: int, batch: int, steps: int, seed: int) -> dict:
    key = jax.random.PRNGKey(seed)
    parts = []
    t0 = time.perf_counter()
    for start in range(0, seeds, batch):
        out = jax.device_get(fn(key, jnp.int32(start), jnp.int32(push_index)))
        n = min(batch, seeds - start)
        parts.append({k: np.asarray(v)[:n] for k, v in out.items()})
        done = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
        print(
            f"[push_calibration] {task}: {start + n}/{seeds} seeds  "
            + "  ".join(f"{k} {int(done[k].sum())}" for k in ("closed_clean", "closed_push", "open_clean", "open_push"))
            + f"  ({time.perf_counter() - t0:.0f} s)",
            flush=True,
        )
    res: dict = {"seeds": seeds, "steps": steps, "seconds": round(time.perf_counter() - t0, 1)}
    for k in ("closed_clean", "closed_push", "open_clean", "open_push"):
        s = int(done[k].sum())
        lo, hi = wilson_interval(s, seeds)
        res[k] = {"successes": s, "rate": s / seeds, "wilson95": [lo, hi]}
    # The replay check: open-loop clean must be the clean closed loop, seed by seed.
    res["replay_matches_clean"] = float(np.mean(done["open_clean"] == done["closed_clean"]))
    pushed = done["first_push_step"] >= 0
    res["pushed_episodes"] = int(pushed.sum())
    res["median_first_push_step"] = float(np.median(done["first_push_step"][pushed])) if pushed.any() else None
    res["episodes_with_sim_errors"] = int((done["sim_errors"] > 0).sum())
    res["meets"] = bool(
        1 - res["open_push"]["rate"] >= OPEN_LOOP_FAIL and res["closed_push"]["rate"] >= CLOSED_LOOP_SUCCESS
    )
    return res


def markdown(results: dict) -> str:
    lines = [
        f"Open-loop replay of the clean expert vs the closed-loop expert under each push. *meets*: open loop "
        f"fails in >= {OPEN_LOOP_FAIL:.0%} and closed loop succeeds in >= {CLOSED_LOOP_SUCCESS:.0%}.",
        "",
        "| task | profile | scale | seeds | closed clean | closed pushed | open-loop pushed | replay = clean | "
        "first push (step) | meets |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    pct = lambda r: f"{100 * r['rate']:.0f}% ({r['successes']})"
    for entry in results.values():
        r = entry["result"]
        first = "–" if r["median_first_push_step"] is None else f"{r['median_first_push_step']:.0f}"
        lines.append(
            f"| {entry['task']} | {entry['profile']} | {entry['scale']:g} | {r['seeds']} | {pct(r['closed_clean'])} | "
            f"{pct(r['closed_push'])} | {pct(r['open_push'])} | {100 * r['replay_matches_clean']:.0f}% | {first} | "
            f"{'yes' if r['meets'] else 'no'} |"
        )
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--tasks", default="insert_usb", help="comma-separated task names")
    p.add_argument(
        "--profiles", default="default,contact", help="comma-separated profile names (named or from --profile-defs)"
    )
    p.add_argument("--profile-defs", default="", help="user profiles: a JSON file, inline JSON or name:field=value;…")
    p.add_argument("--scales", default="1", help="comma-separated magnitude scales of each profile")
    p.add_argument("--seeds", type=int, default=256)
    p.add_argument("--batch", type=int, default=128)
    p.add_argument("--steps", type=int, default=300, help="control steps per episode")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=OUT)
    args, rest = p.parse_known_args(argv)
    # EnvConfig fields as --section.field=value (e.g. --physics.stiction=true), as the training CLI spells them.
    overrides = {}
    for arg in rest:
        key, eq, value = arg.removeprefix("--").partition("=")
        if not arg.startswith("--") or not eq or "." not in key:
            p.error(f"unrecognized argument {arg!r}; EnvConfig overrides look like --physics.stiction=true")
        overrides[key] = value
    tasks = [t for t in args.tasks.split(",") if t]
    names = [n for n in args.profiles.split(",") if n]
    try:
        scales = [float(s) for s in args.scales.split(",") if s]
        user = perturb_lib.parse_profiles(args.profile_defs, "--profile-defs")
        profiles = {n: perturb_lib.get_profile(n, user) for n in names}
    except (ValueError, ConfigError) as e:
        raise SystemExit(f"push_calibration: {e}") from None
    if args.seeds < 1 or args.batch < 1 or args.steps < 1 or not scales or min(scales) <= 0:
        raise SystemExit("push_calibration: --seeds, --batch and --steps must be >= 1 and every scale > 0")
    os.makedirs(args.out, exist_ok=True)
    jpath, mpath = os.path.join(args.out, "push_calibration.json"), os.path.join(args.out, "push_calibration.md")
    results = {}
    if os.path.exists(jpath):
        with open(jpath) as f:
            results = json.load(f)
    combos = [(name, scale, prof.scaled(scale)) for name, prof in profiles.items() for scale in scales]
    for task in tasks:
        todo = []
        for i, (name, scale, _) in enumerate(combos):
            old = results.get(f"{task}/{name}/x{scale:g}")
            same = old and old.get("env_overrides", {}) == overrides
            if same and old["result"]["seeds"] == args.seeds and old["result"]["steps"] == args.steps:
                print(f"[push_calibration] {task}/{name}/x{scale:g}: done earlier, skipped", flush=True)
            else:
                todo.append(i)
        if not todo:
            continue
        try:
            env = make_env(task, tactile=False, cameras=False, episode_steps=args.steps, **overrides)
        except ConfigError as e:
            raise SystemExit(f"push_calibration: {e}") from None
        try:
            for _, _, push in combos:
                env.check_profile(push)
        except ConfigError as e:
            raise SystemExit(f"push_calibration: {task}: {e}") from None
        fn = make_calibration(env, make_expert(task, env), args.batch, args.steps, tuple(p for _, _, p in combos))
        for i in todo:
            name, scale, push = combos[i]
            key = f"{task}/{name}/x{scale:g}"
            print(f"[push_calibration] {key}: {args.seeds} seeds x {args.steps} steps", flush=True)
            res = calibrate(fn, task, i, args.seeds, args.batch, args.steps, args.seed)
            results[key] = {
                "task": task,
                "profile": name,
                "scale": scale,
                "profile_params": perturb_lib.describe(push),
                "device": jax.devices()[0].device_kind,
                "env_overrides": overrides,
                "seed": args.seed,
                "result": res,
            }
            with open(jpath, "w") as f:
                json.dump(results, f, indent=1)
            with open(mpath, "w") as f:
                f.write(markdown(results))
    print(markdown(results))
    print(f"[push_calibration] {jpath}, {mpath}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
