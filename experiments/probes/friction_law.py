"""Does a held part obey Coulomb friction? Steady loads on the grasped part of each task's own scene, in MJX
and in MuJoCo C (C with noslip iterations as the reference), per physics lever.

For each held part (insert_usb plug, adjust_pencil pencil, adjust_tube tube, assemble_gear_small gear), each
grip force and each lever, the arm holds its home pose, the grip settles for `SETTLE_S`, then a steady load is
applied through `xfrc_applied` (gravity stays on):
- tangential: a force along the pad face (world −z, gravity included) of `frac` · 2μF, with F the measured
  normal force per pad, its line of action through the TCP;
- torsional: a torque about the pad normal of `frac` · T_lim, with T_lim = Σ_contacts fn·√((μ r)² + μ_t²) the
  elliptic-cone limit of the pad contacts (r: the contact's distance from the normal axis through the TCP).
Slip is the part's displacement in the TCP frame (torsion: its rotation, and the arc it sweeps at the pad's
half length). The issue's law: frac 0.8 slips ≤ 0.5 mm over 10 s, frac 1.2 slides ≥ 5 mm within 1 s.

    python -m experiments.probes.friction_law                       # all parts, levers, engines
    python -m experiments.probes.friction_law --tasks insert_usb --levers old,elliptic_300 --engines c
    python -m experiments.probes.friction_law --levers stiction --engines mjx   # the stick–slip element (MJX only)

Results: a table on stdout and JSON in experiments/results/friction_law/ (one file per run; the run resumes:
finished (task, lever, engine) rows already in the file are kept).
"""

from __future__ import annotations

import argparse
import copy
import functools
import json
import os
import time

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from unitac_jax.sim import make_env
from unitac_jax.sim import tactile as tactile_lib

TASKS = ("insert_usb", "adjust_pencil", "adjust_tube", "assemble_gear_small")
# Physics levers: make_env overrides. "old" is the physics before the friction change.
LEVERS = {
    "old": {"physics.cone": "pyramidal", "physics.impratio": 1.0},
    "pyramidal_100": {"physics.cone": "pyramidal", "physics.impratio": 100.0},
    "elliptic_1": {"physics.cone": "elliptic", "physics.impratio": 1.0},
    "elliptic_30": {"physics.cone": "elliptic", "physics.impratio": 30.0},
    "elliptic_100": {"physics.cone": "elliptic", "physics.impratio": 100.0},
    "elliptic_300": {"physics.cone": "elliptic", "physics.impratio": 300.0},
    "elliptic_1000": {"physics.cone": "elliptic", "physics.impratio": 1000.0},
    "elliptic_300_it30": {
        "physics.cone": "elliptic",
        "physics.impratio": 300.0,
        "physics.solver_iterations": 30,
        "physics.ls_iterations": 20,
    },
    "elliptic_100_ls20": {"physics.cone": "elliptic", "physics.impratio": 100.0, "physics.ls_iterations": 20},
    "elliptic_300_it50": {
        "physics.cone": "elliptic",
        "physics.impratio": 300.0,
        "physics.solver_iterations": 50,
        "physics.ls_iterations": 50,
    },
    "elliptic_300_ls20": {"physics.cone": "elliptic", "physics.impratio": 300.0, "physics.ls_iterations": 20},
    "elliptic_1000_ls20": {"physics.cone": "elliptic", "physics.impratio": 1000.0, "physics.ls_iterations": 20},
    # The stick–slip element (MJX only: MuJoCo C runs the scene without it) on the default contacts.
    "stiction": {"physics.stiction": True},
    "stiction_d9999": {"physics.stiction": True, "physics.stick_solimp": (0.9999, 0.9999, 0.001)},
}
MJX_ONLY = ("stiction", "stiction_d9999")
# The contact levers are measured on the contacts alone: the stick element is on by default, so turn it off.
LEVERS = {k: v if k in MJX_ONLY else {"physics.stiction": False, **v} for k, v in LEVERS.items()}
GRIPS = (3.0, 8.0, 20.0)  # N per pad, commanded through the gripper servo
LOADS = (("tangential", 0.8), ("tangential", 1.2), ("torsion", 0.8), ("torsion", 1.2))
SETTLE_S = 0.3
HOLD_S = 10.0  # below the limit
SLIDE_S = 1.0  # above it
PAD_ARM = 0.01  # m: torsion slip is reported as the arc at the pad's half length
ESCAPED = 0.02  # m: a part this far from where it was held has left the grasp; the run stops there
NOSLIP_ITERATIONS = 20
HOLD_MAX, SLIDE_MIN = 0.0005, 0.005  # the law, m


