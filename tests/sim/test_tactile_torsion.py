"""The gel field sees a twist: insert_usb's plug, held in the grasp, twisted about the left pad's normal in
MJX; each pad's field shear moment about its pressure centre against MuJoCo C's contact torques on the same
model and state.

Conditions (one vmapped rollout): a steady torque of -TWIST, 0 and +TWIST on the plug about the left pad's
normal (world), ramped in over RAMP physics steps and held to STEPS, gravity and the arm's position hold on.
Each pad carries about half: the left pad's normal is the twist axis, the right pad's is opposite, so the
two pads' moments about their own normals have opposite signs.
"""

import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from tests.sim.env_fixtures import physics_only
from unitac_jax.sim import tactile

TWIST = 0.02  # N m: a firm in-hand turn of the 16 g plug, well inside the grasp's torsional limit
TWISTS = (-TWIST, 0.0, TWIST)
RAMP, STEPS = 20, 60  # physics steps: the load comes in smoothly, then holds for ~0.13 s
CFG = dataclasses.replace(tactile.GEL_PRESETS["small"], noise_std=0.0)  # noise is tested in test_tactile.py
# The state fields MuJoCo C needs to redo MJX's last forward pass.
_C_FIELDS = ("qpos", "qvel", "ctrl", "xfrc_applied", "qacc_warmstart", "mocap_pos", "mocap_quat")


@pytest.fixture(scope="module")
def twist():
    env = physics_only("insert_usb")
    m, mx, pads = env.mj_model, env.mjx_model, env.pad_geom_ids
    body = env.task.held_body(env.ids)
    qpos, mocap_pos, mocap_quat, _ = env.task.reset(env.ids, env.ctx, jax.random.PRNGKey(0))
    dc = mujoco.MjData(m)
    dc.qpos[:], dc.mocap_pos[:], dc.mocap_quat[:] = np.asarray(qpos), np.asarray(mocap_pos), np.asarray(mocap_quat)
    mujoco.mj_kinematics(m, dc)
    axis = dc.geom_xmat[pads[0]].reshape(3, 3)[:, 2].copy()  # left pad normal, world
    d0 = mjx.make_data(mx).replace(
        qpos=qpos, ctrl=jnp.asarray(env.home_ctrl), mocap_pos=mocap_pos, mocap_quat=mocap_quat
    )

    def rollout(tau):
        # Carries the input of the last step too: its contacts and forces are what the step's data hold.
        def step(carry, i):
            ramp = jnp.minimum(1.0, (i + 1) / RAMP)
            d_in = carry[1].replace(xfrc_applied=carry[1].xfrc_applied.at[body, 3:].set(ramp * tau * axis))
            return (d_in, mjx.step(mx, d_in)), None

        (d_in, d), _ = jax.lax.scan(step, (d0, d0), jnp.arange(STEPS))
        return d_in, d

    d_in, d = jax.jit(jax.vmap(rollout))(jnp.asarray(TWISTS))
    key = jax.random.PRNGKey(0)
    sense = lambda cfg: jax.jit(
        jax.vmap(
            lambda d: (
                tactile.tactile_fields(cfg, mx, d, pads, key),
                tactile.pad_wrenches(mx, d, pads),
                tactile.pad_torques(mx, d, pads),
            )
        )
    )
    fields, wrenches, torques = (np.asarray(x) for x in sense(CFG)(d))
    flat, _, _ = sense(dataclasses.replace(CFG, torsion=False))(d)
    states_in = [jax.tree_util.tree_map(lambda x: np.asarray(x[i]), d_in) for i in range(len(TWISTS))]
    return dict(
        m=m,
        pads=pads,
        fields=fields,
        flat=np.asarray(flat),
        wrenches=wrenches,
        torques=torques,
        c_torques=np.array([_c_pad_torques(m, s, pads) for s in states_in]),
        half=np.asarray(m.geom_size[pads[0]]),
    )


def _c_pad_torques(m, d_in, pads):
    """MuJoCo C's torque on each pad about its normal through its contacts' centre of pressure (N m),
    from mj_contactForce on the state MJX's last step started from."""
    dc = mujoco.MjData(m)
    for name in _C_FIELDS:
        getattr(dc, name)[:] = getattr(d_in, name)
    mujoco.mj_forward(m, dc)
    out, f6 = [], np.zeros(6)
    for pad in pads:
        rot = dc.geom_xmat[pad].reshape(3, 3)
        pos, force, torque = [], [], []
        for c in range(dc.ncon):
            con = dc.contact[c]
            if pad not in con.geom:
                continue
            mujoco.mj_contactForce(m, dc, c, f6)
            frame = con.frame.reshape(3, 3)
            sign = 1.0 if con.geom[1] == pad else -1.0  # the force acts on geom[1]
            pos.append((con.pos - dc.geom_xpos[pad]) @ rot)
            force.append(sign * (f6[:3] @ frame) @ rot)
            torque.append(sign * (f6[3:] @ frame) @ rot)
        pos, force, torque = np.array(pos), np.array(force), np.array(torque)
        fn = np.maximum(-force[:, 2], 0.0)
        cop = (fn[:, None] * pos).sum(0) / fn.sum()
        arm = pos - cop
        out.append(np.sum(arm[:, 0] * force[:, 1] - arm[:, 1] * force[:, 0]) + torque[:, 2].sum())
    return np.array(out)


