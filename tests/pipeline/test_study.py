"""The study CLI on a micro config: two variants × two seeds end to end (data once per seed, one report with the
seed-level comparison), and a study interrupted twice (after a cell, then inside a cell's evaluation) resumes
without recomputing anything that had finished."""

import json
import os

import numpy as np
import pytest

from unitac_jax.config import ConfigError
from unitac_jax.pipeline import study

MICRO = (
    "--data.tasks=insert_usb",
    "--data.episodes_per_task=2",
    "--data.recovery_episodes_per_task=1",
    "--data.episode_steps=30",  # test_dagger's data config: one synthesis program for both files
    # Both training seeds on seed 0's demonstrations: the evaluation program holds the data's norm stats, so on
    # one dataset a cell's second seed reads its evaluation program from the XLA cache.
    "--data.seed=0",
    "--data.keep_failed_episodes=true",
    "--data.image_hw=16,16",
    "--data.tactile_hw=8,8",
    "--stages=stage1,eval",
    "--stage1.steps=2",
    "--stage1.batch_size=2",
    "--stage1.log_every=1",
    "--eval.episodes_per_task=3",
    "--eval.num_flow_steps=2",
    "--eval.trace_episodes=0",
    "--eval.video_episodes=1",
    "--progress=false",
)


def _spec(out, **kw):
    return study.StudySpec(
        **{
            "kind": "custom",
            "config": "quickstart",
            "seeds": (0, 1),
            "out": str(out),
            "variants": ("vision_only", "tacvla"),
            "overrides": MICRO,
            **kw,
        }
    )


def _mtime(path):
    return os.stat(path).st_mtime_ns


def test_plans_name_the_paper_tables_and_refuse_what_the_study_sets(tmp_path):
    cells, ref = study.plan_cells(_spec(tmp_path, kind="baselines", variants=()))
    assert [c.name for c in cells][-1] == "unitac_dagger" and ref == "unitac"
    dagger = cells[-1]
    assert dagger.no_touch and dagger.model == "unitac" and dagger.variant == "unitac"  # evaluated, not trained
    cells, ref = study.plan_cells(_spec(tmp_path, kind="ladder", variants=()))
    assert [c.name for c in cells][:2] == ["abl_tactile_only", "abl_queries"] and ref == "abl_full"
    cells, ref = study.plan_cells(_spec(tmp_path, kind="horizon", variants=(), horizons=(4, 12, 20)))
    assert [c.overrides for c in cells] == [(f"--model.tactile_horizon={k}",) for k in (4, 12, 20)]
    assert ref == "unitac_K12"
    with pytest.raises(ConfigError, match="the study sets it"):
        _spec(tmp_path, overrides=("--seed=3",))
    with pytest.raises(ConfigError, match="(?i)did you mean 'tacvla'"):
        study.plan_cells(_spec(tmp_path, variants=("vision_only", "tacvl")))


def test_the_no_touch_switch_gets_its_own_results_folder_and_is_free_on_resume():
    from unitac_jax import config as config_lib
    from unitac_jax.pipeline.evaluate import eval_marker
    from unitac_jax.pipeline.run import _FREE_ON_RESUME
    from unitac_jax.training.config import get_preset

    cfg = config_lib.apply_overrides(get_preset("quickstart"), ["--eval.drop_tactile=true"])
    assert eval_marker(cfg, "/nonexistent") == "eval_notouch"
    stage1 = config_lib.apply_overrides(cfg, ["--eval.stage=stage1"])
    assert eval_marker(stage1, "/nonexistent") == "eval_stage1_notouch"
    assert "eval.drop_tactile" in _FREE_ON_RESUME


