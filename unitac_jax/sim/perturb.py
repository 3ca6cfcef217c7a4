"""Seeded, named profiles of external wrenches ("a person pushing"), applied through `xfrc_applied`.

Every episode draws a schedule at reset from its own key (split off the episode key the same way for
every profile, so "clean" and "default" runs with the same seed share the object/fixture randomisation
and differ only in the pushes). There are always two targets, in this order:
  0 "object": the held / manipulated object's body, 1 "hand": the gripper's hand body.
Each target gets `events` pushes; each push has an onset (s), a duration (s), a force (N, magnitude uniform
in range; direction uniform on the sphere, or the profile's fixed `direction` in the world frame) and a
torque (N·m, direction uniform, magnitude uniform in range), applied at the body's centre of mass.
A target a profile does not push keeps zero wrenches. `PerturbState` records the schedule, the wrench
applied in the current control step per target and whether it is active.

A profile may also **bump the fixtures** (`fixture_shift_range`, `fixture_yaw_range`): every fixture (the
task's mocap bodies: socket, gear shaft, board, stop block) slides by a distance uniform in the range, in a
direction uniform in the table plane, and turns by a yaw of random sign, linearly over the first push's
window, and stays there. An unclamped fixture knocked by a person or by the part itself moves like that, and
a stiff position servo does not undo it: only a controller that re-reads the fixture's pose survives it,
where a push on the part or the hand is over when it ends (the arm's servo and the grasp's static friction
return everything to where it was). `pushed(p)` is true while a push or a bump is under way.

Onsets count from a phase event of the task (`onset_phase`): "reset" (time since reset), "contact" (first
contact of the held part with the fixture or surface), "align" (the fine-alignment phase: the part near its
target) or "mesh" (the gear's teeth reach the fixed gear's plane). Each task reports its events from the sim
state (`Task.phase_events`); the env records the control step of the first one in `PerturbState.phase_step`
(`observe_phase`), so a push tied to a phase lands in that phase whatever the episode's pace.

Profiles beyond the named ones (`PROFILES` for training, `HELD_OUT` for evaluation only) come from
`parse_profiles`: a JSON file, inline JSON or a compact `name:field=value;field=value` text, each entry's
fields on top of a named `base` profile, checked field by field (`check_profile`).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import typing
from typing import Any, Literal, Mapping

import jax
import jax.numpy as jnp
from flax import struct

from unitac_jax import schema
from unitac_jax.config import ConfigError, check_choice, did_you_mean

TARGETS = ("object", "hand")
OnsetPhase = Literal["reset", "contact", "align", "mesh"]
PHASES: tuple[str, ...] = typing.get_args(OnsetPhase)
NOT_YET = -1  # PerturbState.phase_step before the phase event


@dataclasses.dataclass(frozen=True)
class PerturbProfile:
    targets: tuple[str, ...] = ("object", "hand")  # which of TARGETS this profile pushes
    events: int = 1  # pushes per target per episode
    probability: float = 1.0  # chance each push happens at all
    force_range: tuple[float, float] = (0.0, 0.0)  # N
    torque_range: tuple[float, float] = (0.0, 0.0)  # N·m
    onset_range: tuple[float, float] = (1.0, 4.0)  # s after the onset phase's event
    duration_range: tuple[float, float] = (0.2, 0.8)  # s
    hand_scale: float = 1.0  # the hand is ~100× heavier than the objects: its force range is scaled
    # The hand's torque range (N·m); None: torque_range × hand_scale.
    hand_torque_range: tuple[float, float] | None = None
    # Fixed force direction in the world frame (normalised; z up), None: uniform on the sphere. The world
    # frame rather than the task's: every fixture here stands upright on the table, so "up" and "along the
    # pads" (world ±y at home) mean the same in every scene.
    direction: tuple[float, float, float] | None = None
    onset_phase: OnsetPhase = "reset"  # the task event the onsets count from (module docstring)
    fixture_shift_range: tuple[float, float] = (0.0, 0.0)  # m the fixtures slide in the table plane (a bump)
    fixture_yaw_range: tuple[float, float] = (0.0, 0.0)  # rad they turn, random sign

    def __post_init__(self):
        check_profile(self)

    def scaled(self, factor: float) -> "PerturbProfile":
        """The same profile with every force, torque and fixture-bump magnitude × `factor`."""
        mul = lambda r: None if r is None else tuple(factor * x for x in r)
        return dataclasses.replace(
            self,
            force_range=mul(self.force_range),
            torque_range=mul(self.torque_range),
            hand_torque_range=mul(self.hand_torque_range),
            fixture_shift_range=mul(self.fixture_shift_range),
            fixture_yaw_range=mul(self.fixture_yaw_range),
        )


_RANGES = (
    "force_range",
    "torque_range",
    "onset_range",
    "duration_range",
    "hand_torque_range",
    "fixture_shift_range",
    "fixture_yaw_range",
)


def check_profile(p: PerturbProfile, where: str = "perturbation profile") -> None:
    """Raise ConfigError naming the first bad field: unknown targets or phase, a negative or reversed
    range, a probability outside [0, 1], a zero direction."""
    for t in p.targets:
        check_choice(t, TARGETS, f"{where}: targets")
    check_choice(p.onset_phase, PHASES, f"{where}: onset_phase")
    if not isinstance(p.events, int) or isinstance(p.events, bool) or p.events < 1:
        raise ConfigError(f"{where}: events must be an integer >= 1, got {p.events!r}")
    if not 0.0 <= p.probability <= 1.0:
        raise ConfigError(f"{where}: probability must be in [0, 1], got {p.probability!r}")
    if not (math.isfinite(p.hand_scale) and p.hand_scale >= 0):
        raise ConfigError(f"{where}: hand_scale must be a finite number >= 0, got {p.hand_scale!r}")
    for name in _RANGES:
        r = getattr(p, name)
        if r is None:
            continue
        if len(r) != 2 or not all(math.isfinite(x) and x >= 0 for x in r) or r[0] > r[1]:
            raise ConfigError(f"{where}: {name} must be two finite numbers 0 <= lo <= hi, got {r!r}")
    if p.direction is not None:
        if len(p.direction) != 3 or not all(math.isfinite(x) for x in p.direction):
            raise ConfigError(f"{where}: direction must be three finite numbers (world x, y, z), got {p.direction!r}")
        if math.hypot(*p.direction) < 1e-9:
            raise ConfigError(f"{where}: direction {p.direction!r} has no length; give e.g. 0,0,1 for up")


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
    # The push lands while the part touches the fixture or surface, where only feedback can tell that the
    # part was moved: a push before contact is corrected by the approach anyway, one after success tests
    # nothing.
    "contact": PerturbProfile(
        targets=("object",),
        force_range=(1.0, 3.0),
        torque_range=(0.0, 0.005),
        onset_phase="contact",
        onset_range=(0.0, 0.3),
        duration_range=(0.2, 0.5),
    ),
    # The fixture is knocked 2-4 mm (and up to 3 degrees) in the fine-alignment phase: beyond every task's
    # clearance, so a replay of the clean actions misses, while a controller that watches the fixture re-aims.
    # Not at first contact: an insertion's contact event includes the pins entering the mouth, and a socket
    # moved then carries the plug with it.
    "bump": PerturbProfile(
        targets=(),
        fixture_shift_range=(0.002, 0.004),
        fixture_yaw_range=(0.0, 0.05),
        onset_phase="align",
        onset_range=(0.0, 0.3),
        duration_range=(0.1, 0.3),
    ),
}

# Evaluation-only profiles: each differs from a training profile in one respect a policy never saw pushed.
HELD_OUT = {
    # Another direction: straight up, pulling the part off the fixture, where training pushes are isotropic.
    "heldout_up": dataclasses.replace(PROFILES["contact"], direction=(0.0, 0.0, 1.0)),
    # 1.5× magnitude of the default profile's forces and torques.
    "heldout_1p5x": PROFILES["default"].scaled(1.5),
    # Another phase: the contact profile's push during fine alignment instead of at first contact.
    "heldout_align": dataclasses.replace(PROFILES["contact"], onset_phase="align"),
    # Another direction again: along the pads (world y at home), the grasp's weakest axis against slip.
    "heldout_along_pads": dataclasses.replace(PROFILES["contact"], direction=(0.0, 1.0, 0.0)),
    # The bump in another phase: during the approach (0.3-0.8 s after reset) instead of fine alignment.
    "heldout_bump_approach": dataclasses.replace(PROFILES["bump"], onset_phase="reset", onset_range=(0.3, 0.8)),
}


# Per-task size of a named profile: on the listed tasks its forces, torques and bump distances are × the factor
# (`for_task`), because a task's tolerance decides how large a perturbation must be before only feedback
# survives it (the per-task calibration in docs/SIM.md, "Perturbations"). 1 on every task not listed.
_BUMP_X2 = {"assemble_gear_small": 2.0, "assemble_gear_large": 2.0, "adjust_pencil": 2.0}
TASK_SCALE: dict[str, dict[str, float]] = {
    "bump": _BUMP_X2,
    "heldout_bump_approach": _BUMP_X2,
}


def for_task(name: str, profile: PerturbProfile, task: str) -> PerturbProfile:
    """`profile` (what the name `name` resolved to) at its size on `task` (TASK_SCALE)."""
    factor = TASK_SCALE.get(name, {}).get(task, 1.0)
    return profile if factor == 1.0 else profile.scaled(factor)


def builtin_profiles() -> dict[str, PerturbProfile]:
    return {**PROFILES, **HELD_OUT}


def get_profile(name: "str | PerturbProfile", user: Mapping[str, PerturbProfile] | None = None) -> PerturbProfile:
    """The profile `name` refers to: a PerturbProfile as it is, else a name among PROFILES, HELD_OUT and
    `user` (from `parse_profiles`), refused with a close-match suggestion."""
    if isinstance(name, PerturbProfile):
        check_profile(name)
        return name
    if not isinstance(name, str):
        raise ConfigError(
            f"perturbation profile: expected a profile name or a PerturbProfile, got {type(name).__name__} {name!r}"
        )
    known = {**builtin_profiles(), **(user or {})}
    if name not in known:
        raise ConfigError(
            f"unknown perturbation profile {name!r}; known: {sorted(known)} (or define it with "
            f"--eval.profiles / --data.profiles).{did_you_mean(name, known)}"
        )
    return known[name]


def describe(p: PerturbProfile) -> dict[str, Any]:
    """The profile's full parameters as plain JSON values (for results files)."""
    return json.loads(json.dumps(dataclasses.asdict(p)))


