"""Observable wiping experts (wipe_board, wipe_vase): what a robot with the two cameras, the gel pads and its
joint encoders can do, next to the privileged expert of `wipe`, which reads the surface's exact pose.

What it knows
  - a camera-grade estimate of the surface, made once at the start of the episode (`camera_estimate`): the
    true fixture pose, height and vase radius plus Gaussian errors of the size the cameras leave at the small
    preset (`experiments/probes/surface_localisation.py`); the task's geometry (path shape, force band) is
    task knowledge, as a CAD model and an instruction are;
  - each step a `WipeObservation` (`observe`): the joint state, the TCP pose by forward kinematics of the
    joints, and the gel fields. Nothing else of the sim state reaches the plan; `act` never calls
    `env.privileged` (a test hides it).

How it holds the band
  The sponge is squeezed between the two side pads, so the surface's reaction pushes it along the pads' faces:
  the force shows in the pads' shear channel along the hand's axis, not in their normal channel (that one
  carries the grip). `surface_force_from_fields` turns the two pads' summed shear into newtons with the gel's
  own constants (sum(shear) * A_taxel = F_t * h / G per pad), minus the tare read at the start (the sponge's
  weight). A PI loop on that force (integral by default), toward the band's middle, sets the press depth; the sweep advances only
  while the felt force is in band, and the expert keeps its own record of the waypoints it has wiped in band
  (it cannot read the task's coverage).

Vision-only version (`touch=False`): the same expert with its touch channel replaced by the camera estimate:
the force it regulates is the one a contact of stiffness `vision_stiffness` would give at the tool's depth
below the *estimated* surface (forward kinematics), so an error in the seen height becomes a force error the
loop cannot notice. The gap between the two versions on the same seeds is the touch effect a learned policy
can at most recover.

Phases: 0 APPROACH (hover above the first estimated waypoint), 1 DESCEND (along the normal until the force
reaches the band), 2 WIPE (sweep and PI press), 3 DONE (every waypoint wiped in band by its own record: lift).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct

from unitac_jax.data.experts import common
from unitac_jax.data.experts import wipe as wipe_priv
from unitac_jax.sim import ik as ik_lib

PHASES = ("approach", "descend", "wipe", "done")


@struct.dataclass
class WipeObservation:
    """What the observable expert sees each step: no pose of the sponge or the surface, no contact force."""

    proprio: jax.Array  # [16] joint positions, opening, joint velocities, opening rate (env's proprio)
    tactile: jax.Array  # [2, H, W, 3] gel fields (normal, shear_x, shear_y) in mm
    tcp_pos: jax.Array  # [3] forward kinematics of the joints
    tcp_mat: jax.Array  # [3, 3]


def observe(env, state) -> WipeObservation:
    """The observation of `state`: the env's proprio and tactile, the TCP pose from the joints' kinematics."""
    d = state.data
    return WipeObservation(
        proprio=state.obs["proprio"],
        tactile=state.obs["tactile"],
        tcp_pos=d.site_xpos[env.tcp_site],
        tcp_mat=d.site_xmat[env.tcp_site].reshape(3, 3),
    )


# Per task, how far the cameras place the surface at the small preset (m): the surface_localisation probe's
# held-out RMSE from both cameras' images at 32 px (docs/SIM.md, "Wiping: what the cameras and the pads
# resolve"); the worse of the two horizontal axes.
CAMERA_ERROR = {
    "wipe_board": {"height": 0.00055, "xy": 0.0018, "radius": 0.0},
    "wipe_vase": {"height": 0.00088, "xy": 0.0003, "radius": 0.0003},
}


@dataclasses.dataclass(frozen=True)
class TouchWipeParams(wipe_priv.WipeParams):
    # Camera-grade estimate errors (standard deviations, m), drawn once per episode: the surface height, the
    # fixture's horizontal position and the vase radius; None takes the task's entry of CAMERA_ERROR.
    camera_height_std: float | None = None
    camera_xy_std: float | None = None
    camera_radius_std: float | None = None
    touch: bool = True  # False: the vision-only version (force from the camera estimate, see the module doc)
    # PI press loop on the felt force, toward the band's middle: press = integral + kp * error.
    # The integral gain is the one the privileged expert used before static friction: without the stick-slip
    # element the sponge creeps through the pads at a rate set by the load, so the press must go in fast
    # enough that the force the creep lets through stays in band.
    force_kp: float = 0.0  # m of press per N of force error
    force_ki: float = 0.00008  # m of press per N of force error, accumulated each step
    record_radius: float = 0.6  # fraction of the task's cover radius within which it records a waypoint wiped
    # Contact stiffness (N per m of the tool's depth below the surface) of the vision-only force model: the
    # median force over nominal tool depth of the observable expert's in-band steps on wipe_board with the
    # stick-slip element on (without it the sponge creeps up the grasp and no depth holds a force).
    vision_stiffness: float = 1400.0
    force_filter: float = 1.0  # weight of the newest reading in the low-passed force (1: this step's)
    # How far (m) the press may go either side of the estimated surface: the estimate is off by the cameras'
    # error, and the sponge creeps up through the pads under load (docs/SIM.md, "Friction"), so the depth that
    # holds the band drifts over an episode; the force, not a depth, bounds it.
    press_travel: float = 0.03


def pad_force_weights(env) -> np.ndarray:
    """[2] weights turning each pad's summed shear_y field (mm) into the surface's push along the hand's axis
    (N): the gel's constants (G * A_taxel / h) with the sign of the pad's local y against the hand's z."""
    m = env.mj_model
    d = mujoco.MjData(m)
    d.qpos[:] = env.ctx.qpos0
    mujoco.mj_kinematics(m, d)
    tcp_z = d.site_xmat[env.tcp_site].reshape(3, 3)[:, 2]
    gel = env.cfg.gel
    out = []
    for g in env.pad_geom_ids:
        sx, sy = m.geom_size[g, 0], m.geom_size[g, 1]
        area = (2 * sx / gel.width) * (2 * sy / gel.height)  # m² per taxel
        pad_y = d.geom_xmat[g].reshape(3, 3)[:, 1]
        # The surface pushes the sponge along -tcp_z (up, out of the hand); the sponge drags each gel that way.
        sign = -float(np.sign(np.dot(pad_y, tcp_z)))
        out.append(sign * gel.shear_stiffness * area / (gel.thickness * 1e3))
    return np.asarray(out, np.float32)


