"""A dataset: a directory of episode files plus index.json; write a batch of episodes into one, list and read it."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Callable, Iterator, Sequence

from unitac_jax.data import episode as ep_lib
from unitac_jax.data.episode import Episode, EpisodeBatch, EpisodeError, EpisodeMeta
from unitac_jax.data.mcap.index import DatasetEntry, entry_of, load_index, write_index
from unitac_jax.data.mcap.layout import EPISODE_FILE, INDEX_FILE, DatasetError
from unitac_jax.data.mcap.pool import write_job
from unitac_jax.data.mcap.reader import read_episode


def write_episodes(
    directory: str | os.PathLike,
    batch: EpisodeBatch | Sequence[Episode],
    metas: Sequence[EpisodeMeta],
    *,
    tcot: Sequence[Sequence[str]] | None = None,
    compression: str = "zstd",
    executor: Any = None,
    tactile_encoding: str = "float32le",
) -> list[Path]:
    """Write each episode of a (padded) batch to its own file `episode_NNNNNN.mcap` and update index.json.

    Numbering continues after the episodes already in the directory's index. Encoding and compression
    are CPU-bound Python, one core per file: pass `executor` (e.g. `writer_pool(n)`, kept open across
    batches, since each spawned worker pays a few seconds of imports once) to write files in parallel.
    """
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    episodes = (
        ep_lib.unstack_episodes(batch) if isinstance(batch, EpisodeBatch) else [ep_lib.to_numpy(e) for e in batch]
    )
    if len(metas) != len(episodes):
        raise EpisodeError(f"write_episodes: {len(episodes)} episodes but {len(metas)} metadata entries")
    if tcot is not None and len(tcot) != len(episodes):
        raise EpisodeError(f"write_episodes: {len(episodes)} episodes but {len(tcot)} T-CoT text lists")
    entries = load_index(directory) if (directory / INDEX_FILE).exists() else []
    numbers = [int(Path(e.file).stem.split("_")[-1]) for e in entries if Path(e.file).stem.split("_")[-1].isdigit()]
    start = 1 + max(numbers, default=-1)
    jobs = [
        (
            directory / EPISODE_FILE.format(start + i),
            episode,
            meta,
            None if tcot is None else tcot[i],
            compression,
            tactile_encoding,
        )
        for i, (episode, meta) in enumerate(zip(episodes, metas))
    ]
    if executor is not None:
        paths = [Path(p) for p in executor.map(write_job, jobs)]
    else:
        paths = [Path(write_job(job)) for job in jobs]
    entries += [entry_of(directory, p) for p in paths]
    write_index(directory, entries)
    return paths


class Dataset:
    """A directory of episode files; lists them from index.json (or by scanning, if there is none)."""

    def __init__(self, directory: str | os.PathLike):
        self.directory = Path(directory)
        if not self.directory.is_dir():
            raise DatasetError(self.directory, None, "dataset directory does not exist")
        if (self.directory / INDEX_FILE).exists():
            self.entries = load_index(self.directory)
            for e in self.entries:
                if not (self.directory / e.file).exists():
                    raise DatasetError(
                        self.directory / e.file,
                        None,
                        f"listed in {INDEX_FILE} but missing; rebuild with Dataset.reindex",
                    )
        else:
            self.entries = [entry_of(self.directory, p) for p in sorted(self.directory.glob("*.mcap"))]

    @staticmethod
    def reindex(directory: str | os.PathLike) -> "Dataset":
        directory = Path(directory)
        write_index(directory, [entry_of(directory, p) for p in sorted(directory.glob("*.mcap"))])
        return Dataset(directory)

    def __len__(self) -> int:
        return len(self.entries)

    def path(self, i: int) -> Path:
        return self.directory / self.entries[i].file

    @property
    def paths(self) -> list[Path]:
        return [self.path(i) for i in range(len(self))]

    @property
    def total_steps(self) -> int:
        return sum(e.num_steps for e in self.entries)

    def __getitem__(self, i: int) -> tuple[Episode, EpisodeMeta]:
        return read_episode(self.path(i))

    def read(self, i: int, **kwargs: Any) -> tuple[Episode, EpisodeMeta]:
        return read_episode(self.path(i), **kwargs)

    def iter_episodes(self, **kwargs: Any) -> Iterator[tuple[Episode, EpisodeMeta]]:
        for i in range(len(self)):
            yield self.read(i, **kwargs)

    def select(self, predicate: Callable[[DatasetEntry], bool]) -> list[int]:
        return [i for i, e in enumerate(self.entries) if predicate(e)]
