"""Perturbations: seeded schedules, recorded wrenches, same seed → same trajectory, pushes move the object."""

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