def surface_force_from_fields(tactile: jax.Array, weights: jax.Array) -> jax.Array:
    """The push along the hand's axis that the two pads' shear_y fields [2, H, W, 3] show (N, tare not removed)."""
    return jnp.sum(jnp.sum(tactile[..., 2], axis=(-2, -1)) * weights, axis=-1)


def camera_estimate(env, state, key, params: TouchWipeParams) -> dict:
    """The surface as the cameras would place it, from the state at reset: the task's path and fixture, each
    shifted by a draw of the cameras' error. The one place the true pose is read (it stands for the image)."""
    priv = env.privileged(state)
    k_xy, k_z, k_r = jax.random.split(key, 3)
    err = jnp.concatenate(
        [params.camera_xy_std * jax.random.normal(k_xy, (2,)), params.camera_height_std * jax.random.normal(k_z, (1,))]
    )
    centre = priv["target_pos"]
    wp = priv["waypoints"]
    if env.task.name == "wipe_vase":
        # The episode's radius (recorded at reset from its model) plus the cameras' error on it; the path
        # keeps its directions from the centre.
        r_est = jnp.maximum(priv["surface_radius"] + params.camera_radius_std * jax.random.normal(k_r, ()), 1e-3)
        radial = wp - centre
        wp = centre + radial / jnp.linalg.norm(radial, axis=-1, keepdims=True) * r_est
    else:
        r_est = priv["surface_radius"]
    return {"waypoints": wp + err, "target_pos": centre + err, "surface_radius": r_est}