def _grid(half):
    u = (-1 + (2 * np.arange(CFG.width) + 1) / CFG.width) * half[0]
    v = (1 - (2 * np.arange(CFG.height) + 1) / CFG.height) * half[1]
    return np.meshgrid(u, v)


def _traction_scale(half):
    """N per taxel per metre of shear displacement: tau = s G / h over one taxel's area."""
    area = np.prod(2 * half[:2] / np.array([CFG.width, CFG.height]))
    return CFG.shear_stiffness / CFG.thickness * area


def _field_moment(field, half):
    """Shear moment (N m) of one pad's field about its pressure centre, about the pad normal."""
    uu, vv = _grid(half)
    p = field[..., 0]
    cu, cv = (p * uu).sum() / p.sum(), (p * vv).sum() / p.sum()
    s_x, s_y = field[..., 1] * 1e-3, field[..., 2] * 1e-3
    return _traction_scale(half) * np.sum((uu - cu) * s_y - (vv - cv) * s_x)


def _moments(t, key="fields"):
    return np.array([[_field_moment(t[key][i, p], t["half"]) for p in range(2)] for i in range(len(TWISTS))])


def test_field_shear_moment_matches_mujoco_c_contact_torques(twist):
    field, c, mjx_t = _moments(twist), twist["c_torques"], twist["torques"]
    for i in (TWISTS.index(-TWIST), TWISTS.index(TWIST)):
        tau = TWISTS[i]
        # Each pad carries about half the twist; the left pad's normal is the twist axis, the right's opposite.
        assert np.all(np.sign(field[i]) == np.sign([tau, -tau])), field[i]
        assert np.all(np.sign(c[i]) == np.sign([tau, -tau])), c[i]
        assert np.all(np.abs(field[i]) > 0.35 * TWIST), field[i]
        # The field carries MJX's own contact torque; the spread's truncation at the pad edges loses ~1%.
        np.testing.assert_allclose(field[i], mjx_t[i], rtol=0.03)
        # Per pad against C: MJX's box-box collider puts 4 contacts on the face where C's puts 5, so the two
        # split the (statically indeterminate) twist between the pads differently, by up to ~8% of a pad's
        # share; 15% leaves room for contact-parameter changes.
        np.testing.assert_allclose(field[i], c[i], rtol=0.15)
        # Both pads together balance the twist (the plug barely accelerates), in MJX's field and in C.
        left_axis = field[i, 0] - field[i, 1]
        assert left_axis == pytest.approx(tau, rel=0.05)
        assert left_axis == pytest.approx(c[i, 0] - c[i, 1], rel=0.05)
    # The sign flips with the twist, at the same size per pad within the split's asymmetry (the pad that takes
    # the larger share swaps with the twist's sign, in MJX as in C).
    np.testing.assert_allclose(field[TWISTS.index(TWIST)], -field[TWISTS.index(-TWIST)], rtol=0.15)


def test_no_twist_no_moment_and_the_switch_turns_it_off(twist):
    field, c = _moments(twist), twist["c_torques"]
    still = TWISTS.index(0.0)
    assert np.all(np.abs(field[still]) < 0.01 * TWIST), field[still]
    assert np.all(np.abs(c[still]) < 0.01 * TWIST), c[still]
    # torsion=False: the translational field alone, whose moment about its pressure centre is ~0 whatever
    # the twist (the field before the rotational pattern).
    assert np.all(np.abs(_moments(twist, "flat")) < 0.01 * TWIST)


def test_rotational_pattern_adds_no_net_shear_and_grows_with_radius(twist):
    half, scale = twist["half"], _traction_scale(twist["half"])
    uu, vv = _grid(half)
    for i, tau in enumerate(TWISTS):
        for p in range(2):
            f = twist["fields"][i, p]
            # Net shear is still the tangential load on the pad (the twist pattern sums to zero).
            net = scale * 1e-3 * f[..., 1:].reshape(-1, 2).sum(0)
            np.testing.assert_allclose(net, twist["wrenches"][i, p, :2], atol=2e-3)
            np.testing.assert_allclose(twist["flat"][i, p, ..., 0], f[..., 0], atol=1e-6)  # normal unchanged
            if tau == 0.0:
                continue
            # Azimuthal shear about the pressure centre, over the imprint: outer taxels shear more.
            pn = f[..., 0]
            cu, cv = (pn * uu).sum() / pn.sum(), (pn * vv).sum() / pn.sum()
            du, dv = uu - cu, vv - cv
            r = np.hypot(du, dv)
            s_theta = (du * f[..., 2] - dv * f[..., 1]) / np.maximum(r, 1e-9)
            inside = pn > 0.5 * pn.max()
            inner = inside & (r <= np.median(r[inside]))
            outer = inside & (r > np.median(r[inside]))
            direction = np.sign(twist["torques"][i, p])
            assert direction * s_theta[outer].mean() > 1.5 * direction * s_theta[inner].mean() > 0, (i, p)
