"""Does a policy steer towards the target at all? The alignment gain of closed-loop traces.

Reads trace files (`eval/trace_<task>.npz` from `--eval.trace_episodes`, or `experiments/experts/trace_expert.py`'s
output) of a point-target task. Let o0 be the horizontal target-to-tip offset after the first control step
and o1 the offset at `--at` seconds. The gain is the least-squares g in o1 − o0 ≈ −g · o0, with x and y
pooled over every traced episode of every condition:
- 1 means the initial offset is removed (the expert);
- 0 means the motion ignores where the target is (a blind policy that replays the mean motion);
- negative means it moves away.
The script also prints the median |o1|, so a gain near 1 that overshoots is told apart from a real
alignment.

    python -m experiments.probes.alignment_gain --at 1.0 \
        experiments/results/trace_expert/trace_expert_insert_usb_cpu_2026-12-18.npz runs/study_touch/unitac/eval/trace_insert_usb.npz
"""

from __future__ import annotations

import argparse
import sys

import numpy as np

from unitac_jax.schema import CONTROL_HZ  # numpy only: the script reads traces without importing jax


def alignment_gain(offset_mm: np.ndarray, at_step: int) -> dict:
    """`offset_mm` [conditions, episodes, steps, 3] -> gain, its episodes and the median lateral at `at_step`."""
    xy = np.asarray(offset_mm, np.float64)[..., :2].reshape(-1, offset_mm.shape[-2], 2)
    if not 0 < at_step < xy.shape[1]:
        raise ValueError(f"--at: step {at_step} is outside the trace's {xy.shape[1]} steps")
    o0, o1 = xy[:, 0], xy[:, at_step]
    gain = -float(np.sum((o1 - o0) * o0) / np.sum(o0 * o0))
    return {
        "episodes": len(xy),
        "gain": gain,
        "median_lateral_start_mm": float(np.median(np.linalg.norm(o0, axis=-1))),
        "median_lateral_at_mm": float(np.median(np.linalg.norm(o1, axis=-1))),
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("traces", nargs="+", help="trace .npz files with an offset_mm array")
    p.add_argument("--at", type=float, default=1.0, help="seconds after the start (default 1.0)")
    args = p.parse_args(argv)
    at_step = int(round(args.at * CONTROL_HZ)) - 1
    for path in args.traces:
        with np.load(path) as f:
            if "offset_mm" not in f:
                raise SystemExit(
                    f"{path}: no offset_mm array (a trace of a point-target task, written by this "
                    "version of the evaluation or experiments/experts/trace_expert.py, is needed)"
                )
            r = alignment_gain(f["offset_mm"], at_step)
        print(
            f"{path}: gain {r['gain']:+.2f} over {r['episodes']} episodes; median lateral "
            f"{r['median_lateral_start_mm']:.1f} mm at the start, {r['median_lateral_at_mm']:.1f} mm at {args.at:g} s"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
