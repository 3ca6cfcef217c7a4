"""Wiping experts (wipe_board, wipe_vase): press the grasped sponge on the surface with a force inside
the task's band and sweep it along the path until every waypoint is covered.

Phases
  0 APPROACH  carry the sponge to `hover` above the first waypoint along its surface normal, the hand
              tilted so the sponge face is parallel to the surface there (board: flat; vase: radial normal,
              tilt limited to `tilt_range`, what the arm reaches).
  1 DESCEND   move along the normal into the surface until the contact force reaches the band.
  2 WIPE      sweep along the path (a continuous parameter s over the waypoints, surface-projected) at
              `wipe_speed`; the sweep only advances while the force is in band and the sponge is on the
              path, so every waypoint it passes is covered. The press depth is a force integrator:
              press += gain · (f_goal − f) each step. At the end of the path the sweep reverses if any
              waypoint is still uncovered.
  3 DONE      every waypoint covered: lift the sponge off and hold.

Closed loop: the sponge's offset in the hand is measured every step (it creeps in the grasp under load
and a push can shift it), the tool target is re-projected on the surface from the fixture's current
pose, and a push that breaks contact during WIPE makes the force integrator press back in place; the
sweep waits until the force is back in band.
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp

from unitac_jax.data.experts import common

PHASES = ("approach", "descend", "wipe", "done")


@dataclasses.dataclass(frozen=True)
class WipeParams:
    hover: float = 0.015  # m above the first waypoint along its normal
    approach_speed: float = 0.006  # m per control step
    descend_speed: float = 0.001
    wipe_speed: float = 0.003  # m per control step along the path (9 cm/s)
    force_goal: float = 5.0  # N, inside the task's band (2–10 N)
    # m of press per N of force error per step. The loop's gain is this times the contact stiffness the
    # press meets: with static friction the sponge is held rigidly (no creep to give), so the gain is low
    # enough that the press does not overshoot the band on the vase's curve.
    force_gain: float = 0.000015
    press_max: float = 0.008  # m
    track_tol: float = 0.006  # m: the sponge must be this close to the path target for the sweep to advance
    lift: float = 0.03  # m lift-off after DONE
    grip_squeeze: float = 0.010  # m below the sponge width (≈ 20 N grip)
    # Reachable hand tilt about world y (rad). The RM75 cannot hold the sponge normal to the vase on its
    # far side (tilt > 0.2 rad needs joint6 past its 2.233 rad limit) nor beyond ≈0.55 rad on the near
    # side (joint4 limit), measured with solve_ik_c along the arc; outside this range the sponge presses
    # with its edge, which still covers the waypoint.
    tilt_range: tuple[float, float] = (-0.5, 0.15)


def surface_at(task, priv, s):
    """Surface point and outward normal at path parameter s (float waypoint index)."""
    wp = priv["waypoints"]
    n = wp.shape[0]
    i0 = jnp.clip(jnp.floor(s), 0, n - 2).astype(jnp.int32)
    frac = jnp.clip(s - i0, 0.0, 1.0)
    p = wp[i0] * (1 - frac) + wp[i0 + 1] * frac
    if task.name == "wipe_vase":
        centre = priv["target_pos"]
        radial = p - centre
        normal = radial / jnp.maximum(jnp.linalg.norm(radial), 1e-9)
        p = centre + normal * priv["surface_radius"]  # the model's radius (domain-randomised)
    else:
        normal = jnp.array([0.0, 0.0, 1.0])  # the board fixture stays level (mocap, translated only)
    return p, normal


def hand_tilt(normal, params):
    """Tilt (rad, about world y) pointing the hand's z along -normal (a path in the x–z plane), limited
    to what the arm can reach."""
    return jnp.clip(jnp.arctan2(normal[0], normal[2]), *params.tilt_range)


def sweep(params, waypoints, s, direction, phase, in_band, off_path):
    """(s, direction) after one step of the sweep along `waypoints` [N, 3]: s advances only while WIPE presses in
    band on the path, and the direction bounces at the path's ends."""
    n_wp = waypoints.shape[0]
    spacing = jnp.linalg.norm(waypoints[1] - waypoints[0])
    advance = (phase == 2) & in_band & (off_path < params.track_tol)
    s_new = s + jnp.where(advance, direction * params.wipe_speed / spacing, 0.0)
    at_end = (s_new >= n_wp - 1) | (s_new <= 0)
    direction = jnp.where(at_end & (phase == 2), -direction, direction)
    return jnp.clip(s_new, 0.0, n_wp - 1.0), direction


