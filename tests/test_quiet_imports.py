"""Importing the package keeps mujoco.mjx's "Failed to import warp" notice (its optional Warp backend is absent)
out of every command's output, and changes nothing else about the import."""

import importlib.util
import subprocess
import sys

import pytest


@pytest.mark.skipif(importlib.util.find_spec("warp") is not None, reason="Warp is installed: mjx prints nothing")
def test_mjx_warp_notice_is_dropped_and_mjx_still_imports():
    code = "import unitac_jax, mujoco.mjx, mujoco.mjx.warp as w; print('warp', w.WARP_INSTALLED, mujoco.mjx.put_model)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert "Failed to import" not in out
    assert out.startswith("warp False <function put_model")
    bare = subprocess.run([sys.executable, "-c", "import mujoco.mjx"], capture_output=True, text=True).stdout
    assert "Failed to import warp" in bare  # without the package's hook mjx does print it: the test can fail
