"""The pure, vmappable environment: `make_env(task, **overrides)` → `Env` with `reset` / `step`.

Conventions
- Actions: float32 [8] joint-position targets, 7 arm joints (rad) + gripper opening (m, distance between
  the two gel surfaces), held for one 30 Hz control step = `physics.substeps` MJX steps of 1/(30·n) s.
  Targets are clipped to the actuators' ctrlrange: joint limits, opening −0.02 … max_opening (a command
  below 0 squeezes harder, up to the gripper's force limit).
- A NaN/inf anywhere in an action: the whole action is ignored, the previous targets are held, and
  `State.bad_action` is True for that step (the counter `State.n_bad_actions` keeps the total). The
  physics state is never fed a non-finite number.
- A wrong action shape is a `ValueError` at trace time.
- A physics step that diverges (non-finite qpos/qvel, or any |qvel| ≥ MAX_SPEED = 1000) is not committed: the previous state is kept with
  zero velocities and `State.sim_error` / `n_sim_errors` record it (MuJoCo C's reset-on-bad-qacc).
- Observations follow `unitac_jax.schema.ObsSpec` (`env.obs_spec`): images uint8 [2, Hi, Wi, 3] (wrist,
  first_person), tactile f32 [2, Ht, Wt, 3] (left, right pads: normal, shear x, shear y), proprio f32
  [16] = [q_arm(7), opening(1), qd_arm(7), d opening/dt(1)]. With `tactile=False` / `cameras=False`
  (benchmarks) those fields are zeros of the same shape.
- Reset: arm at the task's home pose (IK solved once at build time), the object placed from the episode
  key (grasped for adjust/insert/wipe), fixtures moved via mocap, a push schedule drawn from the
  perturbation profile; then `settle_steps` control steps let the grasp form before step 0.
- Pushes: each step first reads the task's phase events (`Task.phase_events`) from the current state and
  records the control step of the profile's onset phase in `State.perturb.phase_step`; the onsets count
  from it (`unitac_jax.sim.perturb`).
- Domain randomisation of model parameters: `models, in_axes = env.randomized_models(key, n)` gives a
  batched `mjx.Model`; run
      jax.vmap(env.reset, in_axes=(0, in_axes))(keys, models)
      jax.vmap(env.step, in_axes=(0, 0, in_axes))(states, actions, models)
  (mujoco_playground style). Without `model`, the env's nominal model is closed over.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct
from mujoco import mjx

from unitac_jax import schema
from unitac_jax.config import ConfigError, apply_overrides, did_you_mean, replace_path
from unitac_jax.sim import camera as camera_lib
from unitac_jax.sim import perturb as perturb_lib
from unitac_jax.sim import robot as robot_lib
from unitac_jax.sim import scene as scene_lib
from unitac_jax.sim import stiction as stiction_lib
from unitac_jax.sim import tactile as tactile_lib
from unitac_jax.sim.ik import solve_ik_c
from unitac_jax.sim.tasks import REGISTRY, base

# Hand pointing down, fingers opening along world ±y (a pitch of π about y from the zero pose).
_DOWN = np.diag([-1.0, 1.0, -1.0])
_IK_SEED = (0.0, 0.6, 0.0, 1.2, 0.0, 1.0, 0.0)
GRASP_PRELOAD = 0.0002  # m of total pad interpenetration at reset (0.1 mm per pad)
# Evaluation-time physics randomisation (`Env.physics_variation`), outside the training domain randomisation
# (task.randomize: friction and mass ±20%): a scale 1 ± U(EVAL_SCALE_BAND), either sign; the fixture moved by
# U(EVAL_FIXTURE_SHIFT_M) in a uniform direction and turned by ±U(EVAL_FIXTURE_YAW_RAD) on top of the task's
# own placement (the insertion socket's training range is ±12 mm, ±0.15 rad).
EVAL_SCALE_BAND = (0.2, 0.4)
EVAL_FIXTURE_SHIFT_M = (0.003, 0.006)
EVAL_FIXTURE_YAW_RAD = (0.05, 0.1)
MAX_SPEED = 1000.0  # m/s or rad/s in any dof after a control step: above it the step counts as diverged


def move_fixtures(mocap_pos: jax.Array, mocap_quat: jax.Array, delta: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Every mocap body (the task's fixtures) slid by `delta` [3] = (dx m, dy m, dyaw rad) in the table
    plane and turned about its own origin."""
    mocap_pos = mocap_pos.at[:, :2].add(delta[:2])
    mocap_quat = jax.vmap(lambda q: base.quat_mul(base.yaw_quat(delta[2]), q))(mocap_quat)
    return mocap_pos, mocap_quat


