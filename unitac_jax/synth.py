"""`python -m unitac_jax.synth --out DIR [--data.<field>=value ...] [--batch 64] [--workers 8]`

Runs the compiled synthesis program (`unitac_jax.data.synth`) batch by batch, writes one MCAP file per
episode (`unitac_jax.data.mcap.write_episodes`, with index.json), the dataset's normalisation
statistics (norm_stats.json) and a summary (synth_summary.json), and prints the summary: episodes,
steps, expert success per condition (clean / perturbed), label histogram, perturbed / recovery steps.

What to synthesise is said with the training config's own keys (`DataConfig`, docs/TRAINING.md), so a dataset
written here is the one the pipeline's synth stage would make with the same `--data.*` options: the task
(`--data.tasks=insert_usb`, one per dataset), `--data.episodes_per_task` clean episodes and
`--data.recovery_episodes_per_task` under `--data.perturb_profile`, the scene (`--data.image_hw`,
`--data.tactile_hw`, `--data.episode_steps`, `--data.task_params`), the expert (`--data.expert_params`,
`--data.executor_params` with `--data.executor_keep=all`) and its exploration noise
(`--data.exploration_std_rad`, `--data.exploration_tau_steps`, `--data.exploration_steps`).
With both clean and perturbed episodes, episode i runs perturbed when floor((i+1)·r/n) > floor(i·r/n) (r
perturbed of n episodes), so every prefix of the dataset holds the perturbed share exactly; each file's
metadata names its profile. The other options are this CLI's own: where and how it writes.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import time
from pathlib import Path
from typing import Any

import numpy as np

from unitac_jax.training.config import DataConfig


@dataclasses.dataclass(frozen=True)
class SynthOptions:
    """What `--data.<field>=value` options set: the training config's data section."""

    data: DataConfig = DataConfig()


# The DataConfig fields that say how the training pipeline reads or keeps data, not what to synthesise.
PIPELINE_ONLY = ("source", "mcap_dir", "write_mcap", "keep_failed_episodes", "cache_dir")


def parse_args(argv):
    """The CLI-only options, plus `args.data` (the DataConfig of every `--data.<field>=value`) and what it
    implies: `task`, `episodes`, `profiles` (("clean",), (profile,) or ("clean", profile)), `perturbed`
    (episodes under the profile of a mixed dataset)."""
    from unitac_jax import config as config_lib

    p = argparse.ArgumentParser(
        prog="python -m unitac_jax.synth",
        description=__doc__.split("\n\n")[0],
        epilog="what to synthesise: --data.<field>=value, the fields of "
        "unitac_jax.training.config.DataConfig (e.g. --data.tasks=insert_usb "
        "--data.episodes_per_task=256 --data.recovery_episodes_per_task=64)",
    )
    p.add_argument("--out", required=True, help="dataset directory (created; numbering continues if it exists)")
    p.add_argument("--batch", type=int, default=32, help="episodes per compiled batch")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--no-randomize", action="store_true", help="no domain randomisation of friction/mass")
    p.add_argument("--no-mcap", action="store_true", help="run and summarise only (benchmarks, success figures)")
    p.add_argument(
        "--workers",
        type=int,
        default=1,
        help="processes writing MCAP files in parallel (JSON/base64 encoding is the bottleneck)",
    )
    p.add_argument(
        "--tactile-encoding",
        default="float32le",
        choices=("float32le", "float16le"),
        help="element type of the /tactile/* messages: float32le is bit-exact; float16le halves the gel "
        "fields' bytes and their compression time (rounding far below the gel's noise floor; "
        "docs/DATASET.md)",
    )
    p.add_argument(
        "--env",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="any other env override, on top of the --data ones, e.g. --env tactile=false (repeatable)",
    )
    from unitac_jax.cli import add_debug_flag

    add_debug_flag(p)
    args, rest = p.parse_known_args(argv)
    try:
        data = config_lib.apply_overrides(SynthOptions(), rest).data
    except config_lib.ConfigError as e:
        p.error(f"{e} (give what to synthesise as --data.<field>=value, e.g. --data.tasks=insert_usb)")
    if data.seed != DataConfig().seed:
        p.error(f"--data.seed={data.seed}: this CLI's synthesis seed is --seed; pass --seed={data.seed}")
    given = [f for f in PIPELINE_ONLY if getattr(data, f) != getattr(DataConfig(), f)]
    if given:
        p.error(
            f"--data.{given[0]} is a training-pipeline option; this CLI writes every episode it synthesises "
            "as MCAP (its metadata records the expert's success): drop it"
        )
    if len(data.tasks) != 1:
        p.error(f"--data.tasks={','.join(data.tasks)}: one task per dataset; run the CLI once per task")
    clean, perturbed = data.episodes_per_task, data.recovery_episodes_per_task
    if clean < 0 or perturbed < 0 or clean + perturbed < 1 or args.batch < 1:
        p.error(
            "--data.episodes_per_task and --data.recovery_episodes_per_task must be >= 0 with at least one "
            "episode, and --batch >= 1"
        )
    args.data, args.task, args.episodes = data, data.tasks[0], clean + perturbed
    args.profiles = (
        ("clean",) if not perturbed else (data.perturb_profile,) if not clean else ("clean", data.perturb_profile)
    )
    args.perturbed = perturbed if len(args.profiles) == 2 else None
    return args


