"""What every scripted expert shares: its state pytree, the `Expert` interface, Cartesian servoing.

An expert is a phase machine over privileged sim state (`env.privileged(state)`): each control step it
re-plans from the *current* object / fixture poses, so a push that moves the hand or the object is
simply a new start point for the same plan (closed loop). The phase is an int32 kept in
`ExpertState.phase`; transitions are `jnp.where` on conditions of the current state, never Python
control flow, so `act` is jittable and vmappable over thousands of environments.

Recovery bookkeeping (for stage 2's 80/20 mix) also lives here because it needs the expert's notion of
"back on track": `track_recovery` raises `recovering` when a push ends and lowers it once the expert's
own `on_track` predicate holds again (see docs/EXPERTS.md for each task's predicate).
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from unitac_jax.sim import ik as ik_lib
from unitac_jax.sim import perturb as perturb_lib

# Hand pointing down with the fingers opening along world ±y rotated by yaw (env's home convention).
_DOWN = np.diag([-1.0, 1.0, -1.0]).astype(np.float32)


@struct.dataclass
class ExpertState:
    phase: jax.Array  # int32: index into the expert's PHASES
    phase_steps: jax.Array  # int32: control steps spent in the current phase
    memory: dict  # task-specific carried values (integrators, latched targets, …): arrays only
    on_track: jax.Array  # bool: the expert's own "nominal progress" predicate at the last step
    recovering: jax.Array  # bool: a push has ended and the expert is not yet back on track
    max_phase: jax.Array  # int32: furthest phase reached (phase < max_phase means it was knocked back)


@dataclasses.dataclass(frozen=True)
class Expert:
    """A scripted expert bound to one env. `init` / `act` are pure (jit / vmap them freely).

    `act(expert_state, state, model=None) -> (expert_state, action [8])`: joint-position targets for the
    7 arm joints (rad, from one damped-least-squares IK step toward the planned TCP pose) and the gripper
    opening (m). Pass `model` when stepping a batch of domain-randomised models.
    """

    name: str
    env: Any
    phases: tuple[str, ...]
    init_memory: Callable[[Any, dict, jax.Array], dict]  # (env, privileged, key) -> memory
    policy: Callable[
        ..., tuple
    ]  # (env, es, state, priv, model) -> (phase, memory, tcp_pos, tcp_mat, opening, on_track)

    def init(self, state) -> ExpertState:
        priv = self.env.privileged(state)
        return ExpertState(
            phase=jnp.zeros((), jnp.int32),
            phase_steps=jnp.zeros((), jnp.int32),
            memory=with_push_memory(self.init_memory(self.env, priv, memory_key(state))),
            on_track=jnp.ones((), bool),
            recovering=jnp.zeros((), bool),
            max_phase=jnp.zeros((), jnp.int32),
        )

    def act(self, es: ExpertState, state, model=None) -> tuple[ExpertState, jax.Array]:
        env = self.env
        m = env.mjx_model if model is None else model
        priv = env.privileged(state, model)
        phase, memory, tcp_pos, tcp_mat, opening, on_track = self.policy(env, es, state, priv, m)
        q_arm = ik_lib.ik_step(m, state.data, env.tcp_site, tcp_pos, tcp_mat, rot_weight=0.3, max_step=0.15)
        # The env clips the opening to its ctrlrange (below 0 = squeeze harder) anyway; clip here so
        # datasets hold what was applied.
        opening = jnp.clip(opening, env.ctrl_lo[7], env.ctrl_hi[7])
        action = jnp.concatenate([q_arm, jnp.reshape(opening, (1,))]).astype(jnp.float32)
        action = sanitize_action(action, state.target)
        es = track_recovery(es, state, phase, memory, on_track)
        return es, action


EXPERT_KEY = 0xE4E7  # folded into the env state's key for an expert's own per-episode draws


def memory_key(state) -> jax.Array:
    """The key an expert draws its per-episode choices from (e.g. the insertion expert's deliberate miss):
    folded out of the env state's key at reset, so it is fixed by the episode's seed and leaves the
    env's own (sensor-noise) stream untouched."""
    return jax.random.fold_in(state.key, EXPERT_KEY)


def sanitize_action(action: jax.Array, held: jax.Array) -> jax.Array:
    """No non-finite action ever leaves an expert: where any entry is NaN / inf, hold `held` (the env's
    targets in force, `state.target`) for the whole action, as the env itself would."""
    finite = jnp.all(jnp.isfinite(action))
    return jnp.where(finite, action, jnp.asarray(held, action.dtype))


def track_recovery(es: ExpertState, state, phase, memory, on_track) -> ExpertState:
    """Advance the phase counters and the recovery flag.

    recovering(t) = (a push was active at t-1 and is not at t) or (recovering(t-1) and not on_track(t)),
    and never while a push is active (those steps are `perturbed`).
    """
    pushed_now = perturb_lib.pushed(state.perturb)
    push_ended = es_pushed(es) & ~pushed_now
    recovering = (push_ended | es.recovering) & ~on_track & ~pushed_now
    same = phase == es.phase
    return es.replace(
        phase=phase.astype(jnp.int32),
        phase_steps=jnp.where(same, es.phase_steps + 1, 0).astype(jnp.int32),
        memory={**memory, "_pushed": pushed_now},
        on_track=on_track,
        recovering=recovering,
        max_phase=jnp.maximum(es.max_phase, phase).astype(jnp.int32),
    )


def es_pushed(es: ExpertState) -> jax.Array:
    return es.memory.get("_pushed", jnp.zeros((), bool))


def with_push_memory(memory: dict) -> dict:
    return {**memory, "_pushed": jnp.zeros((), bool)}


# ------------------------------------------------------------------------------------------------ geometry


def rot_z(angle: jax.Array) -> jax.Array:
    c, s = jnp.cos(angle), jnp.sin(angle)
    z, o = jnp.zeros_like(angle), jnp.ones_like(angle)
    return jnp.stack([jnp.stack([c, -s, z]), jnp.stack([s, c, z]), jnp.stack([z, z, o])])


def rot_y(angle: jax.Array) -> jax.Array:
    c, s = jnp.cos(angle), jnp.sin(angle)
    z, o = jnp.zeros_like(angle), jnp.ones_like(angle)
    return jnp.stack([jnp.stack([c, z, s]), jnp.stack([z, o, z]), jnp.stack([-s, z, c])])


def quat_to_mat(q: jax.Array) -> jax.Array:
    w, x, y, z = q[0], q[1], q[2], q[3]
    return jnp.stack(
        [
            jnp.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)]),
            jnp.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)]),
            jnp.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]),
        ]
    )


