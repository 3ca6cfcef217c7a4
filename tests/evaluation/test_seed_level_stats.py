"""Seed-level statistics: each function against scipy or a value worked by hand, and the property that
matters, that pooling episodes across seeds cannot manufacture evidence the seeds do not carry."""

import math

import numpy as np
import pytest
from scipy import stats as sps

from unitac_jax.evaluation.stats import compare, hierarchical_bootstrap, mcnemar_exact, paired_seed_test


def test_mcnemar_exact_matches_the_binomial_test_on_discordant_scenes():
    a = np.array([1] * 9 + [0] * 2 + [1] * 20 + [0] * 5, bool)  # 9 only-a, 2 only-b, 20 both, 5 neither
    b = np.array([0] * 9 + [1] * 2 + [1] * 20 + [0] * 5, bool)
    r = mcnemar_exact(a, b)
    assert (r["only_a"], r["only_b"], r["scenes"]) == (9, 2, 36)
    assert r["p"] == pytest.approx(sps.binomtest(2, 11, 0.5).pvalue, rel=1e-12)
    assert r["p"] == pytest.approx(2 * (1 + 11 + 55) / 2**11)  # worked by hand
    assert mcnemar_exact(a, a)["p"] == 1.0
    with pytest.raises(ValueError, match="equal-length"):
        mcnemar_exact(a, b[:-1])


def test_paired_seed_test_matches_scipy_ttest_rel_and_the_exact_sign_flip():
    rng = np.random.default_rng(1)
    a = rng.random((5, 128)) < np.array([0.6, 0.5, 0.7, 0.55, 0.65])[:, None]
    b = rng.random((5, 128)) < np.array([0.4, 0.45, 0.5, 0.5, 0.5])[:, None]
    r = paired_seed_test(a, b)
    ref = sps.ttest_rel(a.mean(1), b.mean(1))
    assert r["p_t"] == pytest.approx(ref.pvalue, rel=1e-9)
    ci = ref.confidence_interval(0.95)
    assert (r["ci_low"], r["ci_high"]) == pytest.approx((ci.low, ci.high), rel=1e-9)
    assert (r["seeds"], r["scenes_per_seed"]) == (5, 128)
    # five positive differences: only the all-plus and all-minus sign patterns are as extreme, p = 2/32
    assert all(x > 0 for x in r["per_seed_diff"]) and r["p_sign_flip"] == pytest.approx(2 / 32)


def test_three_seeds_cannot_give_a_sign_flip_p_below_a_quarter():
    a = np.ones((3, 128), bool)
    b = np.zeros((3, 128), bool)
    assert paired_seed_test(a, b)["p_sign_flip"] == pytest.approx(0.25)


def test_seed_level_tests_refuse_what_pooling_would_call_significant():
    # One seed with a large effect, two with none: 3 x 128 scenes each. Pooled into one Fisher test the
    # 448 vs 384 successes of 3 x 128 episodes look strong; at the seed level they are one seed's anecdote.
    a = np.zeros((3, 128), bool)
    b = np.zeros((3, 128), bool)
    a[0, :100], b[0, :36] = True, True
    a[1:, :64], b[1:, :64] = True, True
    pooled = sps.fisher_exact([[a.sum(), a.size - a.sum()], [b.sum(), b.size - b.sum()]]).pvalue
    assert pooled < 1e-3
    seed_level = paired_seed_test(a, b)
    assert seed_level["p_t"] > 0.3 and seed_level["p_sign_flip"] >= 0.25
    boot = hierarchical_bootstrap(a, b, n_boot=4000, seed=0)
    assert boot["ci_low"] <= 0.0 <= boot["ci_high"]  # a third of the replicates draw only the two null seeds


def test_hierarchical_bootstrap_keeps_pairing_and_finds_a_consistent_effect():
    rng = np.random.default_rng(0)
    base = rng.random((4, 128)) < 0.5
    same = hierarchical_bootstrap(base, base, n_boot=2000)
    assert same["ci_low"] == same["ci_high"] == 0.0 and same["p"] == 1.0  # pairing kept: every diff is 0
    better = base | (rng.random((4, 128)) < 0.3)
    r = hierarchical_bootstrap(better, base, n_boot=4000, seed=3)
    assert 0 < r["ci_low"] < r["mean_diff"] < r["ci_high"] and r["p"] < 0.01
    assert r["mean_diff"] == pytest.approx(float(better.mean() - base.mean()))


def test_compare_prints_n_beside_the_figures():
    rng = np.random.default_rng(2)
    a, b = rng.random((3, 128)) < 0.6, rng.random((3, 128)) < 0.4
    out = compare(a, b, n_boot=500)
    assert "n = 3 seeds x 128 scenes" in out["summary"]
    assert len(out["mcnemar_per_seed"]) == 3 and all(0 <= m["p"] <= 1 for m in out["mcnemar_per_seed"])
    assert not math.isnan(out["seed_level"]["p_t"])
    with pytest.raises(ValueError, match="same seeds"):
        paired_seed_test(a, b[:2])