@dataclasses.dataclass(frozen=True)
class EnvConfig:
    physics: scene_lib.PhysicsConfig = scene_lib.PhysicsConfig()
    robot: robot_lib.RobotConfig = robot_lib.RobotConfig()
    camera: camera_lib.CameraConfig = camera_lib.CameraConfig()
    gel: tactile_lib.GelConfig = tactile_lib.GEL_PRESETS["small"]
    episode_steps: int = 300  # 10 s at 30 Hz
    settle_steps: int = 0  # control steps run inside reset (each costs an extra compiled mjx.step loop)
    # A name in unitac_jax.sim.perturb.PROFILES / HELD_OUT, or a PerturbProfile (e.g. from parse_profiles).
    perturbation: str | perturb_lib.PerturbProfile = "clean"
    # User-defined profiles (name, profile) that `perturbation` and callers' profile names may refer to;
    # make_env takes a mapping or the text `perturb.parse_profiles` reads.
    profiles: tuple[tuple[str, perturb_lib.PerturbProfile], ...] = ()
    tactile: bool = True  # compute the gel fields (off: zeros, for benchmarking the physics)
    cameras: bool = True  # ray-cast the two cameras (off: zeros)
    # Capacities for MJX's Warp implementation, passed to mjx.make_data(impl="warp") by callers that use
    # it; the JAX implementation used here sizes contacts / constraints from the explicit pairs.
    naconmax: int = 64
    njmax: int = 256


@struct.dataclass
class State:
    data: mjx.Data
    obs: dict
    step: jax.Array  # int32 control steps since reset
    key: jax.Array  # PRNG key for sensor noise; advanced every step
    target: jax.Array  # [8] targets in force (after clipping / NaN hold)
    success: jax.Array  # bool: the task predicate now
    ever_success: jax.Array  # bool: the predicate held at some step of this episode
    done: jax.Array  # bool: step >= episode_steps
    bad_action: jax.Array  # bool: this step's action was non-finite and was ignored
    n_bad_actions: jax.Array  # int32
    sim_error: jax.Array  # bool: this step's physics diverged; the previous state was kept, at rest
    n_sim_errors: jax.Array  # int32
    info: dict  # task info (e.g. wiping coverage) + "pad_wrench" [2, 3] (fx, fy, fn per pad)
    perturb: perturb_lib.PerturbState


