"""How hard the port face pushes back on a plug's pins, and where the observable insert expert's pins go.

`force` (MuJoCo C): the plug is placed with its first pin `depth` into the port face, `dy` off its slot's
axis (on the face, off the mouth), its velocity zero; one `mj_forward` and `mj_contactForce` give the
normal force the solver puts on the pins. The contacts' impedance scales with the plug's effective mass, so
a light plug's face pushes back little per mm of penetration (docs/SIM.md, "What is approximated").

`press` (MuJoCo C and MJX): the plug held at the home pose by an 18 N grip (the insert expert's squeeze),
its first pin 2 mm above the port face and `--press-offset` off its slot's axis; the socket (a mocap body)
then rises 0.4 mm per control step (the expert's descent speed) for `--press-steps` steps. Per control step:
how far the pins are below the face (penetration), how far the plug has moved up in the hand, and the pads'
normal force. C runs without the stick–slip element (as in every C check); MJX with it and without.

`trace` (MJX): the observable insert expert's clean episodes, with each pin's end relative to its slot
mouth (socket frame, mm) at the step INSERT begins and at the end, and the largest pad-shear change the
expert felt before it (its contact threshold is `contact_shear`, 0.015 mm).

    python -m experiments.probes.plug_face_force --mode force --out experiments/results/notes/plug_face_force_cpu.json
    python -m experiments.probes.plug_face_force --mode press --task insert_plug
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


def _press_setup(env, m, offset: float):
    """(qpos, mocap_pos, mocap_quat, socket mocap index, pin-end site ids, mouth site id, grip ctrl)."""
    import mujoco

    from experiments.probes import friction_law as fl

    qpos, mocap_pos, mocap_quat = fl.initial_state(env)
    d = mujoco.MjData(m)
    d.qpos[:], d.mocap_pos[:], d.mocap_quat[:] = qpos, mocap_pos, mocap_quat
    mujoco.mj_forward(m, d)
    sock = int(m.body_mocapid[m.body(env.task._n("socket")).id])
    mouth = m.site(env.task._n("slot0")).id
    ends = [m.site(env.task._n(f"pin{i}_end")).id for i in range(len(env.task.pin_x))]
    target = d.site_xpos[ends[0]] + np.array([0.0, offset, -0.002])
    mocap_pos = mocap_pos.copy()
    mocap_pos[sock] += target - d.site_xpos[mouth]
    return qpos, mocap_pos, mocap_quat, sock, ends, mouth, fl.grip_ctrl(env, 18.0)


def press(task: str, offset: float, steps: int, rise: float = 0.0004) -> dict:
    """Penetration, in-hand rise and pad normal force per control step, in C and in MJX (stiction on/off)."""
    import jax
    import jax.numpy as jnp
    import mujoco
    from mujoco import mjx

    from experiments.probes import friction_law as fl
    from unitac_jax.sim import make_env
    from unitac_jax.sim import tactile as tactile_lib

    out = {}
    for engine, stiction in (("c", False), ("mjx", True), ("mjx", False)):
        env = make_env(task, tactile=False, cameras=False, **{"physics.stiction": stiction})
        m = env.mj_model
        qpos, mocap_pos, mocap_quat, sock, ends, mouth, ctrl = _press_setup(env, m, offset)
        n_sub, b, tcp = env.cfg.physics.substeps, env.task.held_body(env.ids), env.tcp_site
        settle = round(fl.SETTLE_S * 30)
        lift = np.zeros_like(mocap_pos)
        lift[sock, 2] = rise
        if engine == "c":
            d = mujoco.MjData(m)
            d.qpos[:], d.mocap_pos[:], d.mocap_quat[:], d.ctrl[:] = qpos, mocap_pos, mocap_quat, ctrl
            rows = []
            for k in range(settle + steps):
                if k >= settle:
                    d.mocap_pos[:] += lift
                for _ in range(n_sub):
                    mujoco.mj_step(m, d)
                if k >= settle:
                    p_hand = fl.in_tcp(env, d.xpos, d.xmat, d.site_xpos, d.site_xmat)[0]
                    pen = d.site_xpos[mouth][2] - min(d.site_xpos[e][2] for e in ends)
                    fn = float(
                        np.mean(
                            np.asarray(
                                tactile_lib.pad_wrenches(env.mjx_model, mjx.put_data(m, d), tuple(env.pad_geom_ids))[
                                    :, 2
                                ]
                            )
                        )
                    )
                    rows.append((pen, p_hand, fn))
        else:
            d0 = mjx.make_data(env.mjx_model).replace(
                qpos=jnp.asarray(qpos, jnp.float32),
                mocap_pos=jnp.asarray(mocap_pos, jnp.float32),
                mocap_quat=jnp.asarray(mocap_quat, jnp.float32),
                ctrl=jnp.asarray(ctrl, jnp.float32),
            )
            mm = env.mjx_model

            def physics(d):
                return jax.lax.fori_loop(0, n_sub, lambda _, x: env.substep(mm, x), d)

            @jax.jit
            def run(d):
                d = jax.lax.fori_loop(0, settle, lambda _, x: physics(x), d)

                def body(d, _):
                    d = physics(d.replace(mocap_pos=d.mocap_pos + jnp.asarray(lift, jnp.float32)))
                    r = d.site_xmat[tcp]
                    p_hand = r.T @ (d.xpos[b] - d.site_xpos[tcp])
                    pen = d.site_xpos[mouth][2] - jnp.min(d.site_xpos[jnp.asarray(ends)][:, 2])
                    fn = jnp.mean(tactile_lib.pad_wrenches(mm, d, tuple(env.pad_geom_ids))[:, 2])
                    return d, (pen, p_hand, fn)

                return jax.lax.scan(body, d, None, length=steps)[1]

            pen, p_hand, fn = jax.tree.map(np.asarray, run(d0))
            rows = list(zip(pen, p_hand, fn))
        hand0 = rows[0][1]
        key = f"{engine}_stiction_{'on' if stiction else 'off'}"
        out[key] = {
            "penetration_mm": [round(1e3 * float(r[0]), 2) for r in rows],
            "plug_rise_in_hand_mm": [round(1e3 * float(np.linalg.norm(r[1] - hand0)), 2) for r in rows],
            "pad_normal_n": [round(float(r[2]), 2) for r in rows],
        }
        print(
            key,
            "penetration mm",
            out[key]["penetration_mm"][::2],
            "rise in hand mm",
            out[key]["plug_rise_in_hand_mm"][::2],
            flush=True,
        )
    return out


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
    p.add_argument("--mode", choices=("force", "press", "trace"), default="force")
    p.add_argument("--press-offset", type=float, default=0.0025, help="press: m off the slot's axis")
    p.add_argument("--press-steps", type=int, default=20)
    p.add_argument("--task", default="insert_plug", help="trace: the insert task")
    p.add_argument("--episodes", type=int, default=8)
    p.add_argument("--steps", type=int, default=120)
    p.add_argument("--out", default="")
    args = p.parse_args(argv)
    if args.mode == "force":
        rows = face_force("insert_plug") + face_force("insert_usb")
    elif args.mode == "press":
        rows = [press(args.task, args.press_offset, args.press_steps)]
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
