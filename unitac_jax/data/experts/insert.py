"""Insertion experts (insert_usb, insert_plug): align the plug over the socket by privileged pose, descend.

Phases
  0 ALIGN   hover the plug tip 5 mm above the socket mouth, turning (and if a push tilted the plug in the
            grasp, tilting) the hand so the plug's axes match the socket's (the plug is 180°-symmetric:
            the nearer of the two matching orientations is used) and moving it until the tip is within
            `align_tol` of the socket axis.
  1 INSERT  descend at `insert_speed` while re-centring every step; knocked back to ALIGN if the tip leaves
            the axis before it has entered the mouth, or jams on a wall top (tip force with no depth).
  2 SEATED  the tip is past the success depth: hold it just above the socket floor, keep centring;
            back to INSERT if a push pulls it out above `reseat_depth`.

Closed loop: every step the TCP target is recomputed from the current tip and socket poses (the plug may
have shifted or turned in the grasp after a push), so the same rules recover from any displacement.
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np

from unitac_jax.data.experts import common
from unitac_jax.sim import ik as ik_lib

PHASES = ("align", "insert", "seated")


@dataclasses.dataclass(frozen=True)
class InsertParams:
    hover: float = 0.005  # m above the mouth in ALIGN
    align_tol: float = 0.00015  # m: tip-to-axis distance that allows the descent
    yaw_tol: float = 0.01  # rad of plug-to-socket orientation error (tilt and yaw)
    abort_lateral: float = 0.0006  # m: off-axis before entering → back to ALIGN
    jam_force: float = 4.0  # N on the tip while not yet inside → lift and re-align
    approach_speed: float = 0.006  # m per control step (18 cm/s)
    insert_speed: float = 0.0006  # m per control step (18 mm/s)
    # SEATED holds the tip this far *above* the socket floor: pressing on the floor makes MuJoCo's soft
    # friction creep the plug up through the grasp (measured ≈ 0.12 mm per step at 2 N), so don't.
    floor_gap: float = 0.0005
    reseat_depth: float = 0.008  # m
    on_track_lateral: float = 0.0005  # m: "back on track" after a push
    grip_squeeze: float = 0.007  # m commanded below the object's width (≈ 14 N grip at 2000 N/m)


def _target_rotation(r_obj, r_sock):
    """The socket-aligned plug orientation nearest the current one (the plug is 180°-symmetric about z)."""
    flip = jnp.diag(jnp.array([-1.0, -1.0, 1.0]))
    candidates = jnp.stack([r_sock, r_sock @ flip])
    # trace(R_t R_objᵀ) is 1 + 2 cos(angle): the larger, the closer.
    score = jnp.einsum("kij,ij->k", candidates, r_obj)
    return candidates[jnp.argmax(score)]


def _plan(task, params: InsertParams, env, es, state, priv, m):
    tip, tcp = priv["tip_pos"], priv["tcp_pos"]
    r_tcp = priv["tcp_mat"].reshape(3, 3)
    r_sock = common.quat_to_mat(priv["target_quat"])
    r_obj = common.quat_to_mat(priv["object_quat"])
    mouth = priv["target_pos"]
    local = priv["tip_in_target"]
    lateral = jnp.linalg.norm(local[:2])
    depth = -local[2]
    # Full orientation correction: a push can turn *and tilt* the plug in the grasp (the pads have no
    # torsional friction), so the hand turns by the rotation that takes the plug onto the socket axes.
    r_delta = _target_rotation(r_obj, r_sock) @ r_obj.T
    angle_err = jnp.linalg.norm(ik_lib._rotvec(r_delta))  # pylint: disable=protected-access

    floor_depth = task.socket_depth
    inside = depth > 0.0005
    aligned = (lateral < params.align_tol) & (angle_err < params.yaw_tol)
    at_hover = jnp.abs(depth + params.hover) < 0.0015
    jammed = (priv["contact_force"] > params.jam_force) & ~inside
    phase = es.phase
    phase = common.set_phase(
        phase,
        ((phase == 0) & aligned & at_hover, 1),
        ((phase == 1) & ((~inside & ((lateral > params.abort_lateral) | (angle_err > 3 * params.yaw_tol))) | jammed), 0),
        ((phase == 1) & (depth >= task.success_depth + 0.0005) & (lateral <= task.success_lateral * 0.6), 2),
        ((phase == 2) & (depth < params.reseat_depth), 1),
    )

    # Tip target in the socket frame → world; the descent is rate limited, the approach less so.
    hover_tip = mouth + r_sock[:, 2] * params.hover
    deep_tip = mouth - r_sock[:, 2] * (floor_depth - params.floor_gap)
    insert_tip = common.step_toward(tip, deep_tip, params.insert_speed)
    tip_goal = jnp.where(phase == 0, hover_tip, jnp.where(phase == 1, insert_tip, deep_tip))
    # Centre at every phase: the goal is projected onto the socket axis (its off-axis part is zero).
    tip_goal = mouth + r_sock[:, 2] * jnp.dot(tip_goal - mouth, r_sock[:, 2])

    # Turn the hand by r_delta about the TCP; the tip swings with it.
    tcp_goal = tip_goal - r_delta @ (tip - tcp)
    speed = jnp.where(phase == 0, params.approach_speed, 3 * params.insert_speed)
    tcp_target = common.step_toward(tcp, tcp_goal, speed)
    opening = task.grasp_width - params.grip_squeeze
    on_track = (phase >= es.max_phase) & (lateral < params.on_track_lateral) & (angle_err < 3 * params.yaw_tol)
    return phase, es.memory, tcp_target, r_delta @ r_tcp, opening, on_track


def make_insert_expert(env, params: InsertParams = InsertParams()) -> common.Expert:
    task = env.task

    def policy(env, es, state, priv, m):
        return _plan(task, params, env, es, state, priv, m)

    return common.Expert(name=task.name, env=env, phases=PHASES, init_memory=lambda env, priv: {}, policy=policy)
