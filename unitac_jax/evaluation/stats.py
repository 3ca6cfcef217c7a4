"""Success-rate statistics for closed-loop evaluations.

The unit that varies between two training runs is the training seed, so a comparison of two policies is
tested at the seed level: each seed's two policies are evaluated on the same scenes (paired), the per-seed
success-rate differences are the sample, and scenes only make each seed's rate more precise. Episodes are never
pooled across seeds, or across clean and pushed conditions, into one test: that treats thousands of correlated
episodes as independent and overstates the evidence.

- `wilson_interval`: one cell's binomial interval.
- `paired_seed_test`: the per-seed differences, a paired t-test and an exact sign-flip test over seeds.
- `hierarchical_bootstrap`: seeds resampled, then scenes within each seed, pairing kept.
- `mcnemar_exact`: within one seed, the per-scene paired test of two policies.
- `compare`: all of the above for two [seeds, scenes] success arrays, with n printed beside every figure.
"""

from __future__ import annotations

import itertools
import math
from typing import Any

import numpy as np


def wilson_interval(successes: int, trials: int, z: float = 1.959963984540054) -> tuple[float, float]:
    """95% Wilson score interval for a binomial proportion (well-behaved at 0 and 1, unlike the normal one)."""
    if trials <= 0:
        return (0.0, 1.0)
    p = successes / trials
    denom = 1 + z * z / trials
    centre = (p + z * z / (2 * trials)) / denom
    half = z * math.sqrt(p * (1 - p) / trials + z * z / (4 * trials * trials)) / denom
    # The interval always holds p; at p = 0 or 1 rounding alone would put a bound a few ulps past it.
    return (max(0.0, min(p, centre - half)), min(1.0, max(p, centre + half)))


def fisher_exact_two_sided(a: int, n1: int, b: int, n2: int) -> float:
    """Two-sided Fisher exact p of a/n1 successes against b/n2 (the tables as or less likely than the observed
    one, margins fixed). Independent samples only: two policies of one training seed on different scenes, never
    episodes pooled across seeds or conditions (use `compare` for those)."""
    k, n = a + b, n1 + n2
    prob = lambda x: math.comb(k, x) * math.comb(n - k, n1 - x) / math.comb(n, n1)
    p0 = prob(a)
    return min(1.0, sum(prob(x) for x in range(max(0, k - n2), min(k, n1) + 1) if prob(x) <= p0 * (1 + 1e-9)))


def markdown_table(rows: list[dict], columns: list[str]) -> str:
    head = "| " + " | ".join(columns) + " |"
    sep = "| " + " | ".join("---" for _ in columns) + " |"
    body = ["| " + " | ".join(str(r.get(c, "")) for c in columns) + " |" for r in rows]
    return "\n".join([head, sep, *body])


def _success_array(x: Any, name: str) -> np.ndarray:
    a = np.asarray(x)
    if a.ndim != 2:
        raise ValueError(f"{name}: expected success flags [seeds, scenes], got shape {a.shape}")
    return a.astype(np.float64)


def mcnemar_exact(a: Any, b: Any) -> dict:
    """Exact two-sided McNemar test of two policies on the same scenes (bool [scenes] each): only the discordant
    scenes count, and under no difference each is equally likely to favour either policy (binomial, p = 1/2)."""
    a, b = np.asarray(a, bool), np.asarray(b, bool)
    if a.shape != b.shape or a.ndim != 1:
        raise ValueError(f"mcnemar_exact: two equal-length [scenes] arrays expected, got {a.shape} and {b.shape}")
    only_a, only_b = int(np.sum(a & ~b)), int(np.sum(~a & b))
    n = only_a + only_b
    k = min(only_a, only_b)
    p = 1.0 if n == 0 else min(1.0, 2 * sum(math.comb(n, i) for i in range(k + 1)) / 2**n)
    return {"scenes": int(a.size), "only_a": only_a, "only_b": only_b, "p": p}


def _t_two_sided(t_stat: float, dof: int) -> float:
    from scipy import stats as sps

    return float(2 * sps.t.sf(abs(t_stat), dof))


