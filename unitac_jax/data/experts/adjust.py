"""In-hand adjustment experts.

adjust_tube — pivot the grasped tube in the grasp by pressing one end on the table:
  0 TILT    tilt the hand about world y by beta = clip(target + overshoot, ..) so the tube's TCP-x end
            (the end the in-hand angle raises) points down, and hover with that end `hover` above the
            table; full grip.
  1 PRESS   loosen the grip to `press_squeeze` and lower the hand at `press_speed`: the end rests on the
            table and the tube pivots in the grasp toward level; stop as soon as the in-hand angle
            (privileged `measure`) reaches the target.
  2 HOLD    re-tighten the grip in place for `regrip_steps`, then lift off; drop back to PRESS if the angle fell short by more than the
            tolerance (e.g. a push turned it back).
  The in-hand angle never exceeds the hand tilt beta, and the arm reaches beta ≤ ≈0.55 rad here (joint4
  limit, as for wipe_vase's near side): targets above that (the top ≈15% of 0.26–0.61 rad) cannot be
  reached this way.

adjust_pencil — not implemented: see `make_adjust_expert`.
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp

from unitac_jax.data.experts import common

PHASES = ("tilt", "press", "hold")


@dataclasses.dataclass(frozen=True)
class TubeParams:
    overshoot: float = 0.12  # rad of hand tilt beyond the target
    max_tilt: float = 0.55  # rad the arm reaches
    hover: float = 0.01  # m of the low end above the table in TILT
    approach_speed: float = 0.005
    press_speed: float = 0.0008  # m per step down while pivoting
    grip_squeeze: float = 0.007  # m (full grip)
    press_squeeze: float = 0.002  # m (loose enough to pivot)
    lift: float = 0.03
    stop_early: float = 0.02  # rad: stop pressing this far before the target (the tube settles on)
    regrip_steps: int = 6


def _tube_plan(task, params: TubeParams, env, es, state, priv, m):
    tcp = priv["tcp_pos"]
    r_tcp = priv["tcp_mat"].reshape(3, 3)
    angle, target = priv["measure"], priv["target"]
    beta = jnp.minimum(target + params.overshoot, params.max_tilt)
    r_goal = common.rot_y(-beta) @ common.hand_down(jnp.float32(task.home_yaw))
    # Low end of the tube (world), its height above the table.
    centre = priv["object_pos"]
    axis_w = r_tcp @ priv["axis_in_hand"]
    low_end = centre + axis_w * (task.half_length + task.radius)
    low_end = jnp.where(low_end[2] < (centre - axis_w * (task.half_length + task.radius))[2], low_end,
                        centre - axis_w * (task.half_length + task.radius))
    end_height = low_end[2] - task.radius
    tilt_ok = jnp.linalg.norm(r_tcp[:, 2] - r_goal[:, 2]) < 0.03
    phase = es.phase
    phase = common.set_phase(
        phase,
        ((phase == 0) & tilt_ok & (jnp.abs(end_height - params.hover) < 0.003), 1),
        ((phase == 1) & (angle >= target - params.stop_early), 2),
        ((phase == 2) & (angle < target - task.tolerance), 1),
    )
    down = jnp.array([0.0, 0.0, 1.0])
    goal = jnp.where(phase == 0, tcp + down * (params.hover - end_height),
                     jnp.where(phase == 1, tcp - down * params.press_speed, tcp + down * params.lift))
    # HOLD lifts once (to `lift` above where it stopped pressing): latch the height.
    hold_z = jnp.where((phase == 2) & (es.phase != 2), tcp[2] + params.lift, es.memory["hold_z"])
    # Re-grip in place for `regrip_steps` before lifting: lifting a loosely held tube lets it swing.
    lifting = es.phase_steps >= params.regrip_steps
    goal = jnp.where(phase == 2, jnp.where(lifting, goal.at[2].set(hold_z), tcp), goal)
    speed = jnp.where(phase == 1, params.press_speed, params.approach_speed)
    tcp_target = common.step_toward(tcp, goal, speed)
    squeeze = jnp.where(phase == 1, params.press_squeeze, params.grip_squeeze)
    opening = task.grasp_width - squeeze
    on_track = (phase >= es.max_phase) & jnp.where(phase == 2, jnp.abs(angle - target) < task.tolerance, True)
    return phase, {**es.memory, "hold_z": hold_z}, tcp_target, r_goal, opening, on_track


def make_adjust_expert(env, params: TubeParams = TubeParams()) -> common.Expert:
    task = env.task
    if task.name == "adjust_pencil":
        raise NotImplementedError(
            "adjust_pencil: no expert. The target offset (−25…−15 mm along TCP x) needs the pencil to slide "
            "toward world +x in the hand, but the stop block stands in front (+x) of the pencil's far tip: "
            "pushing against it slides the pencil the other way (offset grows). Either the stop must face the "
            "near (−x) tip or the target range must be positive (see the report to the scene)."
        )

    def policy(env, es, state, priv, m):
        return _tube_plan(task, params, env, es, state, priv, m)

    return common.Expert(name=task.name, env=env, phases=PHASES,
                         init_memory=lambda env, priv: {"hold_z": priv["tcp_pos"][2]}, policy=policy)
