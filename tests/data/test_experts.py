"""Scripted experts: success on small batches above floors the full 256-seed figures support
(experiments/results/expert_success_cpu.json), closed-loop recovery, and the interface contract."""

import jax
import numpy as np
import pytest

from tests.data import synth_fixtures as fx
from unitac_jax.config import ConfigError
from unitac_jax.data.experts import make_expert
from unitac_jax.data.experts import insert as insert_expert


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


@pytest.mark.xfail(reason="insert_usb under the default pushes succeeds in ~15% of 256 seeds "
                          "(experiments/results/expert_success_cpu.json): below the 80% bar, see docs/EXPERTS.md",
                   strict=False)
def test_insert_usb_perturbed_mostly_succeeds():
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
    # The recorded gripper command is the expert's squeeze below the plug width, clipped as the env does.
    grip = out.batch.episodes.action[..., 7]
    want = max(env.task.grasp_width - insert_expert.InsertParams().grip_squeeze, 0.0)
    np.testing.assert_allclose(grip, want, atol=1e-6)
