"""Why a held plug gets thrown: MJX rollouts of the insert_usb expert with a constant per-episode joint
offset on its actions (a stand-in for a policy's 2–5 cm target error), then the recorded servo targets
replayed open loop in MuJoCo C under model variants, counting launched plugs and spin-ups.

    python -m experiments.probes.physics_launch --sigma 0.05 --episodes 32 --out experiments/results/physics_launch/physics_launch_cpu.json

`launched`: episodes where the plug moved > 5 cm in one 33 ms control step; `spin>50`: episodes where its
angular speed passed 50 rad/s (a 2 cm plug; nothing in the task spins that fast). Open-loop replay diverges
from the MJX rollout after the first contact, so compare variants with each other, not with the MJX row.
"""

from __future__ import annotations

import argparse
import json

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from unitac_jax.data.experts import make_expert
from unitac_jax.evaluation.closed_loop import LAUNCH_JUMP_M as LAUNCH_M
from unitac_jax.sim import make_env

SPIN_RAD_S = 50.0


def record(env, sigma: float, episodes: int, steps: int, seed: int):
    """MJX closed loop: expert action + a constant N(0, sigma²) offset per arm joint and episode."""
    expert = make_expert(env.task.name, env)
    a = env.ids["object_qadr"]

    def episode(key):
        state = env.reset(key)
        es = expert.init(state)
        off = sigma * jax.random.normal(jax.random.fold_in(key, 7), (8,)) * jnp.array([1.0] * 7 + [0.0])
        d0 = state.data

        def body(c, _):
            state, es = c
            es, act = expert.act(es, state)
            p0 = state.data.qpos[a : a + 3]
            state = env.step(state, act + off)
            return (state, es), (state.data.ctrl, jnp.linalg.norm(state.data.qpos[a : a + 3] - p0), state.sim_error)

        _, (ctrls, jump, err) = jax.lax.scan(body, (state, es), None, length=steps)
        return d0.qpos, d0.qvel, d0.mocap_pos, d0.mocap_quat, ctrls, jump, err

    keys = jax.vmap(lambda i: jax.random.fold_in(jax.random.PRNGKey(seed), i))(jnp.arange(episodes))
    out = jax.tree.map(np.asarray, jax.jit(jax.vmap(episode))(keys))
    rec = dict(zip(("qpos", "qvel", "mocap_pos", "mocap_quat", "ctrls"), out[:5]))
    mjx_row = {"launched": int((out[5] > LAUNCH_M).any(1).sum()), "sim_error_episodes": int(out[6].any(1).sum())}
    return rec, mjx_row


def replay(env, rec, modify=None, substeps=None):
    """MuJoCo C, open loop on the recorded servo targets, with `modify(model)` applied to a fresh copy."""
    m = env.spec.compile()
    if modify is not None:
        modify(m, env)
    n = substeps or env.cfg.physics.substeps
    m.opt.timestep = 1.0 / (30 * n)
    a = env.ids["object_qadr"]
    launched = spin = 0
    for e in range(rec["qpos"].shape[0]):
        d = mujoco.MjData(m)
        d.qpos[:], d.qvel[:] = rec["qpos"][e], rec["qvel"][e]
        d.mocap_pos[:], d.mocap_quat[:] = rec["mocap_pos"][e], rec["mocap_quat"][e]
        mujoco.mj_forward(m, d)
        max_jump = max_w = 0.0
        for t in range(rec["ctrls"].shape[1]):
            d.ctrl[:] = rec["ctrls"][e, t]
            p0 = d.qpos[a : a + 3].copy()
            for _ in range(n):
                mujoco.mj_step(m, d)
                max_w = max(max_w, float(np.abs(d.qvel[-3:]).max()))
            max_jump = max(max_jump, float(np.linalg.norm(d.qpos[a : a + 3] - p0)))
        launched += max_jump > LAUNCH_M
        spin += max_w > SPIN_RAD_S
    return {"launched": int(launched), "spin>50": int(spin)}


def _pad_pairs(m, env):
    return [i for i in range(m.npair) if m.pair_geom1[i] in env.pad_geom_ids or m.pair_geom2[i] in env.pad_geom_ids]


VARIANTS = {
    "nominal": None,
    "solver 50 iterations": lambda m, env: (setattr(m.opt, "iterations", 50), setattr(m.opt, "ls_iterations", 50)),
    "elliptic cone": lambda m, env: setattr(m.opt, "cone", mujoco.mjtCone.mjCONE_ELLIPTIC),
    "pad pairs condim 3": lambda m, env: [m.pair_dim.__setitem__(i, 3) for i in _pad_pairs(m, env)],
    "pad pairs solref 20 ms": lambda m, env: [m.pair_solref.__setitem__((i, 0), 0.02) for i in _pad_pairs(m, env)],
    "plug inertia x100": lambda m, env: m.body_inertia.__setitem__(
        env.ids["object_body"], m.body_inertia[env.ids["object_body"]] * 100
    ),
    "arm joint damping x3": lambda m, env: m.dof_damping.__setitem__(slice(0, 7), m.dof_damping[:7] * 3),
    "no pin-table contact": lambda m, env: [
        m.pair_margin.__setitem__(i, -1.0)
        for i in range(m.npair)
        if m.geom("table").id in (m.pair_geom1[i], m.pair_geom2[i])
    ],
}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--task", default="insert_usb")
    p.add_argument("--sigma", type=float, default=0.05, help="joint offset std (rad)")
    p.add_argument("--episodes", type=int, default=32)
    p.add_argument("--steps", type=int, default=60)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=None)
    args = p.parse_args(argv)
    env = make_env(args.task, episode_steps=args.steps, tactile=False, cameras=False)
    rec, mjx_row = record(env, args.sigma, args.episodes, args.steps, args.seed)
    rows = {"MJX closed loop (recording)": mjx_row}
    print(f"MJX closed loop: {mjx_row}", flush=True)
    for name, fn in VARIANTS.items():
        rows[f"C replay: {name}"] = replay(env, rec, fn)
        print(f"C replay, {name}: {rows[f'C replay: {name}']}", flush=True)
    rows["C replay: 30 substeps"] = replay(env, rec, None, substeps=30)
    print(f"C replay, 30 substeps: {rows['C replay: 30 substeps']}", flush=True)
    if args.out:
        with open(args.out, "w") as f:
            json.dump(
                {
                    "task": args.task,
                    "sigma_rad": args.sigma,
                    "episodes": args.episodes,
                    "steps": args.steps,
                    "mujoco": mujoco.__version__,
                    "rows": rows,
                },
                f,
                indent=1,
            )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
