"""Gel sensor behaviour on a real MJX squeeze (tests/sim/sensor_scene.py), checked against physics and MuJoCo C."""

import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from tests.sim import sensor_scene as sc
from unitac_jax.config import ConfigError
from unitac_jax.sim import tactile

CFG = tactile.GelConfig()
# Conditions of the one shared rollout: which object is grasped, grip target (slide travel, m) and an
# external pull on the box (N, world). Contact starts at sc.CONTACT_TRAVEL[object].
OPEN, LIGHT, FIRM = -0.005, 0.005, 0.015  # travel past first contact
CONDITIONS = {
    "open": ("box", OPEN, (0.0, 0.0, 0.0)),
    "light": ("box", LIGHT, (0.0, 0.0, 0.0)),
    "firm": ("box", FIRM, (0.0, 0.0, 0.0)),
    "pull_y": ("box", FIRM, (0.0, 1.0, 0.0)),  # world +y = left pad local +x = right pad local -x
    "pull_down": ("box", FIRM, (0.0, 0.0, -1.0)),  # world -z = local -y on both pads
    "capsule_light": ("capsule", LIGHT, (0.0, 0.0, 0.0)),
    "capsule_firm": ("capsule", FIRM, (0.0, 0.0, 0.0)),
}
NAMES = list(CONDITIONS)
STEPS, PULL_FROM = 300, 150


@pytest.fixture(scope="module")
def box():
    m = sc.build_model()
    mx = mjx.put_model(m)
    ids = sc.ids(m)
    d0 = mjx.make_data(mx)
    box_body = ids["bodies"]["box"]

    def rollout(qpos, ctrl, pull):
        def body(d, i):
            f = jnp.where(i >= PULL_FROM, 1.0, 0.0) * pull
            d = d.replace(xfrc_applied=d.xfrc_applied.at[box_body, :3].set(f))
            return mjx.step(mx, d), None

        d, _ = jax.lax.scan(body, d0.replace(qpos=qpos, ctrl=jnp.full((m.nu,), ctrl)), jnp.arange(STEPS))
        return d

    qpos = jnp.array(np.stack([sc.initial_qpos(m, CONDITIONS[n][0]) for n in NAMES]))
    ctrls = jnp.array([CONDITIONS[n][1] + sc.CONTACT_TRAVEL[CONDITIONS[n][0]] for n in NAMES])
    pulls = jnp.array([CONDITIONS[n][2] for n in NAMES])
    ds = jax.jit(jax.vmap(rollout))(qpos, ctrls, pulls)
    keys = jax.random.split(jax.random.PRNGKey(0), len(NAMES))
    sense = jax.jit(
        jax.vmap(
            lambda d, k: (tactile.tactile_fields(CFG, mx, d, ids["pads"], k), tactile.pad_wrenches(mx, d, ids["pads"]))
        )
    )
    fields, wrenches = sense(ds, keys)
    return dict(
        m=m, mx=mx, ids=ids, ds=ds, keys=keys, sense=sense, fields=np.asarray(fields), wrenches=np.asarray(wrenches)
    )


def _state(ds, i):
    return jax.tree_util.tree_map(lambda x: x[i], ds)


def _taxel_grid(half):
    u = (-1 + (2 * np.arange(CFG.width) + 1) / CFG.width) * half[0]
    v = (1 - (2 * np.arange(CFG.height) + 1) / CFG.height) * half[1]
    return np.meshgrid(u, v)  # [H, W] each, metres in the pad frame


def _pad_frame_point(d, pad, world_pt):
    return (np.asarray(world_pt) - np.asarray(d.geom_xpos[pad])) @ np.asarray(d.geom_xmat[pad])


def _footprint(normal, frac=0.3):
    return normal > frac * normal.max()


