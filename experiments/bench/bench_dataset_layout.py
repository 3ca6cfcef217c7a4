"""Peak host memory of the training dataset for a DAgger-shaped dataset: full-length demonstrations plus many
short relabelled segments, held padded to the longest episode (`records.assemble`'s padded layout) or as
`EpisodeBuckets` (each source padded to its own length, the device dataset flat over valid steps).

Each layout runs in its own process (peak RSS is per process): the episodes are random (no sim: this measures
the data layout, not synthesis) at the preset's image and gel sizes, then `build_device_dataset` runs on the
CPU backend, where device arrays live in host memory too.

    python -m experiments.bench.bench_dataset_layout --config first-policy --demos 64 --segments 2304 \
        --segment-steps 15 --out experiments/results/bench_dataset_layout/first_policy_cpu.json
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time


def _child(args) -> dict:
    import numpy as np

    from unitac_jax.data import episode as episode_lib
    from unitac_jax.data.normstats import compute_norm_stats
    from unitac_jax.pipeline.records import assemble
    from unitac_jax.policy.text import build_tokenizer
    from unitac_jax.schema import ObsSpec
    from unitac_jax.training import batches as batches_lib
    from unitac_jax.training.config import get_preset

    d = get_preset(args.config).data
    spec = ObsSpec(image_hw=tuple(d.image_hw), tactile_hw=tuple(d.tactile_hw))
    rng = np.random.default_rng(0)
    demos = episode_lib.stack_episodes(
        [episode_lib.random_episode(rng, d.episode_steps, spec) for _ in range(args.demos)]
    )
    segs = episode_lib.stack_episodes(
        [episode_lib.random_episode(rng, args.segment_steps, spec) for _ in range(args.segments)]
    )
    n = args.demos + args.segments
    metas = [None] * n
    t0 = time.perf_counter()
    batch, _, _, _ = assemble([demos, segs], [np.zeros(args.demos, np.int32), np.zeros(args.segments, np.int32)],
                              [], pad=args.layout == "padded")  # fmt: skip
    del demos, segs, metas
    norm = compute_norm_stats([batch])
    tok = build_tokenizer(["insert the usb plug into the port"])
    ds = batches_lib.build_device_dataset(
        batch, np.zeros(n, np.int32), np.zeros(n, bool), ["insert the usb plug into the port"], norm, tok, 12, 72
    )
    steps = int(ds.images.shape[0])
    return {
        "layout": args.layout,
        "episodes": n,
        "device_rows": steps,
        "valid_steps": int(np.sum(batch.length)),
        "build_s": round(time.perf_counter() - t0, 1),
        "peak_rss_gib": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20, 2),
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--config", default="first-policy")
    p.add_argument("--demos", type=int, default=64)
    p.add_argument("--segments", type=int, default=2304)
    p.add_argument("--segment-steps", type=int, default=15)
    p.add_argument("--layouts", default="buckets,padded")
    p.add_argument("--layout", default="", help=argparse.SUPPRESS)  # the child process's one layout
    p.add_argument("--out", default="")
    args = p.parse_args(argv)
    if args.layout:
        print(json.dumps(_child(args)))
        return 0
    rows = []
    for layout in args.layouts.split(","):
        if layout not in ("buckets", "padded"):
            p.error(f"--layouts: {layout!r} unknown; use buckets and/or padded")
        cmd = [
            sys.executable,
            "-m",
            "experiments.bench.bench_dataset_layout",
            *(argv or sys.argv[1:]),
            "--layout",
            layout,
        ]
        proc = subprocess.run(cmd, capture_output=True, text=True)
        if proc.returncode != 0:  # e.g. killed for memory: recorded, not raised
            rows.append({"layout": layout, "failed": proc.returncode, "stderr_tail": proc.stderr[-400:]})
        else:
            rows.append(json.loads(proc.stdout.strip().splitlines()[-1]))
        print(json.dumps(rows[-1]), flush=True)
    if args.out:
        os.makedirs(os.path.dirname(args.out) or ".", exist_ok=True)
        with open(args.out, "w") as f:
            json.dump({"args": vars(args), "rows": rows}, f, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
