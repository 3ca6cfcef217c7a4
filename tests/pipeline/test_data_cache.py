"""The dataset cache (--data.cache_dir): a second run of the same data config synthesises nothing and trains
on the first run's episodes; a changed data config synthesises anew; an entry whose content disagrees with
its recorded key is refused, never used; an interrupted synthesis leaves no entry.

The expert program is the deterministic stand-in of test_synth_resume.py (random episodes in the episode
layout, seeded by the task's key), so these test the cache's bookkeeping in seconds."""

import json

import pytest

from tests.pipeline.test_synth_resume import TASKS, _same_data, fake_synth  # noqa: F401 (a fixture)
from unitac_jax import config as config_lib
from unitac_jax.pipeline import data_cache, synthesis
from unitac_jax.pipeline.context import StageContext
from unitac_jax.pipeline.run import Run
from unitac_jax.training.config import get_preset


@pytest.fixture
def programs(fake_synth):  # noqa: F811 (the imported fixture, by name)
    """The seeds of every synthesis program call (one per task synthesised)."""
    return fake_synth


def _ctx(run_dir, cache_dir, *overrides, write_mcap=False):
    cfg = config_lib.apply_overrides(
        get_preset("quickstart"),
        [
            f"--run_dir={run_dir}",
            f"--data.cache_dir={cache_dir}",
            f"--data.tasks={','.join(TASKS)}",
            "--data.episodes_per_task=4",
            "--data.recovery_episodes_per_task=2",
            f"--data.write_mcap={str(write_mcap).lower()}",
            "--data.image_hw=8,8",
            "--data.tactile_hw=8,8",
            "--progress=false",
            *overrides,
        ],
    )
    return StageContext(run=Run(cfg, resume=False), cfg=cfg, resume=False)


@pytest.mark.parametrize("write_mcap", [False, True])
def test_second_run_of_the_same_data_config_synthesises_nothing(tmp_path, programs, write_mcap):
    cache = tmp_path / "cache"
    first = _ctx(tmp_path / "a", cache, write_mcap=write_mcap)
    s1 = synthesis.run_synth(first)
    assert len(programs) == len(TASKS)
    assert s1["cache"]["misses"] == len(TASKS) and s1["cache"]["hits"] == 0

    programs.clear()
    # Another variant of the study: the model differs, the data config does not.
    second = _ctx(tmp_path / "b", cache, "--model.variant=vision_only", write_mcap=write_mcap)
    s2 = synthesis.run_synth(second)
    assert programs == []  # the synthesis program was never called
    assert s2["cache"]["hits"] == len(TASKS) and s2["cache"]["misses"] == 0
    for task in TASKS:
        assert s2["tasks"][task]["cache"] == dict(s1["tasks"][task]["cache"], hit=True)
    _same_data(first.data, second.data)
    # The run's own records read back the same episodes (a later stage of the second run, or its resume).
    second.data = None
    _same_data(first.data, second.load_data())
    if write_mcap:
        from unitac_jax.data.mcap import Dataset

        assert len(Dataset(tmp_path / "b" / "data").entries) == len(first.data[3])


def test_a_changed_data_config_synthesises_anew(tmp_path, programs):
    cache = tmp_path / "cache"
    synthesis.run_synth(_ctx(tmp_path / "a", cache))
    programs.clear()
    s = synthesis.run_synth(_ctx(tmp_path / "b", cache, "--data.episodes_per_task=5"))
    assert len(programs) == len(TASKS) and s["cache"]["misses"] == len(TASKS)
    programs.clear()
    # A per-task option changes the key of its own task only.
    s = synthesis.run_synth(_ctx(tmp_path / "c", cache, f"--data.task_params.{TASKS[1]}.socket_yaw_range=0"))
    assert len(programs) == 1
    assert s["tasks"][TASKS[0]]["cache"]["hit"] and not s["tasks"][TASKS[1]]["cache"]["hit"]
    programs.clear()
    s = synthesis.run_synth(_ctx(tmp_path / "d", cache, "--seed=1"))
    assert len(programs) == len(TASKS)


