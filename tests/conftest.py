import os
import shutil
import tempfile

import pytest

# Must precede any jax import: vmapped MJX on CPU is ~100x slower with fusion emitters on.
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
# files that land on different workers. The cache is keyed on the program's HLO, compile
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


# ---- Scheduling on CI's two xdist workers (`--dist loadgroup --no-loadscope-reorder`, .ci/run) ----------------
# The suite is two long single-threaded compile streams, so the wall time is the busier worker's. Test
# files run heaviest first (longest-processing-time order: the long poles start at once, on different
# workers, and the small files even out the end) from these per-file seconds of `--durations` runs on the
# 2-core VMs. They only order the files: a wrong figure costs balance, never a test. Files not listed keep
# their collection order, after these, so a file that takes more than a minute belongs here.
_FILE_SECONDS = {
    "tests/sim/test_friction_law.py": 280,
    "tests/pipeline/test_dagger.py": 240,
    "tests/pipeline/test_pipeline_e2e.py": 230,
    "tests/pipeline/test_study.py": 210,
    "tests/data/test_adjust_experts.py": 150,
    "tests/data/test_experts.py": 130,
    "tests/training/test_distributed.py": 130,
    "tests/sim/test_parity.py": 120,
    "tests/data/test_synth.py": 120,
    "tests/data/test_wipe_touch.py": 90,
    "tests/data/test_insert_touch.py": 80,
    "tests/policy/test_plan_chunk.py": 80,
    "tests/training/test_stages.py": 70,
    "tests/evaluation/test_tcot_closed_loop.py": 70,
    "tests/models/test_inference_fast.py": 70,
    "tests/evaluation/test_rollout_program.py": 70,
    "tests/models/test_unitac.py": 50,
    "tests/evaluation/test_eval_progress.py": 50,
    "tests/sim/test_env.py": 50,
    "tests/pipeline/test_eval_conditions.py": 40,
    "tests/sim/test_perturb_phase.py": 40,
    "tests/training/test_faults.py": 40,
    "tests/models/test_dit.py": 40,
    "tests/data/test_labels.py": 40,
    "tests/models/test_backbone.py": 40,
    "tests/sim/test_camera.py": 30,
    "tests/sim/test_socket_latch.py": 30,
    "tests/sim/test_tactile_torsion.py": 30,
    "tests/sim/test_tactile.py": 30,
    "tests/models/test_vmae.py": 30,
    "tests/export/test_export_model.py": 30,
    "tests/training/test_stage2_rows.py": 20,
    "tests/models/test_qwen3.py": 19,
    "tests/runtime/test_loop.py": 18,
    "tests/training/test_flop_formula.py": 13,
    "tests/models/test_variants.py": 13,
}
# Files that build the same compiled program through a per-process cache share one xdist group, so one
# worker traces and compiles it once (on two workers each paid ~70 s for it): synth_fixtures.insert_program
# serves these three, and the sim conftest's session env `usb_sensing` test_env and test_perturb. The study
# and dagger tests synthesise with one data config, and their program builds start from empty in-memory
# caches (tests/pipeline/conftest.py), so on one worker, one after the other, the second reads the first's
# synthesis program from the XLA cache (on two workers at once both would compile it).
_SHARED_GROUPS = {
    "tests/pipeline/test_study.py": "micro_synth",
    "tests/pipeline/test_dagger.py": "micro_synth",
    "tests/data/test_experts.py": "insert_program",
    "tests/data/test_labels.py": "insert_program",
    "tests/data/test_synth.py": "insert_program",
    "tests/sim/test_env.py": "usb_sensing",
    "tests/sim/test_perturb.py": "usb_sensing",
}


def _test_file(item) -> str:
    return item.nodeid.split("::", 1)[0]


def pytest_collection_modifyitems(config, items):
    group = {f: _SHARED_GROUPS.get(f, f) for f in {_test_file(it) for it in items}}
    seconds: dict[str, float] = {}
    for f, g in group.items():
        seconds[g] = seconds.get(g, 0.0) + _FILE_SECONDS.get(f, 0.0)
    first = {}
    for i, it in enumerate(items):
        first.setdefault(group[_test_file(it)], i)
    # Groups heaviest first; list.sort is stable, so a group's tests keep their order (module fixtures too).
    items.sort(key=lambda it: (-seconds[group[_test_file(it)]], first[group[_test_file(it)]]))
    if config.pluginmanager.hasplugin("xdist"):
        for it in items:  # every file is a group of its own unless it shares one: loadgroup then schedules whole files
            it.add_marker(pytest.mark.xdist_group(group[_test_file(it)]))
