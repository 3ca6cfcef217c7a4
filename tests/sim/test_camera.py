"""Ray-cast cameras: visibility, colour, occlusion, depth, and agreement with MuJoCo C's mj_ray."""

import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from tests.sim import sensor_scene as sc
from unitac_jax.config import ConfigError
from unitac_jax.sim import camera

CFG = camera.CameraConfig()  # 32 x 32
OCCLUDER_IN_VIEW = (0.0, -0.05, sc.PAD_Z + sc.OBJECTS["box"]["offset"][2])  # between the front camera and the box


def _posed(mx, d):
    d = mjx.kinematics(mx, d)
    return mjx.camlight(mx, mjx.com_pos(mx, d))


@pytest.fixture(scope="module")
def scene():
    m = sc.build_model()
    mx = mjx.put_model(m)
    ids = sc.ids(m)
    d0 = mjx.make_data(mx).replace(qpos=jnp.array(sc.initial_qpos(m, "box")))
    occ = ids["occluder_mocap"]
    states = [
        d0,
        d0.replace(mocap_pos=d0.mocap_pos.at[occ].set(jnp.array(OCCLUDER_IN_VIEW))),
        d0.replace(qpos=d0.qpos.at[0].set(0.004)),  # left pad slid in
        d0.replace(mocap_pos=d0.mocap_pos.at[occ].set(jnp.array([0.02, -0.05, OCCLUDER_IN_VIEW[2]]))),  # hides x > 0
    ]
    ds = jax.tree_util.tree_map(lambda *x: jnp.stack(x), *states)
    render = jax.jit(jax.vmap(lambda d: camera.render_rgbd(CFG, mx, _posed(mx, d), ids["cams"])))
    rgb, depth, seg = (np.asarray(x) for x in render(ds))
    return dict(m=m, mx=mx, ids=ids, ds=ds, rgb=rgb, depth=depth, seg=seg)


def _project(cam_pos, cam_mat, fovy, point, h, w):
    """Pixel (row, col) of a world point, written independently of camera.camera_rays."""
    local = (np.asarray(point) - cam_pos) @ cam_mat  # camera frame
    t = np.tan(np.deg2rad(fovy) / 2)
    x, y = local[0] / -local[2], local[1] / -local[2]
    col = (x / (t * w / h) + 1) / 2 * w
    row = (1 - y / t) / 2 * h
    return int(row), int(col)


def _red(rgb):
    rgb = rgb.astype(int)
    return (rgb[..., 0] > 2 * rgb[..., 1]) & (rgb[..., 0] > 2 * rgb[..., 2]) & (rgb[..., 0] > 60)


def _blue(rgb):
    rgb = rgb.astype(int)
    return (rgb[..., 2] > 2 * rgb[..., 0]) & (rgb[..., 2] > 1.5 * rgb[..., 1]) & (rgb[..., 2] > 60)


def test_camera_sees_the_object_in_its_colour(scene):
    m, obj = scene["m"], scene["ids"]["object"]
    d = mujoco.MjData(m)
    d.qpos[:] = sc.initial_qpos(m, "box")
    mujoco.mj_forward(m, d)
    for c, cam in enumerate(scene["ids"]["cams"]):
        seg, rgb = scene["seg"][0, c], scene["rgb"][0, c]
        is_obj = seg == obj
        assert is_obj.sum() >= 4, f"camera {c} does not see the object"
        row, col = _project(
            d.cam_xpos[cam], d.cam_xmat[cam].reshape(3, 3), m.cam_fovy[cam], d.geom_xpos[obj], CFG.height, CFG.width
        )
        assert seg[row, col] == obj
        # Colour follows identity: object pixels are red, and nothing else in view is.
        assert np.all(_red(rgb)[is_obj])
        assert not np.any(_red(rgb)[~is_obj])


