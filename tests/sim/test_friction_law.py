"""Coulomb's law for a held part, per held part (plug, pencil, tube, small gear) in its task's own scene.

The arm holds still, the grip settles at ~8 N per pad, then a steady load acts through `xfrc_applied`
(gravity on): a force along the pad face of 0.8 and 1.2 × 2μF, and a torque about the pad normal of 0.8 and
1.2 × the contacts' torsional limit (experiments/probes/friction_law.py computes both and has the 10 s
figures). Over `HOLD_S`:
- below the limit the part stays put: ≤ `HOLD_MAX_M` of slip, ≤ `HOLD_MAX_RAD` of rotation;
- above it the part slides: ≥ `SLIDE_MIN_M`, or turns ≥ `SLIDE_MIN_RAD`.

`COULOMB` is the setting that obeys the law in MuJoCo C, with and without noslip iterations (the reference);
the scene's default physics (pyramidal cone, impratio 1) slides out of the grasp at 0.8 of the limit within
this horizon. MJX in float32 does not obey it at `COULOMB` (docs/SIM.md "Friction"; the probe measures it,
`python -m experiments.probes.friction_law --engines mjx`), so no test here runs MJX at that setting.

With the stick–slip element on (`STICTION`, unitac_jax/sim/stiction.py) MJX in float32 meets the law on the
default contacts, with the same verdicts as the C-with-noslip reference at `COULOMB`, and the element leaves
the pads' normal force what the contacts give (MuJoCo C runs the scene without the element).
"""

import mujoco
import numpy as np
import pytest

from experiments.probes import friction_law as fl
from unitac_jax.config import ConfigError
from unitac_jax.sim import make_env

PARTS = ("insert_usb", "adjust_pencil", "adjust_tube", "assemble_gear_small")
COULOMB = fl.LEVERS["elliptic_1000_ls20"]
STICTION = fl.LEVERS["stiction"]
GRIP_N = 8.0
HOLD_S = 0.5
HOLD_MAX_M = 1e-4  # the 0.5 mm over 10 s, with room for the settling transient
HOLD_MAX_RAD = 0.01  # 0.1 mm of arc at the pad's half length
# With the stick–slip element: the 0.5 mm of arc at the pad's half length. The weld's elastic twist
# under the torque appears within a few control steps and then stays, so no room for growth is needed.
STICK_HOLD_MAX_RAD = 0.05
# ... and of slip: the weld's elastic offset under the load, flat over the hold but jittering with float32
# rounding (the light pencil at 8 N: 0.02-0.10 mm from step to step, and 0.09 mm after 10 s in the probe), not
# creep, which takes the same contacts 20 mm in these 0.5 s without the element.
STICK_HOLD_MAX_M = 2.5e-4
SLIDE_MIN_M = 0.005
SLIDE_MIN_RAD = 0.02  # a light part turning from rest under 1.2 × its torsional limit
CASES = (("tangential", 0.8), ("tangential", 1.2), ("torsion", 0.8), ("torsion", 1.2))


def _violations(kind, frac, slip_m, rot_rad, hold_max_rad=HOLD_MAX_RAD, hold_max_m=HOLD_MAX_M) -> list[str]:
    if kind == "tangential":
        bad = slip_m > hold_max_m if frac < 1 else not slip_m >= SLIDE_MIN_M
        return [f"tangential ×{frac}: {1e3 * slip_m:.3f} mm"] if bad else []
    bad = rot_rad > hold_max_rad if frac < 1 else not rot_rad >= SLIDE_MIN_RAD
    return [f"torsion ×{frac}: {1e3 * rot_rad:.1f} mrad"] if bad else []


def _c_violations(env, noslip: int) -> list[str]:
    out = []
    for kind, frac in CASES:
        r = fl.run_c(env, env.mj_model, GRIP_N, kind, frac, noslip)
        out += _violations(kind, frac, 1e-3 * r["slip_mm"], 1e-3 * r["rot_mrad"])
    return out


