"""A host EpisodeBatch in a shared-memory file, so that MCAP writer processes read their episodes in place.

Handing episodes to a process pool pickles each one and sends it through the pool's single call pipe. That
pipe is one stream whatever the number of workers, and its rate alone would hold the synthesis CLI below the
rate that 100 h of demonstrations in 10 minutes need (docs/DATASET.md, Throughput). Here the parent
copies the batch once into a file in /dev/shm (tmpfs: memory, not disk) and each job carries only a small
`SharedEpisode` reference; the worker maps the file read-only and writes views of its episode. Files are
reused batch after batch (`SharedArena`) because a fresh tmpfs page costs a fault and zeroing on first
touch: 2.4-3.2 ms per episode warm against 10-12 ms for the first batch, on the same VM.

A batch's file goes back to its arena when the batch is written (`SharedBatch.close`), and `SharedArena.close`
removes the arena's files. A process killed hard leaves them behind; their names start with `unitac-synth-`.
"""

from __future__ import annotations

import dataclasses
import os
import tempfile
from pathlib import Path
from typing import Any

import jax
import numpy as np

from unitac_jax.data.episode import Episode, EpisodeBatch

SHM_DIR = Path("/dev/shm")
FILE_PREFIX = "unitac-synth-"
_ALIGN = 64  # every array starts on a cache line


@dataclasses.dataclass(frozen=True)
class SharedBatchRef:
    """What a worker needs to read episodes of a shared batch: small and cheap to pickle."""

    path: str
    treedef: Any  # of one Episode's leaves
    layout: tuple[tuple[int, tuple[int, ...], str], ...]  # per leaf: byte offset, shape [N, T, ...], dtype
    lengths: tuple[int, ...]

    def episode(self, i: int) -> Episode:
        """Episode i, cut to its valid length, as read-only numpy views of the shared file."""
        if not 0 <= i < len(self.lengths):
            raise IndexError(f"episode {i} of a shared batch of {len(self.lengths)}")
        buf = _mapped(self.path, i)
        n = self.lengths[i]
        leaves = []
        for offset, shape, dtype in self.layout:
            count = int(np.prod(shape))
            arr = np.ndarray(shape, np.dtype(dtype), buffer=buf, offset=offset) if count else np.zeros(shape, dtype)
            leaves.append(arr[i, :n])
        return jax.tree.unflatten(self.treedef, leaves)


# A writer process keeps its read-only mapping of each arena file across jobs: mapping 4.5 MB of an episode
# afresh costs ~1100 page faults per job. Keyed by path and size (an arena file grows in place for a bigger
# batch); the mappings of removed files are dropped at the next new mapping.
_READ_MAPS: dict[str, tuple[int, np.memmap]] = {}


def _mapped(path: str, i: int) -> np.memmap:
    try:
        size = os.stat(path).st_size
    except FileNotFoundError:
        _READ_MAPS.pop(path, None)
        raise FileNotFoundError(
            f"{path}: the shared batch was removed before episode {i} was read "
            "(its SharedBatch was closed while writers still needed it)"
        ) from None
    cached = _READ_MAPS.get(path)
    if cached is None or cached[0] != size:
        for stale in [p for p in _READ_MAPS if p != path and not os.path.exists(p)]:  # a closed arena's files:
            del _READ_MAPS[stale]  # unmapping lets tmpfs free their pages
        _READ_MAPS[path] = (size, np.memmap(path, mode="r", dtype=np.uint8))
    return _READ_MAPS[path][1]


@dataclasses.dataclass(frozen=True)
class SharedEpisode:
    """Episode `index` of a shared batch: what a writer job carries instead of the episode's arrays."""

    ref: SharedBatchRef
    index: int

    def load(self) -> Episode:
        return self.ref.episode(self.index)


