"""The mujoco / mujoco-mjx pair check: a mismatched pair is refused with the fix, before put_model fails."""

from importlib import metadata

import pytest

from unitac_jax.sim import env as env_lib


def _fake_versions(monkeypatch, versions):
    real = metadata.version
    monkeypatch.setattr(metadata, "version", lambda dist: versions.get(dist) or real(dist))


def test_mjx_older_than_mujoco_4_1_is_refused_with_the_fix(monkeypatch):
    _fake_versions(monkeypatch, {"mujoco": "4.1.0", "mujoco-mjx": "3.17.0"})
    with pytest.raises(ImportError, match=r"mujoco 4\.1\.0 with mujoco-mjx 3\.17\.0.*mujoco-mjx==4\.1\.0"):
        env_lib._require_mjx_for_mujoco()


@pytest.mark.parametrize("pair", [("4.0.1", "3.17.0"), ("4.1.0", "4.1.0")])
def test_pairs_released_together_pass(monkeypatch, pair):
    _fake_versions(monkeypatch, {"mujoco": pair[0], "mujoco-mjx": pair[1]})
    env_lib._require_mjx_for_mujoco()