@pytest.fixture(autouse=True)
def _short_horizon(monkeypatch):
    monkeypatch.setattr(fl, "HOLD_S", HOLD_S)
    monkeypatch.setattr(fl, "SLIDE_S", HOLD_S)


@pytest.mark.parametrize("task", PARTS)
def test_coulomb_setting_obeys_the_law_in_c(task):
    env = make_env(task, tactile=False, cameras=False, **COULOMB)
    assert _c_violations(env, fl.NOSLIP_ITERATIONS) == [], "noslip reference"
    assert _c_violations(env, 0) == [], "soft contacts (the model MJX runs)"


def test_friction_levers_are_env_overrides():
    env = make_env("insert_usb", tactile=False, cameras=False, **COULOMB)
    opt = env.mj_model.opt
    assert (opt.cone, opt.impratio, opt.ls_iterations) == (mujoco.mjtCone.mjCONE_ELLIPTIC, 1000.0, 20)
    with pytest.raises(ConfigError, match="Did you mean 'elliptic'"):
        make_env("insert_usb", tactile=False, cameras=False, **{"physics.cone": "eliptic"})


@pytest.mark.parametrize("task", ["insert_usb"])
def test_default_physics_creeps_below_the_limit(task):
    # What the Coulomb setting fixes: at 0.8 of the limit the default contacts slide the part in C, which runs
    # the scene without MJX's stick element (so the test above is not passing by construction of the loads).
    env = make_env(task, tactile=False, cameras=False)
    assert "tangential ×0.8" in " ".join(_c_violations(env, 0))


def _mjx_stiction_violations(task) -> list[str]:
    env = make_env(task, tactile=False, cameras=False, **STICTION)
    limits, wrenches = fl.c_loads(env, env.mj_model, GRIP_N, CASES)
    fn, slip, rot = fl.mjx_rollout(env, [GRIP_N] * len(CASES), wrenches, round(HOLD_S * 30))
    # The weld's normal row follows the part, so the squeeze is the contacts' own: MJX with the element
    # grips as hard as MuJoCo C without it, and the loads are the same fraction of the limit in both.
    np.testing.assert_allclose(fn.mean(axis=1), np.mean(limits["grip_n"]), rtol=0.05)
    # Below the limit the last pose counts (a non-finite one fails); above it, how far the part got before it
    # left the grasp (a free plug thrown out of the hand may go non-finite afterwards).
    moved = [(s[-1], r[-1]) if f < 1 else (np.nanmax(s), np.nanmax(r)) for s, r, (_, f) in zip(slip, rot, CASES)]
    return [
        v
        for (k, f), (s, r) in zip(CASES, moved)
        for v in _violations(k, f, float(s), float(r), STICK_HOLD_MAX_RAD, STICK_HOLD_MAX_M)
    ]


def _reference_violations(task) -> list[str]:
    return _c_violations(make_env(task, tactile=False, cameras=False, **COULOMB), fl.NOSLIP_ITERATIONS)


def test_mjx_with_stiction_obeys_the_law_like_c_noslip():
    assert _mjx_stiction_violations("insert_usb") == _reference_violations("insert_usb") == []


@pytest.mark.slow  # one MJX compile per part
@pytest.mark.parametrize("task", PARTS[1:])
def test_mjx_with_stiction_obeys_the_law_like_c_noslip_other_parts(task):
    assert _mjx_stiction_violations(task) == _reference_violations(task) == []