def _plan(task, params: TouchWipeParams, weights, es, obs: WipeObservation):
    mem = es.memory
    s, integral, direction, wiped = mem["s"], mem["integral"], mem["direction"], mem["wiped"]
    est = {"waypoints": mem["est_waypoints"], "target_pos": mem["est_centre"], "surface_radius": mem["est_radius"]}
    tcp, r_tcp = obs.tcp_pos, obs.tcp_mat
    # The sponge face in the hand where the grasp put it nominally (its grasp offset is not observed).
    tool_in_tcp = jnp.array([0.0, 0.0, task.sponge_offset_z + task.sponge_half[2]])
    tool = tcp + r_tcp @ tool_in_tcp
    point, normal = wipe_priv.surface_at(task, est, s)
    height = jnp.dot(tool - point, normal)  # tool above the estimated surface along its normal
    off_path = jnp.linalg.norm((tool - point) - normal * height)
    if params.touch:
        felt = surface_force_from_fields(obs.tactile, weights) - mem["tare"]
    else:
        felt = params.vision_stiffness * jnp.maximum(-height, 0.0)
    # The press loop holds the low-passed force (the rigid sponge chatters on the surface from step to step,
    # and the loop should hold the mean, not chase each bounce); the band test that advances the sweep and
    # keeps the coverage record uses the force of this step, the one the task judges.
    force = mem["force"] + params.force_filter * (felt - mem["force"])
    lo, hi = task.force_lo, task.force_hi
    goal = 0.5 * (lo + hi)
    in_band = (felt >= lo) & (felt <= hi)
    all_wiped = jnp.all(wiped)

    phase = es.phase
    phase = common.set_phase(
        phase,
        ((phase == 0) & (off_path < 0.003) & (jnp.abs(height - params.hover) < 0.004), 1),
        ((phase == 1) & (felt >= lo + 0.5), 2),
        ((phase == 2) & all_wiped, 3),
    )
    # Its own coverage record: the estimated waypoint nearest the tool, wiped while the felt force is in band.
    dist = jnp.linalg.norm(est["waypoints"] - tool[None], axis=-1)
    nearest = jnp.argmin(dist)
    # A smaller radius than the task's: its waypoints and tool position are estimates (camera, nominal grasp).
    hit = (phase == 2) & in_band & (dist[nearest] <= params.record_radius * task.cover_radius)
    wiped = wiped.at[nearest].set(wiped[nearest] | hit)

    s_new, direction = wipe_priv.sweep(params, est["waypoints"], s, direction, phase, in_band, off_path)

    # PI press on the force error while touching; DESCEND also creeps in until the band is reached.
    touching = phase >= 1
    error = goal - force
    integral_new = jnp.where(touching, integral + params.force_ki * error, 0.0)
    integral_new = jnp.where(
        phase == 1, jnp.maximum(integral_new, integral + params.descend_speed * (felt < lo)), integral_new
    )
    integral_new = jnp.clip(integral_new, -params.press_travel, params.press_travel)
    press = jnp.clip(
        integral_new + jnp.where(phase == 2, params.force_kp * error, 0.0), -params.press_travel, params.press_travel
    )

    point, normal = wipe_priv.surface_at(task, est, s_new)
    r_goal = common.rot_y(wipe_priv.hand_tilt(normal, params)) @ common.hand_down(jnp.float32(task.home_yaw))
    standoff = jnp.where(phase == 0, params.hover, jnp.where(phase == 3, params.lift, -press))
    tcp_goal = point + normal * standoff - r_goal @ tool_in_tcp
    speed = jnp.where(phase == 0, params.approach_speed, jnp.where(phase == 3, 0.003, 0.004))
    tcp_target = common.step_toward(tcp, tcp_goal, speed)
    opening = task.grasp_width - params.grip_squeeze
    on_track = (phase >= es.max_phase) & jnp.where(phase == 2, in_band & (off_path < params.track_tol), True)
    memory = {
        **mem,
        "s": s_new,
        "integral": integral_new,
        "direction": direction,
        "wiped": wiped,
        "force": force,
        "felt": felt,
    }
    return phase, memory, tcp_target, r_goal, opening, on_track