def initial_state(env):
    qpos, mocap_pos, mocap_quat, _ = env.task.reset(env.ids, env.ctx, jax.random.PRNGKey(0))
    return np.asarray(qpos, np.float64), np.asarray(mocap_pos, np.float64), np.asarray(mocap_quat, np.float64)


def grip_ctrl(env, grip: float) -> np.ndarray:
    ctrl = env.home_ctrl.astype(np.float64).copy()
    ctrl[7] = env.task.grasp_width - grip / env.cfg.robot.gripper_kp
    return ctrl


def in_tcp(env, xpos, xmat, site_xpos, site_xmat):
    """(object origin in the TCP frame (3,), object rotation in the TCP frame (3, 3))."""
    b = env.task.held_body(env.ids)
    r = site_xmat[env.tcp_site].reshape(3, 3)
    return r.T @ (xpos[b] - site_xpos[env.tcp_site]), r.T @ xmat[b].reshape(3, 3)


def rot_angle(r0, r1) -> float:
    c = (np.trace(r0.T @ r1) - 1.0) / 2.0
    return float(np.arccos(np.clip(c, -1.0, 1.0)))


def grasp_limits(env, m, d) -> dict:
    """Normal force per pad, μ, and the tangential / torsional limits of the pad contacts (MuJoCo C data)."""
    pads, b = env.pad_geom_ids, env.task.held_body(env.ids)
    axis = d.geom_xmat[pads[0]].reshape(3, 3)[:, 2]  # pad normal
    p_tcp = d.site_xpos[env.tcp_site]
    fn, mu, t_lim, f6 = np.zeros(2), 0.0, 0.0, np.zeros(6)
    for i in range(d.ncon):
        c = d.contact[i]
        if c.efc_address < 0 or c.dist > 0:
            continue
        for j, p in enumerate(pads):
            other = c.geom2 if c.geom1 == p else c.geom1 if c.geom2 == p else -1
            if other < 0 or m.geom_bodyid[other] != b:
                continue
            mujoco.mj_contactForce(m, d, i, f6)
            fn[j] += f6[0]
            mu = float(c.friction[0])
            mu_t = float(c.friction[2]) if c.dim >= 4 else 0.0
            rel = c.pos - p_tcp
            r = np.linalg.norm(rel - (rel @ axis) * axis)
            t_lim += f6[0] * np.hypot(mu * r, mu_t)
    return {"grip_n": fn.tolist(), "mu": mu, "tangential_limit_n": 2 * mu * float(fn.mean()), "torsion_limit_nm": t_lim}


def load_wrench(env, kind: str, frac: float, limits: dict, com, p_tcp, axis, mass: float, g: float) -> np.ndarray:
    """xfrc_applied row [force, torque] at the COM for the load case."""
    w = np.zeros(6)
    if kind == "tangential":
        f = np.array([0.0, 0.0, -(frac * limits["tangential_limit_n"] - mass * g)])
        w[:3] = f
        w[3:] = np.cross(p_tcp - com, f)  # line of action through the TCP
    else:
        w[3:] = frac * limits["torsion_limit_nm"] * axis
    return w


def run_c(env, m0, grip: float, kind: str, frac: float, noslip: int) -> dict:
    m = copy.deepcopy(m0)
    m.opt.noslip_iterations = noslip
    d, limits, load = _settle_c(env, m, grip)
    b = env.task.held_body(env.ids)
    wrench = load(kind, frac)
    p0, r0 = in_tcp(env, d.xpos, d.xmat, d.site_xpos, d.site_xmat)
    seconds = HOLD_S if frac < 1 else SLIDE_S
    slip, rot = 0.0, 0.0
    for _ in range(round(seconds / m.opt.timestep)):
        d.xfrc_applied[b] = wrench
        mujoco.mj_step(m, d)
        p, r = in_tcp(env, d.xpos, d.xmat, d.site_xpos, d.site_xmat)
        slip, rot = float(np.linalg.norm(p - p0)), rot_angle(r0, r)
        if not np.isfinite(slip) or slip > ESCAPED:
            break
    return {**limits, "seconds": seconds, "slip_mm": 1e3 * slip, "rot_mrad": 1e3 * rot}


