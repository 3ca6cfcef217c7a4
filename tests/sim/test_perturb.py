"""Perturbations: seeded schedules, recorded wrenches, same seed → same trajectory, pushes move the object;
profiles given as objects, user-defined profiles and their errors, held-out profiles, conditions."""

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from unitac_jax.config import ConfigError
from unitac_jax.sim import perturb

PUSH = perturb.PerturbProfile(
    targets=("object",),
    force_range=(6.0, 6.0),
    torque_range=(0.0, 0.0),
    onset_range=(0.0, 0.0),
    duration_range=(1.0, 1.0),
)


def test_profiles_are_seeded_and_clean_is_zero():
    key = jax.random.PRNGKey(7)
    a = perturb.sample(perturb.get_profile("strong"), key)
    b = perturb.sample(perturb.get_profile("strong"), key)
    np.testing.assert_array_equal(np.asarray(a.schedule_wrench), np.asarray(b.schedule_wrench))
    c = perturb.sample(perturb.get_profile("clean"), key)
    assert not np.any(np.asarray(c.schedule_wrench))
    one = perturb.sample(perturb.get_profile("default"), key)  # one push per target
    live = perturb.at_time(one, one.onset[0, 0] + 1e-3)
    assert bool(live.active[0])
    np.testing.assert_allclose(np.asarray(live.wrench[0]), np.asarray(one.schedule_wrench[0, 0]), atol=1e-6)
    after = perturb.at_time(one, one.onset[0, 0] + one.duration[0, 0] + 1e-3)
    assert not bool(after.active[0]) and not np.any(np.asarray(after.wrench[0]))
    mag = np.linalg.norm(np.asarray(a.schedule_wrench)[0, :, :3], axis=-1)
    assert np.all((mag >= 3.0 - 1e-5) & (mag <= 8.0 + 1e-5))
    with pytest.raises(ConfigError, match="default"):
        perturb.get_profile("defualt")


def _run(c, states, n):
    traj = []
    for _ in range(n):
        states = c.step(states, c.hold(states))
        traj.append(np.asarray(states.data.qpos))
    return states, np.stack(traj)


def test_same_seed_same_perturbed_trajectory_and_push_moves_the_object(usb_sensing):
    c, env = usb_sensing, usb_sensing.env
    # Same episode seed in both rows; row 1 gets a 6 N push on the plug from t = 0. Built inside a jit
    # so the batch has exactly the layout the compiled step saw before (no recompile).
    pushed = perturb.sample(PUSH, jax.random.PRNGKey(0))

    key = jax.random.PRNGKey(11)
    s0 = c.reset(jnp.stack([key, key]))

    @jax.jit
    def push_row_1(s, push):
        return s.replace(perturb=jax.tree_util.tree_map(lambda a, b: a.at[1].set(b), s.perturb, push))

    s0 = push_row_1(s0, pushed)
    s_a, traj_a = _run(c, s0, 6)
    s_b, traj_b = _run(c, s0, 6)
    np.testing.assert_array_equal(traj_a, traj_b)  # deterministic given the seed

    adr = env.ids["object_qadr"]
    moved = np.linalg.norm(traj_a[-1, 1, adr : adr + 3] - traj_a[-1, 0, adr : adr + 3])
    assert moved > 1e-3, f"a 6 N push moved the plug only {moved * 1e3:.2f} mm relative to the clean run"
    # The record: row 1 active on the object with the scheduled wrench, row 0 all zeros.
    assert bool(s_a.perturb.active[1, 0]) and not bool(np.any(np.asarray(s_a.perturb.active[0])))
    np.testing.assert_allclose(
        np.asarray(s_a.perturb.wrench[1, 0]), np.asarray(pushed.schedule_wrench[0, 0]), atol=1e-6
    )
    assert not np.any(np.asarray(s_a.perturb.wrench[0]))
    assert np.asarray(s_a.data.xfrc_applied)[1, env.ids["object_body"]].any()


def test_a_profile_object_is_taken_wherever_a_name_is():
    """The issue's call: a PerturbProfile given to make_env is the env's profile (it was a TypeError from difflib)."""
    from unitac_jax.sim import make_env

    prof = dataclasses.replace(perturb.PROFILES["default"], force_range=(1.5, 4.5))
    env = make_env("insert_usb", perturbation=prof, tactile=False, cameras=False)
    assert env.profile == prof
    assert env.check_profile(prof) == prof and perturb.get_profile(prof) is prof
    with pytest.raises(ConfigError, match="expected a profile name or a PerturbProfile"):
        perturb.get_profile(3)


