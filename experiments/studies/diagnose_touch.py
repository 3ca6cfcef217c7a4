"""Open-loop diagnosis for the touch study: does the tactile input make the policy's actions closer to the
expert's where touch should matter (pushed and recovering steps, contact, vision occluded, slip)?

    python -m experiments.studies.diagnose_touch --runs runs/study_touch/unitac,runs/study_touch/vision_only \
        --heldout runs/heldout --out experiments/results/diagnose_touch/diagnose_touch_cpu

Closed-loop success (study_touch.py) says whether a policy works, not why touch does or does not help. This
takes trained run dirs and held-out demonstrations (the `synth` stage of another run dir with the same data
config and another --seed), and scores, on the same (episode, step) pairs and the same flow noise for every
run, what the closed loop would execute there:
- `first_arm_mrad`: the action executed now (the chunk's first step after the 30 Hz controller, when the
  run has one, on the current gel fields) against the expert's action now, mean |error| over the 7 arm
  joint targets in mrad; `first_grip_l1`: its gripper command; `first_l1`: all 8, absolute-normalised units;
- `chunk_arm_mrad`: the 2 Hz chunk (backbone; VLA-Touch's bridge applied) against the expert's next H actions.
Two references need no model: "zero motion" (every arm target = the joint state now) and the expert's own
previous command (privileged). `DIR@stage1` scores a run's stage-1 backbone (controller off).
Each is reported per group of steps (by the sim's labels at that step) with the mean and its standard error,
and for every run after the first the paired difference (this run − the first) with a 95% interval. Each run
is scored with its own norm stats and tokenizer; the held-out episodes are the same for all.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import time

import jax
import jax.numpy as jnp
import numpy as np

from unitac_jax import config as config_lib
from unitac_jax.data import episode as episode_lib
from unitac_jax.data.normstats import ARM_DIMS
from unitac_jax.pipeline import context as context_lib
from unitac_jax.policy import plan as plan_lib
from unitac_jax.policy.transforms import NORM_MODE
from unitac_jax.schema import SLIP_RISKS, STAGES
from unitac_jax.training import batches as batches_lib
from unitac_jax.training.config import TrainConfig


class _ReadOnlyRun:
    """The paths of an existing run dir (pipeline.Run would rewrite its config.json)."""

    def __init__(self, directory: str):
        self.dir = os.path.abspath(directory)

    def path(self, *parts: str) -> str:
        return os.path.join(self.dir, *parts)


def open_run(run_dir: str) -> context_lib.StageContext:
    path = os.path.join(run_dir, "config.json")
    if not os.path.exists(path):
        raise FileNotFoundError(f"{run_dir}: no config.json; pass a run dir made by python -m unitac_jax.train")
    with open(path) as f:
        cfg = config_lib.from_dict(TrainConfig, json.load(f))
    cfg = dataclasses.replace(cfg, run_dir=os.path.abspath(run_dir))
    return context_lib.StageContext(run=_ReadOnlyRun(run_dir), cfg=cfg, resume=True)


def step_groups(episodes, ep: np.ndarray, t: np.ndarray, clean_episode: np.ndarray) -> dict[str, np.ndarray]:
    """Boolean masks over the scored (episode, step) pairs, from the sim's labels at each step."""
    e = episodes.episodes
    lab = e.labels
    stage = np.asarray(lab.stage)[ep, t]
    visible = np.asarray(lab.visible)[ep, t]  # [n, cameras]
    slip = np.asarray(lab.slip_risk)[ep, t]
    pushed = np.asarray(e.perturbed)[ep, t]
    recovering = np.asarray(e.recovery)[ep, t]
    groups = {
        "all": np.ones(len(ep), bool),
        "clean episodes": clean_episode[ep],
        "pushed steps": pushed,
        "recovery steps": recovering,
        "perturbed-episode steps, neither": ~clean_episode[ep] & ~pushed & ~recovering,
    }
    for i, name in enumerate(STAGES):
        groups[f"stage {name}"] = stage == i
    groups["contact, seen by both cameras"] = (stage == STAGES.index("contact")) & visible.all(axis=1)
    groups["contact, occluded in a camera"] = (stage == STAGES.index("contact")) & ~visible.all(axis=1)
    groups["slip risk medium/high"] = slip >= SLIP_RISKS.index("medium")
    return groups