# ------------------------------------------------------------------------------------------ user profiles
_FIELDS = {f.name: f for f in dataclasses.fields(PerturbProfile)}


def _field_value(name: str, value: Any, where: str) -> Any:
    """A JSON / compact-text value for field `name`, converted to the field's type."""
    if name == "targets":
        items = value.split(",") if isinstance(value, str) else list(value)
        return tuple(str(t).strip() for t in items if str(t).strip())
    if name == "onset_phase":
        if not isinstance(value, str):
            raise ConfigError(f"{where}: onset_phase must be one of {list(PHASES)}, got {value!r}")
        return value
    if isinstance(value, str):
        text = value.strip()
        if text.lower() in ("none", "null"):
            value = None
        else:
            try:
                parts = [float(x) for x in text.strip("()[]").split(",") if x.strip()]
            except ValueError:
                raise ConfigError(f"{where}: {name}={value!r} is not a number or numbers joined by ','") from None
            value = parts[0] if len(parts) == 1 and "," not in text else parts
    if value is None:
        if name in ("hand_torque_range", "direction"):
            return None
        raise ConfigError(f"{where}: {name} cannot be none")
    if name in ("events",):
        if isinstance(value, bool) or not isinstance(value, (int, float)) or float(value) != int(value):
            raise ConfigError(f"{where}: events must be an integer, got {value!r}")
        return int(value)
    if name in ("probability", "hand_scale"):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where}: {name} must be a number, got {value!r}")
        return float(value)
    # the tuple fields
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        value = [value, value] if name != "direction" else [value]
    if not isinstance(value, (list, tuple)) or not all(
        isinstance(x, (int, float)) and not isinstance(x, bool) for x in value
    ):
        raise ConfigError(f"{where}: {name} must be numbers, got {value!r}")
    return tuple(float(x) for x in value)


