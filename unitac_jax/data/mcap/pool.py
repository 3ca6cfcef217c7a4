"""Processes that write episode files in parallel, and the jobs they run."""

from __future__ import annotations

import os
from typing import Any

from unitac_jax.data.mcap.writer import write_episode
from unitac_jax.data.shared_batch import SharedEpisode

_WRITER_ENV = {"JAX_PLATFORMS": "cpu", "XLA_PYTHON_CLIENT_PREALLOCATE": "false"}


def writer_pool(workers: int) -> Any:
    """A process pool for `write_episodes(executor=...)`; spawned, not forked (the parent may hold JAX's threads).

    Its processes are started with JAX_PLATFORMS=cpu: they only encode numpy arrays, but their imports pull in
    jax, and a JAX process on a GPU host preallocates most of the GPU's memory at its first array, so a dozen
    writers beside the synthesis program would run the GPU out of memory. The parent's own JAX is already
    initialised and keeps its device."""
    import concurrent.futures
    import multiprocessing

    class CpuOnlyWriterPool(concurrent.futures.ProcessPoolExecutor):
        def submit(self, *args, **kwargs):  # workers are spawned inside submit: give them the CPU-only env
            saved = {k: os.environ.get(k) for k in _WRITER_ENV}
            os.environ.update(_WRITER_ENV)
            try:
                return super().submit(*args, **kwargs)
            finally:
                for k, v in saved.items():
                    if v is None:
                        os.environ.pop(k, None)
                    else:
                        os.environ[k] = v

    return CpuOnlyWriterPool(workers, mp_context=multiprocessing.get_context("spawn"))


def write_job(job: tuple) -> str:
    """A pool job: the episode comes as arrays or as a `shared_batch.SharedEpisode` to read in place."""
    path, episode, meta, tcot, compression, tactile_encoding = job
    if isinstance(episode, SharedEpisode):
        episode = episode.load()
    return str(
        write_episode(path, episode, meta, tcot=tcot, compression=compression, tactile_encoding=tactile_encoding)
    )


def write_job_with_summary(job: tuple) -> tuple[str, Any]:
    """A pool job as `write_job`, whose tuple ends in one more element, `summarise`: a picklable function of the
    episode, computed in the worker from the arrays in hand, whose result comes back with the path (for
    statistics of every gel pixel, too costly for the parent at synthesis rates). Returns (path, result)."""
    *write_args, summarise = job
    path, episode, meta, tcot, compression, tactile_encoding = write_args
    if isinstance(episode, SharedEpisode):
        episode = episode.load()
    summary = summarise(episode)
    return write_job((path, episode, meta, tcot, compression, tactile_encoding)), summary
