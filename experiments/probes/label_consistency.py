"""Do a run's demonstrations execute their own labels? The recorded joint target of each row against the
joint state the next row reached.

A scripted expert that executes what it records reaches its target within the servo's tracking error, so
|a_t − q_{t+1}| is small (millimetres of joint motion the PD loop has not yet made). Where the executed
action was not the recorded one (DART noise, an executing expert: `synth.make_program(executor=...)`),
the gap is the correction the labels ask for and the executed arm did not make. The policy is trained on
chunks a_t..a_{t+H−1} executed open loop, so rows with a large gap make chunks that ask for a deviation
and its correction at once (`synth.demonstrated_suffix` removes them).

    python -m experiments.probes.label_consistency RUN_DIR [RUN_DIR ...] [--task insert_usb] [--steps 10:80]

Reads each run's `synth/<task>.npz` (a run trained with `--data.write_mcap=false`) and prints the median, p95 and p99 of |a_t − q_{t+1}| (rad, 7 arm joints, valid rows of every kept episode)
over all rows and over the rows of `--steps` (default 10:80, the insertion's approach and descent).
"""

from __future__ import annotations

import argparse
import json
import os
import sys

import numpy as np


def target_gaps(action: np.ndarray, proprio: np.ndarray, length: np.ndarray, steps: tuple[int, int]):
    """(gaps of all valid rows, gaps of the valid rows in steps[0]..steps[1]) in rad, 7 arm joints."""
    gap = np.linalg.norm(action[:, :-1, :7] - proprio[:, 1:, :7], axis=-1)  # [N, T-1]
    t = np.arange(gap.shape[1])[None]
    valid = t < (np.asarray(length)[:, None] - 1)
    window = valid & (t >= steps[0]) & (t < steps[1])
    return gap[valid], gap[window]


def load(run_dir: str, task: str):
    npz = os.path.join(run_dir, "synth", f"{task}.npz")
    if not os.path.exists(npz):
        raise SystemExit(
            f"{npz}: not found; this script reads the synth stage's npz store (a run trained with "
            "--data.write_mcap=false)"
        )
    with np.load(npz) as z:
        return z["f:action"], z["f:proprio"], z["__length__"]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("runs", nargs="+")
    p.add_argument("--task", default="insert_usb")
    p.add_argument("--steps", default="10:80", help="FIRST:LAST control steps of the windowed figure")
    args = p.parse_args(argv)
    try:
        steps = tuple(int(x) for x in args.steps.split(":"))
        assert len(steps) == 2 and 0 <= steps[0] < steps[1]
    except (ValueError, AssertionError):
        p.error(f"--steps: FIRST:LAST with 0 <= FIRST < LAST, got {args.steps!r}")
    for run in args.runs:
        action, proprio, length = load(run, args.task)
        every, window = target_gaps(action, proprio, length, steps)
        row = {"run": run, "episodes": int(len(length)), "rows": int(every.size)}
        for name, g in (("all", every), (f"steps_{steps[0]}_{steps[1]}", window)):
            row[name] = {q: float(np.percentile(g, v)) for q, v in (("median", 50), ("p95", 95), ("p99", 99))}
        print(json.dumps(row))
    return 0


if __name__ == "__main__":
    sys.exit(main())