class Env:
    """One task scene; methods are pure functions of their arguments (jit / vmap them freely)."""

    def __init__(self, task: base.Task, cfg: EnvConfig):
        self.cfg = cfg
        if cfg.episode_steps < 1:
            raise ConfigError(f"episode_steps must be >= 1, got {cfg.episode_steps}")
        self.task = task
        self.profile = self.check_profile(cfg.perturbation)  # fails early on a bad name or phase
        spec = scene_lib.new_spec(cfg.physics, task.name)
        scene_lib.add_environment(spec)
        robot_lib.add_robot(spec, cfg.robot)
        task.build(spec)
        self.spec = spec
        self.mj_model: mujoco.MjModel = spec.compile()
        m = self.mj_model
        self.ids = task.resolve(m)
        if cfg.physics.stiction:
            part = m.body(task.held_body(self.ids)).name
            p = cfg.physics
            stiction_lib.add_weld(spec, part, robot_lib.HAND_BODY, p.stick_solref, p.stick_solimp)
            self.mj_model = m = spec.compile()
            self.ids = task.resolve(m)
        self.arm_qadr = np.array([m.jnt_qposadr[m.joint(j).id] for j in robot_lib.ARM_JOINTS])
        self.arm_dadr = np.array([m.jnt_dofadr[m.joint(j).id] for j in robot_lib.ARM_JOINTS])
        self.finger_qadr = np.array([m.jnt_qposadr[m.joint(j).id] for j in robot_lib.FINGER_JOINTS])
        self.finger_dadr = np.array([m.jnt_dofadr[m.joint(j).id] for j in robot_lib.FINGER_JOINTS])
        self.pad_geom_ids = tuple(int(m.geom(g).id) for g in robot_lib.PAD_GEOMS)
        self.cam_ids = tuple(int(m.camera(c).id) for c in schema.CAMERAS)
        self.tcp_site = int(m.site(robot_lib.TCP_SITE).id)
        self.hand_body = int(m.body(robot_lib.HAND_BODY).id)
        self.perturb_bodies = np.array([task.held_body(self.ids), self.hand_body], np.int32)
        self.ctrl_lo = np.asarray(m.actuator_ctrlrange[:, 0], np.float32)
        self.ctrl_hi = np.asarray(m.actuator_ctrlrange[:, 1], np.float32)
        self.obs_spec = schema.ObsSpec(
            image_hw=(cfg.camera.height, cfg.camera.width), tactile_hw=(cfg.gel.height, cfg.gel.width)
        )
        self.ctx, self.home_ctrl = self._home(m)
        _require_mjx_for_mujoco()
        self.mjx_model = mjx.put_model(m)
        self._data0 = mjx.make_data(self.mjx_model)
        self.stiction_ids = (
            stiction_lib.resolve(m, task.held_body(self.ids), self.hand_body, self.pad_geom_ids, self.tcp_site)
            if cfg.physics.stiction
            else None
        )
        self.contact_capacity = int(self._data0._impl.contact.dist.shape[0])  # pylint: disable=protected-access

    def check_profile(self, profile: str | perturb_lib.PerturbProfile) -> perturb_lib.PerturbProfile:
        """The profile `profile` names at its size on this task (`perturb.TASK_SCALE`: named built-in profiles
        only; a PerturbProfile object or a user profile is taken as it is), refused when its onset phase is not
        one this task reports."""
        prof = perturb_lib.get_profile(profile, dict(self.cfg.profiles))
        if isinstance(profile, str) and profile in perturb_lib.builtin_profiles():
            prof = perturb_lib.for_task(profile, prof, self.task.name)
        if prof.onset_phase not in self.task.phases:
            raise ConfigError(
                f"perturbation profile {profile if isinstance(profile, str) else prof!r}: task {self.task.name!r} "
                f"has no phase {prof.onset_phase!r}; its phases: {list(self.task.phases)}"
            )
        return prof

    # ------------------------------------------------------------------ build-time helpers
    def _home(self, m: mujoco.MjModel):
        task = self.task
        yaw = task.home_yaw
        rz = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]])
        q_arm = solve_ik_c(m, task.home_tcp_pos, rz @ _DOWN, _IK_SEED)
        d = mujoco.MjData(m)
        d.qpos[self.arm_qadr] = q_arm
        width = task.grasp_width if task.grasp_width is not None else self.cfg.robot.max_opening
        # Pads start 0.1 mm into the object: at exactly zero distance MJX (float32) and MuJoCo C
        # (float64) disagree on which contacts are active in the first substep, and the resulting
        # one-sided impulse spins light objects differently in the two.
        d.qpos[self.finger_qadr] = (width - (GRASP_PRELOAD if task.grasp_width is not None else 0.0)) / 2
        mujoco.mj_kinematics(m, d)
        ctx = base.ResetContext(
            qpos0=d.qpos.copy(),
            mocap_pos0=d.mocap_pos.copy(),
            mocap_quat0=d.mocap_quat.copy(),
            tcp_pos=d.site_xpos[self.tcp_site].copy(),
            tcp_mat=d.site_xmat[self.tcp_site].reshape(3, 3).copy(),
        )
        opening = width - task.grasp_squeeze if task.grasp_width is not None else width
        home_ctrl = np.concatenate([q_arm, [opening]]).astype(np.float32)
        return ctx, home_ctrl

    # ------------------------------------------------------------------ API
    @property
    def action_dim(self) -> int:
        return schema.ACTION_DIM

    @property
    def dt(self) -> float:
        return 1.0 / schema.CONTROL_HZ

    def reset(self, key: jax.Array, model: mjx.Model | None = None, fixture_shift: jax.Array | None = None) -> State:
        """`fixture_shift` [3] (dx m, dy m, dyaw rad) moves every fixture (mocap body) on top of the task's
        own placement: an evaluation-time fixture pose outside the training distribution."""
        m = self.mjx_model if model is None else model
        k_task, k_perturb, k_noise = jax.random.split(key, 3)
        qpos, mocap_pos, mocap_quat, info = self.task.reset(self.ids, self.ctx, k_task)
        info = self.task.reset_info(self.ids, m, info)
        if fixture_shift is not None:
            mocap_pos, mocap_quat = move_fixtures(mocap_pos, mocap_quat, fixture_shift)
        ctrl = jnp.asarray(self.home_ctrl)
        d = self._data0.replace(
            qpos=qpos, qvel=jnp.zeros_like(self._data0.qvel), ctrl=ctrl, mocap_pos=mocap_pos, mocap_quat=mocap_quat
        )
        d = mjx.forward(m, d)
        p = perturb_lib.sample(self.profile, k_perturb)
        info = dict(info)
        info["pad_wrench"] = jnp.zeros((2, 3))
        state = State(
            data=d,
            obs={},
            step=jnp.zeros((), jnp.int32),
            key=k_noise,
            target=ctrl,
            success=jnp.zeros((), bool),
            ever_success=jnp.zeros((), bool),
            done=jnp.zeros((), bool),
            bad_action=jnp.zeros((), bool),
            n_bad_actions=jnp.zeros((), jnp.int32),
            sim_error=jnp.zeros((), bool),
            n_sim_errors=jnp.zeros((), jnp.int32),
            info=info,
            perturb=p,
        )
        if self.cfg.settle_steps > 0:
            d = jax.lax.fori_loop(
                0, self.cfg.settle_steps * self.cfg.physics.substeps, lambda _, dd: self.substep(m, dd), d
            )
            state = state.replace(data=d)
        key, sub = jax.random.split(state.key)
        return state.replace(obs=self._observe(m, d, sub), key=key, info=self._sense_info(m, d, state.info))

    def step(self, state: State, action: jax.Array, model: mjx.Model | None = None) -> State:
        m = self.mjx_model if model is None else model
        action = jnp.asarray(action)
        if action.shape != (schema.ACTION_DIM,):
            raise ValueError(
                f"env.step: action has shape {action.shape}, expected ({schema.ACTION_DIM},) = 7 arm joint targets "
                "(rad) + gripper opening (m); for a batch, jax.vmap(env.step)"
            )
        action = action.astype(jnp.float32)
        finite = jnp.all(jnp.isfinite(action))
        clipped = jnp.clip(jnp.where(finite, action, 0.0), self.ctrl_lo, self.ctrl_hi)
        target = jnp.where(finite, clipped, state.target)

        time = state.step.astype(jnp.float32) * self.dt
        # The phase event is read from the state the action was chosen in, so a push tied to it is applied
        # from this very control step when its onset is 0.
        events = perturb_lib.phase_vector(self.task.phase_events(self.ids, m, state.data, state.info))
        p = perturb_lib.observe_phase(state.perturb, events, state.step)
        p = perturb_lib.at_time(p, time, self.dt)
        xfrc = perturb_lib.apply(jnp.zeros_like(state.data.xfrc_applied), self.perturb_bodies, p)
        d = state.data.replace(ctrl=target, xfrc_applied=xfrc)
        # A fixture bump's progress over this control step moves the fixtures (zero, and exact, without one;
        # unconditional because the schedule may come from any of several profiles chosen per episode).
        mocap_pos, mocap_quat = move_fixtures(d.mocap_pos, d.mocap_quat, p.fixture_now - state.perturb.fixture_now)
        d = d.replace(mocap_pos=mocap_pos, mocap_quat=mocap_quat)
        d = jax.lax.fori_loop(0, self.cfg.physics.substeps, lambda _, dd: self.substep(m, dd), d)
        # A diverged solve (non-finite qpos/qvel, seen with MJX's box-box collider in rare face-parallel
        # configurations) must not leak into the state: keep the previous step's state at rest and flag it,
        # as MuJoCo C resets on a bad qacc.
        # "Diverged" includes a finite blow-up: MJX's box–box collider on a pin jammed in a 0.3 mm socket
        # under a push can fling the plug at 1e8 m/s without a NaN; no body here moves at 1000 m/s or rad/s.
        sane = jnp.all(jnp.isfinite(d.qpos)) & jnp.all(jnp.isfinite(d.qvel)) & (jnp.max(jnp.abs(d.qvel)) < MAX_SPEED)
        fallback = state.data.replace(qvel=jnp.zeros_like(state.data.qvel), ctrl=target)
        d = jax.tree_util.tree_map(lambda new, old: jnp.where(sane, new, old), d, fallback)

        d = self.task.constrain(self.ids, m, d)
        info = self.task.update(self.ids, m, d, state.info)
        info = self._sense_info(m, d, info)
        success = self.task.success(self.ids, m, d, info)
        key, sub = jax.random.split(state.key)
        step = state.step + 1
        return state.replace(
            data=d,
            obs=self._observe(m, d, sub),
            step=step,
            key=key,
            target=target,
            success=success,
            ever_success=state.ever_success | success,
            done=step >= self.cfg.episode_steps,
            bad_action=~finite,
            n_bad_actions=state.n_bad_actions + (~finite).astype(jnp.int32),
            sim_error=~sane,
            n_sim_errors=state.n_sim_errors + (~sane).astype(jnp.int32),
            info=info,
            perturb=p,
        )

    def substep(self, m: mjx.Model, d: mjx.Data) -> mjx.Data:
        """One physics step: `mjx.step`, with the stick–slip element deciding after it when it is on."""
        if self.stiction_ids is None:
            return mjx.step(m, d)
        return stiction_lib.substep(self.stiction_ids, self.cfg.physics, m, d)

    def privileged(self, state: State, model: mjx.Model | None = None) -> dict[str, jax.Array]:
        """Ground truth for scripted experts and labels: the task's accessors + TCP pose + pad wrenches."""
        m = self.mjx_model if model is None else model
        d = state.data
        out = dict(self.task.privileged(self.ids, m, d, state.info))
        out["tcp_pos"] = d.site_xpos[self.tcp_site]
        out["tcp_mat"] = d.site_xmat[self.tcp_site]
        out["pad_wrench"] = state.info["pad_wrench"]
        out["perturb_wrench"] = state.perturb.wrench
        out["perturb_active"] = state.perturb.active
        return out

    def randomized_models(self, key: jax.Array, n: int) -> tuple[mjx.Model, Any]:
        """A batch of `n` models with the task's parameter randomisation, and the matching vmap in_axes."""
        keys = jax.random.split(key, n)
        fields = jax.vmap(lambda k: self.task.randomize(self.ids, self.mjx_model, k))(keys)
        models = self.mjx_model.tree_replace(fields)
        in_axes = jax.tree_util.tree_map(lambda _: None, self.mjx_model)
        in_axes = in_axes.tree_replace({k: 0 for k in fields})
        return models, in_axes

    def physics_variation(self, key: jax.Array, kinds: tuple[str, ...]) -> tuple[dict[str, jax.Array], jax.Array]:
        """One episode's evaluation-time physics (`kinds` ⊆ perturb.PHYSICS): (model fields: every contact
        pair's friction and the held object's mass and inertia, scaled where chosen and nominal otherwise;
        the fixture shift [3] for `reset`, zero unless "fixture"). Vmap over keys for a batch."""
        unknown = [k for k in kinds if k not in perturb_lib.PHYSICS]
        if unknown:
            raise ConfigError(f"physics randomisation {unknown}: use some of {list(perturb_lib.PHYSICS)}")
        m = self.mjx_model
        k_f, k_m, k_fix = jax.random.split(key, 3)

        def scale(k, shape):
            k1, k2 = jax.random.split(k)
            mag = jax.random.uniform(k1, shape, minval=EVAL_SCALE_BAND[0], maxval=EVAL_SCALE_BAND[1])
            return 1.0 + jnp.where(jax.random.bernoulli(k2, 0.5, shape), mag, -mag)

        fr = (
            scale(k_f, (m.pair_friction.shape[0], 1))
            if "friction" in kinds
            else jnp.ones((m.pair_friction.shape[0], 1))
        )
        ms = scale(k_m, ()) if "mass" in kinds else jnp.ones(())
        body = self.task.held_body(self.ids)
        fields = {
            "pair_friction": m.pair_friction * fr,
            "body_mass": m.body_mass.at[body].multiply(ms),
            "body_inertia": m.body_inertia.at[body].multiply(ms),
        }
        k_d, k_r, k_y, k_s = jax.random.split(k_fix, 4)
        angle = jax.random.uniform(k_d, (), minval=-jnp.pi, maxval=jnp.pi)
        r = jax.random.uniform(k_r, (), minval=EVAL_FIXTURE_SHIFT_M[0], maxval=EVAL_FIXTURE_SHIFT_M[1])
        yaw = jax.random.uniform(k_y, (), minval=EVAL_FIXTURE_YAW_RAD[0], maxval=EVAL_FIXTURE_YAW_RAD[1])
        yaw = jnp.where(jax.random.bernoulli(k_s), yaw, -yaw)
        shift = jnp.stack([r * jnp.cos(angle), r * jnp.sin(angle), yaw])
        return fields, shift if "fixture" in kinds else jnp.zeros(3)

    def active_contacts(self, d: mjx.Data) -> jax.Array:
        """Number of contact slots currently touching (distance ≤ 0)."""
        return jnp.sum(d._impl.contact.dist <= 0)  # pylint: disable=protected-access

    # ------------------------------------------------------------------ internals
    def _proprio(self, d: mjx.Data) -> jax.Array:
        q = d.qpos[self.arm_qadr]
        qd = d.qvel[self.arm_dadr]
        opening = jnp.sum(d.qpos[self.finger_qadr])
        d_opening = jnp.sum(d.qvel[self.finger_dadr])
        return jnp.concatenate([q, opening[None], qd, d_opening[None]]).astype(jnp.float32)

    def _observe(self, m: mjx.Model, d: mjx.Data, key: jax.Array) -> dict:
        shapes = self.obs_spec.shapes()
        if self.cfg.tactile:
            extra = None
            if self.stiction_ids is not None:  # the weld's force is the pads' static friction
                fn = tactile_lib.pad_wrenches(m, d, self.pad_geom_ids)[:, 2]
                extra = stiction_lib.pad_shares(self.stiction_ids, d, fn)[:, :2]
            tactile = tactile_lib.tactile_fields(self.cfg.gel, m, d, self.pad_geom_ids, key, extra).astype(jnp.float32)
        else:
            tactile = jnp.zeros(shapes["tactile"][0], jnp.float32)
        if self.cfg.cameras:
            images = camera_lib.render_cameras(self.cfg.camera, m, d, self.cam_ids)
        else:
            images = jnp.zeros(shapes["images"][0], jnp.uint8)
        return {"images": images, "tactile": tactile, "proprio": self._proprio(d)}

    def _sense_info(self, m, d, info):
        info = dict(info)
        wrench = tactile_lib.pad_wrenches(m, d, self.pad_geom_ids)
        if self.stiction_ids is not None:  # the weld's force is the pads' static friction
            wrench = wrench + stiction_lib.pad_shares(self.stiction_ids, d, wrench[:, 2])
        info["pad_wrench"] = wrench.astype(jnp.float32)
        return info


