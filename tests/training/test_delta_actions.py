"""Delta actions: statistics of chunk-relative targets, batches that convert back exactly, the stage-2
base chunk in absolute units, and the exported chunk function returning absolute joint targets."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from unitac_jax.data import episode as episode_lib
from unitac_jax.data.normstats import NormStats, compute_norm_stats, delta_chunks
from unitac_jax.models.variants import make_variant
from unitac_jax.pipeline.model_setup import fit_to_data
from unitac_jax.policy import transforms
from unitac_jax.policy.text import build_tokenizer
from unitac_jax.schema import ObsSpec
from unitac_jax.training import batches as batches_lib

SPEC = ObsSpec(image_hw=(16, 16), tactile_hw=(8, 8))
INSTRUCTIONS = ["insert the usb plug into the port"]
H = 15


def _episodes():
    rng = np.random.default_rng(1)
    eps = [episode_lib.random_episode(rng, n, SPEC) for n in (20, 26)]
    # A trajectory whose targets lead the joint state by a small, known motion: absolute targets span the
    # joint range, deltas stay small — the point of the representation.
    out = []
    for k, e in enumerate(eps):
        t = np.arange(e.proprio.shape[0], dtype=np.float32)[:, None]
        phase = 2.0 * k + np.arange(7)[None]  # episodes in different places of the workspace
        proprio = np.asarray(e.proprio).copy()
        proprio[:, :7] = np.sin(0.01 * t + phase)
        action = np.asarray(e.action).copy()
        action[:, :7] = np.sin(0.01 * (t + 1) + phase)
        out.append(dataclasses.replace(e, proprio=proprio, action=action))
    return out


def test_delta_chunks_hold_the_last_action_and_offset_only_the_arm():
    rng = np.random.default_rng(0)
    prop = rng.normal(size=(5, 16))
    act = rng.normal(size=(5, 8))
    d = delta_chunks(prop, act, 3).reshape(5, 3, 8)
    np.testing.assert_allclose(d[1, 2, :7], act[3, :7] - prop[1, :7])
    np.testing.assert_allclose(d[4, 2, :7], act[4, :7] - prop[4, :7])  # held past the end
    np.testing.assert_allclose(d[2, 1, 7], act[3, 7])  # gripper absolute


def test_norm_stats_carry_the_delta_field_and_survive_a_round_trip(tmp_path):
    eps = _episodes()
    stats = compute_norm_stats(eps, action_horizon=H)
    assert stats.action_horizon == H
    delta = stats["action_delta"]
    absolute = stats["action"]
    # the chunk-relative arm targets span much less than the absolute ones
    assert np.all((delta.q99 - delta.q01)[:7] < 0.5 * (absolute.q99 - absolute.q01)[:7])
    ref = np.concatenate([delta_chunks(e.proprio, e.action, H) for e in eps])
    np.testing.assert_allclose(delta.mean, ref.mean(axis=0), rtol=1e-9, atol=1e-12)
    loaded = NormStats.load(stats.save(tmp_path / "n.json"))
    assert loaded.action_horizon == H
    np.testing.assert_array_equal(loaded["action_delta"].q01, delta.q01)
    with pytest.raises(ValueError, match="action_delta"):
        transforms.check_action_space("delta", compute_norm_stats(eps), H)
    with pytest.raises(ValueError, match="action_horizon is 16"):
        transforms.check_action_space("delta", stats, 16)


def test_per_position_delta_stats_are_each_positions_own_quantiles():
    eps = _episodes()
    stats = compute_norm_stats(eps, action_horizon=H)
    step = stats["action_delta_step"]
    ref = np.concatenate([delta_chunks(e.proprio, e.action, H) for e in eps]).reshape(-1, H, 8)
    np.testing.assert_allclose(step.mean.reshape(H, 8), ref.mean(axis=0), rtol=1e-9, atol=1e-12)
    q = transforms.delta_stats_arrays(stats, "delta_step", H)
    assert q["q01"].shape == (H, 8)
    # lattice-histogram quantiles: within a bin of np.quantile, position by position
    width = (ref.max(axis=0) - ref.min(axis=0)) / 2048 + 1e-9
    assert np.all(np.abs(np.asarray(q["q99"]) - np.quantile(ref, 0.99, axis=0)) <= 2 * width + 1e-6)
    # the first position moves far less than the last: its own range is a fraction of the pooled one
    span = np.asarray(q["q99"] - q["q01"])[:, :7]
    pooled = (stats["action_delta"].q99 - stats["action_delta"].q01)[:7]
    assert np.all(span[0] < 0.3 * pooled) and np.all(span[-1] > 0.7 * pooled)
    with pytest.raises(ValueError, match="action_delta_step"):
        old = NormStats(fields={k: v for k, v in stats.fields.items() if k != "action_delta_step"}, action_horizon=H)
        transforms.check_action_space("delta_step", old, H)


@pytest.mark.parametrize("space", ["delta", "delta_step"])
def test_delta_batches_convert_back_to_the_absolute_chunk(space):
    eps = _episodes()
    batch = episode_lib.stack_episodes(eps)
    norm = compute_norm_stats([batch], action_horizon=H)
    tok = build_tokenizer(INSTRUCTIONS)
    cfg = fit_to_data(
        make_variant("unitac", "tiny"),
        SPEC.image_hw,
        SPEC.tactile_hw,
        tok.vocab_size,
        H,
        instruction_len=12,
        tcot_len=72,
    )
    ds = batches_lib.build_device_dataset(
        batch,
        np.array([0, 0]),
        np.array([True, False]),
        INSTRUCTIONS,
        norm,
        tok,
        cfg.instruction_len,
        cfg.tcot_len,
        tcot_variants=2,
        action_space=space,
        action_horizon=H,
    )
    b = jax.jit(lambda k: batches_lib.sample_batch(ds, k, 16, H, 2))(jax.random.PRNGKey(0))
    back = transforms.delta_to_absolute_unit(b["actions"], b["joint_pos"], ds.delta_stats, ds.action_stats)
    np.testing.assert_allclose(np.asarray(back), np.asarray(b["expert_actions"]), atol=2e-5)
    # and they differ from the absolute chunk (so the model really sees deltas)
    assert float(jnp.max(jnp.abs(b["actions"] - b["expert_actions"]))) > 0.1
    # a model that predicts absolute chunks refuses a delta dataset (and the other way round)
    from unitac_jax.training import steps as steps_lib

    with pytest.raises(ValueError, match=f"'{space}' action chunks, the model predicts 'absolute'"):
        steps_lib.check_dataset_actions(cfg, ds)
    steps_lib.check_dataset_actions(dataclasses.replace(cfg, action_space=space), ds)
    if space == "delta_step":  # every chunk position spans ≈[-1, 1] of its own range, the first one too
        per_pos = np.asarray(jnp.max(jnp.abs(b["actions"][..., :7]), axis=(0, 2)))
        assert per_pos[0] > 0.3, per_pos


def test_exported_delta_policy_returns_absolute_targets_that_follow_the_arm():
    """The chunk function of a delta model returns joint targets: shifting the observed joint state by δ
    shifts every arm target by δ (the model's input proprio changes too, so compare against the model's
    own delta output converted by hand)."""
    from unitac_jax import config as config_lib
    from unitac_jax.export.model_policy import make_policy_functions
    from unitac_jax.models.unitac import init_params

    eps = _episodes()
    norm = compute_norm_stats(eps, action_horizon=H)
    tok = build_tokenizer(INSTRUCTIONS)
    cfg = fit_to_data(
        make_variant("unitac", "tiny"),
        SPEC.image_hw,
        SPEC.tactile_hw,
        tok.vocab_size,
        H,
        instruction_len=8,
        tcot_len=72,
    )
    cfg = dataclasses.replace(cfg, action_space="delta")
    params = init_params(cfg, jax.random.PRNGKey(0))
    pf = make_policy_functions({"model": config_lib.to_dict(cfg)}, params, norm.to_dict())
    absolute_pf = make_policy_functions(
        {"model": config_lib.to_dict(dataclasses.replace(cfg, action_space="absolute"))}, params, norm.to_dict()
    )
    ex = pf.example_inputs(batch=1, seed=3)
    out = jax.jit(pf.chunk_fn)(pf.chunk_params, ex["obs"], ex["instruction_ids"], ex["rng"])
    # the same network output read as absolute targets, mapped back to unit space and reinterpreted as deltas
    raw = jax.jit(absolute_pf.chunk_fn)(absolute_pf.chunk_params, ex["obs"], ex["instruction_ids"], ex["rng"])
    unit = transforms.to_unit(raw["actions"], norm["action"].q01, norm["action"].q99)
    expect = transforms.from_unit(unit, norm["action_delta"].q01, norm["action_delta"].q99)
    expect = expect + transforms.action_anchor(ex["obs"]["proprio"])[:, None]
    np.testing.assert_allclose(np.asarray(out["actions"]), np.asarray(expect), rtol=1e-4, atol=1e-4)
    # a checkpoint config without the key is an absolute-action model (written before delta actions)
    from unitac_jax.export.model_policy import model_config_from_asset

    old = config_lib.to_dict(cfg)
    old.pop("action_space")
    assert model_config_from_asset({"model": old}).action_space == "absolute"