@dataclasses.dataclass(frozen=True)
class ObservableExpert(common.Expert):
    """An `Expert` whose `act` plans from `observe(env, state)` and its own memory only (no privileged state)."""

    weights: np.ndarray = None
    params: TouchWipeParams = TouchWipeParams()

    def init(self, state) -> common.ExpertState:
        key = common.memory_key(state)
        est = camera_estimate(self.env, state, key, self.params)
        n_wp = est["waypoints"].shape[0]
        memory = {
            "s": jnp.zeros(()),
            "integral": jnp.zeros(()),
            "direction": jnp.ones(()),
            "wiped": jnp.zeros((n_wp,), bool),
            "force": jnp.zeros(()),
            "felt": jnp.zeros(()),
            "tare": surface_force_from_fields(observe(self.env, state).tactile, jnp.asarray(self.weights)),
            "est_waypoints": est["waypoints"],
            "est_centre": est["target_pos"],
            "est_radius": est["surface_radius"],
        }
        return common.ExpertState(
            phase=jnp.zeros((), jnp.int32),
            phase_steps=jnp.zeros((), jnp.int32),
            memory=common.with_push_memory(memory),
            on_track=jnp.ones((), bool),
            recovering=jnp.zeros((), bool),
            max_phase=jnp.zeros((), jnp.int32),
        )

    def act(self, es: common.ExpertState, state, model=None):
        env = self.env
        m = env.mjx_model if model is None else model
        obs = observe(env, state)
        phase, memory, tcp_pos, tcp_mat, opening, on_track = _plan(
            env.task, self.params, jnp.asarray(self.weights), es, obs
        )
        q_arm = ik_lib.ik_step(m, state.data, env.tcp_site, tcp_pos, tcp_mat, rot_weight=0.3, max_step=0.15)
        opening = jnp.clip(opening, env.ctrl_lo[7], env.ctrl_hi[7])
        action = jnp.concatenate([q_arm, jnp.reshape(opening, (1,))]).astype(jnp.float32)
        action = common.sanitize_action(action, state.target)
        es = common.track_recovery(es, state, phase, memory, on_track)
        return es, action


def make_touch_wipe_expert(env, params: TouchWipeParams = TouchWipeParams()) -> ObservableExpert:
    """The observable wiping expert for `env` (wipe_board or wipe_vase); `params.touch=False` gives its
    vision-only version."""
    task = env.task
    if task.name not in ("wipe_board", "wipe_vase"):
        raise ValueError(f"make_touch_wipe_expert: {task.name!r} is not a wiping task")

    def unused(*_):
        raise RuntimeError("ObservableExpert plans in act; it has no privileged policy")

    err = CAMERA_ERROR[task.name]
    params = dataclasses.replace(
        params,
        camera_height_std=err["height"] if params.camera_height_std is None else params.camera_height_std,
        camera_xy_std=err["xy"] if params.camera_xy_std is None else params.camera_xy_std,
        camera_radius_std=err["radius"] if params.camera_radius_std is None else params.camera_radius_std,
    )
    name = task.name + ("_touch" if params.touch else "_vision")
    return ObservableExpert(
        name=name,
        env=env,
        phases=PHASES,
        init_memory=unused,
        policy=unused,
        weights=pad_force_weights(env),
        params=params,
    )


def make_vision_wipe_expert(env, params: TouchWipeParams = TouchWipeParams()) -> ObservableExpert:
    """The vision-only version: `make_touch_wipe_expert` with `touch=False`."""
    return make_touch_wipe_expert(env, dataclasses.replace(params, touch=False))
