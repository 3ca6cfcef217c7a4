"""How host episodes reach the MCAP writer processes of the synthesis CLI: pickled through the pool's pipe
against copied once into a reused shared-memory file (`unitac_jax.data.shared_batch`).

    python -m experiments.bench.bench_handover --workers 2 --episodes 128 --steps 180 --reps 3 --out FILE.json

A batch of random episodes of the default `ObsSpec` (what the synthesis CLI writes) is handed to a warm
`mcap.writer_pool`; each worker reads every byte of its episode (a sum) and writes nothing, so only the hand-over is timed. Rep 0 of the shared path includes the
first-touch cost of the arena's fresh tmpfs pages; later reps reuse them, as the CLI does from its second
batch on.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time

import jax
import numpy as np

from unitac_jax.data import episode as ep_lib
from unitac_jax.data import mcap, shared_batch
from unitac_jax.schema import ObsSpec


def read_all(job) -> float:
    episode = job[1]
    if isinstance(episode, shared_batch.SharedEpisode):
        episode = episode.load()
    return float(sum(np.asarray(a, np.float64).sum() for a in jax.tree.leaves(episode)))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--episodes", type=int, default=128)
    ap.add_argument("--steps", type=int, default=180)
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    rng = np.random.default_rng(0)
    batch = ep_lib.stack_episodes([ep_lib.random_episode(rng, args.steps, ObsSpec()) for _ in range(args.episodes)])
    result = {
        "host": platform.node(),
        "cpus": os.cpu_count(),
        "workers": args.workers,
        "episodes": args.episodes,
        "steps": args.steps,
        "bytes_per_episode": shared_batch.nbytes(batch) // args.episodes,
        "shm_free_bytes": shared_batch.shm_free_bytes(),
        "reps": [],
    }
    pool = mcap.writer_pool(args.workers)
    arena = shared_batch.SharedArena()
    try:
        list(pool.map(read_all, [(0, ep_lib.unstack_one(batch, 0))] * args.workers))  # start the workers
        for rep in range(args.reps):
            for mode in ("pickled", "shared memory"):
                t0 = time.perf_counter()
                shared = shared_batch.SharedBatch(batch, arena) if mode == "shared memory" else None
                episodes = shared.episodes() if shared is not None else ep_lib.unstack_episodes(batch)
                t_prepare = time.perf_counter() - t0
                sums = [f.result() for f in [pool.submit(read_all, (i, e)) for i, e in enumerate(episodes)]]
                wall = time.perf_counter() - t0
                if shared is not None:
                    shared.close()
                row = {
                    "rep": rep,
                    "mode": mode,
                    "wall_s": round(wall, 3),
                    "main_process_prepare_s": round(t_prepare, 3),
                    "ms_per_episode": round(1e3 * wall / args.episodes, 2),
                    "GB_per_s": round(args.episodes * result["bytes_per_episode"] / wall / 1e9, 3),
                }
                assert len(sums) == args.episodes
                result["reps"].append(row)
                print(json.dumps(row))
    finally:
        pool.shutdown()
        arena.close()
    if args.out:
        with open(args.out, "w") as f:
            json.dump(result, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