def _env_overrides(items):
    """`--env KEY=VALUE` items → {key: value}."""
    out = {}
    for item in items:
        if "=" not in item:
            raise SystemExit(f"--env {item!r}: expected KEY=VALUE, e.g. --env camera.height=64")
        k, v = item.split("=", 1)
        out[k.strip()] = v.strip()
    return out


def label_histogram(batch, host_eps=None) -> dict:
    """Counts of every categorical label value, visibility per camera and perturbed/recovery steps."""
    import numpy as np

    from unitac_jax.data.episode import CATEGORICAL_LABELS
    from unitac_jax.schema import CAMERAS

    eps = batch.episodes if host_eps is None else host_eps
    lengths = np.asarray(batch.length)
    valid = np.arange(np.shape(eps.proprio)[1])[None, :] < lengths[:, None]
    out = {}
    for name, vocab in CATEGORICAL_LABELS.items():
        values = np.asarray(getattr(eps.labels, name))[valid]
        out[name] = {v: int((values == i).sum()) for i, v in enumerate(vocab)}
    vis = np.asarray(eps.labels.visible)[valid]
    out["visible"] = {c: int(vis[:, k].sum()) for k, c in enumerate(CAMERAS)}
    out["perturbed"] = int(np.asarray(eps.perturbed)[valid].sum())
    out["recovery"] = int(np.asarray(eps.recovery)[valid].sum())
    out["steps"] = int(valid.sum())
    return out


def merge_histograms(a: dict, b: dict) -> dict:
    if not a:
        return b
    out = {}
    for k, v in a.items():
        out[k] = {kk: vv + b[k][kk] for kk, vv in v.items()} if isinstance(v, dict) else v + b[k]
    return out


def build_program(args):
    """The env, expert and compiled program the arguments ask for: the scene, expert and exploration noise of
    `args.data` as the pipeline's synth stage builds them (`unitac_jax.pipeline.task_setup`)."""
    from unitac_jax.data import synth as synth_lib
    from unitac_jax.data.experts import make_expert
    from unitac_jax.pipeline import task_setup
    from unitac_jax.sim import make_env

    data = args.data
    extra = _env_overrides(args.env)
    try:
        env = task_setup.task_env(make_env, data, args.task, **extra)
        expert, _, executor, _ = task_setup.task_experts(data, args.task, env, make_expert)
        exploration = task_setup.exploration_noise(data)
    except ValueError as e:  # ConfigError too: the message names the option
        raise SystemExit(f"error: {e}") from None
    if executor is not None and data.executor_keep != "all":
        raise SystemExit(
            "error: --data.executor_params: this CLI writes whole episodes; add --data.executor_keep=all "
            "(the pipeline's synth stage can also cut them to the demonstrated rows)"
        )
    return synth_lib.make_program(
        env,
        expert,
        min(args.batch, args.episodes),
        None,
        args.profiles,
        randomize=not args.no_randomize,
        exploration=exploration,
        executor=executor,
    )


