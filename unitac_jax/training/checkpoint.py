"""Orbax checkpoints for training runs.

Each step directory holds four items:
  - ``train_state``: everything needed to continue bit-for-bit (params, optimiser state, step, rng, data cursor);
  - ``params``: the parameters an inference-only load takes alone (EMA params where EMA is on);
  - ``norm_stats`` and ``config``: JSON assets, so a checkpoint carries its own normalisation (openpi's habit).
Saves are asynchronous (training continues while the previous step is written) and keep the newest N.
Restoring into a model of another shape fails with a message naming the mismatched parameter.

Every step directory also gets ``checksums.json`` (sha256 of each file in it), written once its save has
completed; a restore verifies it first. A step that fails the check or cannot be read is passed over, with a
one-line warning, for the newest earlier step that can; a corrupt checkpoint is never trained on. A step
without checksums (written by older code, or by a process killed between the save and its checksums) is
read unverified.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import sys
import threading
from typing import Any, Callable

import jax
import numpy as np
import orbax.checkpoint as ocp


class CheckpointError(ValueError):
    """A checkpoint is missing, incomplete or does not fit the model it is restored into."""


class CheckpointMismatchError(CheckpointError):
    """A readable checkpoint written for another model: an earlier step of it would not fit either."""


CHECKSUMS = "checksums.json"
_HASH_CHUNK_BYTES = 1 << 20  # read files in pieces so a multi-gigabyte array file is never in memory whole


def _file_sha256(path: str) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(_HASH_CHUNK_BYTES), b""):
            h.update(chunk)
    return h.hexdigest()


def step_checksums(step_dir: str) -> dict[str, str]:
    """{relative path: sha256} of every file of a step directory but the checksums file itself."""
    out = {}
    for root, _, files in os.walk(step_dir):
        for name in files:
            path = os.path.join(root, name)
            rel = os.path.relpath(path, step_dir)
            if not rel.startswith(CHECKSUMS):  # itself, or its temporary file while it is being written
                out[rel] = _file_sha256(path)
    return dict(sorted(out.items()))


def verify_step(step_dir: str) -> str | None:
    """None when the step's files match its checksums.json (or it has none), else what differs."""
    path = os.path.join(step_dir, CHECKSUMS)
    if not os.path.exists(path):
        return None
    try:
        with open(path) as f:
            want = json.load(f)
    except (OSError, ValueError) as e:
        return f"unreadable {CHECKSUMS} ({e})"
    got = step_checksums(step_dir)
    missing = sorted(set(want) - set(got))
    if missing:
        return f"file {missing[0]} is missing"
    changed = sorted(k for k in want if want[k] != got[k])
    if changed:
        return f"file {changed[0]} does not match its checksum"
    return None


def _is_main_process() -> bool:
    return jax.process_index() == 0


def _keystr(path) -> str:
    return jax.tree_util.keystr(path, simple=True, separator="/")


def check_tree_compatible(expected: Any, stored_metadata: Any, what: str, directory: str) -> None:
    """Compare a target pytree's shapes with a checkpoint's stored metadata; raise naming the first mismatch."""
    exp = {_keystr(p): v for p, v in jax.tree_util.tree_leaves_with_path(expected)}
    got = {_keystr(p): v for p, v in jax.tree_util.tree_leaves_with_path(stored_metadata)}
    missing = sorted(set(exp) - set(got))
    unexpected = sorted(set(got) - set(exp))
    if missing or unexpected:
        parts = []
        if missing:
            parts.append(f"missing from checkpoint: {missing[:5]}{' …' if len(missing) > 5 else ''}")
        if unexpected:
            parts.append(f"not in the model: {unexpected[:5]}{' …' if len(unexpected) > 5 else ''}")
        raise CheckpointMismatchError(
            f"checkpoint {directory} ({what}) has a different parameter structure than the model: "
            + "; ".join(parts)
            + ". Was it written by another model config? Compare its config.json with yours."
        )
    for k in sorted(exp):
        es = tuple(np.shape(exp[k]))
        gs = tuple(getattr(got[k], "shape", np.shape(got[k])))
        if es != gs:
            raise CheckpointMismatchError(
                f"checkpoint {directory} ({what}): parameter {k!r} has shape {gs} in the checkpoint but {es} in "
                f"the model. The checkpoint was written by a model of another shape; use its config.json "
                f"(saved beside it) or a matching preset."
            )


