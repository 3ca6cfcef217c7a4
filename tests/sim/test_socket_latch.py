"""The insertion sockets' retention latch: it engages only on a seated, centred plug and then holds the
plug against a pull that lifts an unlatched plug out. Physics through MuJoCo C on the env's own model
(the same equality rows MJX builds); the switch through the task's jitted `constrain` on MJX data."""

import jax
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from tests.sim.plug_pose import plug_at_depth
from unitac_jax.sim import make_env


@pytest.fixture(scope="module")
def usb():
    return make_env("insert_usb", tactile=False, cameras=False)


@pytest.fixture(scope="module")
def power():
    return make_env("insert_plug", tactile=False, cameras=False)


def _constrain(env, md):
    return jax.jit(lambda dd: env.task.constrain(env.ids, env.mjx_model, dd))(md)


@pytest.mark.parametrize("turned", [False, True])
def test_two_blade_plug_latches_the_assignment_it_sits_in(power, turned):
    out = _constrain(power, mjx.put_data(power.mj_model, plug_at_depth(power, 0.0095, turned=turned)))
    direct, swapped = (np.asarray(out.eq_active)[list(e)] for e in power.ids["latch_eqs"])
    # One connect per blade, so a seated plug cannot pivot about a single latch point.
    assert (swapped if turned else direct).all() and not (direct if turned else swapped).any()


def _depth(env, d):
    return float(d.site_xpos[env.ids["slot_sites"][0]][2] - d.site_xpos[env.ids["pin_end_sites"][0]][2])


@pytest.mark.parametrize("depth,lateral,engages", [(0.0095, 0.0, True), (0.005, 0.0, False), (0.0095, 0.0015, False)])
def test_latch_engages_only_on_a_seated_centred_plug(usb, depth, lateral, engages):
    d = plug_at_depth(usb, depth, lateral)
    e = usb.ids["latch_eqs"][0][0]
    assert not d.eq_active[e], "the latch starts off"
    md = mjx.put_data(usb.mj_model, d)
    out = _constrain(usb, md)
    assert bool(out.eq_active[e]) == engages
    # Once on it stays on, wherever the plug goes.
    again = _constrain(usb, out.replace(qpos=md.qpos.at[usb.ids["object_qadr"] + 2].add(0.05)))
    assert bool(again.eq_active[e]) == engages


@pytest.mark.parametrize("latched", [False, True])
def test_latch_holds_a_seated_plug_against_a_pull(usb, latched):
    m = usb.mj_model
    d = plug_at_depth(usb, 0.0095)
    d.eq_active[usb.ids["latch_eqs"][0][0]] = latched
    # 1.5 N up on the 16 g plug (about 10x its weight; the default profile's object pushes are 1-3 N).
    d.xfrc_applied[usb.ids["object_body"], 2] = 1.5
    for _ in range(30 * usb.cfg.physics.substeps):  # 1 s
        mujoco.mj_step(m, d)
    depth = _depth(usb, d)
    if latched:
        # Pulled home to the seat (0.5 mm above the floor: 11.5 mm deep) and held there, past the success depth.
        assert depth >= usb.task.success_depth, depth
    else:
        assert depth < 0.0, f"an unlatched plug is pulled out (depth {depth * 1e3:.1f} mm)"


def _pulled_mjx(env, force: float, control_steps: int = 30):
    """A latched, seated plug pulled straight up at `force` N for `control_steps` control steps in MJX, with the
    task's `constrain` after each step as the env runs it: (depth [steps] m, latched [steps])."""
    d = plug_at_depth(env, 0.0095)
    for e in env.ids["latch_eqs"][0]:
        d.eq_active[e] = True
    d.xfrc_applied[env.ids["object_body"], 2] = force
    m = env.mjx_model
    task, ids = env.task, env.ids

    def control(md, _):
        md = jax.lax.fori_loop(0, env.cfg.physics.substeps, lambda _, x: mjx.step(m, x), md)
        md = task.constrain(ids, m, md)
        depth = md.site_xpos[ids["slot_sites"][0]][2] - md.site_xpos[ids["pin_end_sites"][0]][2]
        return md, (depth, task.latched(ids, md))

    _, (depth, latched) = jax.jit(lambda md: jax.lax.scan(control, md, None, length=control_steps))(
        mjx.put_data(env.mj_model, d)
    )
    return np.asarray(depth), np.asarray(latched)


def test_latch_holds_below_its_extraction_force_and_lets_go_above():
    env = make_env("insert_usb", tactile=False, cameras=False)
    release = env.task.latch_release_force
    assert 5.0 <= release <= 20.0
    # 0.8 of the extraction force for 1 s: still latched and seated past the success depth.
    depth, latched = _pulled_mjx(env, 0.8 * release)
    assert latched.all(), latched
    assert depth.min() >= env.task.success_depth, depth.min()
    # 1.2 of it: the latch lets go and the plug leaves the socket.
    depth, latched = _pulled_mjx(env, 1.2 * release)
    assert not latched[-1]
    assert depth[-1] < 0.0, depth[-1]