def test_occluder_hides_the_object_and_depth_orders_them(scene):
    obj, occ = scene["ids"]["object"], scene["ids"]["occluder"]
    front, top = 0, 1
    was_obj = scene["seg"][0, front] == obj
    # Occluder between camera and object: those pixels now show the (blue, nearer) occluder.
    assert not np.any(scene["seg"][1, front] == obj)
    assert np.all(scene["seg"][1, front][was_obj] == occ)
    assert not np.any(_red(scene["rgb"][1, front]))
    assert np.all(_blue(scene["rgb"][1, front])[was_obj])
    depth_obj, depth_occ = scene["depth"][0, front][was_obj], scene["depth"][1, front][was_obj]
    # Planar depth = distance along the optical axis (world +y) to the facing surface.
    cam_y = -0.12
    obj_face = sc.OBJECTS["box"]["offset"][1] - sc.OBJ_HALF[1]
    np.testing.assert_allclose(depth_obj, obj_face - cam_y, rtol=1e-4)
    np.testing.assert_allclose(depth_occ, OCCLUDER_IN_VIEW[1] - 0.002 - cam_y, rtol=1e-4)
    assert np.all(depth_occ < depth_obj)
    # The occluder is only in the front camera's line of sight: the top camera still sees the object.
    np.testing.assert_array_equal(scene["seg"][1, top] == obj, scene["seg"][0, top] == obj)
    # Partly in view: some object pixels hidden, some not.
    hidden = was_obj & (scene["seg"][3, front] == occ)
    assert 0 < hidden.sum() < was_obj.sum()


def test_background_has_no_depth_and_no_geom(scene):
    seg, depth, rgb = scene["seg"][0, 0], scene["depth"][0, 0], scene["rgb"][0, 0]
    sky = seg == -1
    assert sky[0].all(), "the front camera's top row looks over the scene"
    assert np.all(depth[sky] == 0.0) and np.all(depth[~sky] > 0)
    np.testing.assert_array_equal(rgb[sky], np.broadcast_to(np.round(np.array(CFG.background) * 255), rgb[sky].shape))
    # The floor (material colour, green) fills the bottom rows.
    assert np.all(seg[-1] == mujoco.mj_name2id(scene["m"], mujoco.mjtObj.mjOBJ_GEOM, "floor"))
    assert np.all(rgb[-1, :, 1] > rgb[-1, :, 0])


def test_ray_caster_matches_mujoco_c(scene):
    """Random rays at every geom type (cylinder and mesh included) and camera pixel rays against mj_ray."""
    m, mx = scene["m"], scene["mx"]
    d = mujoco.MjData(m)
    d.qpos[:] = sc.initial_qpos(m, "box")
    mujoco.mj_forward(m, d)
    dx = mjx.put_data(m, d)
    rng = np.random.default_rng(0)
    n = 600
    origins = rng.uniform([-0.15, -0.1, 0.0], [0.15, 0.25, 0.2], (n, 3))
    targets = rng.uniform([-0.1, 0.08, 0.03], [0.1, 0.16, 0.17], (n, 3))
    dirs = (targets - origins) / np.linalg.norm(targets - origins, axis=1, keepdims=True)
    cam_o, cam_d, _ = camera.camera_rays(CFG, mx, dx, scene["ids"]["cams"])
    origins = np.concatenate([origins, np.repeat(np.asarray(cam_o), CFG.height * CFG.width, 0)])
    dirs = np.concatenate([dirs, np.asarray(cam_d).reshape(-1, 3)])
    ids = camera.raycast_geoms(mx, np.arange(m.ngeom))
    t, _ = jax.jit(lambda o, v: camera.geom_ray_distances(mx, dx, o, v, ids))(jnp.array(origins), jnp.array(dirs))
    t = np.asarray(t)
    best = t.argmin(-1)
    t_best = t[np.arange(len(t)), best]
    ours = np.where(np.isfinite(t_best), ids[best], -1)
    geomid = np.zeros(1, np.int32)
    theirs, dist = [], []
    for o, v in zip(origins, dirs):
        dist.append(mujoco.mj_ray(m, d, o, v, None, 1, -1, geomid))
        theirs.append(int(geomid[0]))
    theirs, dist = np.array(theirs), np.array(dist)
    # Pixel rays of this symmetric scene can graze a box edge exactly, where float32 and float64 may
    # disagree; anything beyond a handful of such rays is a real difference.
    same = ours == theirs
    assert same.mean() > 0.997, np.nonzero(~same)
    hit = (theirs >= 0) & same
    np.testing.assert_allclose(t_best[hit], dist[hit], atol=1e-5)
    types = set(m.geom_type[theirs[hit]].tolist())
    assert {
        int(mujoco.mjtGeom.mjGEOM_CYLINDER),
        int(mujoco.mjtGeom.mjGEOM_MESH),
        int(mujoco.mjtGeom.mjGEOM_ELLIPSOID),
    } <= types


