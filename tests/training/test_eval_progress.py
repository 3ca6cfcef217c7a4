"""Closed-loop evaluation's progress column for the in-hand adjustment tasks: their target is a pose in
the hand, so progress is |measure − target| in the task's unit (tube: degrees), not a distance in space."""

import jax
import numpy as np

from unitac_jax.evaluation import closed_loop
from unitac_jax.sim import make_env


def test_adjust_progress_is_the_in_hand_error_in_the_tasks_unit():
    env = make_env("adjust_tube", tactile=False, cameras=False)
    states = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(3), 2))
    out = jax.device_get(jax.jit(lambda s: closed_loop._progress(env, s))(states))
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
    out = jax.device_get(jax.jit(lambda s: closed_loop._progress(env, s))(states))
    assert set(out) == {"final_target_distance_mm", "final_lateral_mm", "final_height_mm"}
    np.testing.assert_allclose(np.hypot(out["final_lateral_mm"], out["final_height_mm"]),
                               out["final_target_distance_mm"], rtol=1e-5)
    assert (out["final_height_mm"] > 0).all(), out  # it starts grasped above the socket: ~10 mm aside, ~36 mm up
    row = {"median_final_target_distance_mm": 20.04, "median_min_target_distance_mm": 3.21}
    assert closed_loop._progress_cell(row) == "20.0 mm to target (closest 3.2)"
