"""A dataset directory's index.json: one entry per episode file (task, steps, outcome, seed, size), read,
written atomically, rebuilt from the files, and pruned to a set of tasks."""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path
from typing import Sequence

from unitac_jax.data.episode import EpisodeMeta
from unitac_jax.data.mcap.layout import INDEX_FILE, INDEX_FORMAT, DatasetError
from unitac_jax.data.mcap.reader import describe


@dataclasses.dataclass(frozen=True)
class DatasetEntry:
    file: str  # relative to the dataset directory
    task: str
    num_steps: int
    duration_ns: int
    success: bool
    expert_success: bool
    perturbation_profile: str
    seed: int
    bytes: int


def entry_of(directory: Path, path: Path) -> DatasetEntry:
    info = describe(path)
    meta: EpisodeMeta = info["meta"]
    return DatasetEntry(
        file=str(path.relative_to(directory)),
        task=meta.task,
        num_steps=int(info["metadata"].get("num_steps", 0)),
        duration_ns=int(info["end_ns"] - info["start_ns"]) if info["start_ns"] is not None else 0,
        success=meta.success,
        expert_success=meta.expert_success,
        perturbation_profile=meta.perturbation_profile,
        seed=meta.seed,
        bytes=info["bytes"],
    )


def write_index(directory: Path, entries: Sequence[DatasetEntry]) -> None:
    tmp = directory / (INDEX_FILE + ".partial")
    tmp.write_text(json.dumps({"format": INDEX_FORMAT, "episodes": [dataclasses.asdict(e) for e in entries]}, indent=1))
    os.replace(tmp, directory / INDEX_FILE)


def load_index(directory: Path) -> list[DatasetEntry]:
    path = directory / INDEX_FILE
    try:
        data = json.loads(path.read_text())
        if data.get("format") != INDEX_FORMAT:
            raise DatasetError(path, None, f"index format {data.get('format')!r}, expected {INDEX_FORMAT!r}")
        return [DatasetEntry(**e) for e in data["episodes"]]
    except (json.JSONDecodeError, KeyError, TypeError) as e:
        raise DatasetError(
            path, None, f"unreadable dataset index ({e}); rebuild it with Dataset.reindex(directory)"
        ) from None


def prune_to_tasks(directory: str | os.PathLike, tasks: set[str] | frozenset[str]) -> int:
    """Keep only the indexed episode files of `tasks` in a dataset directory: delete every other `*.mcap`
    (those of other tasks, and files an interrupted `write_episodes` left unindexed) and rewrite the index.
    Returns the number of files removed."""
    directory = Path(directory)
    if not directory.is_dir():
        return 0
    index = directory / INDEX_FILE
    keep = [e for e in (load_index(directory) if index.exists() else []) if e.task in tasks]
    listed = {e.file for e in keep}
    removed = 0
    for path in directory.glob("*.mcap"):
        if str(path.relative_to(directory)) not in listed:
            path.unlink()
            removed += 1
    if keep:
        write_index(directory, keep)
    elif index.exists():
        index.unlink()
    return removed