def test_a_tiny_study_runs_end_to_end_and_resumes_without_recomputing(tmp_path, monkeypatch, micro_data_cache):
    from unitac_jax.pipeline import evaluate

    overrides = MICRO + (micro_data_cache,)
    spec = _spec(tmp_path / "study", overrides=overrides)
    logs = []
    # 1. stopped after its first cell, as a session that ran out of time
    study.run_study(spec, max_cells=1, log=logs.append)
    first = study.cell_path(spec, study.Cell("vision_only", "vision_only"), 0)
    assert os.path.exists(first)
    data0 = os.path.join(spec.out, "data", "seed0")
    synth_marker = os.path.join(data0, "stages", "synth.json")
    marks = {first: _mtime(first), synth_marker: _mtime(synth_marker)}
    assert not os.path.exists(os.path.join(spec.out, "data", "seed1"))  # a seed's data is made when it is reached

    # 2. killed inside the second cell's evaluation, after its training finished
    real_eval = evaluate.run_eval

    def killed(ctx):
        raise KeyboardInterrupt

    monkeypatch.setattr(evaluate, "run_eval", killed)
    with pytest.raises(KeyboardInterrupt):
        study.run_study(spec, log=logs.append)
    tacvla0 = os.path.join(spec.out, "runs", "tacvla", "seed0")
    stage1_marker = os.path.join(tacvla0, "stages", "stage1.json")
    marks[stage1_marker] = _mtime(stage1_marker)
    assert not os.path.exists(study.cell_path(spec, study.Cell("tacvla", "tacvla"), 0))

    # 3. rerun: the finished cell, the data and the finished training stage are not recomputed
    monkeypatch.setattr(evaluate, "run_eval", real_eval)
    logs.clear()
    report = study.run_study(spec, log=logs.append)
    assert {p: _mtime(p) for p in marks} == marks
    assert any("vision_only seed 0: finished earlier" in line for line in logs)
    # every variant of a seed read that seed's one dataset
    for v in ("vision_only", "tacvla"):
        for s in (0, 1):
            with open(os.path.join(spec.out, "runs", v, f"seed{s}", "config.json")) as f:
                data = json.load(f)["data"]
            assert data["source"] == "mcap" and data["mcap_dir"] == os.path.join(spec.out, "data", f"seed{s}", "data")
    assert sorted(os.listdir(os.path.join(spec.out, "data"))) == ["seed0", "seed1"]
    # both seeds pin one data seed, so seed 1's synthesis read seed 0's episodes from the dataset cache
    with open(os.path.join(spec.out, "data", "seed1", "stages", "synth.json")) as f:
        assert json.load(f)["cache"]["hits"] == 1

    assert report["finished_cells"] == report["expected_cells"] == 4
    rows = {(e["policy"], e["condition"]): e for e in report["table"]}
    assert set(rows) == {(v, c) for v in ("vision_only", "tacvla") for c in ("clean", "default")}
    for (policy, condition), e in rows.items():
        assert e["seeds"] == [0, 1] and e["scenes_per_seed"] == [3] and e["episodes"] == 6
        assert 0.0 <= e["ci95_low"] <= e["success_rate"] <= e["ci95_high"] <= 1.0
        if policy == "tacvla":
            cmp = e["vs_reference"]
            assert cmp["reference"] == "vision_only" and cmp["seed_level"]["seeds"] == 2
            assert len(cmp["mcnemar_per_seed"]) == 2
            # the comparison reads the cells' per-scene successes, seed by seed
            a = np.stack([_scenes(spec, "tacvla", s, condition) for s in (0, 1)])
            b = np.stack([_scenes(spec, "vision_only", s, condition) for s in (0, 1)])
            np.testing.assert_allclose(cmp["seed_level"]["per_seed_diff"], a.mean(1) - b.mean(1))
        else:
            assert "vs_reference" not in e
    # rollout videos of the first episode of each condition, every third control step a frame
    from PIL import Image

    videos = os.path.join(spec.out, "runs", "tacvla", "seed1", "eval", "videos")
    gifs = sorted(os.listdir(videos))
    assert [g.split("_ep0_")[0] for g in gifs] == ["insert_usb_clean", "insert_usb_default"]
    for g in gifs:
        with Image.open(os.path.join(videos, g)) as gif:
            assert gif.n_frames == 10  # 30 control steps
    with open(os.path.join(spec.out, "report.md")) as f:
        md = f.read()
    assert "| insert_usb | clean | tacvla | 2 × 3 |" in md and "(n = 2 × 3)" in md
    with open(os.path.join(spec.out, "report.png"), "rb") as f:
        assert f.read(8) == b"\x89PNG\r\n\x1a\n"
    # a rerun of a finished study runs nothing and refuses another config for the same directory
    logs.clear()
    study.run_study(spec, log=logs.append)
    assert sum("finished earlier" in line for line in logs) == 4
    with pytest.raises(ConfigError, match="other overrides"):
        study.run_study(_spec(spec.out, overrides=overrides + ("--stage1.steps=3",)))


def _scenes(spec, cell, seed, condition):
    with open(study.cell_path(spec, study.Cell(cell, cell), seed)) as f:
        rows = json.load(f)["rows"]
    return np.asarray(next(r for r in rows if r["condition"] == condition)["episode_success"], float)
