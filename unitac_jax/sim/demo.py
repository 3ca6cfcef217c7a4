"""A look at the scene: a scripted insert (or wipe) with privileged state + DLS IK, as a PNG contact sheet.

  python -m unitac_jax.sim.demo --task insert_usb --out out

The script (not a learned policy): align the grasped object over its target using the privileged poses,
descend / press, and record both cameras and both pads' tactile channels (normal, shear x, shear y)
over time, plus the pad normal forces. Writes `<out>/<task>_contact_sheet.png` and a JSON summary.
"""

from __future__ import annotations

import argparse
import json
import os

import jax
import jax.numpy as jnp
import numpy as np

from unitac_jax.sim import ik, make_env

_DOWN = jnp.array([[-1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, -1.0]])


def _yaw_of(quat):
    w, x, y, z = quat[0], quat[1], quat[2], quat[3]
    return jnp.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def _rz(yaw):
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    return jnp.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def scripted_action(env, state, t):
    """Joint targets for control step t: a goal TCP pose from privileged state, one IK step toward it."""
    p = env.privileged(state)
    tcp = p["tcp_pos"]
    if "tip_pos" in p:  # insertion: tip over the mouth, then down at 2 cm/s
        align = p["target_pos"] - p["tip_pos"]
        hover = 0.006 - jnp.clip((t - 30) * (0.02 / 30.0), 0.0, 0.017)  # stop 1 mm above the floor
        goal = tcp + jnp.array([align[0], align[1], align[2] + hover])
        yaw = _yaw_of(p["target_quat"])
    else:  # wiping: sweep the waypoint path pressing 4 mm past first contact
        wp = p["waypoints"]
        i = jnp.clip((t - 20) // 6, 0, wp.shape[0] - 1)
        sponge_bottom = p["object_pos"][2] - env.task.sponge_half[2]
        press = jnp.where(t < 20, 0.01, -0.004)
        goal = (
            tcp
            + (wp[i] - jnp.array([p["object_pos"][0], p["object_pos"][1], sponge_bottom]))
            + jnp.array([0.0, 0.0, press])
        )
        yaw = 0.0
    step_goal = tcp + jnp.clip(goal - tcp, -0.01, 0.01)  # ≤ 1 cm per control step
    q = ik.ik_step(env.mjx_model, state.data, env.tcp_site, step_goal, _rz(yaw) @ _DOWN)
    return jnp.concatenate([q, state.target[7:]])


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--task", default="insert_usb")
    ap.add_argument("--out", default="out")
    ap.add_argument("--steps", type=int, default=90)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--image-size", type=int, default=96)
    ap.add_argument("--frames", type=int, default=8, help="columns of the contact sheet")
    ap.add_argument("--perturbation", default="clean")
    args = ap.parse_args(argv)

    env = make_env(
        args.task, perturbation=args.perturbation, **{"camera.height": args.image_size, "camera.width": args.image_size}
    )

    @jax.jit
    def rollout(key):
        s0 = env.reset(key)

        def body(s, t):
            s = env.step(s, scripted_action(env, s, t))
            priv = env.privileged(s)
            rec = {
                "images": s.obs["images"],
                "tactile": s.obs["tactile"],
                "pad_wrench": s.info["pad_wrench"],
                "success": s.success,
                "object_pos": priv["object_pos"],
                "contact_force": priv["contact_force"],
            }
            return s, rec

        return jax.lax.scan(body, s0, jnp.arange(args.steps))

    final, rec = rollout(jax.random.PRNGKey(args.seed))
    rec = jax.tree_util.tree_map(np.asarray, rec)
    os.makedirs(args.out, exist_ok=True)
    png = os.path.join(args.out, f"{args.task}_contact_sheet.png")
    _contact_sheet(rec, png, args.task, args.frames)
    summary = {
        "task": args.task,
        "steps": args.steps,
        "success_final": bool(final.success),
        "ever_success": bool(final.ever_success),
        "max_pad_normal_force_N": float(rec["pad_wrench"][..., 2].max()),
        "max_object_contact_force_N": float(rec["contact_force"].max()),
        "max_tactile_normal_mm": float(rec["tactile"][..., 0].max()),
        "png": png,
    }
    with open(os.path.join(args.out, f"{args.task}_summary.json"), "w") as f:
        json.dump(summary, f, indent=2)
    print(json.dumps(summary, indent=2))


def _contact_sheet(rec, path, task, n_frames):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    T = rec["images"].shape[0]
    cols = np.linspace(0, T - 1, n_frames).round().astype(int)
    rows = [("wrist cam", None), ("first-person cam", None)]
    chans = ["normal", "shear x", "shear y"]
    rows += [(f"{pad} pad {c}", (pi, ci)) for pi, pad in enumerate(("left", "right")) for ci, c in enumerate(chans)]
    fig = plt.figure(figsize=(2.0 * n_frames, 2.0 * len(rows) + 2.5))
    gs = fig.add_gridspec(len(rows) + 1, n_frames, height_ratios=[1] * len(rows) + [1.4])
    tac = rec["tactile"]
    lim_n = max(float(tac[..., 0].max()), 1e-3)
    lim_s = max(float(np.abs(tac[..., 1:]).max()), 1e-3)
    for r, (label, idx) in enumerate(rows):
        for c, t in enumerate(cols):
            ax = fig.add_subplot(gs[r, c])
            if idx is None:
                ax.imshow(rec["images"][t, r])
            else:
                pi, ci = idx
                img = tac[t, pi, :, :, ci]
                if ci == 0:
                    ax.imshow(img, cmap="magma", vmin=0, vmax=lim_n)
                else:
                    ax.imshow(img, cmap="coolwarm", vmin=-lim_s, vmax=lim_s)
            ax.set_xticks([])
            ax.set_yticks([])
            if r == 0:
                ax.set_title(f"t = {t / 30:.2f} s", fontsize=9)
            if c == 0:
                ax.set_ylabel(label, fontsize=8)
    ax = fig.add_subplot(gs[-1, :])
    time = np.arange(T) / 30.0
    ax.plot(time, rec["pad_wrench"][:, 0, 2], label="left pad normal force (N)")
    ax.plot(time, rec["pad_wrench"][:, 1, 2], label="right pad normal force (N)")
    ax.plot(time, rec["contact_force"], label="object–fixture contact force (N)")
    ax.plot(
        time, rec["success"].astype(float) * max(1.0, float(rec["pad_wrench"][..., 2].max())), "k--", label="success"
    )
    ax.set_xlabel("time (s)")
    ax.legend(fontsize=8, loc="upper left")
    fig.suptitle(f"{task}: cameras and gel fields (normal 0–{lim_n:.2f} mm, shear ±{lim_s:.3f} mm)")
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)


if __name__ == "__main__":
    main()