def write_dataset(args, program, pool=None) -> dict:
    """Run `program` batch by batch for `args.episodes` episodes; write MCAP, norm stats and the summary.

    `pool`: an already started `mcap.writer_pool` to write with (left open; benchmarks pass a warm one);
    otherwise one of `args.workers` processes is started when `args.workers > 1` and shut down at the end."""
    import jax
    from tqdm import tqdm

    from unitac_jax import config as config_lib
    from unitac_jax.data import mcap, normstats, shared_batch
    from unitac_jax.data import synth as synth_lib
    from unitac_jax.data.episode import EpisodeMeta

    env, expert, batch, profiles = program.env, program.expert, program.num_episodes, program.profiles
    if args.task != env.task.name:
        raise SystemExit(f"--data.tasks={args.task} but the program was built for {env.task.name!r}")
    if tuple(profiles) != tuple(args.profiles):
        raise SystemExit(f"program profiles {profiles} do not match the --data episode counts' {args.profiles}")
    out_dir = Path(args.out)
    out_dir.mkdir(parents=True, exist_ok=True)
    scene_xml = env.spec.to_xml()
    key = jax.random.PRNGKey(args.seed)
    acc = normstats.NormStatsAccumulator()
    hist: dict = {}
    outcome = {p: [0, 0] for p in profiles}  # successes, episodes
    t_sim = t_write = 0.0
    t_start = time.perf_counter()
    done = 0
    bar = tqdm(total=args.episodes, unit="ep", desc=f"synth {args.task}")
    own_pool = pool is None and args.workers > 1 and not args.no_mcap
    if (own_pool or pool is not None) and any(out_dir.glob("*.mcap")):
        raise SystemExit(f"--workers > 1 writes into a new directory only; {out_dir} already holds episodes")
    if own_pool:
        pool = mcap.writer_pool(args.workers)

    def launch(first: int):
        """Dispatch the batch of episodes first.. (JAX runs it asynchronously; the first call compiles)."""
        nonlocal t_sim
        t0 = time.perf_counter()
        which_all = synth_lib.profile_assignment(first + np.arange(batch), args.episodes, args.perturbed)
        device_out = program(key, first, which_all)
        t_sim += time.perf_counter() - t0
        return first, which_all, device_out

    # Double-buffered: batch i+1 is dispatched before batch i is copied to the host, so the device computes
    # it while the host copies, summarises and hands batch i to the writers; at most two batches wait in
    # the writer pool (each in a shared-memory file of `arena`, or as pickled copies, until written).
    in_flight = launch(0)
    written: list[tuple] = []  # (futures, SharedBatch or None) of each batch the pool is writing
    arena = shared_batch.SharedArena() if pool is not None else None  # reused /dev/shm files for the hand-over
    handover = {"shared memory": 0, "pickled": 0}  # how batches reached the writer processes

    # The writers compute the tactile statistics of the episodes they write (every gel pixel: most of the
    # parent's per-episode work otherwise); the parent merges them in episode order, so the result does not
    # depend on which worker wrote what.
    worker_stats = ("tactile",) if pool is not None and not args.no_mcap else ()

    def finish(entry) -> None:
        futures, shared = entry
        try:
            for f in futures:
                _, stats = f.result()
                for name, field_stats in stats.items():
                    acc.add_field_stats(name, field_stats)
        finally:
            if shared is not None:
                shared.close()

    try:
        while in_flight is not None:
            first, which_all, device_out = in_flight
            n = min(batch, args.episodes - first)
            in_flight = launch(first + n) if first + n < args.episodes else None  # queued behind this batch
            t0 = time.perf_counter()
            out = synth_lib.to_host(device_out)  # the copy overlaps the next batch's compute
            t_sim += time.perf_counter() - t0
            del device_out
            t1 = time.perf_counter()
            host = jax.tree.map(lambda a: a[:n], out)
            which = which_all[:n]
            success = np.asarray(host.success)
            for k, p in enumerate(profiles):
                outcome[p][0] += int(success[which == k].sum())
                outcome[p][1] += int((which == k).sum())
            hist = merge_histograms(hist, label_histogram(host.batch))
            acc.add_batch(host.batch, skip=worker_stats)
            if not args.no_mcap:
                metas = [
                    EpisodeMeta(
                        task=args.task,
                        instruction=env.task.instruction,
                        seed=int(host.episode_index[i]),
                        success=bool(success[i]),
                        expert_success=bool(success[i]),
                        perturbation_profile=profiles[int(which[i])],
                        obs_spec=env.obs_spec,
                        scene_mjcf=scene_xml,
                        extra={
                            "source": "sim",
                            "key_seed": str(args.seed),
                            "expert": expert.name,
                            "ever_success": str(bool(host.ever_success[i])).lower(),
                            "domain_randomized": str(program.randomize).lower(),
                            "exploration": program.exploration.describe(),
                        },
                    )
                    for i in range(n)
                ]
                if pool is None:
                    mcap.write_episodes(out_dir, host.batch, metas, tactile_encoding=args.tactile_encoding)
                else:
                    while len(written) >= 2:  # back-pressure: host memory holds at most two batches in the pool
                        finish(written.pop(0))
                    entry = write_parallel(
                        pool, out_dir, host.batch, metas, first, args.tactile_encoding, arena, stats_fields=worker_stats
                    )
                    handover["shared memory" if entry[1] is not None else "pickled"] += 1
                    written.append(entry)
            t_write += time.perf_counter() - t1
            done += n
            bar.update(n)
        if pool is not None:
            t1 = time.perf_counter()
            while written:
                finish(written.pop(0))
            mcap.Dataset.reindex(out_dir)
            t_write += time.perf_counter() - t1
    finally:
        if own_pool:
            pool.shutdown(cancel_futures=bool(written))
        if arena is not None:  # also when interrupted or failed: nothing stays behind in /dev/shm
            arena.close()
    bar.close()
    acc.finalize().save(out_dir / "norm_stats.json")
    steps = hist["steps"]
    summary = {
        "task": args.task,
        "episodes": done,
        "steps": steps,
        "hours_of_demonstration": steps / env_hz() / 3600.0,
        "expert_success": {
            ("clean" if p == "clean" else "perturbed") + f" ({p})": {
                "success": s,
                "episodes": e,
                "rate": (s / e if e else None),
            }
            for p, (s, e) in outcome.items()
        },
        "labels": hist,
        # the device keeps synthesising while the host works, so the parts overlap and need not add up to wall
        "seconds": {
            "wall": round(time.perf_counter() - t_start, 2),
            "dispatch + waiting for synthesis (incl. first compile, host copy)": round(t_sim, 2),
            "labels, stats, mcap (incl. waiting for writers)": round(t_write, 2),
        },
        "tactile_encoding": None if args.no_mcap else args.tactile_encoding,
        # batches handed to the writer processes through /dev/shm or pickled through the pool's pipe
        "writer_handover": handover if pool is not None else None,
        "out": str(out_dir),
        "data": config_lib.to_dict(args.data),
        "env": list(args.env),
    }
    (out_dir / "synth_summary.json").write_text(json.dumps(summary, indent=1))
    _print_summary(summary)
    return summary


