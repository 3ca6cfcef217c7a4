"""Closed-loop evaluation benchmark: the pipeline's eval program (`evaluation.closed_loop.make_rollout`: one
compiled program per task running every condition) for N scenes × conditions × tasks at a model size, with
its compile and its run timed apart, first with an empty persistent compilation cache and program cache
(cold) and then, in a fresh process, with the caches the cold phase filled (warm: what a second evaluation of
the same model pays). The program cache (`_xla.exported_program`, in the compilation cache's directory;
`--program-cache off` leaves it out) keeps the traced program, so a warm process reads it instead of tracing.

    python -m experiments.bench.bench_eval --config sim-small --scenes 128 \
        --out experiments/results/bench_eval/bench_eval_sim_small_128_h100.json

The model is the run's (`--config` preset, `--variant`, the pipeline's model_config_for) with random
parameters and norm stats of random episodes: this times the program, not a policy. Each phase runs in its
own process (the in-process jit cache would hide a warm compile's real cost) and is written to --out when it
ends; `--resume` skips the phases already there. Per task: lower_s (tracing), compile_s (XLA, or the cache
read when warm), run_s (the first call), rerun_s (a second call: the steady state), the cache hits, and
other_cell_s: a second evaluation of the task in the same process by a policy with other norm stats (a study's
next cell: build, compile and run; with the program cache on it reuses the program); per phase the wall time
from process start to the last result (imports, env and model builds included).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time

T_START = time.perf_counter()


def _phase(args) -> dict:
    """One process's measurement, the compilation cache at args.cache_dir."""
    import jax
    import numpy as np
    from jax import monitoring

    from unitac_jax import config as config_lib
    from unitac_jax._xla import configure_compile_cache, program_cache_dir
    from unitac_jax.data import episode as episode_lib
    from unitac_jax.data.normstats import compute_norm_stats
    from unitac_jax.evaluation.closed_loop import PolicyBundle, make_rollout
    from unitac_jax.models.unitac import init_params
    from unitac_jax.pipeline.model_setup import model_config_for
    from unitac_jax.pipeline.task_setup import task_env
    from unitac_jax.policy.text import build_tokenizer, encode_texts
    from unitac_jax.schema import ObsSpec
    from unitac_jax.sim import make_env
    from unitac_jax.sim.tasks import REGISTRY
    from unitac_jax.training.config import get_preset

    cache = configure_compile_cache(args.cache_dir)
    programs = program_cache_dir() if args.program_cache == "on" else None
    hits = []
    monitoring.register_event_listener(lambda name, **kw: hits.append(name) if name.endswith("cache_hits") else None)
    tasks = tuple(args.tasks.split(","))
    conditions = tuple(args.conditions.split(","))
    overrides = [f"--model.variant={args.variant}", f"--data.tasks={','.join(tasks)}", *args.override]
    if args.episode_steps:
        overrides.append(f"--data.episode_steps={args.episode_steps}")
    cfg = config_lib.apply_overrides(get_preset(args.config), overrides)
    instructions = [REGISTRY[t].instruction for t in tasks]
    tok = build_tokenizer(instructions)
    mcfg = model_config_for(cfg, tok, instructions)
    spec = ObsSpec(image_hw=tuple(cfg.data.image_hw), tactile_hw=tuple(cfg.data.tactile_hw))
    rng = np.random.default_rng(0)
    norms = [
        compute_norm_stats(
            [episode_lib.stack_episodes([episode_lib.random_episode(rng, 60, spec) for _ in range(8)])],
            action_horizon=mcfg.backbone.action_horizon,
        )
        for _ in range(2)
    ]
    params = init_params(mcfg, jax.random.PRNGKey(0))
    policy = PolicyBundle(mcfg, params, norms[0], cfg.eval.num_flow_steps)
    ids, mask = encode_texts(tok, instructions, mcfg.instruction_len, "instruction")
    out = {"cache_dir": cache, "program_cache": programs, "tasks": {}}
    for ti, task in enumerate(tasks):
        t0 = time.perf_counter()
        env = task_env(make_env, cfg.data, task)
        fn = make_rollout(env, policy, ids[ti], mask[ti], args.scenes, conditions, program_cache=programs)
        key = jax.random.PRNGKey(cfg.eval.seed + ti)
        t1 = time.perf_counter()
        lowered = fn.lower(params, key)  # with the program cache: traced and exported, or read back
        t2 = time.perf_counter()
        n_hits = len(hits)
        compiled = lowered.compile()
        t3 = time.perf_counter()
        res = jax.block_until_ready(compiled(params, fn.cell, key))
        t4 = time.perf_counter()
        jax.block_until_ready(compiled(params, fn.cell, jax.random.PRNGKey(cfg.eval.seed + ti + 1)))
        t5 = time.perf_counter()
        other = make_rollout(
            env,
            dataclasses.replace(policy, norm=norms[1]),
            ids[ti],
            mask[ti],
            args.scenes,
            conditions,
            program_cache=programs,
        )
        jax.block_until_ready(other(params, key))  # as the pipeline calls it: build, compile (or reuse), run
        t6 = time.perf_counter()
        out["tasks"][task] = {
            "env_build_s": t1 - t0,
            "lower_s": t2 - t1,
            "compile_s": t3 - t2,
            "run_s": t4 - t3,
            "rerun_s": t5 - t4,
            "cache_hits": len(hits) - n_hits,
            "episodes": int(np.size(res["success"])),
            "episode_steps": int(env.cfg.episode_steps),
            "control_steps_per_s": float(np.size(res["success"]) * env.cfg.episode_steps / (t5 - t4)),
            "other_cell_s": t6 - t5,
        }
        print(f"[bench_eval] {args.phase} {task}: {json.dumps(out['tasks'][task])}", flush=True)
    per = out["tasks"].values()
    out["compile_s"] = sum(t["lower_s"] + t["compile_s"] for t in per)
    out["run_s"] = sum(t["run_s"] for t in per)
    out["eval_s"] = sum(t["env_build_s"] + t["lower_s"] + t["compile_s"] + t["run_s"] for t in per)
    out["process_wall_s"] = time.perf_counter() - T_START
    dev = jax.devices()[0]
    out["device"] = {"platform": dev.platform, "kind": getattr(dev, "device_kind", dev.platform)}
    out["model"] = {"variant": args.variant, "size": cfg.model.size, "dtype": cfg.model.dtype}
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default="sim-small", help="training preset: its model size, image and tactile sizes")
    ap.add_argument("--variant", default="unitac")
    ap.add_argument("--scenes", type=int, default=128, help="episodes per condition per task")
    ap.add_argument("--tasks", default="insert_usb,wipe_board")
    ap.add_argument("--conditions", default="clean,default")
    ap.add_argument("--episode-steps", type=int, default=0, help="0: each task's default episode length")
    ap.add_argument("--override", action="append", default=[], help="a further --section.field=value of the run")
    ap.add_argument("--out", default="experiments/results/bench_eval/bench_eval.json")
    ap.add_argument("--resume", action="store_true", help="skip the phases --out holds already")
    ap.add_argument("--cache-dir", default="", help="the compilation cache (default: a fresh temporary directory)")
    ap.add_argument(
        "--program-cache",
        choices=("on", "off"),
        default="on",
        help="keep the traced program in the compilation cache (_xla.exported_program); off: trace every time",
    )
    ap.add_argument("--phase", choices=("cold", "warm"), help=argparse.SUPPRESS)  # a child process's phase
    args = ap.parse_args(argv)
    if args.phase:
        print("PHASE " + json.dumps(_phase(args)), flush=True)
        return 0
    report = {}
    if args.resume and os.path.exists(args.out):
        with open(args.out) as f:
            report = json.load(f)
    own_cache = not args.cache_dir and not report.get("cache_dir")
    cache = args.cache_dir or report.get("cache_dir") or tempfile.mkdtemp(prefix="bench_eval_xla_")
    report.update(
        config=args.config,
        variant=args.variant,
        scenes=args.scenes,
        tasks=args.tasks.split(","),
        conditions=args.conditions.split(","),
        cache_dir=cache,
        program_cache=args.program_cache,
    )
    report.setdefault("phases", {})
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    try:
        for phase in ("cold", "warm"):
            if phase in report["phases"]:
                print(f"[bench_eval] {phase}: in {args.out} already, skipped")
                continue
            os.makedirs(cache, exist_ok=True)
            if phase == "cold" and os.listdir(cache):  # the program cache inside it too: a cold process traces
                shutil.rmtree(cache)
                os.makedirs(cache)
            if phase == "warm" and not os.listdir(cache):
                print(f"[bench_eval] warning: {cache} is empty (cleared since the cold phase?): warm is cold")
            cmd = [sys.executable, "-m", "experiments.bench.bench_eval", *(argv or sys.argv[1:]), "--phase", phase]
            cmd += ["--cache-dir", cache]
            print(f"[bench_eval] {phase}: {' '.join(cmd)}", flush=True)
            t0 = time.perf_counter()
            proc = subprocess.run(cmd, stdout=subprocess.PIPE, text=True)
            lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("PHASE ")]
            print("\n".join(ln for ln in proc.stdout.splitlines() if not ln.startswith("PHASE ")), flush=True)
            if proc.returncode != 0 or not lines:
                print(f"[bench_eval] {phase} failed (exit {proc.returncode})", file=sys.stderr)
                return 1
            report["phases"][phase] = dict(
                json.loads(lines[-1][len("PHASE ") :]), subprocess_wall_s=time.perf_counter() - t0
            )
            report["device"] = report["phases"][phase]["device"]
            with open(args.out, "w") as f:  # after every phase: a stopped run keeps what it measured
                json.dump(report, f, indent=2)
            p = report["phases"][phase]
            print(
                f"[bench_eval] {phase}: compile {p['compile_s']:.1f}s, run {p['run_s']:.1f}s, eval "
                f"{p['eval_s']:.1f}s, process {p['process_wall_s']:.1f}s",
                flush=True,
            )
    finally:
        if own_cache and "warm" in report["phases"]:
            shutil.rmtree(cache, ignore_errors=True)
    print(f"[bench_eval] wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