def test_grip_lights_both_pads_where_the_object_is(box):
    i = NAMES.index("firm")
    d = _state(box["ds"], i)
    half = np.asarray(sc.PAD_HALF)
    uu, vv = _taxel_grid(half)
    pitch = 2 * half[:2] / np.array([CFG.width, CFG.height])
    for p, pad in enumerate(box["ids"]["pads"]):
        normal = box["fields"][i, p, ..., 0]
        assert normal.max() > 20 * CFG.noise_std, f"pad {p} does not feel the grip"
        w = np.where(_footprint(normal), normal, 0.0)
        centroid = np.array([(w * uu).sum(), (w * vv).sum()]) / w.sum()
        expected = _pad_frame_point(d, pad, d.geom_xpos[box["ids"]["object"]])[:2]
        assert np.all(np.abs(centroid - expected) < 0.5 * pitch), (p, centroid, expected)
        # The imprint is the object's face (8 mm along local x, 10 mm along local y), not a point.
        mask = _footprint(normal, 0.5)
        width = (uu[mask].max() - uu[mask].min()) + pitch[0]
        height = (vv[mask].max() - vv[mask].min()) + pitch[1]
        assert abs(width - 2 * sc.OBJ_HALF[1]) <= 2 * pitch[0], (p, width)
        assert abs(height - 2 * sc.OBJ_HALF[2]) <= 2 * pitch[1], (p, height)
        # Far from the imprint the gel is at its noise floor.
        far = (np.abs(uu - expected[0]) > 2 * sc.OBJ_HALF[1]) | (np.abs(vv - expected[1]) > 2 * sc.OBJ_HALF[2])
        assert np.abs(normal[far]).max() < 6 * CFG.noise_std


def test_normal_field_grows_with_grip_force_and_carries_the_load(box):
    light, firm = NAMES.index("light"), NAMES.index("firm")
    fn = box["wrenches"][:, :, 2]
    assert np.all(fn[firm] > 2.0 * fn[light]) and np.all(fn[light] > 0.5)
    area = np.prod(2 * np.asarray(sc.PAD_HALF[:2]) / np.array([CFG.width, CFG.height]))
    for p in range(2):
        n_light, n_firm = box["fields"][light, p, ..., 0], box["fields"][firm, p, ..., 0]
        assert n_firm.max() > 1.5 * n_light.max()
        # Winkler layer: integral of the indentation = F * h / E exactly (noise adds ~1%).
        for i in (light, firm):
            volume = box["fields"][i, p, ..., 0].sum() * 1e-3 * area
            assert volume == pytest.approx(fn[i, p] * CFG.thickness / CFG.stiffness, rel=0.03)
        # ...and it is not the solver's penetration, which barely changes with force (docs/SIM.md).
        assert n_firm.sum() / n_light.sum() == pytest.approx(fn[firm, p] / fn[light, p], rel=0.05)


def test_no_contact_is_the_noise_floor(box):
    i = NAMES.index("open")
    assert np.abs(box["wrenches"][i]).max() < 1e-6
    f = box["fields"][i]
    n = f.size
    assert abs(f.mean()) < 4 * CFG.noise_std / np.sqrt(n)
    assert f.std() == pytest.approx(CFG.noise_std, rel=0.1)
    # Noise is seeded: same key, same field; other key, other field.
    again, _ = box["sense"](box["ds"], box["keys"])
    np.testing.assert_array_equal(np.asarray(again[i]), f)
    other, _ = box["sense"](box["ds"], jax.random.split(jax.random.PRNGKey(1), len(NAMES)))
    assert np.abs(np.asarray(other[i]) - f).max() > CFG.noise_std


def _footprint_shear(box, name, pad, channel):
    i = NAMES.index(name)
    f = box["fields"][i, pad]
    return f[..., channel][_footprint(box["fields"][NAMES.index("firm"), pad, ..., 0])].mean()


def test_tangential_pull_shows_in_shear_with_the_right_sign(box):
    noise = CFG.noise_std
    # world +y pull: object drags the left gel towards its local +x and the right gel towards its local -x.
    left_x, right_x = _footprint_shear(box, "pull_y", 0, 1), _footprint_shear(box, "pull_y", 1, 1)
    assert left_x > 5 * noise and right_x < -5 * noise, (left_x, right_x)
    for p in range(2):
        assert abs(_footprint_shear(box, "pull_y", p, 2)) < 0.1 * abs(left_x)
        # Downward pull: world -z is local -y on both pads.
        assert _footprint_shear(box, "pull_down", p, 2) < -5 * noise
        assert abs(_footprint_shear(box, "pull_down", p, 1)) < 0.1 * abs(left_x)
        # Without a pull the grip alone leaves (almost) no shear.
        for c in (1, 2):
            assert abs(_footprint_shear(box, "firm", p, c)) < 0.1 * abs(left_x)
    # Quantitative: integral of the shear displacement = T * h / G, with T the tangential load on the pad.
    area = np.prod(2 * np.asarray(sc.PAD_HALF[:2]) / np.array([CFG.width, CFG.height]))
    i = NAMES.index("pull_y")
    for p in range(2):
        fx = box["wrenches"][i, p, 0]
        assert abs(fx) == pytest.approx(0.5, rel=0.05)  # the 1 N pull is shared by the two pads
        volume = box["fields"][i, p, ..., 1].sum() * 1e-3 * area
        assert volume == pytest.approx(fx * CFG.thickness / CFG.shear_stiffness, rel=0.08)