def heading(mat: jax.Array, axis: int = 0) -> jax.Array:
    """Yaw (rad) of a body's local `axis` projected on the world xy plane."""
    v = mat[:, axis]
    return jnp.arctan2(v[1], v[0])


def wrap_angle(a: jax.Array, period: float = 2 * np.pi) -> jax.Array:
    """Angle folded into [-period/2, period/2) (period π for a part with a 180° symmetry)."""
    return (a + period / 2) % period - period / 2


def hand_down(yaw: jax.Array) -> jax.Array:
    """TCP rotation: hand pointing straight down, turned by `yaw` about world z (env's home at yaw 0)."""
    return rot_z(yaw) @ jnp.asarray(_DOWN)


def tcp_yaw(tcp_mat: jax.Array) -> jax.Array:
    """Yaw of a hand-down TCP frame (its local y axis is the finger opening direction)."""
    return heading(tcp_mat, axis=1) - np.pi / 2


def rotation_between(a: jax.Array, b: jax.Array) -> jax.Array:
    """Smallest rotation taking unit vector a onto b (Rodrigues).

    Safe for opposite vectors: the textbook form I + [v]× + [v]×² / (1 + a·b) divides by zero there (a
    dropped part lying upside down: its up axis opposite the socket's), and inf·0 made a NaN action on
    the GPU. Within 1e-6 of opposite it returns the half turn about an axis perpendicular to a.
    """
    v = jnp.cross(a, b)
    c = jnp.clip(jnp.dot(a, b), -1.0, 1.0)
    vx = jnp.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])
    opposite = 1.0 + c < 1e-6
    denom = jnp.where(opposite, 1.0, 1.0 + c)
    general = jnp.eye(3) + vx + vx @ vx / denom
    # Half turn about u ⟂ a: u from a × (the basis vector least aligned with a), R = 2uuᵀ − I.
    e = jnp.eye(3)[jnp.argmin(jnp.abs(a))]
    u = jnp.cross(a, e)
    u = u / jnp.maximum(jnp.linalg.norm(u), 1e-12)
    half = 2.0 * jnp.outer(u, u) - jnp.eye(3)
    return jnp.where(opposite, half, general)


def rotation_toward(a: jax.Array, b: jax.Array, max_angle: float) -> jax.Array:
    """The rotation taking unit vector a toward b about their common normal, by at most `max_angle` (rad):
    `rotation_between(a, b)` when they are closer than that. A rate limit for orientation corrections,
    so one step never asks the IK for a large turn (which swings the held part's far end away)."""
    v = jnp.cross(a, b)
    s = jnp.linalg.norm(v)
    c = jnp.clip(jnp.dot(a, b), -1.0, 1.0)
    angle = jnp.arctan2(s, c)
    # Axis: a × b, or (opposite / equal vectors) any axis perpendicular to a.
    e = jnp.eye(3)[jnp.argmin(jnp.abs(a))]
    perp = jnp.cross(a, e)
    axis = jnp.where(s > 1e-6, v / jnp.where(s > 1e-6, s, 1.0), perp / jnp.maximum(jnp.linalg.norm(perp), 1e-12))
    phi = jnp.minimum(angle, max_angle)
    k = jnp.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]])
    return jnp.eye(3) + jnp.sin(phi) * k + (1.0 - jnp.cos(phi)) * (k @ k)


def step_toward(current: jax.Array, target: jax.Array, max_step: jax.Array) -> jax.Array:
    """`target`, or the point `max_step` (m) from `current` along the line to it (a speed limit)."""
    delta = target - current
    dist = jnp.linalg.norm(delta)
    scale = jnp.minimum(1.0, max_step / jnp.maximum(dist, 1e-9))
    return current + delta * scale


def set_phase(phase: jax.Array, *rules: tuple[jax.Array, int]) -> jax.Array:
    """Apply transition rules in order: each (condition, new_phase) overrides the earlier result."""
    out = phase
    for cond, new in rules:
        out = jnp.where(cond, jnp.int32(new), out)
    return out.astype(jnp.int32)
