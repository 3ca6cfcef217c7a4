"""Orbax checkpoints for training runs.

Each step directory holds four items:
  - ``train_state``: everything needed to continue bit-for-bit (params, optimiser state, step, rng, data cursor);
  - ``params``: the parameters an inference-only load takes alone (EMA params where EMA is on);
  - ``norm_stats`` and ``config``: JSON assets, so a checkpoint carries its own normalisation (openpi's habit).
Saves are asynchronous (training continues while the previous step is written) and keep the newest N.
Restoring into a model of another shape fails with a message naming the mismatched parameter.
"""

from __future__ import annotations

import os
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp


class CheckpointError(ValueError):
    """A checkpoint is missing, incomplete or does not fit the model it is restored into."""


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
        raise CheckpointError(
            f"checkpoint {directory} ({what}) has a different parameter structure than the model: "
            + "; ".join(parts)
            + ". Was it written by another model config? Compare its config.json with yours."
        )
    for k in sorted(exp):
        es = tuple(np.shape(exp[k]))
        gs = tuple(getattr(got[k], "shape", np.shape(got[k])))
        if es != gs:
            raise CheckpointError(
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

    def latest_step(self) -> int | None:
        return self._mngr.latest_step()

    def all_steps(self) -> list[int]:
        return list(self._mngr.all_steps())

    def save(self, step: int, train_state: Any, params: Any, norm_stats: dict, config: dict, force: bool = False) -> bool:
        return self._mngr.save(
            step,
            args=ocp.args.Composite(
                train_state=ocp.args.StandardSave(train_state),
                params=ocp.args.StandardSave(params),
                norm_stats=ocp.args.JsonSave(norm_stats),
                config=ocp.args.JsonSave(config),
            ),
            force=force,
        )

    def wait(self) -> None:
        self._mngr.wait_until_finished()

    def close(self) -> None:
        self._mngr.wait_until_finished()
        self._mngr.close()

    def _step_or_latest(self, step: int | None) -> int:
        step = self.latest_step() if step is None else step
        if step is None:
            raise CheckpointError(f"no checkpoint in {self.directory}: nothing to resume from (run without --resume)")
        if step not in self._mngr.all_steps():
            raise CheckpointError(f"no step {step} in {self.directory}; available: {self.all_steps()}")
        return step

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
        step = self._step_or_latest(step)
        return step, self._restore_item(step, "train_state", target)

    def restore_params(self, target: Any, step: int | None = None) -> Any:
        step = self._step_or_latest(step)
        return self._restore_item(step, "params", target)

    def restore_assets(self, step: int | None = None) -> tuple[dict, dict]:
        step = self._step_or_latest(step)
        out = self._mngr.restore(
            step, args=ocp.args.Composite(norm_stats=ocp.args.JsonRestore(), config=ocp.args.JsonRestore())
        )
        return out["norm_stats"], out["config"]
