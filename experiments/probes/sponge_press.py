"""How stiff the wiping sponge's contact with the board is: the sponge held still (upright over the board's
centre, its face a depth δ below the board's top, gravity off) in MuJoCo C on the env's own model, and the
board's normal force after it settles.

    python -m experiments.probes.sponge_press --out experiments/results/notes/sponge_press_cpu.json

MuJoCo's contact is soft (solref/solimp): the press is taken by the contact's penetration, so the force per
millimetre is the contact's stiffness. `--block-mass` repeats the press with the sponge's mass replaced at run
time (the contact's softness constants come from the compiled model, so this shows whether the run-time mass
matters). The pin is kinematic (pose and velocity reset after every step).
"""

from __future__ import annotations

import argparse
import json
import os

import mujoco
import numpy as np

from unitac_jax.sim import make_env


def press(env, depth: float, steps: int, block_mass: float | None) -> dict:
    m, task = env.mj_model, env.task
    body = m.body("sponge").id
    m.opt.gravity[:] = 0.0
    if block_mass is not None:
        scale = block_mass / float(m.body_mass[body])
        m.body_mass[body] *= scale
        m.body_inertia[body] *= scale
    d = mujoco.MjData(m)
    mujoco.mj_resetData(m, d)
    a = env.ids["object_qadr"]
    dof = int(m.jnt_dofadr[m.body_jntadr[body]])
    board_top = float(m.body("wipe_surface").pos[2] + task.board_half[2])
    d.qpos[a : a + 3] = [task.board_center[0], 0.0, board_top + task.sponge_half[2] - depth]
    d.qpos[a + 3 : a + 7] = [1.0, 0.0, 0.0, 0.0]
    q0 = d.qpos[a : a + 7].copy()
    for _ in range(steps):
        mujoco.mj_step(m, d)
        d.qpos[a : a + 7], d.qvel[dof : dof + 6] = q0, 0.0
    sponge, surface = m.geom("sponge_geom").id, m.geom("wipe_surface_geom").id
    force, f, pen = 0.0, np.zeros(6), 0.0
    for i in range(d.ncon):
        c = d.contact[i]
        if {int(c.geom1), int(c.geom2)} == {sponge, surface}:
            mujoco.mj_contactForce(m, d, i, f)
            force += f[0]
            pen = max(pen, -float(c.dist))
    return {"depth_mm": 1e3 * depth, "force_n": force, "n_per_mm": force / (1e3 * depth), "penetration_mm": 1e3 * pen}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--depths-mm", default="1,2,5")
    p.add_argument("--block-mass", default="none,1.0", help="kg, comma-separated; none = the model's own")
    p.add_argument("--steps", type=int, default=300, help="physics steps to settle (300 = 1 s)")
    p.add_argument("--out", default="")
    args = p.parse_args(argv)
    rows = []
    for mass in args.block_mass.split(","):
        bm = None if mass.strip() == "none" else float(mass)
        for depth in (float(x) / 1e3 for x in args.depths_mm.split(",")):
            env = make_env("wipe_board", tactile=False, cameras=False)  # a fresh model: press() edits it
            row = {
                "block_mass_kg": bm if bm is not None else float(env.mj_model.body_mass[env.mj_model.body("sponge").id])
            }
            row.update(press(env, depth, args.steps, bm))
            rows.append(row)
            print(
                f"[sponge_press] mass {row['block_mass_kg']:.3f} kg  press {row['depth_mm']:.1f} mm  "
                f"force {row['force_n']:.3f} N  ({row['n_per_mm']:.3f} N/mm, penetration {row['penetration_mm']:.2f} mm)"
            )
    if args.out:
        os.makedirs(os.path.dirname(args.out) or ".", exist_ok=True)
        with open(args.out, "w") as f:
            json.dump({"task": "wipe_board", "engine": f"MuJoCo C {mujoco.__version__}", "rows": rows}, f, indent=1)
        print(f"[sponge_press] {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
