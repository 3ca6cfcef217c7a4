"""The synthesis CLI's serial per-episode work in the parent process: label histogram and normalisation
statistics, with the tactile statistics computed in the parent (before) or by the MCAP writer processes and
only merged by the parent (now).

    python -m experiments.bench.bench_parent_stats --episodes 128 --steps 180 --reps 3 --out FILE.json

The batch is random episodes of the default `ObsSpec` (what the synthesis CLI writes). Everything the parent
does per batch besides the device copy, the hand-over (timed by bench_handover.py) and building each episode's
metadata is in these rows; the
implied cap is the control-step rate above which the parent alone cannot keep up, whatever the number of
writers. `worker_tactile_stats` is the per-episode cost that moved to the writers (one core each).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time

import numpy as np

from unitac_jax import synth
from unitac_jax.data import episode as ep_lib
from unitac_jax.data import normstats
from unitac_jax.schema import ObsSpec


def _median_s(fn, reps: int) -> float:
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=128)
    ap.add_argument("--steps", type=int, default=180)
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    rng = np.random.default_rng(0)
    episodes = [ep_lib.random_episode(rng, args.steps, ObsSpec()) for _ in range(args.episodes)]
    batch = ep_lib.stack_episodes(episodes)
    worker_stats = [normstats.field_running_stats(e, "tactile") for e in episodes]  # as the writers return them

    def parent_before():
        synth.label_histogram(batch)
        normstats.NormStatsAccumulator().add_batch(batch)

    def parent_now():
        synth.label_histogram(batch)
        acc = normstats.NormStatsAccumulator().add_batch(batch, skip=("tactile",))
        for s in worker_stats:
            acc.add_field_stats("tactile", s)

    def worker():
        for e in episodes:
            normstats.field_running_stats(e, "tactile")

    rows = {}
    for name, fn in (("parent_before", parent_before), ("parent_now", parent_now), ("worker_tactile_stats", worker)):
        ms = 1e3 * _median_s(fn, args.reps) / args.episodes
        rows[name] = {"ms_per_episode": round(ms, 3)}
        if name.startswith("parent"):
            rows[name]["parent_cap_control_steps_per_s"] = round(1e3 / ms * args.steps)
        print(name, json.dumps(rows[name]), flush=True)
    result = {
        "host": platform.node(),
        "cpus": os.cpu_count(),
        "episodes": args.episodes,
        "steps": args.steps,
        "reps": args.reps,
        "command": " ".join(sys.argv),
        "rows": rows,
    }
    if args.out:
        with open(args.out, "w") as f:
            json.dump(result, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