def make_scorer(mcfg, norm, num_flow_steps: int):
    """A jitted (params, ds, ep [B], t [B], key) -> per-pair errors, the closed loop's computation per pair."""
    from unitac_jax.models import inference

    bb = mcfg.backbone
    hist = mcfg.history_len if mcfg.tactile_history == "ssm" else 0
    stats = plan_lib.policy_stats(norm, mcfg.action_space, bb.action_horizon)
    arm = slice(0, ARM_DIMS)

    def raw(x):  # absolute-normalised -> joint targets (rad) and gripper command
        return plan_lib.actions_from_unit(x, stats)

    @jax.jit
    def score(params, ds, ep, t, key):
        batch = batches_lib.batch_at(ds, ep, t, jax.random.key(0), bb.action_horizon, bb.tactile_horizon, hist)
        extras = {k: batch[k] for k in ("contact", "tactile_history") if k in batch}
        chunk = plan_lib.plan_normalized_chunk(
            params, mcfg, stats, batch["obs"], batch["instruction"], key, batch["joint_pos"], num_flow_steps, extras
        )
        actions = chunk["actions"]
        first = inference.controller_step(params, mcfg, actions, chunk["future_latents"], batch["obs"]["tactile"], 0)
        target = batch["expert_actions"]
        return {
            "first_arm_mrad": 1e3 * jnp.mean(jnp.abs(raw(first) - raw(target[:, 0]))[:, arm], axis=-1),
            "first_grip_l1": jnp.abs(first[:, -1] - target[:, 0, -1]),
            "chunk_arm_mrad": 1e3 * jnp.mean(jnp.abs(raw(actions) - raw(target))[..., arm], axis=(1, 2)),
            "first_l1": jnp.mean(jnp.abs(first - target[:, 0]), axis=-1),
        }

    return score


def held_norm_actions(episodes, run_dir: str) -> np.ndarray:
    """The held-out expert actions [N, T, 8] in the reference run's absolute-normalised units."""
    norm = open_run(run_dir).load_norm()
    return np.asarray(norm.normalize("action", np.asarray(episodes.episodes.action, np.float32), NORM_MODE))


