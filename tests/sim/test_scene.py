"""The RM75 scene: the SPEC table made model, pad frames, servo tracking, and cameras in the real scene."""

import jax
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from tests.sim.env_fixtures import physics_only
from unitac_jax.sim import camera, robot, scene


@pytest.fixture(scope="module")
def env():
    return physics_only("insert_usb")


def test_model_follows_the_rm75_table(env):
    m = env.mj_model
    for row in robot.RM75_JOINTS:
        j = m.joint(row.name)
        np.testing.assert_allclose(j.range, [-row.limit, row.limit])
        np.testing.assert_allclose(m.jnt_axis[j.id], row.axis)
        b = m.body(row.child)
        np.testing.assert_allclose(m.body_pos[b.id], row.origin_xyz)
        np.testing.assert_allclose(m.body_quat[b.id], robot.rpy_to_quat(row.origin_rpy), atol=1e-9)
        link = robot.RM75_LINKS[row.child]
        assert m.body_mass[b.id] == pytest.approx(link.mass)
        np.testing.assert_allclose(m.body_ipos[b.id], link.com, atol=1e-12)
        a = m.actuator("act_" + row.name)
        np.testing.assert_allclose(m.actuator_forcerange[a.id], [-row.effort, row.effort])
    assert m.nmat >= 1  # mjx.ray and the camera need a material table
    # Only explicit pairs collide: no arm link can enter a contact.
    assert not np.any(m.geom_contype) and not np.any(m.geom_conaffinity) and m.npair > 0
    assert m.opt.timestep * env.cfg.physics.substeps * 30 == pytest.approx(1.0)


def test_gripper_can_squeeze_to_its_force_limit_and_pad_pairs_resist_spin(env):
    m = env.mj_model
    a = m.actuator(robot.GRIPPER_ACTUATOR).id
    cfg = env.cfg.robot
    # A command below 0 squeezes harder: the firmest command on the 9 mm plug asks for more than the limit.
    np.testing.assert_allclose(m.actuator_ctrlrange[a], [cfg.min_opening_command, cfg.max_opening])
    assert cfg.gripper_kp * (env.task.grasp_width - cfg.min_opening_command) > cfg.gripper_force
    np.testing.assert_allclose(m.actuator_forcerange[a], [-cfg.gripper_force, cfg.gripper_force])
    pads = {m.geom(g).id for g in robot.PAD_GEOMS}
    for i in range(m.npair):
        with_pad = int(m.pair_geom1[i]) in pads or int(m.pair_geom2[i]) in pads
        assert m.pair_dim[i] == (scene.PAD_CONDIM if with_pad else 3)
        if with_pad:
            assert m.pair_friction[i, 2] == pytest.approx(scene.PAD_TORSIONAL)


def test_pad_frames_face_each_other(env):
    m = env.mj_model
    d = mujoco.MjData(m)
    d.qpos[:] = env.ctx.qpos0
    mujoco.mj_kinematics(m, d)
    left, right = (m.geom(g).id for g in robot.PAD_GEOMS)
    zl, zr = d.geom_xmat[left].reshape(3, 3)[:, 2], d.geom_xmat[right].reshape(3, 3)[:, 2]
    to_right = d.geom_xpos[right] - d.geom_xpos[left]
    assert zl @ to_right > 0 and zr @ -to_right > 0
    np.testing.assert_allclose(zl, -zr, atol=1e-9)
    # The gel surfaces (+z faces) are `opening` apart.
    half = m.geom_size[left, 2]
    surf_l = d.geom_xpos[left] + zl * half
    surf_r = d.geom_xpos[right] + zr * half
    assert np.linalg.norm(surf_r - surf_l) == pytest.approx(d.qpos[env.finger_qadr].sum(), abs=1e-9)


def _c_data_without_object(env):
    m = env.mj_model
    d = mujoco.MjData(m)
    d.qpos[:] = env.ctx.qpos0
    adr = env.ids["object_qadr"]
    d.qpos[adr : adr + 3] = [1.5, 1.5, 0.5]  # far from everything: free fingers
    d.ctrl[:] = env.home_ctrl
    return m, d


def test_servos_track_30hz_targets_without_oscillation(env):
    m, d = _c_data_without_object(env)
    target = env.home_ctrl.copy()
    target[[1, 3, 5, 6]] += [0.05, -0.05, 0.05, 0.1]
    target[7] = 0.05
    d.ctrl[:] = target
    errs = []
    for _ in range(15):  # 0.5 s
        for _ in range(env.cfg.physics.substeps):
            mujoco.mj_step(m, d)
        errs.append(np.concatenate([d.qpos[env.arm_qadr] - target[:7], [d.qpos[env.finger_qadr].sum() - target[7]]]))
    errs = np.abs(np.array(errs))
    assert errs[-1, :7].max() < 2e-3, errs[-1]
    assert errs[-1, 7] < 1e-3  # action[7] is the opening between the gel surfaces, in metres
    step = np.abs(target - env.home_ctrl)
    overshoot = np.max(np.abs(np.array(errs)[:, [1, 3, 5, 6]]) / step[[1, 3, 5, 6]], axis=0)
    assert np.all(overshoot <= 1.0 + 1e-6)  # never past the start error: no ringing beyond the target