def _c_pad_wrenches(m, d_mjx, pads):
    """Per-pad (fx, fy, fn) from MuJoCo C on the same state, via mj_contactForce."""
    dc = mujoco.MjData(m)
    dc.qpos[:] = np.asarray(d_mjx.qpos)
    dc.qvel[:] = np.asarray(d_mjx.qvel)
    dc.ctrl[:] = np.asarray(d_mjx.ctrl)
    dc.xfrc_applied[:] = np.asarray(d_mjx.xfrc_applied)
    dc.qacc_warmstart[:] = np.asarray(d_mjx.qacc_warmstart)
    mujoco.mj_forward(m, dc)
    out = np.zeros((2, 3))
    f6 = np.zeros(6)
    for c in range(dc.ncon):
        con = dc.contact[c]
        mujoco.mj_contactForce(m, dc, c, f6)
        f_world = f6[:3] @ con.frame.reshape(3, 3)  # on geom[1]
        for p, pad in enumerate(pads):
            if pad in con.geom:
                sign = 1.0 if con.geom[1] == pad else -1.0
                f = (sign * f_world) @ dc.geom_xmat[pad].reshape(3, 3)
                out[p] += (f[0], f[1], -f[2])
    return out, dc


def test_pad_forces_match_mujoco_c_and_the_actuators(box):
    # MJX's own touch sensor reads 25-35% low against C; our decoding must not.
    for name in ("light", "firm", "pull_y", "pull_down"):
        i = NAMES.index(name)
        d = _state(box["ds"], i)
        c_wrench, dc = _c_pad_wrenches(box["m"], d, box["ids"]["pads"])
        np.testing.assert_allclose(box["wrenches"][i], c_wrench, rtol=0.02, atol=0.01 * c_wrench[:, 2].max())
        # Equilibrium: each pad pushes with its position actuator's force.
        np.testing.assert_allclose(box["wrenches"][i, :, 2], np.asarray(dc.actuator_force), rtol=0.03)


def test_line_contact_from_a_capsule_is_elongated(box):
    light, firm = NAMES.index("capsule_light"), NAMES.index("capsule_firm")
    uu, vv = _taxel_grid(np.asarray(sc.PAD_HALF))
    d = _state(box["ds"], firm)
    for p, pad in enumerate(box["ids"]["pads"]):
        normal = box["fields"][firm, p, ..., 0]
        mask = _footprint(normal, 0.5)
        extent_x = uu[mask].max() - uu[mask].min()  # along the capsule axis
        extent_y = vv[mask].max() - vv[mask].min()
        assert extent_x > 2.0 * extent_y, (extent_x, extent_y)
        # the line runs through the capsule's axis, projected into the pad
        axis_v = _pad_frame_point(d, pad, d.geom_xpos[box["ids"]["capsule"]])[1]
        w = np.where(mask, normal, 0.0)
        assert abs((w * vv).sum() / w.sum() - axis_v) < 0.5 * (2 * sc.PAD_HALF[1] / CFG.height)
        # a rounded indenter presses deeper with force (peak grows, not only the area)
        assert normal.max() > 1.2 * box["fields"][light, p, ..., 0].max()
        # the Newton solve carries the whole load on a curved indenter too
        area = np.prod(2 * np.asarray(sc.PAD_HALF[:2]) / np.array([CFG.width, CFG.height]))
        for i in (light, firm):
            volume = box["fields"][i, p, ..., 0].sum() * 1e-3 * area
            assert volume == pytest.approx(box["wrenches"][i, p, 2] * CFG.thickness / CFG.stiffness, rel=0.03)


