"""Insertion experts (insert_usb, insert_plug): align the plug over the socket by privileged pose, descend.

Phases
  0 ALIGN   hover the plug tip 5 mm above the socket mouth, turning (and if a push tilted the plug in the
            grasp, tilting) the hand so the plug's axes match the socket's (a one-pin plug is
            180°-symmetric; a two-pin plug must put pin i in slot i, a half turn from the home grasp)
            and moving it until the worst pin is within `align_tol` of its slot axis.
  1 INSERT  descend at `insert_speed` while re-centring every step; knocked back to ALIGN if the tip leaves
            the axis before it has entered the mouth, jams on a wall top (tip force with no depth), or
            the descent takes longer than `retry_steps` (wedged after a push: lift and retry).
  2 SEATED  the tip is past the success depth: hold it just above the socket floor, keep centring;
            back to INSERT if a push pulls it out above `reseat_depth`. Once the socket's latch holds the
            plug (privileged `latched`), hold the hand still with the gentle grip: steering a latched
            plug levered its pin onto the wall top until the grasp slipped.

Works for any number of pins (USB: one tip; power plug: two blades): alignment uses the worst pin's
distance to its slot axis and the shallowest pin's depth (`privileged()["pins_in_slots"]`), the TCP goal
the pins' mean end (`tip_pos`) over the socket mouth (`target_pos`).

Closed loop: every step the TCP target is recomputed from the current tip and socket poses (the plug may
have shifted or turned in the grasp after a push), so the same rules recover from any displacement.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from unitac_jax.data.experts import common

PHASES = ("align", "insert", "seated")


@dataclasses.dataclass(frozen=True)
class InsertParams:
    hover: float = 0.005  # m above the mouth in ALIGN
    align_tol: float = 0.00015  # m: tip-to-axis distance that allows the descent
    yaw_tol: float = 0.01  # rad of plug-to-socket orientation error (tilt and yaw)
    max_turn: float = 0.12  # rad of hand turn per control step
    max_tilt_step: float = 0.04  # rad of tilt correction per control step
    # A plug tilted further than this from the socket axis (knocked over in the grasp) cannot be
    # inserted by re-orienting the hand: hold still rather than swing the arm after it.
    give_up_tilt: float = 0.6
    abort_lateral: float = 0.0006  # m: off-axis before entering → back to ALIGN
    jam_force: float = 4.0  # N on the tip while not yet inside → lift and re-align
    approach_speed: float = 0.006  # m per control step (18 cm/s)
    insert_speed: float = 0.0006  # m per control step (18 mm/s)
    # SEATED holds the tip this far *above* the socket floor: pressing on the floor makes MuJoCo's soft
    # friction creep the plug up through the grasp (measured ≈ 0.12 mm per step at 2 N), so don't.
    floor_gap: float = 0.0005
    reseat_depth: float = 0.008  # m
    on_track_lateral: float = 0.0005  # m: "back on track" after a push
    # m commanded below the object's width (commands below 0 squeeze harder): kp × 20 mm = 40 N, the
    # gripper's force limit. A seated pin is pinned by the socket, so a hand push levers the plug about
    # it; the grip must hold that.
    grip_squeeze: float = 0.020
    # ALIGN / INSERT grip more gently (18 N): at 40 N a pin jammed on a wall under a push cannot give in
    # the grasp, and the jam drove MJX's box–box collider to fling the plug (tests: 2 of 4 probes).
    insert_squeeze: float = 0.009
    retry_steps: int = 90  # INSERT longer than this (nominal ≈ 20 steps) → lift and re-align
    # A deliberate miss, off by default: in `miss_fraction` of the episodes the first approach aims
    # `miss_offset` m beside the mouth (direction drawn per episode), descends onto the socket's face and,
    # once the descent ends there (the tip force of a jam, or any other knock-back to ALIGN), aims at the
    # true mouth from then on: lift, re-align, insert. Used as the *executing* expert of a synthesis
    # program whose labels come from the unbiased expert (`synth.make_program(executor=...)`), it puts the
    # policies' own failure state, a plug standing on the face beside the mouth, into the demonstrations
    # with the correction from there.
    miss_offset: float = 0.0
    miss_fraction: float = 1.0

    def __post_init__(self):
        if not (np.isfinite(self.miss_offset) and self.miss_offset >= 0):
            raise ValueError(f"InsertParams.miss_offset must be a distance >= 0 (m), got {self.miss_offset}")
        if not 0.0 <= self.miss_fraction <= 1.0:
            raise ValueError(f"InsertParams.miss_fraction must be in [0, 1], got {self.miss_fraction}")


def _plan(task, params: InsertParams, env, es, state, priv, m):
    tip, tcp = priv["tip_pos"], priv["tcp_pos"]
    r_tcp = priv["tcp_mat"].reshape(3, 3)
    r_sock = common.quat_to_mat(priv["target_quat"])
    r_obj = common.quat_to_mat(priv["object_quat"])
    mouth = priv["target_pos"]
    pins = priv["pins_in_slots"]  # [n_pins, 3] pin ends relative to their slot mouths, socket frame
    miss = es.memory["miss"]  # [2] socket-frame xy of the point aimed at, relative to the mouth (0: none)
    lateral_true = jnp.max(jnp.linalg.norm(pins[:, :2], axis=-1))  # the worst pin (two pins: yaw shows too)
    lateral = jnp.max(jnp.linalg.norm(pins[:, :2] - miss, axis=-1))  # ... from the aimed axis
    depth = jnp.min(-pins[:, 2])  # the shallowest pin
    # Full orientation correction: a push can turn *and tilt* the plug in the grasp, so the hand levels
    # the plug onto the socket axis and turns it to the socket's yaw. Both plugs are 180°-symmetric and
    # the task accepts either pin→slot assignment (`pins_in_slots` reports the nearer one), so the yaw
    # error is taken modulo π; the turn is rate limited to `max_turn` per step.
    r_tilt = common.rotation_toward(r_obj[:, 2], r_sock[:, 2], params.max_tilt_step)
    tilt = jnp.arccos(jnp.clip(jnp.dot(r_obj[:, 2], r_sock[:, 2]), -1.0, 1.0))
    period = np.pi
    yaw_err = common.wrap_angle(common.heading(r_sock, 0) - common.heading(r_obj, 0), period)
    r_delta = common.rot_z(jnp.clip(yaw_err, -params.max_turn, params.max_turn)) @ r_tilt
    angle_err = jnp.abs(yaw_err) + tilt

    floor_depth = task.socket_depth
    inside = depth > 0.0005
    aligned = (lateral < params.align_tol) & (angle_err < params.yaw_tol)
    at_hover = jnp.abs(depth + params.hover) < 0.0015
    jammed = (priv["contact_force"] > params.jam_force) & ~inside
    phase = es.phase
    phase = common.set_phase(
        phase,
        ((phase == 0) & aligned & at_hover, 1),
        (
            (phase == 1) & ((~inside & ((lateral > params.abort_lateral) | (angle_err > 3 * params.yaw_tol))) | jammed),
            0,
        ),
        ((phase == 1) & (es.phase_steps > params.retry_steps), 0),
        ((phase == 1) & (depth >= task.success_depth + 0.0005) & (lateral <= task.success_lateral * 0.6), 2),
        ((phase == 2) & (depth < params.reseat_depth), 1),
    )

    # A missed descent has ended (knocked back to ALIGN): aim at the true mouth from now on.
    miss = jnp.where((es.phase == 1) & (phase == 0), jnp.zeros_like(miss), miss)
    aim = mouth + r_sock[:, :2] @ miss

    # Tip target in the socket frame → world; the descent is rate limited, the approach less so.
    hover_tip = aim + r_sock[:, 2] * params.hover
    deep_tip = aim - r_sock[:, 2] * (floor_depth - params.floor_gap)
    insert_tip = common.step_toward(tip, deep_tip, params.insert_speed)
    tip_goal = jnp.where(phase == 0, hover_tip, jnp.where(phase == 1, insert_tip, deep_tip))
    # Centre at every phase: the goal is projected onto the (aimed) socket axis, its off-axis part zero.
    tip_goal = aim + r_sock[:, 2] * jnp.dot(tip_goal - aim, r_sock[:, 2])

    # Turn the hand by r_delta about the TCP; the tip swings with it.
    tcp_goal = tip_goal - r_delta @ (tip - tcp)
    speed = jnp.where(phase == 0, params.approach_speed, 3 * params.insert_speed)
    tcp_target = common.step_toward(tcp, tcp_goal, speed)
    lost = tilt > params.give_up_tilt
    # A latched plug (the socket's retention holds it) is not steered any more: turning or centring the
    # hand against the latch levered the pin onto the wall top (up to 58 N) until the grasp slipped.
    latched = (phase == 2) & priv["latched"]
    still = lost | latched
    tcp_target = jnp.where(still, tcp, tcp_target)
    r_delta = jnp.where(still, jnp.eye(3), r_delta)
    opening = task.grasp_width - jnp.where((phase == 2) & ~latched, params.grip_squeeze, params.insert_squeeze)
    on_track = (phase >= es.max_phase) & (lateral_true < params.on_track_lateral) & (angle_err < 3 * params.yaw_tol)
    return phase, {**es.memory, "miss": miss}, tcp_target, r_delta @ r_tcp, opening, on_track


def draw_miss(params: InsertParams, key) -> jax.Array:
    """The episode's deliberate miss [2] (socket-frame xy offset of the first aimed point, m): a direction
    uniform on the circle at `miss_offset`, in a `miss_fraction` share of episodes; zeros otherwise."""
    k_dir, k_on = jax.random.split(key)
    angle = jax.random.uniform(k_dir, (), jnp.float32, 0.0, 2 * np.pi)
    on = jax.random.uniform(k_on, ()) < params.miss_fraction
    return jnp.where(on, params.miss_offset, 0.0) * jnp.stack([jnp.cos(angle), jnp.sin(angle)])


def make_insert_expert(env, params: InsertParams = InsertParams()) -> common.Expert:
    task = env.task

    def policy(env, es, state, priv, m):
        return _plan(task, params, env, es, state, priv, m)

    return common.Expert(
        name=task.name,
        env=env,
        phases=PHASES,
        init_memory=lambda env, priv, key: {"miss": draw_miss(params, key)},
        policy=policy,
    )
