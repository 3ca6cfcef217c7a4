"""The synth stage: each task's scripted expert run as one compiled program (sharded over the devices when
there are several), the successful episodes kept, written as MCAP (or npz) with a durable per-task record so
an interrupted stage resumes at the first task without one; then the run's norm stats."""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

import jax
import numpy as np

from unitac_jax import schema
from unitac_jax.data import episode as episode_lib
from unitac_jax.data.normstats import compute_norm_stats
from unitac_jax.pipeline import records
from unitac_jax.pipeline.context import StageContext
from unitac_jax.pipeline.run import write_json
from unitac_jax.pipeline.task_setup import exploration_noise, task_env, task_experts, task_params
from unitac_jax.training.distributed import is_main_process

CLEAN = records.CLEAN


def synth_seed(cfg) -> int:
    """The seed the demonstrations are synthesised from: --data.seed, else the run's --seed."""
    return cfg.data.seed if cfg.data.seed >= 0 else cfg.seed


def synth_program(env, expert, num_episodes: int, profiles, exploration, executor=None):
    """The synthesis program, its episodes sharded over every device when there are several (same
    episodes as the one-device program: each is seeded by its index)."""
    from unitac_jax.data.synth import make_program

    n_dev = jax.device_count()
    if n_dev > 1:
        if num_episodes % n_dev == 0:
            from unitac_jax.data.sharded_synth import make_sharded_program

            return make_sharded_program(
                env, expert, num_episodes, profile=profiles, exploration=exploration, executor=executor
            )
        print(
            f"[synth] {num_episodes} episodes do not split over {n_dev} devices: synthesising on one device "
            f"(use a multiple of {n_dev} episodes per task to shard)"
        )
    return make_program(env, expert, num_episodes, profile=profiles, exploration=exploration, executor=executor)


def run_synth(ctx: StageContext) -> dict:
    cfg = ctx.cfg
    d = cfg.data
    if d.source == "mcap":
        batch, task_index, clean, _ = ctx.load_data()
        ctx.load_norm()
        return {"source": d.mcap_dir, "episodes": int(len(task_index)), "steps": int(np.sum(batch.length))}
    from unitac_jax.data.experts import make_expert
    from unitac_jax.data.mcap import write_episodes
    from unitac_jax.data.synth import to_host
    from unitac_jax.sim import make_env

    out_dir = ctx.run.path("data")
    os.makedirs(ctx.run.path("synth"), exist_ok=True)
    done = {}
    for task in ctx.tasks:
        path = records.task_record_path(ctx.run, task)
        if os.path.exists(path) and ctx.resume:
            with open(path) as f:
                done[task] = json.load(f)
        elif os.path.exists(path) and is_main_process():  # a fresh run does not inherit another's episodes
            os.remove(path)
    if d.write_mcap and is_main_process():
        from unitac_jax.data.mcap import prune_to_tasks

        removed = prune_to_tasks(out_dir, {t for t, r in done.items() if r["store"] == "mcap" or r.get("mcap")})
        if removed:
            print(f"[synth] removed {removed} episode file(s) of an interrupted write from {out_dir}")
    cache = _cache(d)
    all_batches, all_task, all_metas = [], [], []
    summary = {"tasks": {}}
    if cache is not None:
        summary["cache"] = {"dir": str(cache.dir), "hits": 0, "misses": 0}
    for ti, task in enumerate(ctx.tasks):
        if task in done:
            kept, kept_metas = records.load_recorded_task(ctx.run, task, done[task])
            summary["tasks"][task] = dict(done[task]["summary"], resumed=True)
            print(f"[synth] {task}: {len(kept_metas)} episodes from the interrupted run ({done[task]['store']})")
        elif cache is not None:
            kept, kept_metas, summary["tasks"][task] = cached_task(
                ctx, cache, ti, task, lambda: synthesise_task(ctx, ti, task, make_env, make_expert, to_host)
            )
            summary["cache"]["hits" if summary["tasks"][task]["cache"]["hit"] else "misses"] += 1
        else:
            kept, kept_metas, summary["tasks"][task] = synthesise_task(ctx, ti, task, make_env, make_expert, to_host)
            store = "mcap" if d.write_mcap else "npz"
            if is_main_process():
                if d.write_mcap:
                    write_episodes(out_dir, kept, kept_metas)
                else:
                    records.save_task_npz(ctx.run.path("synth", f"{task}.npz"), kept)
                record = {
                    "store": store,
                    "summary": summary["tasks"][task],
                    "metas": [m.to_strings(int(n)) for m, n in zip(kept_metas, np.asarray(kept.length))],
                }
                write_json(records.task_record_path(ctx.run, task), record)
        all_batches.append(kept)
        all_task.append(np.full(len(kept_metas), ti, np.int32))
        all_metas.extend(kept_metas)
    ctx.data = records.assemble(all_batches, all_task, all_metas)
    batch = ctx.data[0]
    ctx.norm = compute_norm_stats([batch], action_horizon=ctx.model_config().backbone.action_horizon)
    if is_main_process():
        ctx.norm.save(ctx.run.path("norm_stats.json"))
    summary["episodes"] = int(len(all_metas))
    summary["steps"] = int(np.sum(batch.length))
    summary["hours"] = summary["steps"] / schema.CONTROL_HZ / 3600
    return summary


