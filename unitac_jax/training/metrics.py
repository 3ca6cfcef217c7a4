"""Run observability: JSONL metrics, optional TensorBoard, a progress bar, loss-curve PNGs."""

from __future__ import annotations

import json
import math
import os
import time
from typing import Any, Mapping

import numpy as np


def _scalar(v: Any) -> float:
    return float(np.asarray(v))


class MetricsLogger:
    """Appends one JSON object per logged step to ``metrics_<stage>.jsonl``."""

    def __init__(
        self,
        run_dir: str,
        stage: str,
        tensorboard: bool = True,
        write: bool | None = None,
        truncate_after: int | None = None,
    ):
        """``write=None``: write only on process 0 of a multi-host run (the others log nothing).
        ``truncate_after=s``: first drop the rows of steps after s, which a run resumed from its step-s
        checkpoint logs again (so every step has one row)."""
        if write is None:
            from unitac_jax.training.distributed import is_main_process

            write = is_main_process()
        self.path = os.path.join(run_dir, f"metrics_{stage}.jsonl")
        self.stage = stage
        self.writes = write
        self._file = None
        self._tb = None
        if not write:
            return
        os.makedirs(run_dir, exist_ok=True)
        if truncate_after is not None and os.path.exists(self.path):
            _drop_rows_after(self.path, truncate_after)
        self._file = open(self.path, "a", buffering=1)
        if tensorboard:
            try:  # optional: only if the user has a writer installed
                from tensorboardX import SummaryWriter  # type: ignore

                self._tb = SummaryWriter(os.path.join(run_dir, "tb", stage))
            except ImportError:
                self._tb = None

    def log(self, step: int, metrics: Mapping[str, Any]) -> dict:
        row = {"stage": self.stage, "step": int(step), "time": time.time()}
        row.update({k: _scalar(v) for k, v in metrics.items()})
        if self._file is None:
            return row
        self._file.write(json.dumps(row) + "\n")
        if self._tb is not None:
            for k, v in row.items():
                if k not in ("stage", "step", "time"):
                    self._tb.add_scalar(k, v, step)
        return row

    def close(self) -> None:
        if self._file is not None:
            self._file.close()
        if self._tb is not None:
            self._tb.close()


def _drop_rows_after(path: str, step: int) -> None:
    """Rewrite a metrics file without its rows of steps after `step` (and any line a kill cut short)."""
    with open(path) as f:
        lines = [ln for ln in f if ln.strip()]
    kept = []
    for ln in lines:
        try:
            if int(json.loads(ln)["step"]) <= step:
                kept.append(ln if ln.endswith("\n") else ln + "\n")
        except (ValueError, KeyError, TypeError):
            continue
    if len(kept) == len(lines):
        return
    tmp = path + ".partial"
    with open(tmp, "w") as f:
        f.writelines(kept)
    os.replace(tmp, path)


def read_jsonl(path: str) -> list[dict]:
    rows = []
    with open(path) as f:
        for line in f:
            line = line.strip()
            if line:
                rows.append(json.loads(line))
    return rows


def plot_loss_curves(jsonl_path: str, png_path: str, title: str | None = None) -> str:
    """One panel per loss term (keys containing 'loss'), log-scale when positive, smoothed overlay."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = read_jsonl(jsonl_path)
    # Keep the last row per step: a resume drops the rows it logs again, but a file may predate that.
    by_step = {r["step"]: r for r in rows}
    steps = sorted(by_step)
    keys = sorted({k for r in rows for k in r if "loss" in k})
    if not keys:
        raise ValueError(f"{jsonl_path}: no loss keys to plot")
    n = len(keys)
    cols = min(3, n)
    fig, axes = plt.subplots(math.ceil(n / cols), cols, figsize=(4.2 * cols, 3.0 * math.ceil(n / cols)), squeeze=False)
    for ax, k in zip(axes.flat, keys):
        xs = np.array([s for s in steps if k in by_step[s]])
        ys = np.array([by_step[s][k] for s in xs])
        ax.plot(xs, ys, lw=0.8, alpha=0.5)
        if len(ys) > 10:
            w = max(2, len(ys) // 20)
            sm = np.convolve(ys, np.ones(w) / w, mode="valid")
            ax.plot(xs[w - 1 :], sm, lw=1.5)
        if len(ys) and np.all(ys > 0):
            ax.set_yscale("log")
        ax.set_title(k)
        ax.set_xlabel("step")
        ax.grid(alpha=0.3)
    for ax in list(axes.flat)[n:]:
        ax.axis("off")
    fig.suptitle(title or os.path.basename(jsonl_path))
    fig.tight_layout()
    fig.savefig(png_path, dpi=100)
    plt.close(fig)
    return png_path


class Progress:
    """A tqdm bar showing step rate and the latest loss terms; silent when not a TTY-friendly context."""

    def __init__(self, total: int, desc: str, initial: int = 0, disable: bool = False):
        from tqdm.auto import tqdm

        self._bar = tqdm(total=total, initial=initial, desc=desc, disable=disable, dynamic_ncols=True)

    def update(self, n: int, metrics: Mapping[str, Any] | None = None) -> None:
        if metrics:
            self._bar.set_postfix({k: f"{_scalar(v):.4g}" for k, v in metrics.items()}, refresh=False)
        self._bar.update(n)

    def close(self) -> None:
        self._bar.close()
