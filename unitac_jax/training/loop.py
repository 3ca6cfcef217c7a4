"""The generic resumable training loop shared by every stage.

A stage supplies a pure, jitted ``step_fn(state, data, step) -> (state, metrics)`` whose batch is drawn on
device from ``data`` with a key folded from the step number; the loop owns checkpointing, metrics, the
progress bar and resume.  Because the batch depends only on (seed, step) and the whole train state
(params, optimiser state, rng) is checkpointed, a run killed and resumed from step s continues exactly as
the uninterrupted run would (tested bit-for-bit).

A stage never trains on, or saves, bad state: a non-finite loss at a log step, or a non-finite loss or train
state at a checkpoint, stops it with `NonFiniteError` before anything is saved (so its newest checkpoint is
the last good state), and a damaged checkpoint is passed over on resume (training/checkpoint.py). SIGTERM or
SIGINT finishes the current step, checkpoints and raises `StageInterrupted`, so the pipeline does not count
the stage as done and `--resume` continues it.
"""

from __future__ import annotations

import dataclasses
import os
import signal
import time
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

from unitac_jax.config import PositiveInt, check_fields
from unitac_jax.training.checkpoint import Checkpointer
from unitac_jax.training.metrics import MetricsLogger, Progress, plot_loss_curves


@dataclasses.dataclass(frozen=True)
class LoopConfig:
    steps: PositiveInt
    log_every: PositiveInt = 10
    checkpoint_every: PositiveInt = 100
    keep_checkpoints: PositiveInt = 2
    async_checkpoint: bool = True
    progress: bool = True

    def __post_init__(self):
        check_fields(self)  # a zero interval would divide by zero only after the stage's compile


class StageInterrupted(RuntimeError):
    """A stage stopped by SIGTERM / SIGINT after checkpointing `step`: not finished, `--resume` continues it.

    `exit_code` is the shell's for death by that signal (128 + signum: 130 for SIGINT, 143 for SIGTERM), so a
    scheduler that sent it sees the usual status (unitac_jax.cli)."""

    def __init__(self, stage: str, step: int, steps: int, signum: int):
        self.stage, self.step, self.signum = stage, step, signum
        self.exit_code = 128 + signum
        super().__init__(
            f"stopped at step {step} of {stage} ({step}/{steps}, {signal.Signals(signum).name}); resume with --resume"
        )


class NonFiniteError(RuntimeError):
    """A stage's loss or train state became NaN / inf: training on would only spread it, so the stage stops
    without checkpointing it."""

    def __init__(self, stage: str, step: int, what: str, last_saved: int | None):
        self.stage, self.step = stage, step
        if last_saved is not None:
            kept = (
                f"its newest checkpoint (step {last_saved}) is the last good state; lower --{stage}.optim.lr "
                "or check the data, and --resume --allow_config_change continues from it"
            )
        else:
            kept = f"no checkpoint was saved; lower --{stage}.optim.lr or check the data"
        super().__init__(f"[{stage}] {what} at step {step}: stopped, {kept}")


def _loss_keys(metrics: dict) -> list[str]:
    return sorted(k for k in metrics if "loss" in k)


@jax.jit
def _all_finite(tree: Any) -> jax.Array:
    """True when every floating-point leaf of `tree` is finite (one fused reduction, one scalar fetched)."""
    leaves = [x for x in jax.tree.leaves(tree) if jnp.issubdtype(x.dtype, jnp.inexact)]
    return jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in leaves])) if leaves else jnp.bool_(True)


class _StopRequested:
    """SIGTERM/SIGINT → finish the current step, checkpoint, raise StageInterrupted (nothing lost)."""

    def __init__(self):
        self.requested = False
        self.signum: int | None = None
        self._old = {}

    def __enter__(self):
        def handler(signum, frame):
            self.requested = True
            self.signum = signum

        for sig in (signal.SIGTERM, signal.SIGINT):
            try:
                self._old[sig] = signal.signal(sig, handler)
            except ValueError:  # not the main thread
                pass
        return self

    def __exit__(self, *exc):
        for sig, h in self._old.items():
            signal.signal(sig, h)


