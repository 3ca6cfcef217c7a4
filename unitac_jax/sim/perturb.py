"""Seeded, named profiles of external wrenches ("a person pushing"), applied through `xfrc_applied`.

Every episode draws a schedule at reset from its own key (split off the episode key the same way for
every profile, so "clean" and "default" runs with the same seed share the object/fixture randomisation
and differ only in the pushes). There are always two targets, in this order:
  0 "object": the held / manipulated object's body, 1 "hand": the gripper's hand body.
Each target gets `events` pushes; each push has an onset (s), a duration (s), a force (N, direction
uniform on the sphere, magnitude uniform in range) and a torque (N·m, likewise), applied at the body's
centre of mass. A target a profile does not push keeps zero wrenches. `PerturbState` records the
schedule, the wrench applied in the current control step per target and whether it is active.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from flax import struct

from unitac_jax.config import select_preset

TARGETS = ("object", "hand")


@dataclasses.dataclass(frozen=True)
class PerturbProfile:
    targets: tuple[str, ...] = ("object", "hand")  # which of TARGETS this profile pushes
    events: int = 1  # pushes per target per episode
    probability: float = 1.0  # chance each push happens at all
    force_range: tuple[float, float] = (0.0, 0.0)  # N
    torque_range: tuple[float, float] = (0.0, 0.0)  # N·m
    onset_range: tuple[float, float] = (1.0, 4.0)  # s after reset
    duration_range: tuple[float, float] = (0.2, 0.8)  # s
    hand_scale: float = 1.0  # the hand is ~100× heavier than the objects: its force range is scaled
    # The hand's torque range (N·m); None: torque_range × hand_scale.
    hand_torque_range: tuple[float, float] | None = None


PROFILES = {
    "clean": PerturbProfile(targets=(), probability=0.0),
    # Object torque: a finger poking a held part pushes its exposed face at some lever arm from the
    # centre of mass, τ = r × F. With 1–3 N and the part's centre within a few mm of the grasp axis a
    # person's poke gives a few mN·m: 5 mN·m = 2.5 N at 2 mm. The earlier 20 mN·m (3 N at the edge of a
    # 16 g plug, 7 mm out) is a flick, ≈ 2·10⁴ rad/s² on its ≈ 1e-6 kg·m² inertia. The hand keeps 0.1 N·m.
    "default": PerturbProfile(
        force_range=(1.0, 3.0), torque_range=(0.0, 0.005), hand_scale=5.0, hand_torque_range=(0.0, 0.1)
    ),
    "strong": PerturbProfile(
        events=2, force_range=(3.0, 8.0), torque_range=(0.02, 0.08), hand_scale=5.0, duration_range=(0.3, 1.2)
    ),
    "object_only": PerturbProfile(targets=("object",), force_range=(1.0, 3.0), torque_range=(0.0, 0.005)),
    "hand_only": PerturbProfile(targets=("hand",), force_range=(5.0, 15.0)),
}


def get_profile(name: str) -> PerturbProfile:
    prof = select_preset(PROFILES, name, what="perturbation profile")
    unknown = [t for t in prof.targets if t not in TARGETS]
    if unknown:
        raise ValueError(f"perturbation profile {name!r}: unknown targets {unknown}; use {TARGETS}")
    return prof


@struct.dataclass
class PerturbState:
    onset: jax.Array  # [T, E] s
    duration: jax.Array  # [T, E] s
    schedule_wrench: jax.Array  # [T, E, 6] force (world), torque (world); zero for a push that does not happen
    wrench: jax.Array  # [T, 6] applied during the current control step
    active: jax.Array  # [T] bool


def _random_vectors(key, n_shape, lo, hi):
    k_dir, k_mag = jax.random.split(key)
    v = jax.random.normal(k_dir, n_shape + (3,))
    v = v / jnp.maximum(jnp.linalg.norm(v, axis=-1, keepdims=True), 1e-9)
    return v * jax.random.uniform(k_mag, n_shape + (1,), minval=lo, maxval=hi)


def sample(profile: PerturbProfile, key: jax.Array) -> PerturbState:
    """Draw an episode's push schedule from `key` (a pure function of profile and key)."""
    t, e = len(TARGETS), max(profile.events, 1)
    k_on, k_dur, k_f, k_t, k_p = jax.random.split(key, 5)
    onset = jax.random.uniform(k_on, (t, e), minval=profile.onset_range[0], maxval=profile.onset_range[1])
    duration = jax.random.uniform(k_dur, (t, e), minval=profile.duration_range[0], maxval=profile.duration_range[1])
    force = _random_vectors(k_f, (t, e), *profile.force_range)
    # Unit torque directions × a uniform fraction, then each target's own range (same draws per profile).
    k_tdir, k_tmag = jax.random.split(k_t)
    t_dir = _random_vectors(k_tdir, (t, e), 1.0, 1.0)
    t_frac = jax.random.uniform(k_tmag, (t, e, 1))
    hand_tr = profile.hand_torque_range or tuple(x * profile.hand_scale for x in profile.torque_range)
    t_lo = jnp.array([hand_tr[0] if name == "hand" else profile.torque_range[0] for name in TARGETS])[:, None, None]
    t_hi = jnp.array([hand_tr[1] if name == "hand" else profile.torque_range[1] for name in TARGETS])[:, None, None]
    torque = t_dir * (t_lo + (t_hi - t_lo) * t_frac)
    scale = jnp.array([profile.hand_scale if name == "hand" else 1.0 for name in TARGETS])[:, None, None]
    happens = jax.random.uniform(k_p, (t, e)) < profile.probability
    pushed = jnp.array([name in profile.targets for name in TARGETS])[:, None]
    on = (happens & pushed)[..., None]
    wrench = jnp.where(on, jnp.concatenate([force * scale, torque], -1), 0.0)
    return PerturbState(
        onset=onset, duration=duration, schedule_wrench=wrench, wrench=jnp.zeros((t, 6)), active=jnp.zeros((t,), bool)
    )


def at_time(p: PerturbState, time: jax.Array) -> PerturbState:
    """The wrenches in force at `time` (s): the sum of the pushes whose window contains it."""
    live = (time >= p.onset) & (time < p.onset + p.duration)  # [T, E]
    wrench = jnp.sum(p.schedule_wrench * live[..., None], axis=1)
    active = jnp.any(live & jnp.any(p.schedule_wrench != 0, axis=-1), axis=1)
    return p.replace(wrench=wrench, active=active)


def apply(xfrc_applied: jax.Array, body_ids: jax.Array, p: PerturbState) -> jax.Array:
    """xfrc_applied [nbody, 6] with the current wrench of each target written on its body."""
    return xfrc_applied.at[body_ids].set(p.wrench)