def test_user_profiles_read_the_same_from_json_inline_json_and_compact_text(tmp_path):
    fields = {"base": "default", "direction": [0, 0, 1], "force_range": [1.5, 4.5], "onset_phase": "contact"}
    path = tmp_path / "p.json"
    path.write_text(json.dumps({"up": fields}))
    compact = "up:base=default;direction=0,0,1;force_range=1.5,4.5;onset_phase=contact"
    forms = [str(path), json.dumps({"up": fields}), compact]
    got = [perturb.parse_profiles(f)["up"] for f in forms]
    assert got[0] == got[1] == got[2]
    base = perturb.PROFILES["default"]
    assert got[0] == dataclasses.replace(base, force_range=(1.5, 4.5), direction=(0.0, 0.0, 1.0), onset_phase="contact")
    # A fixed direction: every push of the schedule points along it (world +z), magnitudes in range.
    s = perturb.sample(got[0], jax.random.PRNGKey(2))
    f = np.asarray(s.schedule_wrench)[0, :, :3]
    np.testing.assert_allclose(f[:, :2], 0.0, atol=1e-6)
    assert np.all((f[:, 2] >= 1.5 - 1e-5) & (f[:, 2] <= 4.5 + 1e-5))
    assert int(s.phase) == perturb.PHASES.index("contact") and int(s.phase_step) == perturb.NOT_YET


@pytest.mark.parametrize(
    "text, message",
    [
        ("up:base=default;dirction=0,0,1", "unknown field 'dirction'; .* Did you mean 'direction'"),
        ("up:base=defualt", "base 'defualt' is not a named profile.* Did you mean 'default'"),
        ("up:onset_phase=alig", "onset_phase: 'alig' is not one of .* Did you mean 'align'"),
        ("up:force_range=3,1", "force_range must be two finite numbers 0 <= lo <= hi"),
        ("up:events=two", "events='two' is not a number"),
        ("up:direction=0,0,0", "has no length"),
        ("up:targets=objct", "'objct' is not one of .* Did you mean 'object'"),
        ('{"up": {"force_range": "x"}}', "force_range='x' is not a number"),
        ('{"up": [1, 2]}', "expected an object"),
        ("default:force_range=1,2", "is taken by a named profile"),
        ("up=force_range", "is not name:field=value"),
    ],
)
def test_a_malformed_user_profile_gets_a_one_line_error_naming_it(text, message):
    with pytest.raises(ConfigError, match=message) as e:
        perturb.parse_profiles(text)
    assert "\n" not in str(e.value)


def test_conditions_combine_a_profile_with_physics_randomisation():
    assert perturb.split_condition("default") == ("default", ())
    assert perturb.split_condition("heldout_up+mass+friction") == ("heldout_up", ("friction", "mass"))
    assert perturb.split_condition("clean+physics") == ("clean", perturb.PHYSICS)
    with pytest.raises(ConfigError, match="Did you mean 'friction'"):
        perturb.split_condition("clean+frction")


def test_held_out_profiles_differ_from_their_training_profile_in_one_respect():
    up, big, align = (perturb.HELD_OUT[k] for k in ("heldout_up", "heldout_1p5x", "heldout_align"))
    contact, default = perturb.PROFILES["contact"], perturb.PROFILES["default"]
    assert up == dataclasses.replace(contact, direction=(0.0, 0.0, 1.0))
    assert align == dataclasses.replace(contact, onset_phase="align")
    bump_approach = dataclasses.replace(perturb.PROFILES["bump"], onset_phase="reset", onset_range=(0.3, 0.8))
    assert perturb.HELD_OUT["heldout_bump_approach"] == bump_approach
    np.testing.assert_allclose(big.force_range, 1.5 * np.asarray(default.force_range))
    np.testing.assert_allclose(big.hand_torque_range, 1.5 * np.asarray(default.hand_torque_range))
    assert not set(perturb.HELD_OUT) & set(perturb.PROFILES)


def test_a_named_profile_takes_its_per_task_size_and_a_profile_object_is_taken_as_it_is():
    from unitac_jax.sim import make_env

    bump = perturb.PROFILES["bump"]
    gear = make_env("assemble_gear_small", tactile=False, cameras=False, perturbation="bump")
    factor = perturb.TASK_SCALE["bump"]["assemble_gear_small"]
    assert factor != 1.0 and gear.profile == bump.scaled(factor)
    np.testing.assert_allclose(gear.profile.fixture_shift_range, factor * np.asarray(bump.fixture_shift_range))
    assert gear.check_profile(bump) == bump  # an explicit profile object: no per-task size
    usb = make_env("insert_usb", tactile=False, cameras=False, perturbation="bump")
    assert usb.profile == bump  # a task the table does not list keeps the profile's own size