def commit_to_device(tree: Any) -> Any:
    """Uncommitted leaves (a fresh init's arrays, numpy) committed to the default device; committed ones
    (restored checkpoints, mesh-placed state) are left as they are.

    jit keys its cache on whether an argument is committed: a fresh init's arrays are not, the step's
    outputs are, so without this the first two steps compile the whole train step twice (measured: 2 × 55 s
    for the quickstart stage 1 on the 2-core CPU).
    """
    device = jax.devices()[0]

    def commit(x):
        if getattr(x, "committed", False):
            return x
        return jax.device_put(x, device)

    return jax.tree.map(commit, tree)


def run_stage(
    name: str,
    run_dir: str,
    cfg: LoopConfig,
    init_state: Callable[[], Any],
    step_fn: Callable[[Any, Any, Any], tuple[Any, dict]],
    data: Any,
    inference_params: Callable[[Any], Any],
    norm_stats: dict,
    config_dict: dict,
    resume: bool = True,
    stop_after: int | None = None,
) -> Any:
    """Train ``cfg.steps`` steps of one stage; return (final train state, last step reached).

    Raises `StageInterrupted` after checkpointing when SIGTERM / SIGINT arrives, `NonFiniteError` (saving
    nothing) when the loss or the state stops being finite. ``stop_after`` ends the loop early, returning
    normally, after that global step (the resume tests' simulated kill).
    """
    ckpt_dir = os.path.join(run_dir, "checkpoints", name)
    ckpt = Checkpointer(ckpt_dir, keep=cfg.keep_checkpoints, async_save=cfg.async_checkpoint)
    state = init_state()
    start = 0
    if resume and ckpt.latest_step() is not None:
        start, state = ckpt.restore_train_state(state)
        print(f"[{name}] resumed from step {start} ({ckpt_dir})")
    last_saved = start if start else None
    state, data = commit_to_device((state, data))
    # the rows a killed run logged after its newest checkpoint are logged again by this one
    logger = MetricsLogger(run_dir, name, truncate_after=start)
    bar = Progress(cfg.steps, desc=name, initial=start, disable=not cfg.progress)
    t_last, n_last = time.perf_counter(), start
    step = shown = start
    try:
        with _StopRequested() as stop:
            while step < cfg.steps:
                state, metrics = step_fn(state, data, np.int32(step))
                step += 1
                if step % cfg.log_every == 0 or step == cfg.steps:
                    metrics = jax.device_get(metrics)
                    bad = [k for k in _loss_keys(metrics) if not np.all(np.isfinite(metrics[k]))]
                    if bad:
                        raise NonFiniteError(
                            name, step, f"{bad[0]} is {float(np.asarray(metrics[bad[0]]))}", last_saved
                        )
                    now = time.perf_counter()
                    metrics = dict(metrics, steps_per_s=(step - n_last) / max(now - t_last, 1e-9))
                    t_last, n_last = now, step
                    logger.log(step, metrics)
                    bar.update(step - shown, {k: v for k, v in metrics.items() if "loss" in k})
                    shown = step
                last = step == cfg.steps or stop.requested or (stop_after is not None and step >= stop_after)
                if step % cfg.checkpoint_every == 0 or last:
                    # the loss of a step between log steps has not been looked at, and a finite loss can
                    # still leave NaN parameters behind (a NaN learning rate): check both before saving
                    if not bool(_all_finite((state, {k: metrics[k] for k in _loss_keys(metrics)}))):
                        raise NonFiniteError(name, step, "the loss or the train state is not finite", last_saved)
                    ckpt.save(step, state, inference_params(state), norm_stats, config_dict, force=True)
                    last_saved = step
                if stop.requested and step < cfg.steps:
                    raise StageInterrupted(name, step, cfg.steps, stop.signum)
                if last and step < cfg.steps:
                    print(f"[{name}] stopped at step {step}; resume with --resume")
                    break
    finally:
        bar.close()
        ckpt.close()
        logger.close()
    if logger.writes and os.path.exists(logger.path):
        try:
            plot_loss_curves(logger.path, os.path.join(run_dir, f"loss_{name}.png"), title=f"{name} losses")
        except ValueError:
            pass
    return state, step