def profile_from_fields(name: str, fields: Mapping[str, Any], where: str = "") -> PerturbProfile:
    """A user profile: `fields` (field → value, and optionally "base": a named profile, default "clean"'s
    zero pushes with the dataclass defaults) on top of its base; every field checked."""
    where = where or f"perturbation profile {name!r}"
    fields = dict(fields)
    base_name = fields.pop("base", None)
    base = PerturbProfile() if base_name is None else None
    if base is None:
        if not isinstance(base_name, str) or base_name not in builtin_profiles():
            raise ConfigError(
                f"{where}: base {base_name!r} is not a named profile; one of {sorted(builtin_profiles())}."
                f"{did_you_mean(str(base_name), builtin_profiles())}"
            )
        base = builtin_profiles()[base_name]
    values = {}
    for key, value in fields.items():
        if key not in _FIELDS:
            raise ConfigError(
                f"{where}: unknown field {key!r}; fields: {sorted(_FIELDS) + ['base']}.{did_you_mean(key, _FIELDS)}"
            )
        values[key] = _field_value(key, value, where)
    try:  # __post_init__ checks every field
        return dataclasses.replace(base, **values)
    except ConfigError as e:
        raise ConfigError(f"{where}: {str(e).removeprefix('perturbation profile: ')}") from None
    except TypeError as e:  # a value of the wrong shape for the field's check
        raise ConfigError(f"{where}: {e}") from None