def test_jit_vmap_batch_matches_unbatched(scene):
    mx, cams = scene["mx"], scene["ids"]["cams"]
    single = jax.jit(lambda d: camera.render_rgbd(CFG, mx, _posed(mx, d), cams))
    for i in (0, 3):
        rgb, depth, seg = single(jax.tree_util.tree_map(lambda x: x[i], scene["ds"]))
        np.testing.assert_array_equal(np.asarray(seg), scene["seg"][i])
        np.testing.assert_allclose(np.asarray(depth), scene["depth"][i], rtol=1e-5)
        assert np.abs(np.asarray(rgb).astype(int) - scene["rgb"][i]).max() <= 1
    assert np.any(scene["seg"][2] != scene["seg"][0]), "moving a pad changes the image"
    one = camera.render_cameras(CFG, mx, _posed(mx, jax.tree_util.tree_map(lambda x: x[0], scene["ds"])), cams[:1])
    assert one.shape == (1, CFG.height, CFG.width, 3) and one.dtype == jnp.uint8


def test_model_without_materials_and_with_a_cylinder_renders():
    # mjx.ray indexes the material table and has no cylinder; our caster needs neither.
    spec = mujoco.MjSpec()
    body = spec.worldbody.add_body()
    body.add_freejoint()  # MJX's kinematics needs at least one degree of freedom
    body.add_geom(type=mujoco.mjtGeom.mjGEOM_CYLINDER, size=[0.05, 0.05, 0], rgba=[0, 1, 0, 1])
    cam = spec.worldbody.add_camera(pos=[0, 0, 0.5], fovy=30.0)  # looks down -z
    del cam
    m = spec.compile()
    assert m.nmat == 0
    mx = mjx.put_model(m)
    d = _posed(mx, mjx.make_data(mx))
    cfg = dataclasses.replace(CFG, height=8, width=8)
    rgb, depth, seg = camera.render_rgbd(cfg, mx, d, (0,))
    assert np.all(np.asarray(seg)[0, 3:5, 3:5] == 0)
    np.testing.assert_allclose(np.asarray(depth)[0, 3:5, 3:5], 0.45, atol=1e-5)  # top cap at z = 0.05
    assert np.all(np.asarray(rgb)[0, 3:5, 3:5, 1] > 150)


def test_bad_inputs_are_refused(scene):
    mx = scene["mx"]
    d = jax.tree_util.tree_map(lambda x: x[0], scene["ds"])
    with pytest.raises(ValueError, match="out of range"):
        camera.render_cameras(CFG, mx, d, (7,))
    with pytest.raises(ValueError, match="empty"):
        camera.render_cameras(CFG, mx, d, ())
    with pytest.raises(ConfigError, match="max_distance"):
        camera.render_cameras(dataclasses.replace(CFG, max_distance=0.0), mx, d, (0,))
    assert camera.CAMERA_PRESETS["small"] == CFG
