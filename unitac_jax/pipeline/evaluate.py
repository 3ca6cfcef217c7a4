"""The eval stage: the final (or a named) checkpoint driven closed loop in the scenes the run trained on, every
task under every `--eval.conditions` condition (a perturbation profile, optionally with evaluation-time physics
randomisation; each results row records the profile's full parameters), written to its own results folder
(`eval_marker`)."""

from __future__ import annotations

import dataclasses
import json
import os

from unitac_jax import config as config_lib
from unitac_jax.pipeline.context import StageContext, final_params, model_param_target
from unitac_jax.pipeline.task_setup import task_env, user_profiles
from unitac_jax.policy.text import encode_texts
from unitac_jax.training.distributed import is_main_process


def eval_marker(cfg, run_dir: str) -> str:
    """The stages/ marker and results folder of an evaluation, so that evaluating another checkpoint or another
    flow step count of a finished run neither skips nor overwrites the earlier results:
    - "eval" for the final checkpoint, "eval_<stage>" for an explicit eval.stage;
    - with "_notouch" appended for eval.drop_tactile (the same checkpoint with no touch at inference);
    - with "_flow<n>" appended when that folder already holds an evaluation made with another
      eval.num_flow_steps (each marker records its count; markers from before that count as the default 10);
    - with "_exec<n>" appended likewise for another model.execute_steps (replanning cadence; default 15), and
      "_rtc<frozen>" / "_nortc" for real-time chunking switched on / off against the recorded evaluation;
    - then with "_c<key>" appended when that folder holds an evaluation of other conditions (`conditions_key`
      of eval.conditions and the profiles they name; markers from before that count as the default
      conditions), so a finished run can be evaluated under held-out conditions beside its own results.
    So a run's own evaluation is always eval/, whatever its step count, cadence and conditions."""
    from unitac_jax.training.config import EvalConfig, ModelSelect

    name = "eval" if cfg.eval.stage == "final" else f"eval_{cfg.eval.stage}"
    if cfg.eval.drop_tactile:
        name += "_notouch"
    n, e = cfg.eval.num_flow_steps, cfg.model.execute_steps
    rtc = cfg.model.rtc_frozen_steps if cfg.model.realtime_chunking else None
    marker = os.path.join(run_dir, "stages", f"{name}.json")
    if os.path.exists(marker):
        with open(marker) as f:
            recorded = json.load(f)
        if recorded.get("num_flow_steps", EvalConfig.num_flow_steps) != n:
            name += f"_flow{n}"
        if recorded.get("execute_steps", ModelSelect.execute_steps) != e:
            name += f"_exec{e}"
        if recorded.get("rtc_frozen_steps") != rtc:
            name += "_nortc" if rtc is None else f"_rtc{rtc}"
    marker = os.path.join(run_dir, "stages", f"{name}.json")
    if os.path.exists(marker):
        with open(marker) as f:
            recorded = json.load(f).get("conditions_key") or conditions_key(cfg.data, EvalConfig())
        key = conditions_key(cfg.data, cfg.eval)
        if recorded != key:
            name += f"_c{key}"
    return name


def conditions_key(data, eval_cfg) -> str:
    """8 hex digits naming an evaluation's conditions: their names and the full parameters of the profiles
    they refer to (a user profile edited in its file is another condition)."""
    import hashlib

    from unitac_jax.sim import perturb

    user = user_profiles(data, eval_cfg.profiles)
    spec = []
    for c in eval_cfg.conditions:
        name, kinds = perturb.split_condition(c)
        spec.append([c, perturb.describe(perturb.get_profile(name, user)), list(kinds)])
    return hashlib.sha1(json.dumps(spec, sort_keys=True).encode()).hexdigest()[:8]


