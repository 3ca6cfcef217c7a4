"""The statistics the experiment scripts report."""

import importlib.util
import os

import pytest


def _load(name):
    path = os.path.join(os.path.dirname(__file__), "..", "experiments", f"{name}.py")
    spec = importlib.util.spec_from_file_location(name, path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_fisher_exact_two_sided_matches_known_tables():
    fisher = _load("flow_steps_eval").fisher_two_sided
    assert fisher(3, 4, 1, 4) == pytest.approx(0.4857, abs=1e-4)  # Fisher's tea tasting, two-sided
    assert fisher(10, 20, 10, 20) == pytest.approx(1.0)
    assert fisher(0, 10, 10, 10) == pytest.approx(1.0825e-5, rel=1e-3)  # 2 / C(20, 10)
    assert fisher(117, 384, 83, 384) < 0.01 < fisher(59, 192, 42, 192)
