"""The runtime's import graph holds jax, numpy, msgpack, flatbuffers and the stdlib only (checked in a fresh
process in which every other installed distribution is refused), and the documented robot-side install is
the `runtime` extra's list."""

import os
import re

from . import runtime_requirements

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def test_runtime_runs_with_only_the_runtime_extras_distributions(fresh_process_run):
    _, outputs, report = fresh_process_run
    assert report["blocker_works"], "the import blocker did not block flax: the test would prove nothing"
    assert report["offending_modules"] == []
    assert report["health"] == "ok"
    assert outputs["b1.actions"].shape == (1, 15, 8) and outputs["b3.action"].shape == (3, 8)
    # What the runtime imported beyond the stdlib: the extra's packages (and jax's own requirements), nothing
    # training-side; the blocker refused the rest, so an unlisted need would have failed the run above.
    assert {"jax", "numpy", "msgpack", "flatbuffers"} <= set(report["third_party_modules"])
    assert not {"flax", "optax", "orbax", "mujoco", "mcap", "zstandard", "etils"} & set(report["third_party_modules"])


def test_the_documented_robot_side_install_is_the_runtime_extras_list():
    with open(os.path.join(REPO, "docs", "RUNTIME.md")) as f:
        text = f.read()
    m = re.search(r"^pip install --no-deps unitac_jax.*\n^pip install (.+)$", text, re.M)
    assert m, "docs/RUNTIME.md lacks the robot-side install (pip install --no-deps unitac_jax, then the list)"
    documented = re.findall(r'"([^"]+)"', m.group(1))
    assert documented == runtime_requirements()


def test_package_init_stays_import_light():
    import subprocess
    import sys

    code = (
        "import sys, unitac_jax, unitac_jax.schema; "
        "heavy = [m for m in ('jax', 'flax', 'mujoco', 'mcap', 'optax') if m in sys.modules]; "
        "assert not heavy, heavy"
    )
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60)