def eval_params(ctx: StageContext, mcfg):
    """(stage, params) of the checkpoint `cfg.eval.stage` names; refuses a stage this run cannot have."""
    want = ctx.cfg.eval.stage
    if want == "final":
        return final_params(ctx, mcfg)
    if want == "stage2" and not mcfg.has_stage2:
        raise config_lib.ConfigError(
            f"eval.stage=stage2: variant {ctx.cfg.model.variant!r} has no controller, "
            "so no stage 2; evaluate stage1 (or final)"
        )
    if want not in ctx.params and not os.path.isdir(ctx.run.path("checkpoints", want)):
        raise FileNotFoundError(
            f"eval.stage={want}: no {want} checkpoints in {ctx.run.path('checkpoints', want)}; "
            f"run --stages={want} first"
        )
    return want, ctx.stage_params(want, model_param_target(mcfg))


def eval_env_factory(cfg):
    """task -> the env the evaluation runs `task` in: the run's scene (`--data.*`), with the named profiles,
    `--data.profiles` and `--eval.profiles` for its conditions to refer to."""
    from unitac_jax.sim import make_env

    user = user_profiles(cfg.data, cfg.eval.profiles)
    return lambda task, **kw: task_env(make_env, cfg.data, task, profiles=user, **kw)


def run_eval(ctx: StageContext) -> dict:
    from unitac_jax._xla import program_cache_dir
    from unitac_jax.evaluation.closed_loop import PolicyBundle, evaluate, success_table, write_results

    mcfg = ctx.model_config()
    stage, params = eval_params(ctx, mcfg)
    label = ctx.cfg.model.variant
    if ctx.cfg.eval.drop_tactile:  # the same params: the switch only cuts the tactile inputs at inference
        mcfg = dataclasses.replace(mcfg, drop_tactile_at_inference=True)
        label += "_notouch"
    out_dir = eval_marker(ctx.cfg, ctx.run.dir)
    tok = ctx.load_tokenizer()
    ids, mask = encode_texts(tok, ctx.instructions(), mcfg.instruction_len, "instruction")
    instructions = {t: (ids[i], mask[i]) for i, t in enumerate(ctx.tasks)}
    m = ctx.cfg.model
    policy = PolicyBundle(
        mcfg,
        params,
        ctx.load_norm(),
        ctx.cfg.eval.num_flow_steps,
        m.execute_steps,
        m.realtime_chunking,
        m.rtc_frozen_steps,
    )
    rows = evaluate(
        eval_env_factory(ctx.cfg),
        ctx.tasks,
        ctx.cfg.eval.conditions,
        policy,
        instructions,
        ctx.cfg.eval.episodes_per_task,
        ctx.cfg.eval.seed,
        label=f"{label}/{stage}",
        trace_episodes=ctx.cfg.eval.trace_episodes,
        video_episodes=ctx.cfg.eval.video_episodes,
        decode_text=tok.decode if ctx.cfg.eval.score_tcot else None,
        trace_dir=ctx.run.path(out_dir) if is_main_process() else None,
        program_cache=program_cache_dir(),  # in the compile cache: a later evaluation skips the tracing too
    )
    jpath, mpath = ctx.run.path(out_dir, "eval.json"), ctx.run.path(out_dir, "eval.md")
    if is_main_process():
        write_results(rows, ctx.run.path(out_dir))
    plot = ctx.run.path(out_dir, "eval.png")
    print("\n" + success_table(rows) + "\n" + (f"\n[eval] plot: {plot}\n" if rows else ""))
    return {
        "results": jpath,
        "table": mpath,
        "plot": plot if rows else None,
        "rows": rows,
        "num_flow_steps": ctx.cfg.eval.num_flow_steps,
        "execute_steps": ctx.cfg.model.execute_steps,
        "rtc_frozen_steps": ctx.cfg.model.rtc_frozen_steps if ctx.cfg.model.realtime_chunking else None,
        "conditions": list(ctx.cfg.eval.conditions),
        "conditions_key": conditions_key(ctx.cfg.data, ctx.cfg.eval),
    }
