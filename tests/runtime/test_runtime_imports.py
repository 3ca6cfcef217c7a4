"""The runtime's import graph holds jax, numpy, msgpack and the stdlib only (checked in a fresh process)."""


def test_runtime_runs_with_training_packages_blocked(fresh_process_run):
    _, outputs, report = fresh_process_run
    assert report["blocker_works"], "the import blocker did not block flax: the test would prove nothing"
    assert report["offending_modules"] == []
    assert report["health"] == "ok"
    assert outputs["b1.actions"].shape == (1, 15, 8) and outputs["b3.action"].shape == (3, 8)


def test_package_init_stays_import_light():
    import subprocess
    import sys

    code = ("import sys, unitac_jax, unitac_jax.schema; "
            "heavy = [m for m in ('jax', 'flax', 'mujoco', 'mcap', 'optax') if m in sys.modules]; "
            "assert not heavy, heavy")
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60)
