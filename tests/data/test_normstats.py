"""Normalisation statistics: exact moments, bounded quantile error, order-free merging, JSON round trip."""

import jax.numpy as jnp
import numpy as np
import pytest

from unitac_jax.data import episode as ep_lib
from unitac_jax.data import mcap
from unitac_jax.data.normstats import (
    NormStats,
    NormStatsAccumulator,
    NormStatsError,
    RunningStats,
    compute_norm_stats,
    normalize,
    unnormalize,
)
from unitac_jax.schema import ObsSpec

SPEC = ObsSpec(image_hw=(4, 4), tactile_hw=(5, 6))


def scaled_episodes():
    """Episodes with different offsets/scales per episode and dimension, so merging matters."""
    rng = np.random.default_rng(0)
    out = []
    for i, n in enumerate((30, 7, 52)):
        ep = ep_lib.random_episode(rng, n, SPEC)
        scale = np.float32(10.0 ** (i - 1))
        out.append(
            ep_lib.Episode(
                **{
                    **ep.__dict__,
                    "proprio": (ep.proprio * scale + i * 3).astype(np.float32),
                    "action": (rng.exponential(1.0 + i, ep.action.shape) - i).astype(np.float32),
                    "tactile": (ep.tactile * [1.0, 0.1, 5.0] * scale).astype(np.float32),
                }
            )
        )
    return out


def concatenated(episodes, name, dim):
    return np.concatenate([np.asarray(getattr(e, name)).reshape(-1, dim) for e in episodes]).astype(np.float64)