class Checkpointer:
    def __init__(self, directory: str, keep: int = 3, async_save: bool = True, save_interval_steps: int = 1):
        self.directory = os.path.abspath(directory)
        options = ocp.CheckpointManagerOptions(
            max_to_keep=keep,
            save_interval_steps=save_interval_steps,
            enable_async_checkpointing=async_save,
            create=True,
        )
        self._mngr = ocp.CheckpointManager(
            self.directory,
            options=options,
            # Handlers named up front so that a fresh process (resume, inference-only load) can read metadata.
            item_handlers={
                "train_state": ocp.StandardCheckpointHandler(),
                "params": ocp.StandardCheckpointHandler(),
                "norm_stats": ocp.JsonCheckpointHandler(),
                "config": ocp.JsonCheckpointHandler(),
            },
        )
        self._unhashed: list[int] = []  # saved steps whose checksums are written once their save completes
        self._hashing: threading.Thread | None = None

    def latest_step(self) -> int | None:
        return self._mngr.latest_step()

    def all_steps(self) -> list[int]:
        return list(self._mngr.all_steps())

    def step_dir(self, step: int) -> str:
        return os.path.join(self.directory, str(step))

    def save(
        self, step: int, train_state: Any, params: Any, norm_stats: dict, config: dict, force: bool = False
    ) -> bool:
        # the previous step's save is complete once this one may start (Orbax waits for it too); its files are
        # hashed on a thread while this one is written, so training never waits on the hashing
        self._write_checksums(background=True)
        saved = self._mngr.save(
            step,
            args=ocp.args.Composite(
                train_state=ocp.args.StandardSave(train_state),
                params=ocp.args.StandardSave(params),
                norm_stats=ocp.args.JsonSave(norm_stats),
                config=ocp.args.JsonSave(config),
            ),
            force=force,
        )
        if saved:
            self._unhashed.append(step)
        return saved

    def _write_checksums(self, background: bool = False) -> None:
        """checksums.json for every completed save that has none yet (the files are final only then); with
        `background`, on a thread that the next call joins."""
        if self._hashing is not None:
            self._hashing.join()
            self._hashing = None
        if not self._unhashed:
            return
        self._mngr.wait_until_finished()
        steps, self._unhashed = self._unhashed, []
        if not _is_main_process():
            return
        if background:
            self._hashing = threading.Thread(target=self._hash_steps, args=(steps,), daemon=True)
            self._hashing.start()
        else:
            self._hash_steps(steps)

    def _hash_steps(self, steps: list[int]) -> None:
        for step in steps:
            d = self.step_dir(step)
            try:
                sums = step_checksums(d)
                tmp = os.path.join(d, CHECKSUMS + ".partial")
                with open(tmp, "w") as f:
                    json.dump(sums, f, indent=1)
                os.replace(tmp, os.path.join(d, CHECKSUMS))
            except FileNotFoundError:  # the keep-N cleanup of a later save removed the step meanwhile
                continue

    def wait(self) -> None:
        self._mngr.wait_until_finished()
        self._write_checksums()

    def close(self) -> None:
        self.wait()
        self._mngr.close()

    def _candidates(self, step: int | None) -> list[int]:
        """[step] when one is asked for, else every step, newest first."""
        self._write_checksums()
        if step is not None:
            if step not in self._mngr.all_steps():
                raise CheckpointError(f"no step {step} in {self.directory}; available: {self.all_steps()}")
            return [step]
        steps = sorted(self._mngr.all_steps(), reverse=True)
        if not steps:
            raise CheckpointError(f"no checkpoint in {self.directory}: nothing to resume from (run without --resume)")
        return steps

    def _restore_verified(self, step: int | None, read: Callable[[int], Any]) -> tuple[int, Any]:
        """(step, read(step)) of `step`, or of the newest step that passes its checksums and reads; a step that
        does not is named in a one-line warning, and an error names every step when none is good."""
        problems = []
        for s in self._candidates(step):
            try:
                bad = verify_step(self.step_dir(s))
                if bad is not None:
                    raise CheckpointError(bad)
                return s, read(s)
            except CheckpointMismatchError:
                raise
            except Exception as e:  # noqa: BLE001 - any failure to read a step (TensorStore, OSError, JSON) is
                # a damaged step, whatever the library raising it: the next older one may be whole
                reason = (str(e).strip().splitlines() or [type(e).__name__])[0]
                problems.append(f"step {s}: {reason}")
                if step is not None:
                    break
                print(
                    f"[checkpoint] warning: {self.step_dir(s)} is damaged ({reason}); trying an earlier step",
                    file=sys.stderr,
                )
        raise CheckpointError(
            f"no usable checkpoint in {self.directory} ({'; '.join(problems)}); delete the damaged "
            "step directories to start over from the newest good one, or the whole directory to "
            "train the stage from scratch"
        )

    def _set_aside_newer(self, step: int) -> None:
        """Move the (damaged) steps newer than `step` to <directory>.damaged/, so that training on from `step`
        can save those step numbers again; they stay there for inspection."""
        newer = [s for s in self.all_steps() if s > step]
        if not newer or not _is_main_process():
            return
        aside = self.directory + ".damaged"
        os.makedirs(aside, exist_ok=True)
        for s in newer:
            target = os.path.join(aside, str(s))
            if os.path.exists(target):
                shutil.rmtree(target)
            os.replace(self.step_dir(s), target)
        print(f"[checkpoint] moved damaged step(s) {newer} to {aside}", file=sys.stderr)
        self._mngr.reload()

    def _restore_item(self, step: int, name: str, target: Any) -> Any:
        meta = self._mngr.item_metadata(step)
        stored = meta[name] if name in meta else None
        if stored is None:
            raise CheckpointError(f"checkpoint {self.directory} step {step} has no item {name!r} (incomplete save?)")
        check_tree_compatible(target, stored, name, f"{self.directory} step {step}")
        abstract = jax.tree_util.tree_map(ocp.utils.to_shape_dtype_struct, target)
        out = self._mngr.restore(step, args=ocp.args.Composite(**{name: ocp.args.StandardRestore(abstract)}))
        return out[name]

    def restore_train_state(self, target: Any, step: int | None = None) -> tuple[int, Any]:
        """(step, train state) of `step` or the newest good step; damaged newer steps are set aside."""
        found, state = self._restore_verified(step, lambda s: self._restore_item(s, "train_state", target))
        if step is None:
            self._set_aside_newer(found)
        return found, state

    def restore_params(self, target: Any, step: int | None = None) -> Any:
        return self._restore_verified(step, lambda s: self._restore_item(s, "params", target))[1]

    def restore_assets(self, step: int | None = None) -> tuple[dict, dict]:
        def read(s):
            out = self._mngr.restore(
                s, args=ocp.args.Composite(norm_stats=ocp.args.JsonRestore(), config=ocp.args.JsonRestore())
            )
            return out["norm_stats"], out["config"]

        return self._restore_verified(step, read)[1]
