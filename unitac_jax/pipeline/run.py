"""The run of the two-stage UniTacVLA pipeline: data → VMAE pretraining → stage 1 → (DAgger) → stage 2 → closed-loop
eval → export.

Every stage is selectable (`--stages`) and resumable: a finished stage leaves `stages/<name>.json` with its
summary and is skipped on `--resume`; an interrupted training stage continues from its newest checkpoint.
The resolved config is written to `<run_dir>/config.json`; resuming with a different config is refused
(naming the differing keys) unless `--allow_config_change`.
"""

from __future__ import annotations

import json
import os
import time
from typing import Any

import jax

from unitac_jax import config as config_lib
from unitac_jax._xla import configure_compile_cache
from unitac_jax.training.config import TrainConfig
from unitac_jax.training.distributed import is_main_process

STAGE_ORDER = ("synth", "vmae", "stage1", "dagger", "stage2", "eval", "export")


class PipelineError(RuntimeError):
    pass


def _flat(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flat(v, prefix + k + "."))
        else:
            out[prefix + k] = v
    return out


def _with_defaults(old: dict) -> dict:
    """A saved config with the fields added to TrainConfig since it was written filled in with their defaults
    (which reproduce what the older code did), so resuming an older run is not refused for them. A field
    removed since stays as it was and is named by the comparison."""
    try:
        return json.loads(json.dumps(config_lib.to_dict(config_lib.from_dict(TrainConfig, old)), default=str))
    except (config_lib.ConfigError, TypeError, ValueError):
        return old


def write_json(path: str, obj: Any) -> None:
    """Atomic JSON write (temp file + rename), on the main process only."""
    if not is_main_process():
        return
    tmp = path + ".partial"
    with open(tmp, "w") as f:
        json.dump(obj, f, indent=2, default=str)
    os.replace(tmp, path)


# run_dir is where the run lives, not what it is: the config.json found in the directory being resumed is that
# run's, however the directory is spelled (a trailing slash, a relative path) or wherever it was moved or copied.
# data.cache_dir says where episodes may be shared from, not which: the cache's key pins those.
# compile_cache_dir, where compiled programs are kept, changes no result either. The replanning settings
# change only the closed loop, which a re-evaluation writes to its own directory.
_FREE_ON_RESUME = (
    "run_dir",
    "stages",
    "progress",
    "eval.stage",
    "eval.num_flow_steps",
    "data.cache_dir",
    "compile_cache_dir",
    "model.execute_steps",
    "model.realtime_chunking",
    "model.rtc_frozen_steps",
    "eval.conditions",  # another set of conditions is evaluated into its own folder (evaluate.eval_marker)
    "eval.profiles",
    "eval.drop_tactile",
    "eval.score_tcot",  # adds the T-CoT score to a results folder; success is unchanged
)


class Run:
    """Paths, the resolved config and the stage markers of one run directory."""

    def __init__(self, cfg: TrainConfig, resume: bool, allow_config_change: bool = False):
        self.cfg = cfg
        self.dir = os.path.abspath(cfg.run_dir)
        os.makedirs(os.path.join(self.dir, "stages"), exist_ok=True)
        cfg_path = os.path.join(self.dir, "config.json")
        new = config_lib.to_dict(cfg)
        if os.path.exists(cfg_path) and resume:
            with open(cfg_path) as f:
                old = json.load(f)
            fo, fn = _flat(_with_defaults(old)), _flat(json.loads(json.dumps(new, default=str)))
            # eval.stage, eval.num_flow_steps, eval.drop_tactile and model.execute_steps / realtime_chunking only
            # pick which checkpoint an evaluation reads, how many Euler steps it samples with, whether it reads touch
            # and how it replans; each combination has its own results folder (evaluate.eval_marker)
            diff = sorted(k for k in set(fo) | set(fn) if fo.get(k) != fn.get(k) and k not in _FREE_ON_RESUME)
            if diff and not allow_config_change:
                raise PipelineError(
                    f"{cfg_path}: resuming with a different config ({', '.join(diff[:6])}); rerun with the same "
                    "overrides, a new --run_dir, or --allow_config_change"
                )
        elif (
            os.path.exists(os.path.join(self.dir, "stages"))
            and not resume
            and os.listdir(os.path.join(self.dir, "stages"))
        ):
            raise PipelineError(
                f"{self.dir} already holds a run; pass --resume to continue it or choose another --run_dir"
            )
        write_json(cfg_path, new)

    def path(self, *parts: str) -> str:
        return os.path.join(self.dir, *parts)

    def done(self, stage: str) -> dict | None:
        p = self.path("stages", f"{stage}.json")
        if os.path.exists(p):
            with open(p) as f:
                return json.load(f)
        return None

    def mark_done(self, stage: str, summary: dict) -> None:
        write_json(self.path("stages", f"{stage}.json"), dict(summary, finished=time.time()))


def _stage_functions() -> dict:
    """Each stage's `run_<stage>(ctx) -> summary`, in STAGE_ORDER."""
    from unitac_jax.pipeline.dagger import run_dagger
    from unitac_jax.pipeline.evaluate import run_eval
    from unitac_jax.pipeline.export import run_export
    from unitac_jax.pipeline.synthesis import run_synth
    from unitac_jax.pipeline.train_stages import run_stage1, run_stage2, run_vmae

    return {
        "synth": run_synth,
        "vmae": run_vmae,
        "stage1": run_stage1,
        "dagger": run_dagger,
        "stage2": run_stage2,
        "eval": run_eval,
        "export": run_export,
    }


def run_pipeline(cfg: TrainConfig, resume: bool = False, allow_config_change: bool = False) -> dict:
    from unitac_jax.pipeline.context import StageContext
    from unitac_jax.pipeline.evaluate import eval_marker

    unknown = [s for s in cfg.stages if s not in STAGE_ORDER]
    if unknown:
        raise config_lib.ConfigError(f"unknown stage(s) {unknown}; stages are {list(STAGE_ORDER)}")
    run = Run(cfg, resume, allow_config_change)
    cache = configure_compile_cache(cfg.compile_cache_dir)  # before the first compile
    print(
        f"[unitac] run {cfg.name} in {run.dir} on {jax.devices()[0].platform} x{jax.device_count()}; "
        f"stages {', '.join(cfg.stages)}" + (f"; compile cache {cache}" if cache else "")
    )
    ctx = StageContext(run=run, cfg=cfg, resume=resume)
    run_stage_fn = _stage_functions()
    results = {}
    for stage in STAGE_ORDER:
        if stage not in cfg.stages:
            continue
        marker = eval_marker(cfg, run.dir) if stage == "eval" else stage
        prev = run.done(marker)
        if prev is not None and resume:
            print(f"[unitac] {marker}: done earlier, skipped ({run.path('stages', marker + '.json')})")
            results[stage] = prev
            continue
        t0 = time.perf_counter()
        summary = run_stage_fn[stage](ctx)
        summary["wall_s"] = time.perf_counter() - t0
        run.mark_done(marker, summary)
        results[stage] = summary
    return results