def _cache(d):
    """The run's dataset cache, or None when --data.cache_dir is empty. Several processes each synthesise
    the whole set and only the main one writes, so a multi-process run does not use it."""
    if not d.cache_dir:
        return None
    if jax.process_count() > 1:
        print(f"[synth] --data.cache_dir is not used by a run of {jax.process_count()} processes: synthesising")
        return None
    from unitac_jax.pipeline.data_cache import DataCache

    return DataCache(d.cache_dir)


def cached_task(ctx: StageContext, cache, ti: int, task: str, synthesise):
    """A task's (kept EpisodeBatch, metas, summary) from its cache entry, `synthesise()`d into a new entry
    when there is none, then installed in the run (synth/<task>.npz linked from the entry, its MCAP files in
    data/ when --data.write_mcap) with the task's record. The summary names the key and whether it hit."""
    from unitac_jax.pipeline import data_cache

    cfg = ctx.cfg
    d = cfg.data
    material = data_cache.key_material(d, task, ti, synth_seed(cfg))
    key = data_cache.key_of(material)
    with cache.locked(key):  # a concurrent run of the same data (a study's other variant) waits here
        entry = cache.lookup(key, material)
        if entry is None:
            kept, kept_metas, task_summary = synthesise()
            meta_strings = [m.to_strings(int(n)) for m, n in zip(kept_metas, np.asarray(kept.length))]

            def fill(tmp):
                records.save_task_npz(str(tmp / data_cache.EPISODES_FILE), kept)
                write_json(str(tmp / data_cache.RECORD_FILE), {"summary": task_summary, "metas": meta_strings})
                if d.write_mcap:
                    from unitac_jax.data.mcap import write_episodes

                    write_episodes(tmp / data_cache.MCAP_DIR, kept, kept_metas)

            entry = cache.write(key, material, fill)
            hit = False
            print(f"[synth] {task}: cached as {entry}")
        else:
            with open(entry / data_cache.RECORD_FILE) as f:
                cached = json.load(f)
            task_summary, meta_strings = cached["summary"], cached["metas"]
            where = str(entry / data_cache.RECORD_FILE)
            kept_metas = [episode_lib.EpisodeMeta.from_strings(m, where=where) for m in meta_strings]
            kept = records.load_task_npz(str(entry / data_cache.EPISODES_FILE))
            hit = True
            print(f"[synth] {task}: {len(kept_metas)} episodes from the dataset cache {entry} (nothing synthesised)")
        task_summary = dict(task_summary, cache={"key": key, "hit": hit, "entry": str(entry)})
        if is_main_process():
            data_cache.link_or_copy(entry / data_cache.EPISODES_FILE, Path(ctx.run.path("synth", f"{task}.npz")))
            if d.write_mcap:
                _install_mcap(ctx, entry / data_cache.MCAP_DIR, kept, kept_metas)
            record = {"store": "npz", "mcap": bool(d.write_mcap), "summary": task_summary, "metas": meta_strings}
            write_json(records.task_record_path(ctx.run, task), record)
    return kept, kept_metas, task_summary


def _install_mcap(ctx: StageContext, cached_dir: Path, kept, kept_metas) -> None:
    """The task's MCAP files into the run's data/: linked from the cache entry where it has them (in the
    entry's order, numbered after the files already there), else written from the episodes."""
    from unitac_jax.data.mcap import write_episodes
    from unitac_jax.data.mcap.index import entry_of, load_index, write_index
    from unitac_jax.data.mcap.layout import EPISODE_FILE, INDEX_FILE
    from unitac_jax.pipeline.data_cache import link_or_copy

    out_dir = Path(ctx.run.path("data"))
    if not (cached_dir / INDEX_FILE).exists():
        write_episodes(out_dir, kept, kept_metas)
        return
    out_dir.mkdir(parents=True, exist_ok=True)
    entries = load_index(out_dir) if (out_dir / INDEX_FILE).exists() else []
    numbers = [int(Path(e.file).stem.split("_")[-1]) for e in entries if Path(e.file).stem.split("_")[-1].isdigit()]
    start = 1 + max(numbers, default=-1)
    for i, e in enumerate(load_index(cached_dir)):
        dst = out_dir / EPISODE_FILE.format(start + i)
        link_or_copy(cached_dir / e.file, dst)
        entries.append(entry_of(out_dir, dst))
    write_index(out_dir, entries)


