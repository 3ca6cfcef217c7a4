"""The dagger stage on a micro config: a round's aggregated data are student-visited states with expert labels,
and a run killed between rounds resumes to the data and params of an uninterrupted one.

One module-scoped run: synth, stage 1 and the dagger stage uninterrupted (run a), its directory copied as a
process killed at the start of round 1 would leave it (run b), and b resumed. The rollout program is built with its plan-boundary
states kept (`keep_states`), so the test calls the expert on exactly the states the round visited.
"""

import json
import os
import shutil

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from unitac_jax import config as config_lib
from unitac_jax.training.config import get_preset

MICRO = [
    "--data.tasks=insert_usb",
    "--data.episodes_per_task=2",
    "--data.recovery_episodes_per_task=1",
    "--data.episode_steps=30",
    "--data.keep_failed_episodes=true",
    "--data.image_hw=16,16",
    "--data.tactile_hw=8,8",
    "--stage1.steps=2",
    "--stage1.batch_size=4",
    "--stage1.log_every=1",
    "--dagger.rounds=2",
    "--dagger.episodes=2",
    "--dagger.steps=2",
    "--dagger.log_every=1",
    "--dagger.checkpoint_every=1",
    "--eval.num_flow_steps=1",
    "--progress=false",
]


@pytest.fixture(scope="module")
def runs(tmp_path_factory, micro_data_cache):
    from unitac_jax.pipeline import dagger
    from unitac_jax.pipeline.run import run_pipeline

    built = []
    make = dagger.make_dagger_rollout

    def keeping_states(*args, **kwargs):
        fn = make(*args, **dict(kwargs, keep_states=True))
        built.append(fn)
        return fn

    mp = pytest.MonkeyPatch()
    mp.setattr(dagger, "make_dagger_rollout", keeping_states)
    base = tmp_path_factory.mktemp("dagger")
    cfg_of = lambda d: config_lib.apply_overrides(
        get_preset("quickstart"), MICRO + [micro_data_cache, f"--run_dir={d}"]
    )
    rollout_round = dagger.rollout_round

    def snapshot_at_round_1(ctx, r, params, programs=None):
        # Run b is run a as a process killed here would leave it: round 0 finished, round 1 not begun.
        if r == 1 and not (base / "b").exists():
            shutil.copytree(base / "a", base / "b")
        return rollout_round(ctx, r, params, programs)

    mp.setattr(dagger, "rollout_round", snapshot_at_round_1)
    full = config_lib.apply_overrides(cfg_of(base / "a"), ["--stages=synth,stage1,dagger"])
    results = run_pipeline(full)
    mp.setattr(dagger, "rollout_round", rollout_round)
    assert not os.path.exists(base / "b" / "stages" / "dagger.json")
    cfg_b = config_lib.apply_overrides(cfg_of(base / "b"), ["--stages=synth,stage1,dagger"])
    round0 = os.path.getmtime(base / "b" / "dagger" / "round_0.done.json")
    resumed = run_pipeline(cfg_b, resume=True)
    mp.undo()
    return {
        "a": str(base / "a"),
        "b": str(base / "b"),
        "cfg": full,
        "results": results,
        "resumed": resumed,
        "round0_mtime": round0,
        # the newest build of the rollout program (every build here is one program: one config, states kept),
        # compiled after the last in-memory cache clear (tests/pipeline/conftest.py), so calling it compiles nothing
        "fn": built[-1],
    }


def _round_episodes(run_dir, r):
    from unitac_jax.data.mcap import Dataset

    return list(Dataset(os.path.join(run_dir, "dagger", f"round_{r}")).iter_episodes())


