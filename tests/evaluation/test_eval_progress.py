"""Closed-loop evaluation's progress column for the in-hand adjustment tasks: their target is a pose in
the hand, so progress is |measure − target| in the task's unit (tube: degrees), not a distance in space."""

import jax
import numpy as np

from unitac_jax.evaluation import closed_loop
from unitac_jax.sim import make_env


def test_adjust_progress_is_the_in_hand_error_in_the_tasks_unit():
    env = make_env("adjust_tube", tactile=False, cameras=False)
    states = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(3), 2))
    out = jax.device_get(jax.jit(lambda s: closed_loop.progress_measures(env, s))(states))
    assert set(out) == {"final_measure_error"}
    priv = jax.device_get(jax.vmap(env.privileged)(states))
    expected = np.degrees(np.abs(priv["measure"] - priv["target"]))
    np.testing.assert_allclose(out["final_measure_error"], expected, rtol=1e-5)
    # At reset the tube lies level and the target is 15–29° away.
    assert ((out["final_measure_error"] > 12) & (out["final_measure_error"] < 31)).all(), out
    row = {"median_final_measure_error": 20.04, "measure_unit": env.task.measure_unit}
    assert closed_loop._progress_cell(row) == "20.0 deg from target"


def test_insert_progress_splits_the_distance_into_lateral_and_height():
    """For a point target the row says where the tip stands: beside the socket or above its mouth."""
    env = make_env("insert_usb", tactile=False, cameras=False)
    states = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(4), 2))
    out = jax.device_get(jax.jit(lambda s: closed_loop.progress_measures(env, s))(states))
    assert set(out) == {"final_target_distance_mm", "final_lateral_mm", "final_height_mm"}
    np.testing.assert_allclose(
        np.hypot(out["final_lateral_mm"], out["final_height_mm"]), out["final_target_distance_mm"], rtol=1e-5
    )
    assert (out["final_height_mm"] > 0).all(), out  # it starts grasped above the socket: ~10 mm aside, ~36 mm up
    row = {"median_final_target_distance_mm": 20.04, "median_min_target_distance_mm": 3.21}
    assert closed_loop._progress_cell(row) == "20.0 mm to target (closest 3.2)"


def test_in_hand_offset_follows_the_grasp_not_the_arm():
    """A plug carried by the hand keeps its TCP-frame offset wherever the arm goes; one knocked out of the
    grasp does not, and the eval counts the episodes where it slipped (and says so in the progress cell)."""
    env = make_env("insert_usb", tactile=False, cameras=False)
    states = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(5), 2))
    priv = jax.device_get(jax.vmap(env.privileged)(states))
    grasp = np.asarray(closed_loop.in_hand_offset(priv))
    # At reset the plug hangs below the TCP (the hand points down): a few cm along the TCP axis.
    assert (np.linalg.norm(grasp, axis=-1) < 0.05).all(), grasp
    yaw = 0.7
    rot = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]])
    move = np.array([0.05, -0.02, 0.1])
    carried = dict(
        priv,
        tcp_pos=priv["tcp_pos"] @ rot.T + move,
        object_pos=priv["object_pos"] @ rot.T + move,
        tcp_mat=np.einsum("ij,ejk->eik", rot, priv["tcp_mat"].reshape(-1, 3, 3)),
    )
    np.testing.assert_allclose(closed_loop.in_hand_offset(carried), grasp, atol=1e-6)
    dropped = dict(priv, object_pos=priv["object_pos"] + np.array([0.0, 0.0, -0.03]))
    np.testing.assert_allclose(np.linalg.norm(closed_loop.in_hand_offset(dropped) - grasp, axis=-1), 0.03, rtol=1e-5)
    row = {"median_final_target_distance_mm": 20.04, "median_min_target_distance_mm": 3.21, "episodes_grasp_slipped": 3}
    assert closed_loop._progress_cell(row) == "20.0 mm to target (closest 3.2); 3 slipped ≥ 1 cm in the hand"
