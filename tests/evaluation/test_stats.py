import numpy as np
import pytest

from unitac_jax.evaluation.stats import fisher_exact_two_sided, markdown_table, wilson_interval


def test_wilson_interval_known_values_and_coverage():
    lo, hi = wilson_interval(5, 10)
    assert abs(lo - 0.2366) < 1e-3 and abs(hi - 0.7634) < 1e-3
    assert wilson_interval(0, 20)[0] == 0.0 and wilson_interval(20, 20)[1] == 1.0
    for n in range(1, 40):  # the bounds hold the rate exactly at 0 and 1 (a plot's error bars are never negative)
        assert wilson_interval(0, n)[0] == 0.0 and wilson_interval(n, n)[1] == 1.0, n
    rng = np.random.default_rng(0)
    p, n = 0.3, 50
    hits = sum(lo <= p <= hi for lo, hi in (wilson_interval(int(rng.binomial(n, p)), n) for _ in range(2000)))
    assert 0.93 < hits / 2000 < 0.975


def test_fisher_exact_two_sided_matches_known_tables():
    fisher = fisher_exact_two_sided
    assert fisher(3, 4, 1, 4) == pytest.approx(0.4857, abs=1e-4)  # Fisher's tea tasting, two-sided
    assert fisher(10, 20, 10, 20) == pytest.approx(1.0)
    assert fisher(0, 10, 10, 10) == pytest.approx(1.0825e-5, rel=1e-3)  # 2 / C(20, 10)
    assert fisher(117, 384, 83, 384) < 0.01 < fisher(59, 192, 42, 192)


def test_markdown_table():
    t = markdown_table([{"task": "insert_usb", "clean": "0.50"}], ["task", "clean"])
    assert t.splitlines()[2] == "| insert_usb | 0.50 |"


def _row(policy, task, condition, successes, episodes=32):
    from unitac_jax.evaluation.stats import wilson_interval

    lo, hi = wilson_interval(successes, episodes)
    return {
        "policy": policy,
        "task": task,
        "condition": condition,
        "successes": successes,
        "episodes": episodes,
        "success_rate": successes / episodes,
        "ci95_low": lo,
        "ci95_high": hi,
    }


def test_success_plot_draws_each_rate_with_its_interval(tmp_path):
    import matplotlib.pyplot as plt

    from unitac_jax.evaluation.plots import plot_success, success_figure

    rows = [
        _row("unitac", "wipe_board", "clean", 11),
        _row("unitac", "wipe_board", "default", 8),
        _row("vision_only", "wipe_board", "clean", 2),
        _row("vision_only", "wipe_board", "default", 2),
        _row("unitac", "insert_usb", "clean", 0),
        _row("vision_only", "insert_usb", "clean", 1),
    ]
    fig = success_figure(rows)
    try:
        wipe, usb = fig.axes[:2]
        assert wipe.get_title() == "wipe_board" and usb.get_title() == "insert_usb"
        # bars in policy order, conditions along x: heights are the success rates in percent
        heights = [round(b.get_height(), 4) for b in wipe.patches]
        assert heights == [round(100 * s / 32, 4) for s in (11, 8, 2, 2)]
        # one error bar per bar, spanning the Wilson interval
        segments = [seg for coll in wipe.collections for seg in coll.get_segments()]
        spans = sorted((round(float(seg[:, 1].min()), 3), round(float(seg[:, 1].max()), 3)) for seg in segments)
        expected = sorted((round(100 * r["ci95_low"], 3), round(100 * r["ci95_high"], 3)) for r in rows[:4])
        assert spans == expected
        assert {t.get_text() for t in wipe.texts} == {"11/32", "8/32", "2/32"}
        assert [t.get_text() for t in wipe.get_xticklabels()] == ["clean", "default"]
    finally:
        plt.close(fig)
    png = plot_success(rows, str(tmp_path / "eval.png"))
    with open(png, "rb") as f:
        assert f.read(8) == b"\x89PNG\r\n\x1a\n"
    with pytest.raises(ValueError, match="lack"):
        success_figure([{"policy": "x", "task": "t"}])
