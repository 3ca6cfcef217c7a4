"""Shared, session-scoped fixtures: one tiny exported artefact for every runtime test (export costs seconds)."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from unitac_jax.schema import ObsSpec

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
TINY_SPEC = ObsSpec(image_hw=(16, 16), tactile_hw=(8, 8))


@pytest.fixture(scope="session")
def selftest_pf():
    from unitac_jax.export.selftest_policy import make_selftest_policy_functions

    return make_selftest_policy_functions(
        obs_spec=TINY_SPEC, action_horizon=15, tactile_horizon=12, instruction_len=8, width=8, seed=3
    )


@pytest.fixture(scope="session")
def artifact_dir(selftest_pf, tmp_path_factory):
    from unitac_jax.export import export_policy
    from unitac_jax.export.selftest_policy import VOCAB_SIZE

    out = str(tmp_path_factory.mktemp("artifact") / "selftest")
    export_policy(selftest_pf, out, platforms=("cpu", "cuda"), instruction_vocab_size=VOCAB_SIZE)
    return out


@pytest.fixture(scope="session")
def policy(artifact_dir):
    from unitac_jax.runtime import load_artifact

    p = load_artifact(artifact_dir)
    p.warmup()
    return p


@pytest.fixture(scope="session")
def fresh_process_run(selftest_pf, artifact_dir, tmp_path_factory):
    """Inputs at batch 1 and 3, the fresh-process outputs for them, and that process's report."""
    d = tmp_path_factory.mktemp("fresh")
    inputs = {}
    for b in (1, 3):
        ex = selftest_pf.example_inputs(batch=b, seed=10 + b)
        for k, v in ex["obs"].items():
            inputs[f"b{b}.{k}"] = v
        for k in ("instruction_ids", "rng", "base_chunk", "future_latents", "tactile", "step_idx"):
            inputs[f"b{b}.{k}"] = ex[k]
    np.savez(d / "in.npz", **inputs)
    from . import runtime_distributions

    env = dict(
        os.environ,
        PYTHONPATH=REPO + os.pathsep + os.environ.get("PYTHONPATH", ""),
        UNITAC_RUNTIME_ONLY_DISTS=",".join(sorted(runtime_distributions())),
    )
    proc = subprocess.run(
        [
            sys.executable,
            os.path.join(REPO, "tests", "runtime", "fresh_process_check.py"),
            artifact_dir,
            str(d / "in.npz"),
            str(d / "out.npz"),
            str(d / "report.json"),
        ],
        capture_output=True,
        text=True,
        env=env,
        timeout=300,
    )
    assert proc.returncode == 0, f"fresh-process check failed:\n{proc.stdout}\n{proc.stderr}"
    with np.load(d / "out.npz") as f:
        outputs = {k: f[k] for k in f.files}
    with open(d / "report.json") as f:
        report = json.load(f)
    return inputs, outputs, report
