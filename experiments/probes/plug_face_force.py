"""How hard the port face pushes back on a plug's pins, and where the observable insert expert's pins go.

`force` (MuJoCo C): the plug is placed with its first pin `depth` into the port face, `dy` off its slot's
axis (on the face, off the mouth), its velocity zero; one `mj_forward` and `mj_contactForce` give the
normal force the solver puts on the pins. The contacts' impedance scales with the plug's effective mass, so
a light plug's face pushes back little per mm of penetration (docs/SIM.md, "What is approximated").

`trace` (MJX): the observable insert expert's clean episodes, with each pin's end relative to its slot
mouth (socket frame, mm) at the step INSERT begins and at the end, and the largest pad-shear change the
expert felt before it (its contact threshold is `contact_shear`, 0.015 mm).

    python -m experiments.probes.plug_face_force --mode force --out experiments/results/notes/plug_face_force_cpu.json
    python -m experiments.probes.plug_face_force --mode trace --task insert_plug --episodes 8 --steps 120
"""

from __future__ import annotations

import argparse
import json
import os

os.environ.setdefault("XLA_FLAGS", "--xla_cpu_use_fusion_emitters=false")

import numpy as np

PLACEMENTS = ((0.0025, 0.0001), (0.0025, 0.0005), (0.0025, 0.001), (0.0015, 0.001))  # (dy, depth) m


def face_force(task: str) -> list[dict]:
    import mujoco

    from unitac_jax.sim import make_env

    env = make_env(task, tactile=False, cameras=False, **{"physics.stiction": False})  # C runs without it
    m = env.mj_model
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    qa = env.ids["object_qadr"]
    slot = d.site_xpos[m.site(env.task._n("slot0")).id].copy()
    pin_end = d.site_xpos[m.site(env.task._n("pin0_end")).id].copy()
    pins = {m.geom(env.task._n(f"pin{i}")).id for i in range(len(env.task.pin_x))}
    rows = []
    for dy, depth in PLACEMENTS:
        d2 = mujoco.MjData(m)
        d2.qpos[:], d2.mocap_pos[:], d2.mocap_quat[:] = d.qpos, d.mocap_pos, d.mocap_quat
        d2.qpos[qa : qa + 3] += slot + np.array([0.0, dy, -depth]) - pin_end
        mujoco.mj_forward(m, d2)
        f, total, n = np.zeros(6), 0.0, 0
        for i in range(d2.ncon):
            c = d2.contact[i]
            if c.geom1 in pins or c.geom2 in pins:
                mujoco.mj_contactForce(m, d2, i, f)
                total, n = total + f[0], n + 1
        mass = float(m.body_subtreemass[env.task.held_body(env.ids)])
        rows.append(
            {"task": task, "dy_mm": 1e3 * dy, "depth_mm": 1e3 * depth, "contacts": n, "normal_n": round(total, 3)}
        )
        rows[-1]["plug_mass_g"] = round(1e3 * mass, 1)
    return rows


def expert_trace(task: str, episodes: int, steps: int) -> list[dict]:
    import jax

    from unitac_jax.data.experts import make_observable_expert
    from unitac_jax.sim import make_env

    env = make_env(task, episode_steps=steps, cameras=False)
    expert = make_observable_expert(task, env)

    def one(key):
        state = env.reset(key)

        def body(c, _):
            state, es = c
            es, a = expert.act(es, state)
            state = env.step(state, a)
            return (state, es), (es.phase, env.task.pins_in_slots(env.ids, state.data), es.memory["d_shear"])

        (state, _), tr = jax.lax.scan(body, (state, expert.init(state)), None, length=steps)
        return tr, env.task.success(env.ids, env.mj_model, state.data, state.info)

    keys = jax.random.split(jax.random.PRNGKey(0), episodes)
    (phase, pins, d_shear), success = jax.tree.map(np.asarray, jax.jit(jax.vmap(one))(keys))
    rows = []
    for i in range(episodes):
        t3 = int(np.argmax(phase[i] == 3)) if (phase[i] == 3).any() else None
        rows.append(
            {
                "seed": i,
                "success": bool(success[i]),
                "insert_step": t3,
                "pins_at_insert_mm": None if t3 is None else np.round(1e3 * pins[i, t3], 2).tolist(),
                "pins_final_mm": np.round(1e3 * pins[i, -1], 2).tolist(),
                "max_shear_change_before_insert_mm": None if not t3 else round(float(d_shear[i, :t3].max()), 4),
            }
        )
    return rows


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--mode", choices=("force", "trace"), default="force")
    p.add_argument("--task", default="insert_plug", help="trace: the insert task")
    p.add_argument("--episodes", type=int, default=8)
    p.add_argument("--steps", type=int, default=120)
    p.add_argument("--out", default="")
    args = p.parse_args(argv)
    if args.mode == "force":
        rows = face_force("insert_plug") + face_force("insert_usb")
    else:
        rows = expert_trace(args.task, args.episodes, args.steps)
    for r in rows:
        print(json.dumps(r))
    if args.out:
        os.makedirs(os.path.dirname(args.out) or ".", exist_ok=True)
        with open(args.out, "w") as f:
            json.dump({"args": vars(args), "rows": rows}, f, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