def synthesise_task(ctx: StageContext, ti: int, task: str, make_env, make_expert, to_host):
    """Run the expert program for one task: (kept EpisodeBatch, their metas, the task's summary)."""
    cfg = ctx.cfg
    d = cfg.data
    env = task_env(make_env, d, task)
    expert, params, executor, executor_params = task_experts(d, task, env, make_expert)
    n_clean, n_rec = d.episodes_per_task, d.recovery_episodes_per_task
    profiles = (CLEAN, d.perturb_profile) if n_rec else (CLEAN,)
    exploration = exploration_noise(d)
    program = synth_program(env, expert, n_clean + n_rec, profiles, exploration, executor)
    profile_index = np.array([0] * n_clean + [1] * n_rec, np.int32)
    t0 = time.perf_counter()
    out = program(jax.random.fold_in(jax.random.PRNGKey(synth_seed(cfg)), ti), 0, profile_index)
    if jax.process_count() > 1:  # every host keeps the whole (small) demonstration set
        from jax.experimental import multihost_utils

        out = multihost_utils.process_allgather(out, tiled=True)
    out = to_host(out)
    wall = time.perf_counter() - t0
    success = np.asarray(out.success)
    demonstrated_from = None
    if executor is not None and d.executor_keep == "demonstrated":
        from unitac_jax.data.synth import demonstrated_suffix

        out, demonstrated_from = demonstrated_suffix(out)
    metas = [
        episode_lib.EpisodeMeta(
            task=task,
            instruction=env.task.instruction,
            seed=int(out.episode_index[i]),
            success=bool(success[i]),
            expert_success=bool(success[i]),
            perturbation_profile=profiles[profile_index[i]],
            obs_spec=env.obs_spec,
            extra={
                **({"exploration": exploration.describe()} if exploration.enabled else {}),
                **(
                    {"executor_params": ",".join(f"{k}={v}" for k, v in executor_params.items())}
                    if executor_params
                    else {}
                ),
                **({"demonstrated_from_step": str(int(demonstrated_from[i]))} if demonstrated_from is not None else {}),
            },
        )
        for i in range(n_clean + n_rec)
    ]
    # Failed expert episodes are not demonstrations: keep only the successful ones.
    # An executor's episode that deviated up to its last row demonstrates nothing (length 0).
    usable = np.asarray(out.batch.length) > 0
    keep = np.nonzero(usable if d.keep_failed_episodes else success & usable)[0]
    if len(keep) == 0:
        raise RuntimeError(
            f"{task}: the scripted expert failed every episode of {program.steps} steps; no "
            "demonstrations to train on (a longer --data.episode_steps, or "
            "--data.keep_failed_episodes=true for a smoke test)"
        )
    kept = episode_lib.EpisodeBatch(
        episodes=jax.tree.map(lambda a: a[keep], out.batch.episodes), length=out.batch.length[keep]
    )
    task_summary = {
        "episodes": int(n_clean + n_rec),
        "kept": int(len(keep)),
        "wall_s": wall,
        "expert_success_clean": float(success[:n_clean].mean()) if n_clean else None,
        "expert_success_perturbed": float(success[n_clean:].mean()) if n_rec else None,
        "exploration": exploration.describe(),
        "expert_params": params,
        "executor_params": executor_params,
        "executor_keep": d.executor_keep if executor is not None else None,
        "demonstrated_from_step": (
            {"median": float(np.median(demonstrated_from)), "share_cut": float(np.mean(demonstrated_from > 0))}
            if demonstrated_from is not None
            else None
        ),
        "task_params": task_params(d, task),
    }
    print(
        f"[synth] {task}: {n_clean + n_rec} episodes x {program.steps} steps in {wall:.1f}s; expert success "
        f"clean {task_summary['expert_success_clean']}, perturbed {task_summary['expert_success_perturbed']}"
        + (f"; exploration noise {exploration.describe()}" if exploration.enabled else "")
        + (f"; executing expert {executor_params} (labels: the unchanged expert's)" if executor_params else "")
    )
    return kept, [metas[i] for i in keep], task_summary
