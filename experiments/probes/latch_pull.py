"""The insertion sockets' latch in MuJoCo C: how deep a latched, seated plug sits under a steady pull.

    python -m experiments.probes.latch_pull --out experiments/results/latch_pull/latch_pull_cpu.json

The plug is placed seated (free of the gripper, `tests/sim/plug_pose.py`), the latch switched on by hand, and
pulled straight up for 1 s at each force; C has no `Task.constrain`, so the latch never lets go here (the
release at `latch_release_force` is MJX's, tests/sim/test_socket_latch.py). Rows per task and latch solimp.
"""

from __future__ import annotations

import argparse
import json
import os

import mujoco
import numpy as np

from tests.sim.plug_pose import plug_at_depth
from unitac_jax.sim import make_env


def depth_under_pull(env, force: float, seconds: float = 1.0) -> float:
    m = env.mj_model
    d = plug_at_depth(env, 0.0095)
    for e in env.ids["latch_eqs"][0]:
        d.eq_active[e] = True
    d.xfrc_applied[env.ids["object_body"], 2] = force
    for _ in range(int(round(seconds / m.opt.timestep))):
        mujoco.mj_step(m, d)
    slots = d.site_xpos[list(env.ids["slot_sites"])][:, 2]
    ends = d.site_xpos[list(env.ids["pin_end_sites"])][:, 2]
    return float(np.mean(slots - ends))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--tasks", default="insert_usb,insert_plug")
    p.add_argument("--forces", default="0,3,6,8,10,12")
    p.add_argument("--solimps", default="0.99:0.995,0.9:0.95", help="d0:dwidth pairs, comma-separated")
    p.add_argument("--out", default=None)
    args = p.parse_args(argv)
    forces = [float(f) for f in args.forces.split(",")]
    rows = []
    for task in args.tasks.split(","):
        for si in args.solimps.split(","):
            d0, d1 = (float(x) for x in si.split(":"))
            env = make_env(task, tactile=False, cameras=False, **{"task.latch_solimp": (d0, d1, 0.001)})
            depths = [depth_under_pull(env, f) for f in forces]
            rows.append({"task": task, "solimp": [d0, d1, 0.001], "force_n": forces, "depth_mm": depths})
            print(task, si, " ".join(f"{f:g}N:{x * 1e3:.2f}mm" for f, x in zip(forces, depths)), flush=True)
    if args.out:
        os.makedirs(os.path.dirname(args.out), exist_ok=True)
        with open(args.out, "w") as f:
            json.dump({"engine": "mujoco C", "seconds": 1.0, "rows": rows}, f, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