def _compact(text: str, where: str) -> dict[str, dict[str, Any]]:
    """`name:field=value;field=value` entries, several joined by '|'."""
    out: dict[str, dict[str, Any]] = {}
    for entry in (e.strip() for e in text.split("|")):
        if not entry:
            continue
        name, sep, body = entry.partition(":")
        if not sep or not name.strip().isidentifier():
            raise ConfigError(
                f"{where}: {entry!r} is not name:field=value;field=value "
                "(e.g. up_push:base=default;direction=0,0,1;force_range=1.5,4.5), a .json file or inline JSON"
            )
        fields = {}
        for item in (i.strip() for i in body.split(";")):
            if not item:
                continue
            key, eq, value = item.partition("=")
            if not eq:
                raise ConfigError(f"{where}: {name}: {item!r} is not field=value")
            fields[key.strip()] = value.strip()
        out[name.strip()] = fields
    return out


def parse_profiles(text: str, where: str = "--eval.profiles") -> dict[str, PerturbProfile]:
    """User profiles {name: PerturbProfile} from `text`: a path to a JSON file or inline JSON (an object
    {name: {field: value, "base": name}}), or compact `name:field=value;field=value|name2:...`. A name
    may not shadow a named profile; every field is checked, so a bad one fails here, before any compile."""
    text = text.strip()
    if not text:
        return {}
    if text.startswith("{"):
        try:
            raw = json.loads(text)
        except json.JSONDecodeError as e:
            raise ConfigError(f"{where}: inline JSON does not parse ({e.msg} at character {e.pos})") from None
    elif text.endswith(".json") or os.path.isfile(text):
        try:
            with open(text) as f:
                raw = json.load(f)
        except FileNotFoundError:
            raise ConfigError(f"{where}: no file {text!r}; give a JSON file, inline JSON or name:field=value") from None
        except json.JSONDecodeError as e:
            raise ConfigError(f"{where}: {text} is not JSON ({e.msg}, line {e.lineno})") from None
    else:
        raw = _compact(text, where)
    if not isinstance(raw, dict) or not all(isinstance(v, dict) for v in raw.values()):
        raise ConfigError(f"{where}: expected an object {{name: {{field: value}}}}, got {type(raw).__name__}")
    out = {}
    for name, fields in raw.items():
        if name in builtin_profiles() or "+" in name or "," in name:
            raise ConfigError(
                f"{where}: profile name {name!r} is taken by a named profile or holds '+'/','; choose another"
            )
        out[name] = profile_from_fields(name, fields, f"{where}: profile {name!r}")
    return out