def write_parallel(
    pool,
    out_dir,
    batch,
    metas,
    first: int,
    tactile_encoding: str = "float32le",
    arena: Any = None,
    stats_fields: tuple[str, ...] = (),
) -> tuple[list, Any]:
    """Submit each episode of a host batch to a process pool as its own MCAP file (numbered from `first`).
    Each future gives (path, {field: normstats.RunningStats}) for the fields in `stats_fields`.

    Returns (futures, shared). With a `shared_batch.SharedArena` whose file system has room for the batch plus
    a margin, the batch is copied once into one of its shared files and the jobs carry only references
    (`shared` is that `SharedBatch`: close it once the futures are done, which gives the file back for the next
    batch). Otherwise `shared` is None and each episode is pickled through the pool's pipe. The caller
    rebuilds index.json when all are done."""
    from unitac_jax.data import episode as ep_lib
    from unitac_jax.data import mcap, normstats, shared_batch

    shared = None
    if arena is not None and (
        shared_batch.shm_free_bytes(arena.directory)
        >= arena.free_bytes_needed(shared_batch.nbytes(batch)) + SHM_MARGIN_BYTES
    ):
        shared = shared_batch.SharedBatch(batch, arena)
        episodes = shared.episodes()
    else:
        episodes = ep_lib.unstack_episodes(batch)
    try:
        summarise = functools.partial(normstats.fields_running_stats, names=tuple(stats_fields))
        futures = [
            pool.submit(
                mcap.write_job_with_summary,
                (
                    Path(out_dir) / mcap.EPISODE_FILE.format(first + i),
                    ep,
                    meta,
                    None,
                    "zstd",
                    tactile_encoding,
                    summarise,
                ),
            )
            for i, (ep, meta) in enumerate(zip(episodes, metas))
        ]
    except BaseException:
        if shared is not None:
            shared.close()
        raise
    return futures, shared


# Left free in /dev/shm beside a shared batch: tmpfs answers a write past its size with SIGBUS, not an error.
SHM_MARGIN_BYTES = 1 << 30


def main(argv=None) -> int:
    from unitac_jax.cli import run_cli

    return run_cli(_main, argv)


def _main(argv: list[str]) -> int:
    args = parse_args(argv)
    write_dataset(args, build_program(args))
    return 0


def env_hz() -> int:
    from unitac_jax.schema import CONTROL_HZ

    return CONTROL_HZ


def _print_summary(s: dict) -> None:
    print(
        f"task {s['task']}: {s['episodes']} episodes, {s['steps']} steps "
        f"({s['hours_of_demonstration']:.3f} h at 30 Hz) -> {s['out']}"
    )
    for cond, r in s["expert_success"].items():
        rate = "n/a" if r["rate"] is None else f"{100 * r['rate']:.1f}%"
        print(f"  expert success {cond}: {r['success']}/{r['episodes']} = {rate}")
    lab = s["labels"]
    total = max(lab["steps"], 1)
    for name in ("stage", "intensity_level", "slip_risk", "dominant", "visible"):
        parts = ", ".join(f"{k} {100 * v / total:.1f}%" for k, v in lab[name].items())
        print(f"  {name:16s} {parts}")
    print(
        f"  perturbed steps {100 * lab['perturbed'] / total:.1f}%, recovery steps {100 * lab['recovery'] / total:.1f}%"
    )
    wall = s["seconds"]["wall"]
    if wall > 0:
        rate = s["steps"] / wall
        print(
            f"  {rate:.0f} control steps/s = {rate * 60 / env_hz() / 3600:.3f} h of {env_hz()} Hz demonstration "
            f"per minute (wall, first compile included)"
        )
    print(f"  time: {s['seconds']}")


if __name__ == "__main__":
    raise SystemExit(main())
