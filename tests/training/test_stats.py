import numpy as np

from unitac_jax.evaluation.stats import markdown_table, wilson_interval


def test_wilson_interval_known_values_and_coverage():
    lo, hi = wilson_interval(5, 10)
    assert abs(lo - 0.2366) < 1e-3 and abs(hi - 0.7634) < 1e-3
    assert wilson_interval(0, 20)[0] == 0.0 and wilson_interval(20, 20)[1] == 1.0
    rng = np.random.default_rng(0)
    p, n = 0.3, 50
    hits = sum(lo <= p <= hi for lo, hi in (wilson_interval(int(rng.binomial(n, p)), n) for _ in range(2000)))
    assert 0.93 < hits / 2000 < 0.975


def test_markdown_table():
    t = markdown_table([{"task": "insert_usb", "clean": "0.50"}], ["task", "clean"])
    assert t.splitlines()[2] == "| insert_usb | 0.50 |"
