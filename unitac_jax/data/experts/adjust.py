"""In-hand adjustment experts.

adjust_tube — pivot the grasped tube in the grasp by pressing one end on the table:
  0 TILT    tilt the hand about world y by beta = clip(target + overshoot, ..) so the tube's TCP-x end
            (the end the in-hand angle raises) points down, and hover with that end `hover` above the
            table; full grip.
  1 PRESS   loosen the grip to `press_squeeze` and lower the hand at `press_speed`: the end rests on the
            table and the tube pivots in the grasp toward level; stop as soon as the in-hand angle
            (privileged `measure`) reaches the target.
  2 HOLD    re-tighten the grip and stay in place (`lift` 0: the end keeps resting on the table, which
            stops the soft-friction creep back toward level); back to PRESS if the angle falls short by
            more than half the tolerance (a push or creep turned it back); raise the hand slowly while
            the angle is more than half the tolerance past the target (creep down the fingers with the
            end on the table pivots it on).
  The in-hand angle never exceeds the hand tilt beta, and the arm reaches beta ≤ ≈0.55 rad here (joint4
  limit, as for wipe_vase's near side): the task's targets stop at 0.50 rad for that reason (they
  were 0.26–0.61 rad, whose top ≈15% could not be reached).

adjust_pencil — slide the grasped pencil along its axis (from 15–25 mm off-centre back to near the
middle of the grasp) by pushing its far tip on the stop block:
  0 APPROACH move the hand toward the stop (full grip) until the tip is `contact_gap` from the block face.
  1 PUSH     keep moving toward the stop, the tip on the block; the block's reaction L is the load that can
             slide the pencil. The grip opens, quickly to `push_squeeze`, then by `loosen_rate` per step
             while the tip presses on the block (L ≥ `contact_min`) and the pencil slides slower than
             `slide_speed`: the commanded grip F = kp·squeeze per pad falls until L exceeds the pads'
             Coulomb limit 2μF and the pencil slides through the pads (the in-hand offset, privileged
             `measure`, grows by the hand's travel); the grip holds once it slides at that rate, closes
             a little if it slides faster than twice it, and never opens below `min_squeeze`. PUSH ends
             `stop_early` before the target. While an external push acts (privileged
             `perturb_active`) it grips firmly and holds still.
  2 HOLD     re-grip firmly in place for `regrip_steps`, then back away `retreat` from the block. Back to
             APPROACH if the offset fell short by more than the tolerance (a push slid the pencil back).
  The offset only grows this way (the block is in front of the far tip); an overshoot past the
  tolerance cannot be undone, so the push slows to `fine_speed` over the last millimetres.
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp

from unitac_jax.data.experts import common

PHASES = ("tilt", "press", "hold")
PENCIL_PHASES = ("approach", "push", "hold")


@dataclasses.dataclass(frozen=True)
class PencilParams:
    contact_gap: float = 0.001  # m from the block face that ends APPROACH
    approach_speed: float = 0.004  # m per control step
    push_speed: float = 0.0015  # m per control step while sliding
    # m per control step over the last `fine_zone`: the arm's push on the block grows with this lead (≈ 2.5 N
    # at 1.5 mm), so a much smaller step pushes less than the loosest grip (`min_squeeze`) holds.
    fine_speed: float = 0.001
    fine_zone: float = 0.003
    # m per step the slide should reach: the grip opens while the pencil slides slower than this and closes
    # a little while it slides faster than twice this. Just past the Coulomb limit the pencil stick-slips
    # slowly (≈ 0.2 mm per step at 1.2 N per pad); opening on until it slides at this rate keeps the slide
    # within the episode.
    slide_speed: float = 0.0004
    # m short of the target: re-gripping takes a step, in which the pencil slides on by up to `fine_speed`.
    stop_early: float = 0.0008
    grip_squeeze: float = 0.012  # m (firm: 24 N per pad)
    # m of squeeze PUSH opens to at once: a grip the arm's push on the block cannot overcome (2μF ≈ 12 N at
    # 6 N per pad against a push of a few N), so the pencil is still stuck when the slow loosening starts.
    push_squeeze: float = 0.003
    # m of squeeze per step while the pencil is stuck with its tip on the block (0.2 N of grip per step at
    # kp 2000 N/m): the grip crosses the Coulomb limit of the push load within a step's resolution.
    loosen_rate: float = 0.00015
    # m (0.8 N per pad): the loosest grip. Below it the sliding pencil drops through the fingers under its
    # weight (at 0.2 N per pad it fell out within 20 steps); the block's ≈ 2.5 N push still exceeds 2μF here
    # at the top of the friction randomisation (μ 1.2: 1.9 N).
    min_squeeze: float = 0.0004
    contact_min: float = 0.3  # N of block reaction before loosening: the tip presses on the block
    squeeze_rate: float = 0.0008  # m per step of loosening down to `push_squeeze`
    tighten_rate: float = 0.004  # m per step of tightening
    regrip_steps: int = 4
    retreat: float = 0.02  # m back from where it stopped pushing


def _pencil_plan(task, params: PencilParams, env, es, state, priv, m):
    tcp = priv["tcp_pos"]
    r_tcp = priv["tcp_mat"].reshape(3, 3)
    offset, target = priv["measure"], priv["target"]
    home = jnp.asarray(env.ctx.tcp_pos, jnp.float32)
    r_goal = common.hand_down(jnp.float32(task.home_yaw))
    stop = priv["target_pos"]
    # Direction toward the stop (horizontal), the far tip (the end facing the block) and its gap.
    u = jnp.array([stop[0] - home[0], stop[1] - home[1], 0.0])
    u = u / jnp.maximum(jnp.linalg.norm(u), 1e-6)
    axis_w = r_tcp @ priv["axis_in_hand"]
    reach = task.half_length + task.radius
    end_a, end_b = priv["object_pos"] + axis_w * reach, priv["object_pos"] - axis_w * reach
    far_tip = jnp.where(jnp.dot(end_a, u) > jnp.dot(end_b, u), end_a, end_b)
    face = jnp.dot(stop, u) - task.stop_half[0]
    gap = face - jnp.dot(far_tip, u)
    remaining = target - offset
    phase = es.phase
    phase = common.set_phase(
        phase,
        ((phase == 0) & (gap < params.contact_gap + 0.0005), 1),
        ((phase == 1) & (remaining <= params.stop_early), 2),
        ((phase == 2) & (remaining > task.tolerance), 0),
    )
    # While an external push acts, grip firmly and stop sliding (a loosely held 10 g pencil spins).
    pushed = jnp.any(priv["perturb_active"])
    # Goal along u; height and the lateral position stay at home (the block is wide, ±1 cm in y).
    along = jnp.dot(tcp - home, u)
    push_step = jnp.where(remaining < params.fine_zone, params.fine_speed, params.push_speed)
    hold_x = jnp.where((phase == 2) & (es.phase != 2), along - params.retreat, es.memory["hold_along"])
    lifting = es.phase_steps >= params.regrip_steps
    goal_along = jnp.where(
        phase == 0,
        along + gap - params.contact_gap,
        jnp.where(
            phase == 1,
            along + jnp.where(pushed, 0.0, jnp.clip(remaining, 0.0, push_step)),
            jnp.where(lifting, hold_x, along),
        ),
    )
    goal = home + u * goal_along
    speed = jnp.where(
        phase == 0, params.approach_speed, jnp.where(phase == 1, params.push_speed, params.approach_speed)
    )
    tcp_target = common.step_toward(tcp, goal, speed)
    loose = (phase == 1) & ~pushed
    # Open while the pencil, its tip pressing on the block, slides slower than `slide_speed`; close a little
    # while it slides faster than twice that; else hold the grip.
    rate = offset - es.memory["prev_offset"]
    pressing = priv["contact_force"] >= params.contact_min
    current = es.memory["squeeze"]
    trim = jnp.where(
        pressing & (rate < params.slide_speed),
        -params.loosen_rate,
        jnp.where(rate > 2.0 * params.slide_speed, params.loosen_rate, 0.0),
    )
    push_goal = jnp.where(current > params.push_squeeze, params.push_squeeze, current + trim)
    squeeze_goal = jnp.where(loose, jnp.maximum(push_goal, params.min_squeeze), params.grip_squeeze)
    squeeze = current + jnp.clip(squeeze_goal - current, -params.squeeze_rate, params.tighten_rate)
    opening = task.grasp_width - squeeze
    on_track = (phase >= es.max_phase) & jnp.where(phase == 2, jnp.abs(remaining) < task.tolerance, True)
    memory = {**es.memory, "hold_along": hold_x, "squeeze": squeeze, "prev_offset": offset}
    return phase, memory, tcp_target, r_goal, opening, on_track


@dataclasses.dataclass(frozen=True)
class TubeParams:
    overshoot: float = 0.12  # rad of hand tilt beyond the target
    max_tilt: float = 0.55  # rad the arm reaches
    hover: float = 0.01  # m of the low end above the table in TILT
    approach_speed: float = 0.005
    press_speed: float = 0.0008  # m per step down while pivoting
    grip_squeeze: float = 0.007  # m (full grip)
    press_squeeze: float = 0.002  # m (loose enough to pivot)
    # HOLD stays where PRESS stopped, the end resting on the table: MuJoCo's soft friction lets the tube
    # creep back toward level under its own weight once lifted (measured: up to 0.05 rad in 70 steps),
    # and the table blocks that direction. (Earlier 3 cm lift: most clean failures lost the angle there.)
    lift: float = 0.0
    stop_early: float = 0.02  # rad: stop pressing this far before the target (the tube settles on)
    repress: float = 0.5  # × tolerance: HOLD goes back to PRESS when the angle falls this far short
    # While the end rests on the table in HOLD, the tube creeps down the fingers and that pivots it on past
    # the target (clean 300-step episodes ended 4-6° over); HOLD raises the hand `relieve_speed` per step
    # while the angle is more than `relieve` × tolerance past the target, which takes the load off the end.
    relieve: float = 0.5
    relieve_speed: float = 0.0003  # m per step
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
    low_end = jnp.where(
        low_end[2] < (centre - axis_w * (task.half_length + task.radius))[2],
        low_end,
        centre - axis_w * (task.half_length + task.radius),
    )
    end_height = low_end[2] - task.radius
    tilt_ok = jnp.linalg.norm(r_tcp[:, 2] - r_goal[:, 2]) < 0.03
    phase = es.phase
    phase = common.set_phase(
        phase,
        ((phase == 0) & tilt_ok & (jnp.abs(end_height - params.hover) < 0.003), 1),
        ((phase == 1) & (angle >= target - params.stop_early), 2),
        ((phase == 2) & (angle < target - params.repress * task.tolerance), 1),
    )
    down = jnp.array([0.0, 0.0, 1.0])
    goal = jnp.where(
        phase == 0,
        tcp + down * (params.hover - end_height),
        jnp.where(phase == 1, tcp - down * params.press_speed, tcp + down * params.lift),
    )
    # HOLD lifts once (to `lift` above where it stopped pressing): latch the height; then raise it while the
    # angle is past the target (the relief).
    over = (phase == 2) & (angle > target + params.relieve * task.tolerance)
    hold_z = jnp.where(
        (phase == 2) & (es.phase != 2),
        tcp[2] + params.lift,
        es.memory["hold_z"] + jnp.where(over, params.relieve_speed, 0.0),
    )
    # Re-grip in place for `regrip_steps` before lifting: lifting a loosely held tube lets it swing.
    lifting = es.phase_steps >= params.regrip_steps
    goal = jnp.where(phase == 2, jnp.where(lifting, goal.at[2].set(hold_z), tcp), goal)
    speed = jnp.where(phase == 1, params.press_speed, params.approach_speed)
    tcp_target = common.step_toward(tcp, goal, speed)
    squeeze = jnp.where(phase == 1, params.press_squeeze, params.grip_squeeze)
    opening = task.grasp_width - squeeze
    on_track = (phase >= es.max_phase) & jnp.where(phase == 2, jnp.abs(angle - target) < task.tolerance, True)
    return phase, {**es.memory, "hold_z": hold_z}, tcp_target, r_goal, opening, on_track


def make_adjust_expert(env, params=None) -> common.Expert:
    task = env.task
    if task.name == "adjust_pencil":
        pp = params if params is not None else PencilParams()

        def pencil_policy(env, es, state, priv, m):
            return _pencil_plan(task, pp, env, es, state, priv, m)

        return common.Expert(
            name=task.name,
            env=env,
            phases=PENCIL_PHASES,
            init_memory=lambda env, priv, key: {
                "hold_along": jnp.zeros((), jnp.float32),
                "squeeze": jnp.float32(pp.grip_squeeze),
                "prev_offset": priv["measure"],
            },
            policy=pencil_policy,
        )
    tp = params if params is not None else TubeParams()

    def policy(env, es, state, priv, m):
        return _tube_plan(task, tp, env, es, state, priv, m)

    return common.Expert(
        name=task.name,
        env=env,
        phases=PHASES,
        init_memory=lambda env, priv, key: {"hold_z": priv["tcp_pos"][2]},
        policy=policy,
    )
