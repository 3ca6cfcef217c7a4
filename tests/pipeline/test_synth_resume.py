"""The synth stage resumes per task: a run killed after its first task keeps that task's episodes (in the
MCAP dataset, or in `synth/<task>.npz` without MCAP), synthesises only the rest on `--resume`, and ends with
the same data as an uninterrupted run. A killed MCAP write's leftover files are removed.

The expert program is replaced by a deterministic stand-in (random episodes in the episode layout, seeded by
the task's key) so that this tests the stage's bookkeeping in seconds; the real program's determinism and
the whole pipeline on the real scene are covered by tests/data and test_pipeline_e2e.py.
"""

import dataclasses
import os

import jax
import numpy as np
import pytest

from unitac_jax import config as config_lib
from unitac_jax.data import episode as episode_lib
from unitac_jax.data.synth import SynthOutput
from unitac_jax.pipeline import synthesis
from unitac_jax.pipeline.context import StageContext
from unitac_jax.pipeline.run import Run
from unitac_jax.schema import ObsSpec
from unitac_jax.training.config import get_preset

SPEC = ObsSpec(image_hw=(8, 8), tactile_hw=(8, 8))
TASKS = ("insert_usb", "wipe_board")


class _FakeProgram:
    steps = 12

    def __init__(self, num_episodes, calls):
        self.num_episodes, self.calls = num_episodes, calls

    def __call__(self, key, first_index, profile_index):
        seed = int(jax.random.randint(key, (), 0, 2**30))
        self.calls.append(seed)
        if os.environ.get("_FAKE_SYNTH_KILL") == str(len(self.calls)):
            raise KeyboardInterrupt("killed")
        rng = np.random.default_rng(seed)
        eps = [episode_lib.random_episode(rng, self.steps, SPEC) for _ in range(self.num_episodes)]
        batch = episode_lib.stack_episodes(eps)
        n = self.num_episodes
        success = np.arange(n) % 3 != 2  # a failed expert episode is dropped
        return SynthOutput(
            batch=batch, success=success, ever_success=success, episode_index=np.arange(n, dtype=np.int32)
        )


class _FakeEnv:
    def __init__(self, task):
        from unitac_jax.sim.tasks import REGISTRY

        self.task = REGISTRY[task]
        self.obs_spec = SPEC


@pytest.fixture
def fake_synth(monkeypatch):
    calls = []
    monkeypatch.setattr(
        synthesis, "synth_program", lambda env, expert, n, profiles, exploration, executor=None: _FakeProgram(n, calls)
    )
    import unitac_jax.data.experts as experts
    import unitac_jax.data.synth as synth
    import unitac_jax.sim as sim

    monkeypatch.setattr(sim, "make_env", lambda task, **kw: _FakeEnv(task))
    monkeypatch.setattr(experts, "make_expert", lambda task, env: None)
    monkeypatch.setattr(synth, "to_host", lambda out: out)
    return calls


def _ctx(run_dir, write_mcap, resume):
    cfg = config_lib.apply_overrides(
        get_preset("quickstart"),
        [
            f"--run_dir={run_dir}",
            f"--data.tasks={','.join(TASKS)}",
            "--data.episodes_per_task=4",
            "--data.recovery_episodes_per_task=2",
            f"--data.write_mcap={str(write_mcap).lower()}",
            "--data.image_hw=8,8",
            "--data.tactile_hw=8,8",
            "--progress=false",
        ],
    )
    return StageContext(run=Run(cfg, resume), cfg=cfg, resume=resume)


def _same_data(a, b):
    (ba, ta, ca, ma), (bb, tb, cb, mb) = a, b
    np.testing.assert_array_equal(ta, tb)
    np.testing.assert_array_equal(ca, cb)
    assert [dataclasses.replace(m, extra={}) for m in ma] == [dataclasses.replace(m, extra={}) for m in mb]
    np.testing.assert_array_equal(ba.length, bb.length)
    for (path, x), (_, y) in zip(episode_lib.iter_fields(ba.episodes), episode_lib.iter_fields(bb.episodes)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y), err_msg=path)


@pytest.mark.parametrize("write_mcap", [False, True])
def test_killed_synth_resumes_at_the_next_task_with_identical_data(tmp_path, fake_synth, monkeypatch, write_mcap):
    ref = _ctx(tmp_path / "ref", write_mcap, resume=False)
    synthesis.run_synth(ref)
    ref_seeds = list(fake_synth)
    assert len(ref_seeds) == 2

    fake_synth.clear()
    monkeypatch.setenv("_FAKE_SYNTH_KILL", "2")  # killed while synthesising the second task
    killed = _ctx(tmp_path / "run", write_mcap, resume=False)
    with pytest.raises(KeyboardInterrupt):
        synthesis.run_synth(killed)
    run_dir = tmp_path / "run"
    assert (run_dir / "synth" / f"{TASKS[0]}.json").exists()
    assert not (run_dir / "synth" / f"{TASKS[1]}.json").exists()
    if write_mcap:  # a file a killed write of the second task left behind, not in the index
        (run_dir / "data" / "episode_999999.mcap").write_bytes(b"truncated")

    fake_synth.clear()
    monkeypatch.delenv("_FAKE_SYNTH_KILL")
    resumed = _ctx(run_dir, write_mcap, resume=True)
    summary = synthesis.run_synth(resumed)
    assert fake_synth == ref_seeds[1:]  # only the second task was synthesised again
    assert summary["tasks"][TASKS[0]]["resumed"] is True
    _same_data(resumed.data, ref.data)
    if write_mcap:
        assert not (run_dir / "data" / "episode_999999.mcap").exists()
        assert len(list((run_dir / "data").glob("*.mcap"))) == len(ref.data[3])

    # A later stage of the resumed run (fresh process: nothing in memory) reads the same episodes.
    later = _ctx(run_dir, write_mcap, resume=True)
    _same_data(later.load_data(), ref.data)


def test_a_fresh_run_does_not_inherit_an_interrupted_runs_episodes(tmp_path, fake_synth, monkeypatch):
    monkeypatch.setenv("_FAKE_SYNTH_KILL", "2")
    with pytest.raises(KeyboardInterrupt):
        synthesis.run_synth(_ctx(tmp_path / "run", False, resume=False))
    fake_synth.clear()
    monkeypatch.delenv("_FAKE_SYNTH_KILL")
    synthesis.run_synth(_ctx(tmp_path / "run", False, resume=False))
    assert len(fake_synth) == 2  # both tasks synthesised again


def test_a_damaged_task_file_names_itself_and_the_fix(tmp_path, fake_synth):
    synthesis.run_synth(_ctx(tmp_path / "run", False, resume=False))
    (tmp_path / "run" / "synth" / f"{TASKS[1]}.npz").write_bytes(b"not an npz")
    with pytest.raises(RuntimeError, match=rf"{TASKS[1]}\.npz.*delete it"):
        _ctx(tmp_path / "run", False, resume=True).load_data()