def test_stiction_in_env_step_reports_the_held_weight_as_pad_friction():
    # The weld's force is the pads' static friction: with the plug stuck, the pads' tangential forces in
    # info["pad_wrench"] carry its weight, as the contacts alone do without the element.
    import jax
    import jax.numpy as jnp

    from unitac_jax.sim import stiction

    env = make_env("insert_usb", tactile=False, cameras=False, episode_steps=20, **STICTION)
    state = jax.jit(env.reset)(jax.random.PRNGKey(0))
    step = jax.jit(env.step)
    for _ in range(15):
        state = step(state, jnp.asarray(env.home_ctrl))
    assert bool(stiction.stuck(state.data))
    assert float(np.linalg.norm(np.asarray(stiction.weld_wrench(state.data)[0]))) > 0.0
    xmat = np.asarray(state.data.geom_xmat)
    wrench = np.asarray(state.info["pad_wrench"])
    on_pads = sum(xmat[p] @ np.array([wrench[i, 0], wrench[i, 1], 0.0]) for i, p in enumerate(env.pad_geom_ids))
    weight = float(env.mj_model.body_subtreemass[env.task.held_body(env.ids)]) * 9.81
    np.testing.assert_allclose(on_pads[2], -weight, rtol=0.1)
    # ... and the gel field shows the weld's share as shear, along the pad's own tangential force.
    from unitac_jax.sim import tactile

    shares = stiction.pad_shares(env.stiction_ids, state.data, jnp.asarray(wrench[:, 2]))[:, :2]
    fields = jax.jit(
        lambda extra: tactile.tactile_fields(env.cfg.gel, env.mjx_model, state.data, env.pad_geom_ids, state.key, extra)
    )
    extra_shear = np.asarray(fields(shares) - fields(jnp.zeros_like(shares)))[..., 1:].sum(axis=(1, 2))  # [2, 2]
    for pad in range(2):
        s, f = extra_shear[pad], np.asarray(shares[pad])
        assert np.linalg.norm(s) > 0 and s @ f / (np.linalg.norm(s) * np.linalg.norm(f)) > 0.99


def test_a_slide_started_by_a_spike_stops_once_the_load_is_back_inside_the_limit():
    # A load spike past the limit (the sponge striking the board) releases the grasp for a substep; back at 0.7
    # of the limit, kinetic friction stops the slide within a substep. The slip state's soft friction alone
    # cannot: it lets the part creep at a load-proportional speed (the sponge at 17 N per pad: faster than
    # `stick_speed`, so the speed test alone never sticks it again and it slides out of the hand), so the
    # element also sticks again on the load, at any speed (`physics.stick_load_fraction`).
    import jax
    import jax.numpy as jnp
    from mujoco import mjx

    env = make_env("wipe_board", tactile=False, cameras=False, **STICTION)
    grip = 17.0  # N per pad: the wipe expert's squeeze
    _, (spike, hold) = fl.c_loads(env, env.mj_model, grip, [("tangential", 1.2), ("tangential", 0.7)])
    m, body, tcp = env.mjx_model, int(env.task.held_body(env.ids)), int(env.tcp_site)
    qpos, mocap_pos, mocap_quat = fl.initial_state(env)
    d0 = mjx.make_data(m).replace(
        qpos=jnp.asarray(qpos, jnp.float32),
        mocap_pos=jnp.asarray(mocap_pos, jnp.float32),
        mocap_quat=jnp.asarray(mocap_quat, jnp.float32),
        ctrl=jnp.asarray(fl.grip_ctrl(env, grip), jnp.float32),
    )
    n_sub = env.cfg.physics.substeps

    def steps(d, n, wrench):
        d = d.replace(xfrc_applied=d.xfrc_applied.at[body].set(jnp.asarray(wrench, jnp.float32)))
        return jax.lax.fori_loop(0, n, lambda _, x: env.substep(m, x), d)

    def in_hand(d):
        return d.site_xmat[tcp].T @ (d.xpos[body] - d.site_xpos[tcp])

    @jax.jit
    def run(d):
        d = steps(d, round(fl.SETTLE_S * 30) * n_sub, np.zeros(6))
        p0 = in_hand(d)
        d = steps(d, 1, spike)  # one substep past the limit
        p1 = in_hand(d)
        d = steps(d, 15 * n_sub, hold)  # 0.5 s at 0.7 of the limit
        return p0, p1, in_hand(d)

    p0, p1, p2 = (np.asarray(p) for p in run(d0))
    assert np.linalg.norm(p1 - p0) > 1e-6, "the spike released the grasp"
    # (with the speed test alone: 79 mm, out of the hand)
    assert np.linalg.norm(p2 - p1) < STICK_HOLD_MAX_M, f"slid {1e3 * np.linalg.norm(p2 - p1):.2f} mm after the spike"
