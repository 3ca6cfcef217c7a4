"""Gear-assembly experts (assemble_gear_large / _small): turn the held gear into mesh, lower it onto the
shaft past the fixed gear's teeth, and seat it on the collar.

Phases
  0 ALIGN   hold the gear `hover` above its seat (its bore above the shaft top), turn the hand about the
            vertical by the privileged mesh-phase error (`mesh_yaw_error`: yaw to the nearest phase at
            which a tooth gap faces the fixed gear) and tilt it so the gear plane is level with the
            fixture; centre the gear on the shaft axis.
  1 LOWER   descend at `lower_speed`, re-centring and re-phasing every step; back to ALIGN if the gear
            leaves the axis while still above the shaft top, or if its teeth land on the fixed teeth
            (tooth force with the gear still high: a stall).
  2 SEATED  within `seat_tol` of the seat: hold it there (1 mm above, so nothing presses and creeps).

Closed loop: the gear's pose in the hand is re-measured every step, so a push that shifts or turns the
gear in the grasp changes the hand target, not the plan.
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp

from unitac_jax.data.experts import common
from unitac_jax.sim import ik as ik_lib
from unitac_jax.sim.tasks import assemble as assemble_task

PHASES = ("align", "lower", "seated")


@dataclasses.dataclass(frozen=True)
class AssembleParams:
    hover_clearance: float = 0.006  # m of the bore above the shaft top in ALIGN
    align_tol: float = 0.0004  # m off the shaft axis that allows LOWER
    yaw_tol: float = 0.006  # rad of mesh-phase / tilt error that allows LOWER
    abort_lateral: float = 0.0012  # m
    stall_force: float = 2.0  # N tooth-on-tooth with the gear still high → lift and re-phase
    approach_speed: float = 0.006  # m per control step
    lower_speed: float = 0.001
    hold_above_seat: float = 0.001
    seat_tol: float = 0.0015
    on_track_lateral: float = 0.001
    grip_squeeze: float = 0.020  # the gripper's 40 N limit: pushes must not lever the gear out of the hand
    retry_steps: int = 90  # LOWER longer than this (nominal ≈ 35 steps) → lift and re-phase


def _plan(task, params: AssembleParams, env, es, state, priv, m):
    gear, tcp = priv["object_pos"], priv["tcp_pos"]
    r_tcp = priv["tcp_mat"].reshape(3, 3)
    r_fix = common.quat_to_mat(priv["target_quat"])
    r_gear = common.quat_to_mat(priv["object_quat"])
    seat = priv["target_pos"]  # world position of the gear centre when seated
    local = priv["gear_in_fixture"]
    lateral = jnp.linalg.norm(local[:2])
    height = local[2] - task.seat_z  # gear plane above the seat
    yaw_err = priv["mesh_yaw_error"]
    # Level the gear (its up = fixture up), then turn it into mesh about the fixture's vertical.
    r_tilt = common.rotation_between(r_gear[:, 2], r_fix[:, 2])
    up = r_fix[:, 2]
    k = jnp.array([[0.0, -up[2], up[1]], [up[2], 0.0, -up[0]], [-up[1], up[0], 0.0]])
    r_yaw = jnp.eye(3) - jnp.sin(yaw_err) * k + (1 - jnp.cos(yaw_err)) * (k @ k)  # rotation by -yaw_err
    r_delta = r_yaw @ r_tilt
    angle_err = jnp.linalg.norm(ik_lib.rotvec(r_delta))

    hover = assemble_task.SHAFT_TOP - task.seat_z + assemble_task.TOOTH_Z_HALF + params.hover_clearance
    above_shaft = height > assemble_task.SHAFT_TOP - task.seat_z + assemble_task.TOOTH_Z_HALF
    aligned = (lateral < params.align_tol) & (angle_err < params.yaw_tol)
    at_hover = jnp.abs(height - hover) < 0.002
    stalled = (priv["contact_force"] > params.stall_force) & (height > 0.004)
    phase = es.phase
    phase = common.set_phase(
        phase,
        ((phase == 0) & aligned & at_hover, 1),
        ((phase == 1) & ((above_shaft & (lateral > params.abort_lateral)) | stalled), 0),
        ((phase == 1) & (es.phase_steps > params.retry_steps), 0),
        ((phase == 1) & (height < params.seat_tol) & (lateral < task.success_lateral * 0.7), 2),
        ((phase == 2) & (height > 2 * params.seat_tol), 1),
    )
    goal_height = jnp.where(
        phase == 0,
        hover,
        jnp.where(phase == 1, jnp.maximum(height - params.lower_speed, params.hold_above_seat), params.hold_above_seat),
    )
    gear_goal = seat + up * goal_height  # on the shaft axis: lateral error removed
    tcp_goal = gear_goal - r_delta @ (gear - tcp)
    speed = jnp.where(phase == 0, params.approach_speed, 0.003)
    tcp_target = common.step_toward(tcp, tcp_goal, speed)
    opening = task.grasp_width - params.grip_squeeze
    on_track = (phase >= es.max_phase) & (lateral < params.on_track_lateral) & (angle_err < 3 * params.yaw_tol)
    return phase, es.memory, tcp_target, r_delta @ r_tcp, opening, on_track


def make_assemble_expert(env, params: AssembleParams = AssembleParams()) -> common.Expert:
    task = env.task

    def policy(env, es, state, priv, m):
        return _plan(task, params, env, es, state, priv, m)

    return common.Expert(name=task.name, env=env, phases=PHASES, init_memory=lambda env, priv, key: {}, policy=policy)
