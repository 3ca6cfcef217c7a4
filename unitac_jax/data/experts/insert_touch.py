"""Observable insertion expert (insert_usb, insert_plug): aim by a camera-grade estimate, find the mouth by touch.

The privileged expert (`insert.py`) servos on the exact socket pose; a student sees the socket through
cameras whose localisation error (experiments/probes/camera_localisation.py) is several times the 0.3 mm
clearance, so that expert's behaviour shows nothing a student could have inferred from touch. This one acts
only on what a sensor-equipped robot knows:

- a camera-grade estimate, taken once at reset (the plug occludes the mouth from the wrist camera once it
  is over it): the mouth's position and the socket's yaw with Gaussian errors of `camera_xy_std`,
  `camera_z_std`, `camera_yaw_std` (the probe's figures), and the plug's pose in the hand;
- `InsertObservation`: the joint state (the TCP pose is its forward kinematics) and the two gel fields.

It never reads the socket or plug pose after reset: `policy` builds an `InsertObservation` from the state
and passes only that and its own memory to `plan` (tests/data/test_insert_touch.py poisons every privileged
field and the task bodies' poses in the sim state and checks the actions do not change).

Phases
  0 APPROACH  hover the (estimated) tip `hover` above the estimated mouth, hand turned to the estimated yaw.
  1 DESCEND   go down at `descend_speed`. Touch: the pads' shear leaving its value at the start of the
              descent by `contact_shear` (the face pushing the plug up through the grasp) → SEARCH, the
              height of first contact remembered as the face. Reaching `entry_depth` below the
              estimated mouth without contact → INSERT (the estimate was inside the clearance).
  2 SEARCH    press the tip `press` below the face and slide it along an Archimedean spiral about the
              estimate (pitch `spiral_pitch`, below the 0.6 mm of play, so some turn passes within the
              clearance of the mouth), at `slide_speed`, with the firm grip. The pin drops in when it is
              over the mouth: the tip `drop_depth` below the face → INSERT. A spiral past
              `search_radius` starts again.
  3 INSERT    descend at `insert_speed` from where the drop happened (the walls guide the pin), to
              `floor_gap` above the floor; the tip `success_depth` + 0.5 mm below the face → SEATED.
              Stuck for `retry_steps` → SEARCH.
  4 SEATED    hold the hand still with the firm grip (the socket's latch holds the plug).

`touch=False` gives the vision-only version for comparison: the same estimate, no contact sensing, so
DESCEND runs on to the full depth at the estimate (a plug that meets the face stays on it).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from unitac_jax.data.experts import common

PHASES = ("approach", "descend", "search", "insert", "seated")


@struct.dataclass
class InsertObservation:
    """What the observable expert reads each step: joint state and touch, nothing of the socket or plug."""

    tcp_pos: jax.Array  # [3] m, forward kinematics of the arm's joint state
    tcp_mat: jax.Array  # [3, 3]
    proprio: jax.Array  # [16] q_arm, opening, qd_arm, d opening / dt
    tactile: jax.Array  # [2, H, W, 3] gel fields (normal, shear x, shear y) in mm


def observe(env, state) -> InsertObservation:
    d = state.data
    return InsertObservation(
        tcp_pos=d.site_xpos[env.tcp_site],
        tcp_mat=d.site_xmat[env.tcp_site].reshape(3, 3),
        proprio=state.obs["proprio"],
        tactile=state.obs["tactile"],
    )


@dataclasses.dataclass(frozen=True)
class TouchInsertParams:
    # Camera-grade estimate errors (1 σ): the tip-to-mouth offset error of the wrist camera's socket and
    # plug masks at the 32 px training presets, camera_localisation's held-out figure. The cameras do not
    # resolve the socket's yaw at any preset (the plug hides the socket's centre), and this expert does not
    # search yaw by touch yet, so `camera_yaw_std` is a yaw known by other means (a fixture squared to the
    # table); docs/EXPERTS.md.
    camera_xy_std: float = 0.0013  # m, per horizontal axis
    camera_z_std: float = 0.001  # m
    camera_yaw_std: float = 0.01  # rad
    touch: bool = True  # False: the vision-only version (no contact sensing, no search)
    hover: float = 0.004  # m above the estimated mouth in APPROACH
    approach_tol: float = 0.0005  # m: tip within this of the hover point allows the descent
    yaw_tol: float = 0.01  # rad of hand-to-goal yaw error that allows the descent
    max_turn: float = 0.12  # rad of hand turn per control step
    approach_speed: float = 0.006  # m per control step
    descend_speed: float = 0.0004  # m per control step
    entry_depth: float = 0.002  # m below the estimated mouth without contact: the pin is in
    contact_shear: float = 0.015  # mm of mean pad shear change that means the face was touched
    # SEARCH commands the tip `press` below the felt face and counts the pin as dropped into the mouth once
    # the tip is `drop_depth` below it: the pressed pin stays within ≈ 0.15 mm of the face (contact
    # penetration and servo lag), so it never reads as dropped while on the face.
    press: float = 0.001  # m (2 mm dragged the pin off the spiral by the face's friction)
    drop_depth: float = 0.0006  # m
    spiral_pitch: float = 0.0005  # m between spiral turns
    slide_speed: float = 0.0002  # m per control step along the spiral
    search_radius: float = 0.004  # m: the spiral restarts beyond it (≈ 3 camera σ)
    insert_speed: float = 0.0006  # m per control step
    floor_gap: float = 0.0005  # m above the socket floor where INSERT ends (the latch's seat)
    retry_steps: int = 60
    insert_squeeze: float = 0.009  # m below the object's width (18 N) while approaching and inserting
    # SEARCH presses the plug on the face: the firm grip (40 N, the gripper's limit) keeps it from
    # slipping up through the pads, which would read as a drop.
    grip_squeeze: float = 0.020  # m, in SEARCH and once seated

    def __post_init__(self):
        for f in ("camera_xy_std", "camera_z_std", "camera_yaw_std"):
            v = getattr(self, f)
            if not (np.isfinite(v) and v >= 0):
                raise ValueError(f"TouchInsertParams.{f} must be a standard deviation >= 0, got {v}")
        if not 0 < self.spiral_pitch:
            raise ValueError(f"TouchInsertParams.spiral_pitch must be > 0 (m), got {self.spiral_pitch}")


def camera_estimate(params: TouchInsertParams, env, priv, key) -> dict:
    """The reset-time camera estimate (memory arrays): the mouth [3] and socket heading with the
    camera's errors, the tip in the TCP frame [3] and the plug's heading relative to the hand.
    The only place the expert sees simulator truth, standing in for the cameras' pose estimate."""
    k_xy, k_z, k_yaw = jax.random.split(key, 3)
    r_tcp = priv["tcp_mat"].reshape(3, 3)
    noise = jnp.concatenate(
        [params.camera_xy_std * jax.random.normal(k_xy, (2,)), params.camera_z_std * jax.random.normal(k_z, (1,))]
    )
    r_sock = common.quat_to_mat(priv["target_quat"])
    r_obj = common.quat_to_mat(priv["object_quat"])
    return {
        "mouth_est": priv["target_pos"] + noise,
        "socket_yaw_est": common.heading(r_sock, 0) + params.camera_yaw_std * jax.random.normal(k_yaw, ()),
        "tip_in_tcp": r_tcp.T @ (priv["tip_pos"] - priv["tcp_pos"]),
        "plug_yaw_in_hand": common.wrap_angle(common.heading(r_obj, 0) - common.tcp_yaw(r_tcp)),
    }


