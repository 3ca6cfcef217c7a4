"""The generic resumable training loop shared by every stage.

A stage supplies a pure, jitted ``step_fn(state, data, step) -> (state, metrics)`` whose batch is drawn on
device from ``data`` with a key folded from the step number; the loop owns checkpointing, metrics, the
progress bar and resume.  Because the batch depends only on (seed, step) and the whole train state
(params, optimiser state, rng) is checkpointed, a run killed and resumed from step s continues exactly as
the uninterrupted run would (tested bit-for-bit).
"""

from __future__ import annotations

import dataclasses
import os
import signal
import time
from typing import Any, Callable

import jax
import numpy as np

from unitac_jax.training.checkpoint import Checkpointer
from unitac_jax.training.metrics import MetricsLogger, Progress, plot_loss_curves


@dataclasses.dataclass(frozen=True)
class LoopConfig:
    steps: int
    log_every: int = 10
    checkpoint_every: int = 100
    keep_checkpoints: int = 2
    async_checkpoint: bool = True
    progress: bool = True


class _StopRequested:
    """SIGTERM/SIGINT → finish the current step, checkpoint, exit cleanly (nothing lost on interruption)."""

    def __init__(self):
        self.requested = False
        self._old = {}

    def __enter__(self):
        def handler(signum, frame):
            self.requested = True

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

    ``stop_after`` ends the loop early after that global step (used by the resume test to simulate a kill).
    """
    ckpt_dir = os.path.join(run_dir, "checkpoints", name)
    ckpt = Checkpointer(ckpt_dir, keep=cfg.keep_checkpoints, async_save=cfg.async_checkpoint)
    state = init_state()
    start = 0
    if resume and ckpt.latest_step() is not None:
        start, state = ckpt.restore_train_state(state)
        print(f"[{name}] resumed from step {start} ({ckpt_dir})")
    state, data = commit_to_device((state, data))
    logger = MetricsLogger(run_dir, name)
    bar = Progress(cfg.steps, desc=name, initial=start, disable=not cfg.progress)
    t_last, n_last = time.perf_counter(), start
    step = shown = start
    with _StopRequested() as stop:
        while step < cfg.steps:
            state, metrics = step_fn(state, data, np.int32(step))
            step += 1
            if step % cfg.log_every == 0 or step == cfg.steps:
                metrics = jax.device_get(metrics)
                now = time.perf_counter()
                metrics = dict(metrics, steps_per_s=(step - n_last) / max(now - t_last, 1e-9))
                t_last, n_last = now, step
                logger.log(step, metrics)
                bar.update(step - shown, {k: v for k, v in metrics.items() if "loss" in k})
                shown = step
            last = step == cfg.steps or stop.requested or (stop_after is not None and step >= stop_after)
            if step % cfg.checkpoint_every == 0 or last:
                ckpt.save(step, state, inference_params(state), norm_stats, config_dict, force=True)
            if last and step < cfg.steps:
                print(f"[{name}] stopped at step {step}; resume with --resume")
                break
    bar.close()
    ckpt.close()
    logger.close()
    if logger.writes and os.path.exists(logger.path):
        try:
            plot_loss_curves(logger.path, os.path.join(run_dir, f"loss_{name}.png"), title=f"{name} losses")
        except ValueError:
            pass
    return state, step