def merge_profiles(data_text: str, eval_text: str = "") -> dict[str, PerturbProfile]:
    """A run's user profiles: those of `--data.profiles` (`data_text`) and, for evaluation, of
    `--eval.profiles` (`eval_text`); a name defined in both must be the same profile."""
    out = parse_profiles(data_text, "--data.profiles")
    for name, prof in parse_profiles(eval_text, "--eval.profiles").items():
        if name in out and out[name] != prof:
            raise ConfigError(f"--eval.profiles: {name!r} is also defined, differently, in --data.profiles; rename one")
        out[name] = prof
    return out


# ------------------------------------------------------------------------------------------ conditions
# Evaluation-time physics randomisation a condition can add to its pushes: "<profile>+friction+mass",
# "<profile>+fixture", or "+physics" for all three (Env.physics_variation draws them).
PHYSICS = ("friction", "mass", "fixture")


def split_condition(condition: str) -> tuple[str, tuple[str, ...]]:
    """An evaluation condition "<profile>[+<physics>...]" → (profile name, physics kinds in PHYSICS order);
    a bad kind gets a close-match suggestion."""
    if not isinstance(condition, str):
        raise ConfigError(f"condition {condition!r}: expected a name such as 'default' or 'default+friction'")
    name, *kinds = [k.strip() for k in condition.split("+")]
    if not name:
        raise ConfigError(f"condition {condition!r}: name a profile before '+', e.g. clean+{'+'.join(PHYSICS)}")
    chosen = set()
    for k in kinds:
        if k == "physics":
            chosen.update(PHYSICS)
            continue
        check_choice(k, PHYSICS + ("physics",), f"condition {condition!r}: physics randomisation")
        chosen.add(k)
    return name, tuple(k for k in PHYSICS if k in chosen)


# ------------------------------------------------------------------------------------------ the schedule
@struct.dataclass
class PerturbState:
    onset: jax.Array  # [T, E] s after the phase event
    duration: jax.Array  # [T, E] s
    schedule_wrench: jax.Array  # [T, E, 6] force (world), torque (world); zero for a push that does not happen
    wrench: jax.Array  # [T, 6] applied during the current control step
    active: jax.Array  # [T] bool
    phase: jax.Array  # int32 []: index in PHASES of the event the onsets count from
    phase_step: jax.Array  # int32 []: control step at which that event was first seen; NOT_YET before
    fixture_shift: jax.Array  # [3] the bump's full (dx m, dy m, dyaw rad); zero for a profile without one
    fixture_now: jax.Array  # [3] the part of it applied by the current control step
    fixture_active: jax.Array  # bool []: the fixtures are moving in the current control step


def _random_vectors(key, n_shape, lo, hi):
    k_dir, k_mag = jax.random.split(key)
    v = jax.random.normal(k_dir, n_shape + (3,))
    v = v / jnp.maximum(jnp.linalg.norm(v, axis=-1, keepdims=True), 1e-9)
    return v * jax.random.uniform(k_mag, n_shape + (1,), minval=lo, maxval=hi)