def _require_mjx_for_mujoco() -> None:
    """mujoco-mjx reads MjModel fields by name, so an mjx older than mujoco's minor release can break in
    `put_model` with a bare AttributeError (mjx 3.17 reads geom_solmix, which mujoco 4.1 dropped). Say which
    pair is installed and how to fix it instead."""
    from importlib import metadata

    try:
        mujoco_ver, mjx_ver = metadata.version("mujoco"), metadata.version("mujoco-mjx")
        mujoco_minor, mjx_minor = (tuple(int(p) for p in v.split(".")[:2]) for v in (mujoco_ver, mjx_ver))
    except (metadata.PackageNotFoundError, ValueError):
        return  # a source build without metadata: nothing to compare
    if mujoco_minor >= (4, 1) and mjx_minor < (4, 1):
        raise ImportError(
            f"mujoco {mujoco_ver} with mujoco-mjx {mjx_ver}: this mjx predates the mujoco release and cannot "
            f"convert its models. Install the pair released together, e.g. pip install "
            f"'mujoco-mjx=={mujoco_ver}' (or pip install 'mujoco<4.1' for mjx {mjx_ver})."
        )


def make_env(task: str, **overrides: Any) -> Env:
    """Build the env for `task` (a name in `unitac_jax.sim.TASKS`).

    Overrides are EnvConfig fields, nested with double underscores or dots in a string form, e.g.
    `make_env("insert_usb", tactile=False, episode_steps=90, perturbation="default")` or
    `make_env("insert_usb", **{"physics.substeps": 8, "camera.height": 64})`. Keys `task.FIELD` override the
    task's own dataclass fields (e.g. `**{"task.socket_depth": 0.015}`).
    Unknown keys are refused with a close-match suggestion.
    """
    if task not in REGISTRY:
        if task in schema.TASKS:
            raise NotImplementedError(f"task {task!r} is in the schema but its scene is not implemented yet")
        raise ConfigError(f"unknown task {task!r}; known: {sorted(REGISTRY)}.{did_you_mean(task, REGISTRY)}")
    cfg = EnvConfig()
    names = {f.name for f in dataclasses.fields(EnvConfig)}
    task_obj = REGISTRY[task]
    for k, v in overrides.items():
        key = k.replace("__", ".")
        if key.startswith("task."):
            task_obj = _override_task(task_obj, key[5:], v)
            continue
        if key == "profiles":
            user = perturb_lib.parse_profiles(v, "profiles") if isinstance(v, str) else dict(v)
            cfg = dataclasses.replace(cfg, profiles=tuple(sorted(user.items())))
            continue
        if dataclasses.is_dataclass(v):  # a whole sub-config, e.g. camera=CameraConfig(height=64, width=64)
            if key not in names:
                raise ConfigError(f"unknown env override {key!r} for EnvConfig.{did_you_mean(key, sorted(names))}")
            cfg = dataclasses.replace(cfg, **{key: v})
        else:
            cfg = apply_overrides(cfg, [f"--{key}={_as_text(v)}"])
    return Env(task_obj, cfg)


def _override_task(task_obj: base.Task, field: str, value: Any) -> base.Task:
    """`task_obj` with one of its own dataclass fields set, parsed as the config CLI parses a value."""
    fields = {f.name for f in dataclasses.fields(task_obj)}
    if field not in fields or field in ("name", "category"):
        hint = did_you_mean(field, sorted(fields - {"name", "category"}), prefix="task.")
        raise ConfigError(f"task {task_obj.name!r} has no field {field!r}.{hint}")
    try:
        return replace_path(task_obj, field, _as_text(value), _prefix="task.")
    except ConfigError as e:
        raise ConfigError(f"task.{field}: cannot read {value!r} ({e})") from None


def _as_text(value: Any) -> str:
    """An override value in the command-line form the config parser reads."""
    return ",".join(str(x) for x in value) if isinstance(value, (tuple, list)) else str(value)