def mean_sem(x: np.ndarray) -> tuple[float, float]:
    if len(x) == 0:
        return float("nan"), float("nan")
    return float(np.mean(x)), float(np.std(x, ddof=1) / np.sqrt(len(x))) if len(x) > 1 else float("nan")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", required=True, help="comma-separated run dirs; the first is the reference")
    ap.add_argument("--heldout", required=True, help="run dir whose synth stage holds the held-out episodes")
    ap.add_argument("--out", required=True, help="report path stem (.json, .md)")
    ap.add_argument("--stride", type=int, default=5, help="score every stride-th step of each episode")
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--flow-steps", type=int, default=10)
    ap.add_argument("--seed", type=int, default=0, help="flow noise (the same for every run)")
    args = ap.parse_args(argv)

    runs = [r.strip() for r in args.runs.split(",") if r.strip()]  # DIR or DIR@stage1 (default: its final stage)
    held = open_run(args.heldout)
    episodes, task_index, clean, metas = held.load_data()
    if isinstance(episodes, episode_lib.EpisodeBuckets):  # DAgger rounds: step_groups indexes [episode, step]
        episodes = episode_lib.stack_episodes([e for b in episodes.batches for e in episode_lib.unstack_episodes(b)])
    length = np.asarray(episodes.length)
    pairs = [(e, s) for e in range(len(length)) for s in range(0, int(length[e]), args.stride)]
    ep = np.array([p[0] for p in pairs], np.int32)
    t = np.array([p[1] for p in pairs], np.int32)
    n = len(ep)
    pad = (-n) % args.batch
    ep_p, t_p = np.concatenate([ep, ep[:pad]]), np.concatenate([t, t[:pad]])
    groups = step_groups(episodes, ep, t, np.asarray(clean, bool))
    print(f"[diagnose] {len(length)} held-out episodes of {held.tasks}, {n} (episode, step) pairs", flush=True)

    results = {}
    for spec in runs:
        run_dir, _, stage_name = spec.partition("@")
        ctx = open_run(run_dir)
        if tuple(ctx.tasks) != tuple(held.tasks):
            raise ValueError(
                f"{run_dir} trained on tasks {ctx.tasks}, the held-out run has {held.tasks}: the "
                "task index of each episode would mean another task"
            )
        ctx.data = (episodes, task_index, clean, metas)  # held-out episodes, this run's norm stats and tokenizer
        mcfg = ctx.model_config()
        if stage_name:
            stage, params = stage_name, ctx.stage_params(stage_name, context_lib.model_param_target(mcfg))
        else:
            stage, params = context_lib.final_params(ctx, mcfg)
        if stage == "stage1" and mcfg.use_controller:  # the backbone alone: the controller is untrained here
            mcfg = dataclasses.replace(mcfg, use_controller=False)
        ds = ctx.dataset_on_device()
        score = make_scorer(mcfg, ctx.load_norm(), args.flow_steps)
        t0 = time.perf_counter()
        parts = []
        for i in range(0, len(ep_p), args.batch):
            key = jax.random.fold_in(jax.random.key(args.seed), i)  # same noise per pair for every run
            out = score(params, ds, jnp.asarray(ep_p[i : i + args.batch]), jnp.asarray(t_p[i : i + args.batch]), key)
            parts.append(jax.device_get(out))
            if i == 0:
                print(f"[diagnose] {run_dir}: first batch (compile) {time.perf_counter() - t0:.1f} s", flush=True)
        per_pair = {k: np.concatenate([p[k] for p in parts])[:n] for k in parts[0]}
        label = f"{os.path.basename(os.path.normpath(run_dir))}/{stage}"  # the run dir names the variant
        if label in results:
            raise ValueError(f"{label} is given twice in --runs")
        results[label] = {"run_dir": run_dir, "per_pair": per_pair, "wall_s": time.perf_counter() - t0}
        print(
            f"[diagnose] {label}: {n} pairs in {results[label]['wall_s']:.1f} s; all steps: first_arm_mrad "
            f"{per_pair['first_arm_mrad'].mean():.3f}, chunk_arm_mrad {per_pair['chunk_arm_mrad'].mean():.3f}",
            flush=True,
        )

    # References without a model. "zero motion": every arm target = the joint state now (a policy that holds
    # still; it has no gripper analogue). "expert's last action": the expert's previous command repeated
    # (privileged: no policy sees it), the step-to-step change of the demonstrations themselves.
    act = held_norm_actions(episodes, runs[0].partition("@")[0])
    raw_act = np.asarray(episodes.episodes.action, np.float32)
    joints = np.asarray(episodes.episodes.proprio, np.float32)[..., :ARM_DIMS]
    h = np.minimum(t[:, None] + np.arange(ctx.model_config().backbone.action_horizon)[None], length[ep][:, None] - 1)
    prev_t = np.maximum(t - 1, 0)
    refs = {
        "zero motion": {
            "first_arm_mrad": 1e3 * np.abs(joints[ep, t] - raw_act[ep, t, :ARM_DIMS]).mean(-1),
            "chunk_arm_mrad": 1e3 * np.abs(joints[ep, t][:, None] - raw_act[ep[:, None], h, :ARM_DIMS]).mean((1, 2)),
        },
        "expert's last action": {
            "first_arm_mrad": 1e3 * np.abs(raw_act[ep, prev_t, :ARM_DIMS] - raw_act[ep, t, :ARM_DIMS]).mean(-1),
            "first_grip_l1": np.abs(act[ep, prev_t, -1] - act[ep, t, -1]),
            "chunk_arm_mrad": 1e3
            * np.abs(raw_act[ep, prev_t, :ARM_DIMS][:, None] - raw_act[ep[:, None], h, :ARM_DIMS]).mean((1, 2)),
            "first_l1": np.abs(act[ep, prev_t] - act[ep, t]).mean(-1),
        },
    }
    models = list(results)
    for k, v in refs.items():
        results[k] = {"run_dir": None, "wall_s": 0.0, "per_pair": v}
    labels = models + list(refs)
    ref = labels[0]
    report = {
        "runs": {k: v["run_dir"] for k, v in results.items()},
        "heldout": args.heldout,
        "pairs": n,
        "stride": args.stride,
        "flow_steps": args.flow_steps,
        "device": jax.devices()[0].platform,
        "groups": {},
    }
    metrics = ("first_arm_mrad", "first_grip_l1", "chunk_arm_mrad", "first_l1")
    nan = np.full(n, np.nan)
    groups = {g: m for g, m in groups.items() if m.any()}
    for g, mask in groups.items():
        row = {"n": int(mask.sum())}
        for lab in labels:
            row[lab] = {
                m: dict(zip(("mean", "sem"), mean_sem(results[lab]["per_pair"].get(m, nan)[mask]))) for m in metrics
            }
        for lab in models[1:]:
            row[f"{lab} - {ref}"] = {}
            for m in metrics:
                d = results[lab]["per_pair"][m][mask] - results[ref]["per_pair"][m][mask]
                mu, se = mean_sem(d)
                row[f"{lab} - {ref}"][m] = {"mean": mu, "ci95": [mu - 1.96 * se, mu + 1.96 * se]}
        report["groups"][g] = row

    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    with open(args.out + ".json", "w") as f:
        json.dump(report, f, indent=2)
    lines = [
        f"# Open-loop touch diagnosis ({report['device']})",
        "",
        f"Runs: {', '.join(f'{k} ({v})' for k, v in report['runs'].items())}; held-out episodes from "
        f"{args.heldout}; {n} (episode, step) pairs (every {args.stride}th step); {args.flow_steps} flow steps, "
        "the same noise for every run. Errors are mean |policy − expert|: `*_arm_mrad` over the 7 arm joint "
        "targets in mrad, `first_grip_l1` and `first_l1` in absolute-normalised units (≈[-1, 1] per dimension). "
        f"A negative difference means that run's actions are closer to the expert's than {ref}'s. 'zero motion': "
        "every arm target = the joint state now; 'expert's last action': the expert's previous command (privileged).",
        "",
    ]
    for m in metrics:
        head = ["group", "n"] + [f"{lab}" for lab in labels] + [f"{lab} − {ref} (95% CI)" for lab in models[1:]]
        lines += [f"## {m}", "", "| " + " | ".join(head) + " |", "|" + " --- |" * len(head)]
        for g, row in report["groups"].items():
            cells = [g, str(row["n"])]
            cells += [
                "—" if np.isnan(row[lab][m]["mean"]) else f"{row[lab][m]['mean']:.4f} ± {row[lab][m]['sem']:.4f}"
                for lab in labels
            ]
            for lab in models[1:]:
                d = row[f"{lab} - {ref}"][m]
                cells.append(f"{d['mean']:+.4f} ({d['ci95'][0]:+.4f} … {d['ci95'][1]:+.4f})")
            lines.append("| " + " | ".join(cells) + " |")
        lines.append("")
    with open(args.out + ".md", "w") as f:
        f.write("\n".join(lines))
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