def test_coarser_solve_grid_spreads_onto_the_output_grid(box):
    """The solve grid is mapped onto the output grid with the same load in the same place, and the default
    2x supersampling is converged: a 4x solve (the reference) changes the field by little."""
    cfg = dataclasses.replace(CFG, solve_scale=2 * CFG.solve_scale)
    i = NAMES.index("pull_y")
    fine = np.asarray(
        jax.jit(lambda d, k: tactile.tactile_fields(cfg, box["mx"], d, box["ids"]["pads"], k))(
            _state(box["ds"], i), box["keys"][i]
        )
    )
    coarse = box["fields"][i]
    uu, vv = _taxel_grid(np.asarray(sc.PAD_HALF))
    for p in range(2):
        for c in range(3):
            assert coarse[p, ..., c].sum() == pytest.approx(fine[p, ..., c].sum(), rel=0.05, abs=1.0)
        w_c, w_f = (np.where(_footprint(f[p, ..., 0]), f[p, ..., 0], 0.0) for f in (coarse, fine))
        for grid in (uu, vv):
            assert abs((w_c * grid).sum() / w_c.sum() - (w_f * grid).sum() / w_f.sum()) < 5e-4
        diff = np.abs(coarse[p, ..., 0] - fine[p, ..., 0])
        assert diff.max() < 0.2 * fine[p, ..., 0].max()  # at the imprint's edges
        assert diff.sum() < 0.12 * np.abs(fine[p, ..., 0]).sum()
    with pytest.raises(ConfigError, match="spread"):
        tactile.tactile_fields(
            dataclasses.replace(cfg, spread=0.0), box["mx"], _state(box["ds"], i), box["ids"]["pads"], box["keys"][i]
        )
    tactile.tactile_fields(
        dataclasses.replace(cfg, spread=0.0, solve_scale=1.0),
        box["mx"],
        _state(box["ds"], i),
        box["ids"]["pads"],
        box["keys"][i],
    )


def test_jit_vmap_batch_matches_unbatched_and_batched_models(box):
    mx, pads = box["mx"], box["ids"]["pads"]
    single = jax.jit(lambda m, d, k: tactile.tactile_fields(CFG, m, d, pads, k))
    for i in (NAMES.index(n) for n in ("open", "light", "pull_y", "capsule_firm")):
        d, k = _state(box["ds"], i), box["keys"][i]
        np.testing.assert_allclose(box["fields"][i], np.asarray(single(mx, d, k)), atol=1e-5)
        np.testing.assert_allclose(
            box["wrenches"][i], np.asarray(tactile.pad_wrenches(mx, d, pads)), rtol=1e-5, atol=1e-6
        )
    # A batch of models (pads of two sizes), one state: the taxel grid follows each model's pad.
    i = NAMES.index("firm")
    d, k = _state(box["ds"], i), box["keys"][i]
    sizes = [mx.geom_size, mx.geom_size.at[np.array(pads), :2].multiply(0.8)]
    axes = jax.tree_util.tree_map(lambda _: None, mx).replace(geom_size=0)
    stacked = mx.replace(geom_size=jnp.stack(sizes))
    per_model = jax.jit(jax.vmap(lambda m: tactile.tactile_fields(CFG, m, d, pads, k), in_axes=(axes,)))(stacked)
    for j, size in enumerate(sizes):
        np.testing.assert_allclose(
            np.asarray(per_model[j]), np.asarray(single(mx.replace(geom_size=size), d, k)), atol=1e-5
        )
    assert np.abs(np.asarray(per_model[0]) - np.asarray(per_model[1])).max() > 0.05


def test_presets_shapes_and_errors(box):
    mx, pads = box["mx"], box["ids"]["pads"]
    d = _state(box["ds"], 0)
    for name, shape in (("small", (2, 24, 32, 3)), ("dmtac", (2, 240, 320, 3)), ("tacvla", (2, 15, 8, 3))):
        cfg = tactile.GEL_PRESETS[name]
        out = jax.eval_shape(lambda d: tactile.tactile_fields(cfg, mx, d, pads, jax.random.PRNGKey(0)), d)
        assert out.shape == shape and out.dtype == jnp.float32
    with pytest.raises(ValueError, match="box"):
        tactile.tactile_fields(
            CFG,
            mx,
            d,
            (box["ids"]["pads"][0], mujoco.mj_name2id(box["m"], mujoco.mjtObj.mjOBJ_GEOM, "d_sphere")),
            jax.random.PRNGKey(0),
        )
    with pytest.raises(ValueError, match="2 pads"):
        tactile.pad_wrenches(mx, d, pads[:1])
    with pytest.raises(ConfigError, match="thickness"):
        tactile.tactile_fields(dataclasses.replace(CFG, thickness=0.0), mx, d, pads, jax.random.PRNGKey(0))
    # Only geoms that can collide with a pad are felt: objects and the other pad, never decor or the pad itself.
    felt = set(tactile.felt_geoms(CFG, mx, pads[0]).tolist())
    assert felt == {box["ids"]["object"], box["ids"]["capsule"], pads[1]}