def _settle_c(env, m, grip: float):
    """Settle the grip in MuJoCo C: (data, grasp limits, (kind, frac) -> the xfrc_applied row of that load)."""
    d = mujoco.MjData(m)
    d.qpos[:], d.mocap_pos[:], d.mocap_quat[:] = initial_state(env)
    d.ctrl[:] = grip_ctrl(env, grip)
    for _ in range(round(SETTLE_S / m.opt.timestep)):
        mujoco.mj_step(m, d)
    limits = grasp_limits(env, m, d)
    b = env.task.held_body(env.ids)
    axis = d.geom_xmat[env.pad_geom_ids[0]].reshape(3, 3)[:, 2]
    mass, g = float(m.body_subtreemass[b]), float(-m.opt.gravity[2])
    p_obj, p_tcp = d.xipos[b].copy(), d.site_xpos[env.tcp_site].copy()
    return d, limits, lambda kind, frac: load_wrench(env, kind, frac, limits, p_obj, p_tcp, axis, mass, g)


def c_loads(env, m, grip: float, cases) -> tuple[dict, list[np.ndarray]]:
    """Settle the grip in MuJoCo C; its grasp limits and the xfrc_applied row of each (kind, frac) case."""
    _, limits, load = _settle_c(env, m, grip)
    return limits, [load(k, f) for k, f in cases]


@functools.partial(jax.jit, static_argnames=("substep", "body", "tcp", "pads", "settle", "steps"))
def _rollout(m, d0, ctrls, wrenches, *, substep, body: int, tcp: int, pads: tuple, settle: int, steps: int):
    # The model is an argument, not a constant: levers that change only its values (impratio) share a compile.
    def pose(d):
        r = d.site_xmat[tcp]
        return r.T @ (d.xpos[body] - d.site_xpos[tcp]), r.T @ d.xmat[body]

    def physics(n, d):
        return jax.lax.fori_loop(0, n, lambda _, x: substep(m, x), d)

    def one(ctrl, w):
        d = physics(settle, d0.replace(ctrl=ctrl))
        fn = tactile_lib.pad_wrenches(m, d, pads)[:, 2]  # the contacts' own normal force
        d = d.replace(xfrc_applied=d.xfrc_applied.at[body].set(w))
        p0, r0 = pose(d)

        def control_step(dd, _):
            dd = physics(steps[1], dd)
            p, r = pose(dd)
            c = (jnp.trace(r0.T @ r) - 1.0) / 2.0
            return dd, (jnp.linalg.norm(p - p0), jnp.arccos(jnp.clip(c, -1.0, 1.0)))

        slip, rot = jax.lax.scan(control_step, d, None, length=steps[0])[1]
        return fn, slip, rot

    return jax.vmap(one)(ctrls, wrenches)


def mjx_rollout(env, grips, wrenches, steps: int):
    """One vmapped MJX run per case: settle the grip for `SETTLE_S`, then hold `steps` control steps under
    the steady xfrc_applied `wrenches` [n, 6]. Returns (normal force per pad after settling [n, 2], slip (m)
    [n, steps], rotation (rad) [n, steps]), slip and rotation in the TCP frame."""
    m = env.mjx_model
    qpos, mocap_pos, mocap_quat = initial_state(env)
    d0 = mjx.make_data(m)
    dtype = d0.qpos.dtype  # float32, or float64 with JAX_ENABLE_X64=1 (a precision check)
    ctrls = jnp.asarray(np.stack([grip_ctrl(env, g) for g in grips]), dtype)
    n_sub = env.cfg.physics.substeps
    d0 = d0.replace(
        qpos=jnp.asarray(qpos, dtype),
        mocap_pos=jnp.asarray(mocap_pos, dtype),
        mocap_quat=jnp.asarray(mocap_quat, dtype),
    )
    # Under x64 mjx.step returns some index fields as int64: start from its own output types.
    d0 = jax.tree.map(lambda a, b: jnp.asarray(a, b.dtype), d0, jax.eval_shape(mjx.step, m, d0))
    out = _rollout(
        m, d0, ctrls, jnp.asarray(np.stack(wrenches), dtype), substep=env.substep,
        body=int(env.task.held_body(env.ids)), tcp=int(env.tcp_site), pads=tuple(env.pad_geom_ids),
        settle=round(SETTLE_S * 30) * n_sub, steps=(steps, n_sub),
    )  # fmt: skip
    return tuple(np.asarray(x) for x in out)


