import os
import shutil
import tempfile

import pytest

# Must precede any jax import (SPEC §7): vmapped MJX on CPU is ~100x slower with fusion emitters on.
from unitac_jax._xla import configure_cpu_flags

configure_cpu_flags()
os.environ.setdefault("MPLBACKEND", "Agg")

# The suite is compile-bound: most tests run a program for a few steps after compiling it for tens of
# seconds. LLVM at -O0 compiles the MJX step ~3x faster on the 2-core CI machine (insert_usb, sensors on,
# batch 2: 95 s -> 32 s) for ~1.6x slower execution (70 -> 113 ms per step), a large net win here and
# nowhere else, so it is set for the tests only (env var UNITAC_JAX_TEST_OPT=1 turns it off). It sets the
# optimisation level of the CPU backend's LLVM code generation; the HLO the tests check is the same.
_TEST_FAST_COMPILE = "--xla_backend_optimization_level=0"
if os.environ.get("UNITAC_JAX_TEST_OPT") != "1" and _TEST_FAST_COMPILE not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " " + _TEST_FAST_COMPILE).strip()

# One XLA compilation cache for the whole run, shared by the xdist workers and the subprocesses tests
# start (the CLI runs, the fake-device checks): MJX programs cost tens of seconds to a few minutes each
# to compile on CI's 2 cores, and the same program (the same scene and batch) is built by several test
# files that loadfile places on different workers. The cache is keyed on the program's HLO, compile
# options and jax version, so a hit is the executable a fresh compile would have produced. It lives in
# a fresh directory per run (timings stay honest: nothing is carried from an earlier run) unless
# UNITAC_JAX_TEST_CACHE names one (a developer's warm cache). Only programs that took >= 1 s are kept.
_CACHE_ENV = "UNITAC_JAX_TEST_CACHE"
_OWNED_CACHE = None


def _use_cache(path: str) -> None:
    # The environment carries the settings to the subprocesses; this process reads them from jax.config.
    os.environ["JAX_COMPILATION_CACHE_DIR"] = path
    min_s = os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "1")
    import jax

    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", float(min_s))


def pytest_configure(config):
    global _OWNED_CACHE
    workerinput = getattr(config, "workerinput", None)
    if workerinput is not None:  # an xdist worker: the controller chose the directory
        path = workerinput["unitac_jax_cache"]
    elif os.environ.get(_CACHE_ENV):
        path = os.environ[_CACHE_ENV]
    else:
        path = _OWNED_CACHE = tempfile.mkdtemp(prefix="unitac_jax_xla_cache_")
    config.unitac_jax_cache = path
    _use_cache(path)


@pytest.hookimpl(optionalhook=True)
def pytest_configure_node(node):  # xdist controller: hand every worker the same directory
    node.workerinput["unitac_jax_cache"] = node.config.unitac_jax_cache


def pytest_unconfigure(config):
    if _OWNED_CACHE is not None and getattr(config, "workerinput", None) is None:
        shutil.rmtree(_OWNED_CACHE, ignore_errors=True)