def test_stats_match_numpy_on_the_concatenated_dataset():
    episodes = scaled_episodes()
    stats = compute_norm_stats(episodes)
    assert stats.num_episodes == 3 and stats.num_steps == 30 + 7 + 52
    for name, dim in (("proprio", 16), ("action", 8), ("tactile", 3)):
        x = concatenated(episodes, name, dim)
        s = stats[name]
        assert s.count == x.shape[0]
        np.testing.assert_allclose(s.mean, x.mean(0), rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(s.std, x.std(0), rtol=1e-10)
        np.testing.assert_array_equal(s.min, x.min(0))
        np.testing.assert_array_equal(s.max, x.max(0))
        for q, got in ((0.01, s.q01), (0.99, s.q99)):
            exact = np.quantile(x, q, axis=0)
            assert (np.abs(got - exact) <= s.quantile_bin_width).all(), (name, q, got - exact, s.quantile_bin_width)
        # the lattice is fine: bins well below the data's spread
        assert (s.quantile_bin_width <= 4 * (s.max - s.min) / 2048).all()


def test_field_stats_computed_elsewhere_merge_like_one_pass():
    """The synthesis CLI's writers return each episode's tactile RunningStats; the parent adds the rest."""
    from unitac_jax.data.normstats import NormStatsError, RunningStats, field_running_stats

    episodes = scaled_episodes()
    one = NormStatsAccumulator()
    split = NormStatsAccumulator()
    for e in episodes:
        one.add_episode(e)
        split.add_episode(e, skip=("tactile",))
    assert split.stats["tactile"].count == 0 and split.num_steps == one.num_steps
    for e in episodes:
        split.add_field_stats("tactile", field_running_stats(e, "tactile"))
    f1, f2 = one.finalize(), split.finalize()
    for key in ("q01", "q99", "min", "max", "quantile_bin_width"):
        np.testing.assert_array_equal(getattr(f1["tactile"], key), getattr(f2["tactile"], key))
    np.testing.assert_allclose(f1["tactile"].std, f2["tactile"].std, rtol=1e-12)
    with pytest.raises(NormStatsError, match="dim 8 with 2048 bins, expected dim 3"):
        split.add_field_stats("tactile", RunningStats(8))
    with pytest.raises(NormStatsError, match="no field 'images'"):
        split.add_field_stats("images", RunningStats(3))


def test_merging_batches_equals_one_pass():
    episodes = scaled_episodes()
    one = NormStatsAccumulator()
    for e in episodes:
        one.add_episode(e)
    a = NormStatsAccumulator().add_episode(episodes[2])
    b = NormStatsAccumulator().add_episode(episodes[1]).add_episode(episodes[0])
    merged = b.merge(a)
    for name in ("proprio", "action", "tactile"):
        s1, s2 = one.stats[name], merged.stats[name]
        np.testing.assert_array_equal(s1.counts, s2.counts)  # histograms are order-free, exactly
        np.testing.assert_array_equal(s1.exp, s2.exp)
        np.testing.assert_allclose(s1.mean, s2.mean, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(s1.m2, s2.m2, rtol=1e-10)
    f1, f2 = one.finalize(), merged.finalize()
    for name in ("proprio", "action", "tactile"):
        np.testing.assert_array_equal(f1[name].q01, f2[name].q01)
        np.testing.assert_array_equal(f1[name].q99, f2[name].q99)


def test_histogram_rebinning_is_lossless():
    # narrow data first, then wide data: the lattice grows by many octaves
    rng = np.random.default_rng(3)
    parts = [
        np.zeros((20, 2)),
        rng.normal(0, 1e-4, (500, 2)),
        np.zeros((50, 2)),
        rng.normal(50, 200, (800, 2)),
        -rng.exponential(1e3, (100, 2)),
    ]
    streamed = RunningStats(2, bins=256)
    for p in parts:
        streamed.update(p)
    once = RunningStats(2, bins=256).update(np.concatenate(parts))
    np.testing.assert_array_equal(streamed.counts, once.counts)
    assert streamed.counts.sum() == sum(len(p) for p in parts) * 2


def test_padded_batch_counts_only_valid_steps():
    episodes = scaled_episodes()
    batch = ep_lib.stack_episodes(episodes)
    from_batch = NormStatsAccumulator().add_batch(batch).finalize()
    direct = compute_norm_stats(episodes)
    assert from_batch["proprio"].count == direct["proprio"].count == 89
    np.testing.assert_allclose(from_batch["action"].mean, direct["action"].mean, rtol=1e-12)


def test_json_round_trip_and_normalisation(tmp_path):
    stats = compute_norm_stats(scaled_episodes())
    path = stats.save(tmp_path / "norm_stats.json")
    back = NormStats.load(path)
    for name in ("proprio", "action", "tactile"):
        for key in ("mean", "std", "q01", "q99", "min", "max", "quantile_bin_width"):
            np.testing.assert_array_equal(getattr(back[name], key), getattr(stats[name], key))
    assert back["proprio"].names[0] == "q_arm1" and back["tactile"].names == ("normal", "shear_x", "shear_y")

    x = np.random.default_rng(1).normal(size=(5, 7, 8)).astype(np.float32)
    for mode in ("zscore", "quantile"):
        y = back.normalize("action", x, mode)
        np.testing.assert_allclose(back.unnormalize("action", y, mode), x, rtol=1e-5, atol=1e-5)
        yj = back.normalize("action", jnp.asarray(x), mode)
        np.testing.assert_allclose(np.asarray(yj), y, rtol=1e-5, atol=1e-5)
    s = back["action"]
    ends = normalize(np.stack([s.q01, s.q99]).astype(np.float32), s, "quantile")
    np.testing.assert_allclose(ends, [[-1] * 8, [1] * 8], atol=1e-4)
    z = normalize(np.asarray(s.mean, np.float32)[None], s, "zscore")
    np.testing.assert_allclose(z, 0, atol=1e-4)
    with pytest.raises(NormStatsError, match="mode"):
        unnormalize(x, s, "minmax")
    with pytest.raises(NormStatsError, match="last axis"):
        normalize(x[..., :3], s)
    with pytest.raises(NormStatsError, match="no statistics for field"):
        back["images"]


def test_stats_from_a_dataset_directory_match_the_episodes(tmp_path):
    episodes = scaled_episodes()
    metas = [
        ep_lib.EpisodeMeta(
            task="wipe_board", instruction="wipe", seed=i, success=True, expert_success=True, obs_spec=SPEC
        )
        for i in range(3)
    ]
    mcap.write_episodes(tmp_path, episodes, metas)
    from_files = compute_norm_stats(mcap.Dataset(tmp_path))
    direct = compute_norm_stats(episodes)
    for name in ("proprio", "action", "tactile"):
        np.testing.assert_array_equal(from_files[name].q99, direct[name].q99)
        np.testing.assert_allclose(from_files[name].std, direct[name].std, rtol=1e-12)