def test_training_seeds_share_the_demonstrations_of_one_data_seed(tmp_path, programs):
    cache = tmp_path / "cache"
    first = _ctx(tmp_path / "a", cache, "--seed=0")
    synthesis.run_synth(first)
    programs.clear()
    other_seed = _ctx(tmp_path / "b", cache, "--seed=1", "--data.seed=0")
    s = synthesis.run_synth(other_seed)
    assert programs == [] and s["cache"]["hits"] == len(TASKS)
    _same_data(first.data, other_seed.data)


def test_a_changed_simulator_source_changes_the_key(tmp_path, monkeypatch):
    cfg = get_preset("quickstart").data
    code = data_cache.code_version()
    k = data_cache.key_of(data_cache.key_material(cfg, "insert_usb", 0, 0, code))
    other = dict(code, source="0" * 64)
    assert data_cache.key_of(data_cache.key_material(cfg, "insert_usb", 0, 0, other)) != k
    assert data_cache.key_of(data_cache.key_material(cfg, "insert_usb", 1, 0, code)) != k  # its place in tasks
    # how the run keeps its data is not part of the key
    import dataclasses

    kept = dataclasses.replace(cfg, write_mcap=False, cache_dir="/elsewhere")
    assert data_cache.key_of(data_cache.key_material(kept, "insert_usb", 0, 0, code)) == k


@pytest.mark.parametrize("tamper", ["episodes", "key", "renamed"])
def test_a_tampered_entry_is_refused(tmp_path, programs, tamper):
    cache = tmp_path / "cache"
    s = synthesis.run_synth(_ctx(tmp_path / "a", cache))
    entry = cache / s["tasks"][TASKS[0]]["cache"]["key"]
    if tamper == "episodes":  # the episodes changed under the key
        path = entry / data_cache.EPISODES_FILE
        blob = bytearray(path.read_bytes())
        blob[len(blob) // 2] ^= 0xFF
        path.unlink()  # the run's synth/<task>.npz is a hard link of it: leave that one alone
        path.write_bytes(bytes(blob))
    elif tamper == "key":  # the recorded material edited (e.g. by hand, to claim another code version)
        key = json.loads((entry / data_cache.KEY_FILE).read_text())
        key["material"]["seed"] = 7
        (entry / data_cache.KEY_FILE).write_text(json.dumps(key))
    else:  # another task's entry copied under this key
        import shutil

        shutil.rmtree(entry)
        shutil.copytree(cache / s["tasks"][TASKS[1]]["cache"]["key"], entry)
    programs.clear()
    with pytest.raises(data_cache.CacheError, match=str(entry)):
        synthesis.run_synth(_ctx(tmp_path / "b", cache))
    assert programs == []  # refused before anything ran


def test_an_interrupted_synthesis_leaves_no_entry(tmp_path, programs, monkeypatch):
    cache = tmp_path / "cache"
    save = synthesis.records.save_task_npz

    def killed_on_the_second_write(path, batch):
        save(path, batch)  # the episodes are on disk, the entry is not complete yet
        if "cache" in str(path) and len(programs) == 2:
            raise KeyboardInterrupt("killed")

    monkeypatch.setattr(synthesis.records, "save_task_npz", killed_on_the_second_write)
    with pytest.raises(KeyboardInterrupt):
        synthesis.run_synth(_ctx(tmp_path / "a", cache))
    entries = list(cache.iterdir())
    assert [p.is_dir() for p in entries].count(True) == 1  # the first task's, complete; no temporary left
    assert all(not p.name.startswith(".") for p in entries)
    monkeypatch.setattr(synthesis.records, "save_task_npz", save)
    programs.clear()
    s = synthesis.run_synth(_ctx(tmp_path / "b", cache))
    assert len(programs) == 1 and s["cache"]["hits"] == 1 and s["cache"]["misses"] == 1


def test_a_hit_writes_the_mcap_an_entry_without_it_lacks(tmp_path, programs):
    from unitac_jax.data.mcap import Dataset

    cache = tmp_path / "cache"
    first = _ctx(tmp_path / "a", cache, write_mcap=False)
    synthesis.run_synth(first)
    programs.clear()
    second = _ctx(tmp_path / "b", cache, write_mcap=True)
    s = synthesis.run_synth(second)
    assert programs == [] and s["cache"]["hits"] == len(TASKS)
    ds = Dataset(tmp_path / "b" / "data")
    assert [e.task for e in ds.entries] == [m.task for m in first.data[3]]
