"""Scripted experts: success on small batches above floors the full 256-seed figures support
(experiments/results/expert_success/expert_success_cpu.json), closed-loop recovery, and the interface contract."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from mujoco import mjx

from tests.data import synth_fixtures as fx
from unitac_jax.config import ConfigError
from unitac_jax.data.experts import common, make_expert
from unitac_jax.data.experts import insert as insert_expert
from unitac_jax.sim import make_env


def test_insert_usb_clean_succeeds():
    out = fx.insert_run()
    clean = fx.INSERT_INDEX == 0
    # Full figure ≥ 90% clean; 3 episodes: all must succeed (P(≥1 failure) ≈ 3·(1-p) stays small).
    assert out.success[clean].all(), out.success


def test_insert_usb_perturbed_episodes_record_pushes():
    out = fx.insert_run()
    pert = fx.INSERT_INDEX == 1
    eps = out.batch.episodes
    assert eps.perturbed[pert].any(axis=1).all(), "every default-profile episode has pushes"
    assert not eps.perturbed[~pert].any(), "clean episodes have no pushes"
    assert np.abs(eps.perturbation[~pert]).max() == 0.0
    assert np.abs(eps.perturbation[pert]).max() > 0.5


def test_insert_usb_perturbed_mostly_succeeds():
    # Full figure with the socket latch: 216/256 = 84% under the default pushes (docs/EXPERTS.md).
    out = fx.insert_run()
    assert out.success[fx.INSERT_INDEX == 1].sum() >= 2, out.success


def test_insert_phases_progress_in_order():
    out = fx.insert_run()
    phase = out.trace["phase"][fx.INSERT_INDEX == 0]
    assert (phase[:, 0] == 0).all()
    seated = insert_expert.PHASES.index("seated")
    assert (phase[:, -1] == seated).all(), phase[:, -1]
    # Clean runs never go backwards.
    assert (np.diff(phase, axis=1) >= 0).all()


def test_recovery_follows_pushes():
    out = fx.insert_run()
    eps = out.batch.episodes
    pert, rec = eps.perturbed, eps.recovery
    assert not (pert & rec).any(), "a step is either pushed or recovering"
    # Every recovery run starts right after a pushed step or continues one.
    starts = rec[:, 1:] & ~rec[:, :-1]
    assert (pert[:, :-1][starts]).all()
    assert not rec[:, 0].any()


def test_wipe_board_clean_succeeds():
    out = fx.wipe_run()
    assert out.success.sum() >= 3, out.success  # full figure ≥ 90% clean


def test_make_expert_errors_name_the_problem():
    env = fx.insert_env()
    with pytest.raises(ConfigError, match="Did you mean 'insert_usb'"):
        make_expert("insert_usbb", env)
    with pytest.raises(ValueError, match="env is for 'insert_usb'"):
        make_expert("wipe_board", env)
    with pytest.raises(ConfigError, match="no field"):
        make_expert("insert_usb", env, not_a_param=1.0)


def test_act_is_pure_and_vmappable():
    env = fx.insert_env()
    out = fx.insert_run()
    assert out.batch.episodes.action.shape[-1] == 8
    assert np.isfinite(out.batch.episodes.action).all()
    # The recorded gripper command is the expert's squeeze below the plug width (below 0 = squeeze
    # harder): 18 N while aligning / inserting and once the socket has latched the plug, 40 N while
    # seated but not latched; clipped to the ctrlrange as the env does.
    grip = out.batch.episodes.action[..., 7]
    params = insert_expert.InsertParams()
    seated = out.trace["phase"] == insert_expert.PHASES.index("seated")
    gentle, firm = (
        np.clip(env.task.grasp_width - sq, env.ctrl_lo[7], env.ctrl_hi[7])
        for sq in (params.insert_squeeze, params.grip_squeeze)
    )
    assert firm < 0.0
    np.testing.assert_allclose(grip[~seated], gentle, atol=1e-6)
    either = np.isclose(grip[seated], gentle, atol=1e-6) | np.isclose(grip[seated], firm, atol=1e-6)
    assert either.all()
    assert np.isclose(grip[seated], gentle, atol=1e-6).any(), "latched plugs are held gently"


def test_rotation_between_is_finite_for_opposite_vectors():
    up, down = jnp.array([0.0, 0.0, 1.0]), jnp.array([0.0, 0.0, -1.0])
    for a, b in (
        (down, up),
        (up, down),
        (jnp.array([1.0, 0, 0]), jnp.array([-1.0, 0, 0])),
        (up, jnp.array([0.0, 0.6, 0.8])),
    ):
        r = np.asarray(common.rotation_between(a, b))
        assert np.isfinite(r).all()
        np.testing.assert_allclose(r @ np.asarray(a), np.asarray(b), atol=1e-5)
        np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-5)
        assert np.linalg.det(r) > 0.99


@pytest.fixture(scope="module")
def usb_act():
    """insert_usb (sensors off): a plug dropped upside down out of the grasp, and a jitted expert step."""
    env = make_env("insert_usb", tactile=False, cameras=False)
    expert = make_expert("insert_usb", env)

    @jax.jit
    def act(state):
        return expert.act(expert.init(state), state)[1]

    @jax.jit
    def reset_with_plug_quat(key, quat):  # one program for reset + pose change (each MJX forward is a compile)
        state = env.reset(key)
        a = env.ids["object_qadr"]
        d = state.data.replace(qpos=state.data.qpos.at[a + 3 : a + 7].set(quat))
        return state.replace(data=mjx.forward(env.mjx_model, d))

    return env, reset_with_plug_quat(jax.random.PRNGKey(5), jnp.array([0.0, 1.0, 0.0, 0.0])), act


def test_expert_action_is_finite_for_a_dropped_upside_down_plug(usb_act):
    # A plug dropped out of the grasp lying upside down: its up axis is exactly opposite the socket's,
    # the case where the textbook Rodrigues form divided 0 by 0 (the GPU's NaN action, insert_usb).
    env, flipped, act = usb_act
    r_obj = common.quat_to_mat(env.privileged(flipped)["object_quat"])
    assert float(r_obj[2, 2]) < -0.9999
    action = np.asarray(act(flipped))
    assert np.isfinite(action).all(), action


def test_expert_never_emits_a_non_finite_action(usb_act):
    # Whatever the cause (here the state itself carries a NaN), the expert holds the env's targets.
    env, state, act = usb_act
    bad = state.replace(data=state.data.replace(qpos=state.data.qpos.at[0].set(jnp.nan)))
    action = np.asarray(act(bad))
    np.testing.assert_array_equal(action, np.asarray(state.target))