def run_mjx(env, cases: list[tuple]) -> list[dict]:
    """All cases of one env in one MJX rollout, under the loads computed from C's settled grasp (the same
    wrench in both engines); the grip force reported is MJX's own."""
    limits, wrenches = [], []
    for grip in GRIPS:
        sub = [(k, f) for g, k, f in cases if g == grip]
        lim, ws = c_loads(env, env.mj_model, grip, sub)
        limits += [lim] * len(sub)
        wrenches += ws
    fn, slip, rot = mjx_rollout(env, [g for g, _, _ in cases], wrenches, round(HOLD_S * 30))
    out = []
    for i, (_, _, frac) in enumerate(cases):
        seconds = HOLD_S if frac < 1 else SLIDE_S
        k = round(seconds * 30) - 1
        out.append(
            {
                **limits[i],
                "grip_n_c": limits[i]["grip_n"],
                "grip_n": fn[i].tolist(),
                "seconds": seconds,
                "slip_mm": 1e3 * float(slip[i, k]),
                "rot_mrad": 1e3 * float(rot[i, k]),
            }
        )
    return out


def verdict(row: dict) -> bool:
    moved = row["slip_mm"] * 1e-3 if row["kind"] == "tangential" else row["rot_mrad"] * 1e-3 * PAD_ARM
    moved = moved if np.isfinite(moved) else np.inf
    return moved <= HOLD_MAX if row["frac"] < 1 else moved >= SLIDE_MIN


def probe(task: str, lever: str, engine: str) -> list[dict]:
    env = make_env(task, tactile=False, cameras=False, **LEVERS[lever])
    cases = [(grip, kind, frac) for grip in GRIPS for kind, frac in LOADS]
    if engine == "mjx":
        rows = run_mjx(env, cases)
    else:
        noslip = NOSLIP_ITERATIONS if engine == "c_noslip" else 0
        rows = [run_c(env, env.mj_model, grip, kind, frac, noslip) for grip, kind, frac in cases]
    out = []
    for (grip, kind, frac), res in zip(cases, rows):
        row = {"task": task, "lever": lever, "engine": engine, "grip_cmd_n": grip, "kind": kind, "frac": frac, **res}
        row["obeys"] = bool(verdict(row))
        out.append(row)
    return out


def print_rows(rows: list[dict]) -> None:
    for r in rows:
        moved = f"{r['slip_mm']:9.3f} mm" if r["kind"] == "tangential" else f"{r['rot_mrad']:9.2f} mrad"
        print(
            f"{r['task']:20s} {r['lever']:14s} {r['engine']:8s} F={np.mean(r['grip_n']):5.2f} N "
            f"{r['kind']:10s} ×{r['frac']:.1f} over {r['seconds']:4.1f} s: {moved}  {'ok' if r['obeys'] else 'FAIL'}",
            flush=True,
        )


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--tasks", default=",".join(TASKS))
    p.add_argument("--levers", default=",".join(LEVERS))
    p.add_argument("--engines", default="c,c_noslip,mjx", help="c, c_noslip (reference), mjx")
    p.add_argument("--out", default="experiments/results/friction_law/friction_law_cpu.json")
    args = p.parse_args(argv)
    for lever in args.levers.split(","):
        if lever not in LEVERS:
            raise SystemExit(f"unknown lever {lever!r}; choose from {sorted(LEVERS)}")
    done: list[dict] = []
    if os.path.exists(args.out):
        with open(args.out) as f:
            done = json.load(f)["rows"]
    have = {(r["task"], r["lever"], r["engine"]) for r in done}
    os.makedirs(os.path.dirname(args.out) or ".", exist_ok=True)
    for task in args.tasks.split(","):
        for lever in args.levers.split(","):
            for engine in args.engines.split(","):
                if lever in MJX_ONLY and engine != "mjx":
                    continue
                if (task, lever, engine) in have:
                    print_rows([r for r in done if (r["task"], r["lever"], r["engine"]) == (task, lever, engine)])
                    continue
                t0 = time.perf_counter()
                rows = probe(task, lever, engine)
                print_rows(rows)
                print(f"  ({time.perf_counter() - t0:.0f} s)", flush=True)
                done += rows
                with open(args.out, "w") as f:
                    json.dump({"device": jax.devices()[0].device_kind, "rows": done}, f, indent=1)


if __name__ == "__main__":
    main()