def _aligned(n: int) -> int:
    return -(-n // _ALIGN) * _ALIGN


def nbytes(batch: EpisodeBatch) -> int:
    """Bytes a shared copy of `batch` takes (its arrays, aligned)."""
    return sum(_aligned(np.asarray(a).nbytes) for a in jax.tree.leaves(batch.episodes))


def shm_free_bytes(directory: Path = SHM_DIR) -> int:
    """Free bytes of the shared-memory file system (0 when there is none)."""
    try:
        st = os.statvfs(directory)
    except OSError:
        return 0
    return st.f_bavail * st.f_frsize


class SharedArena:
    """Reusable shared files for successive batches: a fresh tmpfs page costs a page fault and zeroing on first
    write (0.9 s for 570 MB on the dev VM, against 0.05 s to rewrite warm pages), so a batch's file goes back
    here when its episodes are written and the next batch is copied into it. `close()` removes every file."""

    def __init__(self, directory: Path | None = None):
        self.directory = Path(SHM_DIR if directory is None else directory)
        self._free: list[tuple[str, int]] = []  # (path, size) of files no batch uses now
        self._all: set[str] = set()
        self._maps: dict[str, np.memmap] = {}  # kept mapped: remapping costs a page fault per 4 KB on each batch

    def buffer(self, path: str, size: int) -> np.memmap:
        m = self._maps.get(path)
        if m is None or m.shape[0] != size:
            m = self._maps[path] = np.memmap(path, mode="r+", dtype=np.uint8, shape=(size,))
        return m

    def take(self, size: int) -> tuple[str, int]:
        """A file of at least `size` bytes: the smallest free one that fits, else the largest grown, else new."""
        fits = sorted((s, p) for p, s in self._free if s >= size)
        if fits:
            s, p = fits[0]
            self._free.remove((p, s))
            return p, s
        if self._free:  # grow the largest free file rather than add one
            largest = max(self._free, key=lambda e: e[1])
            self._free.remove(largest)
            p = largest[0]
        else:
            fd, p = tempfile.mkstemp(prefix=FILE_PREFIX, suffix=".bin", dir=self.directory)
            os.close(fd)
            self._all.add(p)
        os.truncate(p, size)
        return p, size

    def give_back(self, path: str, size: int) -> None:
        if path in self._all:
            self._free.append((path, size))

    def free_bytes_needed(self, size: int) -> int:
        """Bytes of the file system a batch of `size` bytes would newly take (0 if a free file fits)."""
        fits = [s for _, s in self._free if s >= size]
        if fits:
            return 0
        return size - max((s for _, s in self._free), default=0)

    def close(self) -> None:
        self._maps.clear()
        for p in self._all:
            try:
                os.remove(p)
            except FileNotFoundError:
                pass
        self._all.clear()
        self._free.clear()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


class SharedBatch:
    """One host batch in a file of `arena`; `ref` (or `episodes()`) goes to the workers. `close()` gives the file
    back to the arena for the next batch: call it only once every worker has read its episode."""

    def __init__(self, batch: EpisodeBatch, arena: SharedArena):
        leaves, treedef = jax.tree.flatten(batch.episodes)
        leaves = [np.asarray(a) for a in leaves]
        layout, offset = [], 0
        for a in leaves:
            layout.append((offset, tuple(a.shape), a.dtype.str))
            offset += _aligned(a.nbytes)
        self.arena = arena
        self.path, self.size = arena.take(max(offset, 1))
        try:
            buf = arena.buffer(self.path, self.size)
            for (off, shape, dtype), a in zip(layout, leaves):
                if a.size:
                    np.ndarray(shape, np.dtype(dtype), buffer=buf, offset=off)[...] = a
        except BaseException:
            self.close()
            raise
        self.ref = SharedBatchRef(
            path=self.path,
            treedef=treedef,
            layout=tuple(layout),
            lengths=tuple(int(n) for n in np.asarray(batch.length)),
        )

    def episodes(self) -> list[SharedEpisode]:
        return [SharedEpisode(self.ref, i) for i in range(len(self.ref.lengths))]

    def close(self) -> None:
        if self.path is not None:
            self.arena.give_back(self.path, self.size)
            self.path = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
