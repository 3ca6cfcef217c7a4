"""JAX's persistent compilation cache as the pipeline sets it up (`unitac_jax._xla.configure_compile_cache`):
which directory each setting picks, and that a second process building the same program reads it from the
cache instead of compiling it."""

import json
import os
import subprocess
import sys

import jax
import pytest

from unitac_jax._xla import COMPILE_CACHE_ENV, configure_compile_cache

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

# A process that builds one program with the cache at argv[1] and prints the cache hits it saw.
_CHILD = """
import json, sys
import jax, jax.numpy as jnp
from jax import monitoring
from unitac_jax._xla import configure_compile_cache
hits = []
monitoring.register_event_listener(lambda name, **kw: hits.append(name) if name.endswith("cache_hits") else None)
print(json.dumps({"dir": configure_compile_cache(sys.argv[1])}))
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
f = jax.jit(lambda x: jnp.sin(x) @ jnp.cos(x).T + jnp.arange(x.shape[0]))
jax.block_until_ready(f(jnp.ones((8, 8))))
print(json.dumps({"hits": len(hits)}))
"""


@pytest.fixture
def restore_cache_dir():
    before = jax.config.jax_compilation_cache_dir
    yield
    jax.config.update("jax_compilation_cache_dir", before)


def test_settings_pick_the_directory(tmp_path, monkeypatch, restore_cache_dir):
    path = str(tmp_path / "xla")
    assert configure_compile_cache(path) == path and jax.config.jax_compilation_cache_dir == path
    assert configure_compile_cache("off") is None and jax.config.jax_compilation_cache_dir is None
    monkeypatch.setenv(COMPILE_CACHE_ENV, str(tmp_path / "env"))
    assert configure_compile_cache("auto") == str(tmp_path / "env")
    monkeypatch.setenv(COMPILE_CACHE_ENV, "off")
    assert configure_compile_cache("auto") is None
    monkeypatch.delenv(COMPILE_CACHE_ENV)
    jax.config.update("jax_compilation_cache_dir", path)  # given by JAX_COMPILATION_CACHE_DIR: kept
    assert configure_compile_cache("auto") == path
    jax.config.update("jax_compilation_cache_dir", None)
    assert configure_compile_cache("auto") == (
        None if jax.default_backend() == "cpu" else os.path.expanduser("~/.cache/unitac_jax/xla")
    )


def test_a_second_process_reads_the_program_from_the_cache(tmp_path):
    env = {k: v for k, v in os.environ.items() if k not in ("JAX_COMPILATION_CACHE_DIR", COMPILE_CACHE_ENV)}
    env["PYTHONPATH"] = REPO + os.pathsep + env.get("PYTHONPATH", "")

    def hits(cache):
        out = subprocess.run(
            [sys.executable, "-c", _CHILD, cache], env=env, capture_output=True, text=True, check=True
        ).stdout
        lines = [json.loads(ln) for ln in out.splitlines() if ln.startswith("{")]
        return lines[-1]["hits"]

    cache = str(tmp_path / "xla")
    assert hits(cache) == 0  # cold: compiled and written
    assert os.listdir(cache)
    assert hits(cache) >= 1  # warm: read back, not compiled
    assert hits("off") == 0