def test_a_round_holds_student_visited_states_with_expert_labels(runs):
    from unitac_jax.data.experts import make_expert
    from unitac_jax.pipeline import dagger
    from unitac_jax.pipeline.context import StageContext, model_param_target
    from unitac_jax.pipeline.run import Run
    from unitac_jax.pipeline.task_setup import task_env, task_experts
    from unitac_jax.sim import make_env

    cfg, run_dir = runs["cfg"], runs["a"]
    summary = runs["results"]["dagger"]
    assert [s["round"] for s in summary["rounds"]] == [0, 1]
    assert [s["beta"] for s in summary["rounds"]] == [0.5, 0.25]
    assert summary["backbone"] == "dagger_r1" and os.path.exists(summary["plot"])
    eps = _round_episodes(run_dir, 0)
    steps = 17  # the model's action horizon: one chunk of expert actions per relabelled state
    assert len(eps) == 2 * 2  # 2 rollouts x 2 plan boundaries (30 steps, chunks of 15)
    for ep, meta in eps:
        assert ep.action.shape == (steps, 8)
        assert meta.extra["source"] == "dagger" and meta.extra["dagger_round"] == "0"
        assert meta.extra["dagger_controller"] in ("student", "expert") and float(meta.extra["dagger_beta"]) == 0.5
    # the synth stage's mix: one of the two rollouts is pushed
    assert sorted({m.perturbation_profile for _, m in eps}) == ["clean", "default"]
    # the dataset every later stage loads holds the synthesised episodes and both rounds
    ctx = StageContext(run=Run(cfg, resume=True), cfg=cfg, resume=True)
    _, _, clean, metas = ctx.load_data()
    assert len(metas) == 3 + 2 * 4 and sum(m.extra.get("source") == "dagger" for m in metas) == 8

    # the round's program again, on round 0's student and key, its plan-boundary states kept
    mcfg = ctx.model_config()
    params = ctx.stage_params("stage1", model_param_target(mcfg))
    profiles, profile_index = dagger.profile_mix(cfg, 2)
    key = dagger.round_key(cfg.seed, 0, 0)
    run = lambda b: jax.device_get(runs["fn"](params, key, jnp.asarray(profile_index), jnp.float32(b)))
    out = run(0.5)
    for (ep, meta), (i, k) in zip(eps, [(i, k) for i in range(2) for k in range(2)]):  # what was written
        np.testing.assert_array_equal(ep.action, out["rows"].action[i, k])
        np.testing.assert_array_equal(ep.proprio, out["rows"].proprio[i, k])
        assert meta.extra["dagger_controller"] == ("expert" if out["by_expert"][i, k] else "student")
    # a label is the expert's action at that state: a direct call on the visited state
    env = task_env(make_env, cfg.data, "insert_usb")
    expert = task_experts(cfg.data, "insert_usb", env, make_expert)[0]
    direct = jax.jit(jax.vmap(lambda s: expert.act(expert.init(s), s)[1]))
    states = out["states"]  # [chunks, E]
    for k in range(2):
        s_k = jax.tree.map(lambda x: x[k], states)
        np.testing.assert_allclose(np.asarray(direct(s_k)), out["rows"].action[:, k, 0], rtol=0, atol=1e-5)
        np.testing.assert_array_equal(np.asarray(s_k.obs["proprio"]), out["rows"].proprio[:, k, 0])
    # the visited states are the student's where the student drove (beta 0) and the expert's where it did (1)
    alone, expert_driven = run(0.0), run(1.0)
    assert not alone["by_expert"].any() and expert_driven["by_expert"].all()
    after = lambda o: o["rows"].proprio[:, 1, 0]  # the second plan boundary
    expert_path = lambda o: o["rows"].proprio[:, 0, 15]  # the expert's continuation after one chunk
    np.testing.assert_array_equal(after(expert_driven), expert_path(expert_driven))
    assert np.all(np.abs(after(alone) - expert_path(alone)).max(axis=-1) > 1e-4)  # the student went elsewhere


def test_resume_between_rounds_gives_the_uninterrupted_data_and_params(runs, capsys):
    from unitac_jax.training.checkpoint import Checkpointer

    a, b = runs["a"], runs["b"]
    # round 0 was not redone on resume
    assert os.path.getmtime(os.path.join(b, "dagger", "round_0.done.json")) == runs["round0_mtime"]
    for r in (0, 1):
        ea, eb = _round_episodes(a, r), _round_episodes(b, r)
        assert len(ea) == len(eb) == 4
        for (x, mx), (y, my) in zip(ea, eb):
            for leaf_x, leaf_y in zip(jax.tree.leaves(x), jax.tree.leaves(y)):
                np.testing.assert_array_equal(leaf_x, leaf_y)
            assert mx.extra == my.extra
        with (
            open(os.path.join(a, "dagger", f"round_{r}.done.json")) as f,
            open(os.path.join(b, "dagger", f"round_{r}.done.json")) as g,
        ):
            sa, sb = json.load(f), json.load(g)
        assert sa["rollouts"] == sb["rollouts"] and sa["fine_tune"] == sb["fine_tune"]
    # the final backbone, bit for bit
    from unitac_jax.pipeline.context import StageContext, model_param_target
    from unitac_jax.pipeline.run import Run

    cfg = runs["cfg"]
    target = model_param_target(StageContext(run=Run(cfg, resume=True), cfg=cfg, resume=True).model_config())
    pa = Checkpointer(os.path.join(a, "checkpoints", "dagger_r1")).restore_params(target)
    pb = Checkpointer(os.path.join(b, "checkpoints", "dagger_r1")).restore_params(target)
    for x, y in zip(jax.tree.leaves(pa), jax.tree.leaves(pb)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    assert runs["resumed"]["dagger"]["rounds"] == runs["results"]["dagger"]["rounds"]