def shear_feature(tactile: jax.Array) -> jax.Array:
    """[4]: each pad's shear field averaged over its taxels (mm), x and y per pad: proportional to the
    pad's tangential load (the gel model's integral) and independent of the field's resolution."""
    return jnp.mean(tactile[..., 1:3], axis=(1, 2)).reshape(-1)


def init_memory(params: TouchInsertParams, env, priv, key) -> dict:
    return {
        **camera_estimate(params, env, priv, key),
        "shear0": jnp.zeros(4, jnp.float32),
        "d_shear": jnp.zeros((), jnp.float32),
        "face_z": jnp.zeros((), jnp.float32),
        "felt": jnp.zeros((), bool),
        "theta": jnp.zeros((), jnp.float32),
        "found_xy": jnp.zeros(2, jnp.float32),
    }


def plan(task, params: TouchInsertParams, es, obs: InsertObservation):
    """(phase, memory, tcp_target, tcp_mat_target, opening, on_track) from the observation and memory only."""
    mem = es.memory
    tcp, r_tcp = obs.tcp_pos, obs.tcp_mat
    tip = tcp + r_tcp @ mem["tip_in_tcp"]
    mouth = mem["mouth_est"]
    shear = shear_feature(obs.tactile)
    # Change from the grasp's own load (the plug's weight), tracked while approaching; smoothed over two
    # steps: the gel's noise floor alone moves the mean shear by a few µm.
    d_shear = jnp.where(es.phase == 0, 0.0, 0.5 * mem["d_shear"] + 0.5 * jnp.linalg.norm(shear - mem["shear0"]))
    touch = jnp.asarray(params.touch)

    # Hand yaw that puts the plug's heading on the socket's (modulo π: both plugs are 180°-symmetric).
    yaw = common.tcp_yaw(r_tcp)
    yaw_err = common.wrap_angle(mem["socket_yaw_est"] - mem["plug_yaw_in_hand"] - yaw, np.pi)
    turn = jnp.clip(yaw_err, -params.max_turn, params.max_turn)

    phase, steps = es.phase, es.phase_steps
    hover_pt = jnp.concatenate([mouth[:2], mouth[2:] + params.hover])
    at_hover = (jnp.linalg.norm(tip - hover_pt) < params.approach_tol) & (jnp.abs(yaw_err) < params.yaw_tol)
    contact = touch & (d_shear > params.contact_shear)
    entered = tip[2] < mouth[2] - params.entry_depth
    face_z = jnp.where((phase == 1) & contact, tip[2], mem["face_z"])
    dropped = tip[2] < face_z - params.drop_depth
    seated_depth = task.success_depth + 0.0005
    felt = mem["felt"] | ((phase == 1) & contact)
    ref_z = jnp.where(felt, face_z, mouth[2])  # the felt face, else the estimate
    seated = tip[2] < ref_z - seated_depth
    new = common.set_phase(
        phase,
        ((phase == 0) & at_hover, 1),
        ((phase == 1) & contact, 2),
        ((phase == 1) & ~contact & entered & touch, 3),
        ((phase == 2) & dropped, 3),
        ((phase == 3) & seated, 4),
        ((phase == 1) & ~touch & seated, 4),
        ((phase == 3) & (steps > params.retry_steps) & touch, 2),
    )
    shear0 = jnp.where(phase == 0, shear, mem["shear0"])
    found_xy = jnp.where((new == 3) & (phase != 3), tip[:2], mem["found_xy"])
    found_xy = jnp.where((new == 3) & (phase == 1), mouth[:2], found_xy)

    # Spiral about the estimate: r = pitch · θ / 2π, advanced by `slide_speed` of arc per step.
    theta = mem["theta"]
    r = params.spiral_pitch * theta / (2 * np.pi)
    theta = jnp.where(new == 2, theta + params.slide_speed / jnp.maximum(r, params.spiral_pitch), theta)
    theta = jnp.where(r > params.search_radius, 0.0, theta)
    r = params.spiral_pitch * theta / (2 * np.pi)
    spiral = mouth[:2] + r * jnp.stack([jnp.cos(theta), jnp.sin(theta)])

    floor_z = ref_z - task.socket_depth + params.floor_gap
    descend = jnp.concatenate([mouth[:2], jnp.maximum(tip[2] - params.descend_speed, floor_z)[None]])
    slide = jnp.concatenate([spiral, face_z[None] - params.press])
    insert = common.step_toward(tip, jnp.concatenate([found_xy, floor_z[None]]), params.insert_speed)
    goal = jnp.select(
        [new == 0, new == 1, new == 2, new == 3],
        [hover_pt, descend, slide, insert],
        jnp.concatenate([found_xy, floor_z[None]]),
    )
    speed = jnp.where(new == 0, params.approach_speed, 3 * params.insert_speed)
    seated_now = new == 4
    r_goal = common.hand_down(yaw + jnp.where(seated_now, 0.0, turn))
    tcp_goal = goal - r_goal @ mem["tip_in_tcp"]
    tcp_target = jnp.where(seated_now, tcp, common.step_toward(tcp, tcp_goal, speed))
    r_target = jnp.where(seated_now, r_tcp, r_goal)
    firm = seated_now | (new == 2)
    opening = task.grasp_width - jnp.where(firm, params.grip_squeeze, params.insert_squeeze)
    memory = {
        **mem,
        "d_shear": d_shear,
        "shear0": shear0,
        "face_z": face_z,
        "felt": felt,
        "theta": theta,
        "found_xy": found_xy,
    }
    on_track = new >= es.max_phase
    return new, memory, tcp_target, r_target, opening, on_track


def make_touch_insert_expert(env, params: TouchInsertParams = TouchInsertParams()) -> common.Expert:
    task = env.task

    def policy(env, es, state, priv, m):
        del priv, m  # the observable expert reads no simulator truth after reset
        return plan(task, params, es, observe(env, state))

    return common.Expert(
        name=task.name + ("_touch" if params.touch else "_vision"),
        env=env,
        phases=PHASES,
        init_memory=lambda env, priv, key: init_memory(params, env, priv, key),
        policy=policy,
    )