def paired_seed_test(a: Any, b: Any, conf: float = 0.95) -> dict:
    """Seed-level comparison of policy a against b, each [seeds, scenes] success flags with scene j of seed s
    the same scene for both. The sample is the per-seed rate difference d_s = mean_j a[s, j] - mean_j b[s, j]:
    - paired t-test over seeds (p_t) with the `conf` interval of the mean difference;
    - exact sign-flip test (p_sign_flip: every assignment of signs to the d_s, no normality assumed; with 3
      seeds its smallest possible p is 0.25, which is what three seeds can show)."""
    a, b = _success_array(a, "a"), _success_array(b, "b")
    if a.shape != b.shape:
        raise ValueError(
            f"paired_seed_test: a {a.shape} and b {b.shape} must be evaluated on the same seeds and scenes"
        )
    d = a.mean(axis=1) - b.mean(axis=1)
    n = d.size
    out = {
        "seeds": int(n),
        "scenes_per_seed": int(a.shape[1]),
        "rate_a": float(a.mean()),
        "rate_b": float(b.mean()),
        "per_seed_diff": [float(x) for x in d],
        "mean_diff": float(d.mean()),
    }
    if n >= 2:
        from scipy import stats as sps

        sd = float(d.std(ddof=1))
        se = sd / math.sqrt(n)
        half = float(sps.t.ppf(0.5 + conf / 2, n - 1)) * se
        out["ci_low"], out["ci_high"] = out["mean_diff"] - half, out["mean_diff"] + half
        if se > 0:
            out["p_t"] = _t_two_sided(out["mean_diff"] / se, n - 1)
        else:
            out["p_t"] = 1.0 if out["mean_diff"] == 0 else 0.0
    else:
        out["ci_low"] = out["ci_high"] = out["p_t"] = float("nan")
    observed = abs(d.sum())
    flips = np.array(list(itertools.product((1.0, -1.0), repeat=n))) if n <= 16 else None
    if flips is not None:
        out["p_sign_flip"] = float(np.mean(np.abs(flips @ d) >= observed - 1e-12))
    return out


def hierarchical_bootstrap(a: Any, b: Any, n_boot: int = 10000, seed: int = 0, conf: float = 0.95) -> dict:
    """Two-level bootstrap of the mean success difference a - b ([seeds, scenes] each, paired on scenes): each
    replicate draws seeds with replacement, then scenes with replacement within each drawn seed, the same scene
    indices for both policies so the pairing is kept. Returns the percentile interval and a two-sided p (twice
    the share of replicates on the far side of zero)."""
    a, b = _success_array(a, "a"), _success_array(b, "b")
    if a.shape != b.shape:
        raise ValueError(f"hierarchical_bootstrap: a {a.shape} and b {b.shape} must share seeds and scenes")
    n_seeds, n_scenes = a.shape
    rng = np.random.default_rng(seed)
    s = rng.integers(0, n_seeds, size=(n_boot, n_seeds))
    j = rng.integers(0, n_scenes, size=(n_boot, n_seeds, n_scenes))
    d = a - b
    reps = d[s[..., None], j].mean(axis=(1, 2))
    lo, hi = np.quantile(reps, [(1 - conf) / 2, (1 + conf) / 2])
    p = min(1.0, 2 * min(np.mean(reps <= 0), np.mean(reps >= 0)))
    return {
        "seeds": int(n_seeds),
        "scenes_per_seed": int(n_scenes),
        "n_boot": int(n_boot),
        "mean_diff": float(d.mean()),
        "ci_low": float(lo),
        "ci_high": float(hi),
        "p": float(p),
    }


def compare(a: Any, b: Any, n_boot: int = 10000, seed: int = 0) -> dict:
    """Every test above for policies a and b ([seeds, scenes] success flags, paired on seeds and scenes), with a
    one-line summary that prints n (seeds, scenes) beside the figures."""
    a_arr, b_arr = np.asarray(a, bool), np.asarray(b, bool)
    seed_level = paired_seed_test(a_arr, b_arr)
    boot = hierarchical_bootstrap(a_arr, b_arr, n_boot=n_boot, seed=seed)
    per_seed = [mcnemar_exact(x, y) for x, y in zip(a_arr, b_arr)]
    n_s, n_j = a_arr.shape
    summary = (
        f"{100 * seed_level['rate_a']:.1f}% vs {100 * seed_level['rate_b']:.1f}% "
        f"(n = {n_s} seeds x {n_j} scenes): diff {100 * seed_level['mean_diff']:+.1f} pp, "
        f"seed-level paired t p = {seed_level['p_t']:.3g}, "
        f"hierarchical bootstrap 95% CI [{100 * boot['ci_low']:+.1f}, {100 * boot['ci_high']:+.1f}] pp"
    )
    return {"seed_level": seed_level, "bootstrap": boot, "mcnemar_per_seed": per_seed, "summary": summary}