def _plan(task, params: WipeParams, env, es, state, priv, m):
    mem = es.memory
    s, press, direction = mem["s"], mem["press"], mem["direction"]
    tcp, r_tcp = priv["tcp_pos"], priv["tcp_mat"].reshape(3, 3)
    r_obj = common.quat_to_mat(priv["object_quat"])
    # The sponge's face: its centre and four corners, in the world [3, 5] and in the TCP frame (the grasp
    # holds them fixed there).
    hx, hy, hz = task.sponge_half
    face = jnp.array([[0.0, 0.0, -hz], [hx, hy, -hz], [hx, -hy, -hz], [-hx, hy, -hz], [-hx, -hy, -hz]])
    face_world = priv["object_pos"][:, None] + r_obj @ face.T
    face_in_tcp = r_tcp.T @ (face_world - tcp[:, None])
    tool, tool_in_tcp = face_world[:, 0], face_in_tcp[:, 0]  # sponge face centre
    force = priv["contact_force"]
    lo, hi = task.force_lo, task.force_hi
    in_band = (force >= lo) & (force <= hi)
    covered = priv["covered"]
    all_covered = jnp.all(covered)

    point, normal = surface_at(task, priv, s)
    yaw0 = jnp.float32(task.home_yaw)
    r_goal = common.rot_y(hand_tilt(normal, params)) @ common.hand_down(yaw0)
    # The face's lowest point along the normal sets the press: where the arm cannot tilt the face parallel
    # to the surface (the vase's far side), an edge touches first and takes the load.
    height = jnp.min(normal @ (face_world - point[:, None]))
    off_path = jnp.linalg.norm((tool - point) - normal * jnp.dot(tool - point, normal))
    phase = es.phase
    phase = common.set_phase(
        phase,
        ((phase == 0) & (off_path < 0.003) & (jnp.abs(height - params.hover) < 0.004), 1),
        ((phase == 1) & (force >= lo + 0.5), 2),
        ((phase == 2) & all_covered, 3),
    )

    s_new, direction = sweep(params, priv["waypoints"], s, direction, phase, in_band, off_path)

    # Press depth: a force integrator while touching (DESCEND/WIPE), reset elsewhere.
    touching = phase >= 1
    press_new = jnp.where(touching, press + params.force_gain * (params.force_goal - force), 0.0)
    press_new = jnp.where(phase == 1, jnp.maximum(press_new, press + params.descend_speed * (force < lo)), press_new)
    press_new = jnp.clip(press_new, -0.004, params.press_max)

    point, normal = surface_at(task, priv, s_new)
    r_goal = common.rot_y(hand_tilt(normal, params)) @ common.hand_down(yaw0)
    standoff = jnp.where(phase == 0, params.hover, jnp.where(phase == 3, params.lift, -press_new))
    # The TCP goal puts the face's lowest point under the goal rotation at `standoff` along the normal, and
    # its centre over the path point.
    drop = jnp.min(normal @ (r_goal @ (face_in_tcp - tool_in_tcp[:, None])))
    tool_goal = point + normal * (standoff - drop)
    tcp_goal = tool_goal - r_goal @ tool_in_tcp
    speed = jnp.where(phase == 0, params.approach_speed, jnp.where(phase == 3, 0.003, 0.004))
    tcp_target = common.step_toward(tcp, tcp_goal, speed)
    opening = task.grasp_width - params.grip_squeeze
    on_track = (phase >= es.max_phase) & jnp.where(phase == 2, in_band & (off_path < params.track_tol), True)
    memory = {**mem, "s": s_new, "press": press_new, "direction": direction}
    return phase, memory, tcp_target, r_goal, opening, on_track


def make_wipe_expert(env, params: WipeParams = WipeParams()) -> common.Expert:
    task = env.task

    def init_memory(env, priv, key):
        return {"s": jnp.zeros(()), "press": jnp.zeros(()), "direction": jnp.ones(())}

    def policy(env, es, state, priv, m):
        return _plan(task, params, env, es, state, priv, m)

    return common.Expert(name=task.name, env=env, phases=PHASES, init_memory=init_memory, policy=policy)