def sample(profile: PerturbProfile, key: jax.Array) -> PerturbState:
    """Draw an episode's push schedule from `key` (a pure function of profile and key)."""
    t, e = len(TARGETS), max(profile.events, 1)
    k_on, k_dur, k_f, k_t, k_p = jax.random.split(key, 5)
    # The bump's draws come from a key of their own, so a profile without one keeps its earlier schedules.
    k_b1, k_b2, k_b3, k_b4 = jax.random.split(jax.random.fold_in(key, 0xB0), 4)
    angle = jax.random.uniform(k_b1, (), minval=0.0, maxval=2 * math.pi)
    dist = jax.random.uniform(k_b2, (), minval=profile.fixture_shift_range[0], maxval=profile.fixture_shift_range[1])
    yaw = jax.random.uniform(k_b3, (), minval=profile.fixture_yaw_range[0], maxval=profile.fixture_yaw_range[1])
    yaw = jnp.where(jax.random.bernoulli(k_b4), yaw, -yaw)
    bump = jnp.stack([dist * jnp.cos(angle), dist * jnp.sin(angle), yaw])
    onset = jax.random.uniform(k_on, (t, e), minval=profile.onset_range[0], maxval=profile.onset_range[1])
    duration = jax.random.uniform(k_dur, (t, e), minval=profile.duration_range[0], maxval=profile.duration_range[1])
    force = _random_vectors(k_f, (t, e), *profile.force_range)
    if profile.direction is not None:  # the same magnitudes, along the fixed direction
        unit = jnp.asarray(profile.direction, jnp.float32)
        force = jnp.linalg.norm(force, axis=-1, keepdims=True) * unit / jnp.linalg.norm(unit)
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
    phase = PHASES.index(profile.onset_phase)
    return PerturbState(
        onset=onset,
        duration=duration,
        schedule_wrench=wrench,
        wrench=jnp.zeros((t, 6)),
        active=jnp.zeros((t,), bool),
        phase=jnp.int32(phase),
        # "reset" is the event at step 0: known at reset, so a reset-timed schedule needs no observation.
        phase_step=jnp.int32(0 if profile.onset_phase == "reset" else NOT_YET),
        fixture_shift=bump,  # zero for a profile without a bump (its ranges are zero)
        fixture_now=jnp.zeros((3,)),
        fixture_active=jnp.zeros((), bool),
    )


def phase_vector(events: Mapping[str, jax.Array]) -> jax.Array:
    """bool [len(PHASES)] from a task's {phase: bool[]} (`Task.phase_events`); a phase it lacks never comes."""
    return jnp.stack([jnp.asarray(events.get(ph, False), bool) for ph in PHASES])


def observe_phase(p: PerturbState, events: jax.Array, step: jax.Array) -> PerturbState:
    """`p` with `phase_step` set to `step` the first time its phase's event (`events`, bool [len(PHASES)])
    is seen; later events leave it alone (the onsets count from the first)."""
    seen = (p.phase_step == NOT_YET) & events[p.phase]
    return p.replace(phase_step=jnp.where(seen, step.astype(jnp.int32), p.phase_step))


def at_time(p: PerturbState, time: jax.Array, dt: float = 1.0 / schema.CONTROL_HZ) -> PerturbState:
    """The wrenches in force at `time` (s after reset): the sum of the pushes whose window, counted from the
    phase event's control step (× `dt`), contains it; none before the event."""
    since = time - p.phase_step.astype(jnp.float32) * dt
    live = (p.phase_step != NOT_YET) & (since >= p.onset) & (since < p.onset + p.duration)  # [T, E]
    wrench = jnp.sum(p.schedule_wrench * live[..., None], axis=1)
    active = jnp.any(live & jnp.any(p.schedule_wrench != 0, axis=-1), axis=1)
    # The bump follows the first target's first window, counted in whole control steps (no float drift at its
    # end): by the end of the window's n-th step the fixtures have moved n / (window's steps) of the way.
    steps_in = jnp.round(time / dt).astype(jnp.int32) - p.phase_step - jnp.round(p.onset[0, 0] / dt).astype(jnp.int32)
    window = jnp.maximum(jnp.round(p.duration[0, 0] / dt), 1.0)
    frac = jnp.clip((steps_in + 1).astype(jnp.float32) / window, 0.0, 1.0)
    fixture_now = jnp.where(p.phase_step != NOT_YET, frac, 0.0) * p.fixture_shift
    return p.replace(
        wrench=wrench,
        active=active,
        fixture_now=fixture_now,
        fixture_active=jnp.any(fixture_now != p.fixture_now),
    )


def pushed(p: PerturbState) -> jax.Array:
    """bool [...]: a push (on any target) or a fixture bump is under way in the current control step."""
    return jnp.any(p.active, axis=-1) | p.fixture_active


def apply(xfrc_applied: jax.Array, body_ids: jax.Array, p: PerturbState) -> jax.Array:
    """xfrc_applied [nbody, 6] with the current wrench of each target written on its body."""
    return xfrc_applied.at[body_ids].set(p.wrench)