_SEG_FNS = {}


def _segment(env, d_c, cam: str):
    """Segmentation of one camera (96 x 96: the socket is a few pixels at the default 32 x 32)."""
    if cam not in _SEG_FNS:  # one compile per camera, reused across calls
        mx = env.mjx_model
        cfg = camera.CameraConfig(height=96, width=96)
        cid = env.mj_model.camera(cam).id
        _SEG_FNS[cam] = jax.jit(lambda dd: camera.render_segmentation(cfg, mx, mjx.kinematics(mx, dd), (cid,)))
    return np.asarray(_SEG_FNS[cam](mjx.put_data(env.mj_model, d_c)))[0]


def test_cameras_see_the_scene_and_the_hand_occludes(env):
    m = env.mj_model
    d = mujoco.MjData(m)
    d.qpos[:] = env.ctx.qpos0
    mujoco.mj_forward(m, d)
    socket_geoms = [g for g in range(m.ngeom) if m.geom_bodyid[g] == env.ids["socket_body"]]
    hand_geoms = {m.geom("palm").id, *(m.geom(n).id for n in robot.FINGER_GEOMS + robot.PAD_GEOMS)}

    # The wrist camera sees the fingers/pads and the plug between them.
    seg_w = _segment(env, d, "wrist")
    assert np.isin(seg_w, list(hand_geoms)).mean() > 0.02
    assert np.isin(seg_w, [m.geom("usb_housing").id, m.geom("usb_pin0").id]).any()

    # Put the socket on the table where the first-person camera's ray through the palm lands: hidden.
    cam = m.camera("first_person").id
    palm = d.geom_xpos[m.geom("palm").id]
    ray = palm - d.cam_xpos[cam]
    hit = d.cam_xpos[cam] + ray * (-d.cam_xpos[cam][2] / ray[2])  # ray ∩ table plane z = 0
    mid = env.ids["socket_mocap"]
    d.mocap_pos[mid, :2] = hit[:2]
    adr = env.ids["object_qadr"]
    d.qpos[adr : adr + 3] = [1.5, 1.5, 0.5]  # take the plug out of the picture
    mujoco.mj_forward(m, d)
    seg_hidden = _segment(env, d, "first_person")
    # Same socket pose, arm swung away (joint1 by 1.2 rad): now the camera sees it.
    d.qpos[env.arm_qadr[0]] += 1.2
    mujoco.mj_forward(m, d)
    seg_open = _segment(env, d, "first_person")
    visible_open = np.isin(seg_open, socket_geoms).sum()
    visible_hidden = np.isin(seg_hidden, socket_geoms).sum()
    assert visible_open >= 3, "the first-person camera should see the socket when the arm is away"
    assert visible_hidden <= 0.25 * visible_open, (visible_hidden, visible_open)
    # What covers the socket there is the robot (hand or wrist link), not a rendering gap.
    robot_geoms = [g for g in range(m.ngeom) if m.body_rootid[m.geom_bodyid[g]] == m.body("base_link").id]
    covered = seg_hidden[np.isin(seg_open, socket_geoms)]
    assert np.isin(covered, robot_geoms).mean() > 0.75


def test_two_blade_plug_counts_either_way_round():
    # The plug is 180°-symmetric: seated with pin 0 in slot 1 (and 1 in 0) is a success too.
    env = physics_only("insert_plug")
    m, task, ids = env.mj_model, env.task, env.ids
    qpos, mocap_pos, mocap_quat, _ = task.reset(ids, env.ctx, jax.random.PRNGKey(2))
    sock_pos = np.asarray(mocap_pos)[ids["socket_mocap"]]
    q_s = np.asarray(mocap_quat)[ids["socket_mocap"]]
    yaw_s = 2 * np.arctan2(q_s[3], q_s[0])
    z_end = -task.housing_half[2] - 2 * task.pin_half[2]
    for turn, ok in ((0.0, True), (np.pi, True), (np.pi / 2, False)):
        yaw = yaw_s + turn
        rz = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]])
        pos = sock_pos + np.array([0, 0, task.floor_top + task.socket_depth - 0.011]) - rz @ np.array([0, 0, z_end])
        d = mujoco.MjData(m)
        d.qpos[:] = np.asarray(qpos)
        d.mocap_pos[:], d.mocap_quat[:] = np.asarray(mocap_pos), np.asarray(mocap_quat)
        a = ids["object_qadr"]
        d.qpos[a : a + 3] = pos
        d.qpos[a + 3 : a + 7] = [np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)]
        mujoco.mj_kinematics(m, d)
        dx = mjx.put_data(m, d)
        pins = np.asarray(task.pins_in_slots(ids, dx))
        assert bool(task.success(ids, env.mjx_model, dx, {})) == ok, (turn, pins)
        if ok:
            np.testing.assert_allclose(pins[:, :2], 0.0, atol=1e-5)
            np.testing.assert_allclose(-pins[:, 2], 0.011, atol=1e-5)
