"""A content-addressed cache of synthesised episodes, so the variants and seeds of a study train on one
synthesis per data configuration (`--data.cache_dir`; empty: off).

One entry per task, `<cache_dir>/<key>/`, where the key hashes everything that decides the task's episodes:
the task and its place in `--data.tasks` (its synthesis key is folded from it), the synthesis seed, the data
config's fields that change the episodes (counts, profile, episode steps, image and tactile sizes,
exploration, keep_failed_episodes, the task's expert/executor/task params), and the code version (the source
of unitac_jax/sim, the experts, the synthesis and labelling code, the schema; the mujoco, mujoco-mjx, jax and
jaxlib versions; the backend, since GPU and CPU programs do not give bit-equal episodes). Fields that only say
how a run reads or keeps data (source, mcap_dir, write_mcap, cache_dir) are not part of it.

An entry holds `key.json` (the key, what it was hashed from, the sha256 of every file), `record.json` (the
task's synth summary and episode metadata), `episodes.npz` and, when the synthesising run wrote MCAP,
`mcap/` (its episode files). It is written in a temporary directory and renamed into place, so an interrupted
synthesis leaves no half entry; a lock file per key makes concurrent runs (a study's variants) wait for the
first one's synthesis instead of repeating it. Before use an entry is checked: its recorded key must be its
name and the hash of its recorded material, and every file must have its recorded hash. One that fails is
refused with a message naming the entry, never used.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import os
import shutil
import tempfile
from importlib import metadata
from pathlib import Path

import jax

from unitac_jax.training.config import DataConfig

CACHE_FORMAT = 1
KEY_FILE = "key.json"
RECORD_FILE = "record.json"
EPISODES_FILE = "episodes.npz"
MCAP_DIR = "mcap"

# The DataConfig fields that say how a run reads or keeps its data, not which episodes are synthesised; and
# data.seed, whose effect is the synthesis seed the key holds.
NOT_IN_KEY = ("source", "mcap_dir", "write_mcap", "cache_dir", "seed")
# Per-task mappings: only the entry of the task at hand goes into its key.
PER_TASK = ("expert_params", "executor_params", "task_params")

_PACKAGE = Path(__file__).resolve().parent.parent
# The source that decides a synthesised episode: the simulator, the experts, the synthesis program and its
# labels, the episode layout, the schema's constants, and how the pipeline builds the env and expert.
CODE_PATHS = (
    "sim",
    "data/experts",
    "data/synth.py",
    "data/sharded_synth.py",
    "data/labels.py",
    "data/exploration.py",
    "data/episode.py",
    "schema.py",
    "pipeline/task_setup.py",
    "pipeline/synthesis.py",
)
PACKAGES = ("mujoco", "mujoco-mjx", "jax", "jaxlib")


class CacheError(RuntimeError):
    """A cache entry that does not match its recorded key or content."""


def code_version() -> dict:
    """{"source": sha256 of the synthesis source files, "packages": {name: version}}."""
    h = hashlib.sha256()
    files = []
    for rel in CODE_PATHS:
        p = _PACKAGE / rel
        files += sorted(p.rglob("*.py")) if p.is_dir() else [p]
    for f in files:
        h.update(str(f.relative_to(_PACKAGE)).encode() + b"\0" + f.read_bytes() + b"\0")
    versions = {}
    for name in PACKAGES:
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            versions[name] = None
    return {"source": h.hexdigest(), "packages": versions}


def key_material(data: DataConfig, task: str, task_index: int, seed: int, code: dict | None = None) -> dict:
    """What a task's cache key hashes (JSON-able); `seed`: the synthesis seed (`synthesis.synth_seed`)."""
    fields = {}
    for f in dataclasses.fields(data):
        if f.name in NOT_IN_KEY or f.name == "tasks":
            continue
        value = getattr(data, f.name)
        if f.name in PER_TASK:
            value = dict(value.get(task, {}))
        fields[f.name] = value
    return {
        "format": CACHE_FORMAT,
        "task": task,
        "task_index": int(task_index),
        "seed": int(seed),
        "data": json.loads(json.dumps(fields, default=list, sort_keys=True)),
        "code": code if code is not None else code_version(),
        "backend": jax.default_backend(),
    }


def key_of(material: dict) -> str:
    return hashlib.sha256(json.dumps(material, sort_keys=True).encode()).hexdigest()[:32]


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 22), b""):
            h.update(block)
    return h.hexdigest()


def _content(entry: Path) -> dict[str, str]:
    return {
        str(p.relative_to(entry)): _sha256(p) for p in sorted(entry.rglob("*")) if p.is_file() and p.name != KEY_FILE
    }


class DataCache:
    """The per-task entries under one directory."""

    def __init__(self, directory: str | os.PathLike):
        self.dir = Path(directory).resolve()

    def entry(self, key: str) -> Path:
        return self.dir / key

    @contextlib.contextmanager
    def locked(self, key: str):
        """Hold `key`'s lock: a second run asking for the same entry waits until the first has written it."""
        import fcntl

        self.dir.mkdir(parents=True, exist_ok=True)
        with open(self.dir / f"{key}.lock", "w") as f:
            fcntl.flock(f, fcntl.LOCK_EX)
            try:
                yield
            finally:
                fcntl.flock(f, fcntl.LOCK_UN)

    def lookup(self, key: str, material: dict) -> Path | None:
        """The checked entry of `key`, or None when there is none; CacheError when it fails a check."""
        entry = self.entry(key)
        if not entry.is_dir():
            return None
        fix = f"delete {entry} to synthesise it again"
        try:
            recorded = json.loads((entry / KEY_FILE).read_text())
        except (OSError, json.JSONDecodeError) as e:
            raise CacheError(f"{entry}: unreadable {KEY_FILE} ({e}); {fix}") from None
        if recorded.get("key") != key or key_of(recorded.get("material", {})) != key:
            raise CacheError(
                f"{entry}: its recorded key {recorded.get('key')!r} disagrees with its name or with what it "
                f"records having been hashed from; the entry was altered or copied under another name; {fix}"
            )
        if recorded["material"] != material:
            raise CacheError(f"{entry}: recorded for another data config or code version than its key says; {fix}")
        content = _content(entry)
        if content != recorded.get("files"):
            changed = sorted(
                set(content) ^ set(recorded.get("files", {}))
                | {k for k in content if recorded.get("files", {}).get(k) not in (None, content[k])}
            )
            raise CacheError(f"{entry}: its files differ from those recorded ({', '.join(changed[:4])}); {fix}")
        return entry

    def write(self, key: str, material: dict, fill) -> Path:
        """Create `key`'s entry: `fill(tmp_dir)` writes its files into a temporary directory, which is renamed
        into place once its key.json is written (an interrupted fill leaves only a temporary directory)."""
        self.dir.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{key}.", dir=self.dir))
        try:
            fill(tmp)
            record = {"key": key, "material": material, "files": _content(tmp)}
            (tmp / KEY_FILE).write_text(json.dumps(record, indent=1, sort_keys=True))
            os.rename(tmp, self.entry(key))
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        return self.entry(key)


def link_or_copy(src: Path, dst: Path) -> None:
    """Hard-link `src` to `dst` (no copy on the same filesystem), else copy it; `dst` is replaced."""
    dst.parent.mkdir(parents=True, exist_ok=True)
    tmp = dst.with_name(dst.name + ".partial")
    if tmp.exists():
        tmp.unlink()
    try:
        os.link(src, tmp)
    except OSError:
        shutil.copyfile(src, tmp)
    os.replace(tmp, dst)
