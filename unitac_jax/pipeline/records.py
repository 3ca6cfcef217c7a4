"""The synth stage's durable per-task records and the episode metadata the later stages read.

A task's synthesised episodes are durable once its record `synth/<task>.json` exists: in the MCAP dataset
(data/, listed in its index.json) when --data.write_mcap, else in `synth/<task>.npz`. An interrupted synth
stage resumes at the first task without a record; files a killed MCAP write left behind are removed.
"""

from __future__ import annotations

import os

import numpy as np

from unitac_jax.data import episode as episode_lib

CLEAN = "clean"  # the perturbation profile of a clean demonstration


def task_record_path(run, task: str) -> str:
    return run.path("synth", f"{task}.json")


def save_task_npz(path: str, batch: episode_lib.EpisodeBatch) -> None:
    flat = episode_lib.to_flat(batch.episodes)
    with open(path + ".tmp", "wb") as f:
        np.savez(f, __length__=np.asarray(batch.length), **{f"f:{k}": np.asarray(v) for k, v in flat.items()})
    os.replace(path + ".tmp", path)


def load_task_npz(path: str) -> episode_lib.EpisodeBatch:
    try:
        with np.load(path) as z:
            fields = {k[2:]: z[k] for k in z.files if k.startswith("f:")}
            length = z["__length__"]
    except (OSError, ValueError, KeyError) as e:
        raise RuntimeError(
            f"{path}: cannot read the synthesised episodes ({e}); delete it and its .json record "
            "beside it, then rerun with --resume to synthesise that task again"
        ) from None
    return episode_lib.EpisodeBatch(episodes=episode_lib.from_flat(fields), length=length)


def retried_episodes(metas) -> np.ndarray:
    """bool [N]: the episodes kept from after an executor's deviation (their metadata's
    demonstrated_from_step > 0, written by the synth stage and carried through MCAP), whose first rows are
    the expert's retry. An MCAP dataset recorded elsewhere has no such key: none retried."""
    return np.array([int(m.extra.get("demonstrated_from_step", "0")) > 0 for m in metas], bool)


def assemble(batches, task_index, metas, pad: bool = True):
    """StageContext.data from per-source (EpisodeBatch, task index [n], metas): one padded batch of every
    episode, or with `pad=False` the batches as they are (`EpisodeBuckets`: DAgger's short segments beside
    the demonstrations, each padded only to its own length)."""
    if pad:
        batch = episode_lib.stack_episodes([e for b in batches for e in episode_lib.unstack_episodes(b)])
    else:
        batch = episode_lib.EpisodeBuckets(tuple(b for src in batches for b in episode_lib.as_batches(src)))
    clean = np.array([m.perturbation_profile == CLEAN for m in metas], bool)
    return batch, np.concatenate(task_index), clean, metas


def load_recorded_task(run, task: str, record: dict):
    """(EpisodeBatch, metas) of a task synthesised by an earlier, interrupted run of the stage."""
    metas = [episode_lib.EpisodeMeta.from_strings(m, where=f"{task_record_path(run, task)}") for m in record["metas"]]
    if record["store"] == "npz":
        return load_task_npz(run.path("synth", f"{task}.npz")), metas
    from unitac_jax.data.mcap import Dataset

    ds = Dataset(run.path("data"))
    eps = [ds.read(i)[0] for i in ds.select(lambda e: e.task == task)]
    if len(eps) != len(metas):
        raise RuntimeError(
            f"{run.path('data')}: {len(eps)} episodes of {task} in the dataset, its record "
            f"{task_record_path(run, task)} says {len(metas)}; delete the record to synthesise "
            "the task again"
        )
    return episode_lib.stack_episodes(eps), metas


def dagger_rounds(run, tasks) -> tuple[list, list, list]:
    """The episodes of `tasks` of every DAgger round recorded in the run (`dagger/round_<r>.json` beside the
    MCAP dataset `dagger/round_<r>/`, pipeline/dagger.py): (EpisodeBatch per round, task index per round, metas)."""
    from unitac_jax.data.mcap import Dataset

    batches, task_index, metas = [], [], []
    r = 0
    while os.path.exists(run.path("dagger", f"round_{r}.json")):
        ds = Dataset(run.path("dagger", f"round_{r}"))
        eps, ms = [], []
        for ep, meta in ds.iter_episodes():
            if meta.task in tasks:
                eps.append(ep)
                ms.append(meta)
        if eps:
            batches.append(episode_lib.stack_episodes(eps))
            task_index.append(np.array([tasks.index(m.task) for m in ms], np.int32))
            metas.extend(ms)
        r += 1
    return batches, task_index, metas
