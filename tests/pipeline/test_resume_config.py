"""Resuming a run compares its saved config.json with the new one: fields added to the config since the run
was made (absent from its file) count as their defaults; real changes and removed fields are named."""

import json
import os

import pytest

from unitac_jax import config as config_lib
from unitac_jax.pipeline.run import PipelineError, Run
from unitac_jax.training.config import get_preset


def _saved(run_dir, cfg, drop=(), add=None):
    d = config_lib.to_dict(cfg)
    for section, key in drop:
        del d[section][key]
    if add:
        d.update(add)
    os.makedirs(run_dir, exist_ok=True)
    with open(os.path.join(run_dir, "config.json"), "w") as f:
        json.dump(d, f, default=str)


def test_a_run_saved_before_a_field_existed_resumes_and_a_real_change_is_named(tmp_path):
    cfg = config_lib.apply_overrides(get_preset("quickstart"), [f"--run_dir={tmp_path / 'run'}"])
    # written by code that had no early_episodes and no eval.stage: the defaults are what that code did
    _saved(cfg.run_dir, cfg, drop=[("stage1", "early_episodes"), ("stage2", "early_episodes"), ("eval", "stage")])
    Run(cfg, resume=True)
    _saved(cfg.run_dir, cfg, drop=[("stage1", "early_episodes")])
    changed = config_lib.apply_overrides(cfg, ["--stage1.early_episodes=retried"])
    with pytest.raises(PipelineError, match=r"different config \(stage1.early_episodes\)"):
        Run(changed, resume=True)
    # a field the config no longer has is a difference too
    _saved(cfg.run_dir, cfg, add={"retired_field": 3})
    with pytest.raises(PipelineError, match="retired_field"):
        Run(cfg, resume=True)
    # and eval.stage is free to change on a resume (it picks the checkpoint an evaluation reads)
    _saved(cfg.run_dir, cfg)
    Run(config_lib.apply_overrides(cfg, ["--eval.stage=stage1"]), resume=True)


def test_eval_flow_steps_is_free_on_resume_and_a_reevaluation_gets_its_own_results_folder(tmp_path):
    from unitac_jax.pipeline.evaluate import eval_marker
    from unitac_jax.pipeline.run import write_json

    cfg = config_lib.apply_overrides(get_preset("quickstart"), [f"--run_dir={tmp_path / 'run'}"])
    _saved(cfg.run_dir, cfg)
    fewer = config_lib.apply_overrides(cfg, ["--eval.num_flow_steps=5", "--eval.stage=stage2"])
    Run(fewer, resume=True)  # no "different config"
    over = lambda *o: config_lib.apply_overrides(cfg, list(o))
    run = cfg.run_dir
    # a run's own evaluation is eval/ whatever its step count
    assert [eval_marker(c, run) for c in (cfg, over("--eval.num_flow_steps=2"), over("--eval.stage=stage1"))] == [
        "eval",
        "eval",
        "eval_stage1",
    ]
    # once eval/ holds one (its marker records the count; an older marker without it counts as 10), another
    # count goes beside it, the same count is that evaluation
    write_json(os.path.join(run, "stages", "eval.json"), {"results": "x"})
    write_json(os.path.join(run, "stages", "eval_stage2.json"), {"results": "x", "num_flow_steps": 3})
    assert [
        eval_marker(c, run)
        for c in (cfg, over("--eval.num_flow_steps=5"), fewer, over("--eval.stage=stage2", "--eval.num_flow_steps=3"))
    ] == ["eval", "eval_flow5", "eval_stage2_flow5", "eval_stage2"]
    # other eval fields still count as a change of the run (they would overwrite eval/ with other numbers)
    _saved(cfg.run_dir, cfg)
    with pytest.raises(PipelineError, match=r"different config \(eval.episodes_per_task\)"):
        Run(config_lib.apply_overrides(cfg, ["--eval.episodes_per_task=3"]), resume=True)
    with pytest.raises(ValueError, match="--eval.num_flow_steps=0: must be >= 1"):
        config_lib.apply_overrides(cfg, ["--eval.num_flow_steps=0"])


def test_the_same_run_spelled_differently_or_moved_resumes(tmp_path, monkeypatch):
    import shutil

    cfg = config_lib.apply_overrides(get_preset("quickstart"), [f"--run_dir={tmp_path / 'run'}"])
    Run(cfg, resume=False)
    monkeypatch.chdir(tmp_path)
    for spelling in (f"{tmp_path / 'run'}/", "run", "./run/", "../" + tmp_path.name + "/run"):
        Run(config_lib.apply_overrides(cfg, [f"--run_dir={spelling}"]), resume=True)
    shutil.copytree(tmp_path / "run", tmp_path / "copied")
    shutil.move(tmp_path / "run", tmp_path / "moved")
    for where in ("moved", "copied"):
        Run(config_lib.apply_overrides(cfg, [f"--run_dir={where}"]), resume=True)
    with pytest.raises(PipelineError, match=r"different config \(seed\)"):  # what the run is still counts
        Run(config_lib.apply_overrides(cfg, ["--run_dir=moved", "--seed=1"]), resume=True)


def test_a_run_saved_with_the_string_form_of_the_per_task_options_resumes_with_the_mapping(tmp_path):
    cfg = config_lib.apply_overrides(
        get_preset("quickstart"),
        [
            f"--run_dir={tmp_path / 'run'}",
            "--data.task_params.insert_usb.socket_xy_range=0,0",
            "--data.task_params.insert_usb.socket_yaw_range=0",
            "--data.expert_params.insert_usb.max_turn=0.03",
        ],
    )
    d = config_lib.to_dict(cfg)
    d["data"].update(
        task_params=["insert_usb.socket_xy_range=0:0", "insert_usb.socket_yaw_range=0"],
        expert_params=["insert_usb.max_turn=0.03"],
        executor_params=[],
    )
    os.makedirs(cfg.run_dir)
    with open(os.path.join(cfg.run_dir, "config.json"), "w") as f:
        json.dump(d, f)
    Run(cfg, resume=True)  # the same run
    with open(os.path.join(cfg.run_dir, "config.json"), "w") as f:
        json.dump(d, f)
    other = config_lib.apply_overrides(cfg, ["--data.task_params.insert_usb.socket_yaw_range=0.1"])
    with pytest.raises(PipelineError, match=r"different config \(data.task_params.insert_usb.socket_yaw_range\)"):
        Run(other, resume=True)


def test_execute_steps_is_free_on_resume_and_a_reevaluation_gets_its_own_results_folder(tmp_path):
    from unitac_jax.pipeline.evaluate import eval_marker
    from unitac_jax.pipeline.run import write_json

    cfg = config_lib.apply_overrides(get_preset("quickstart"), [f"--run_dir={tmp_path / 'run'}"])
    _saved(cfg.run_dir, cfg)
    faster = config_lib.apply_overrides(cfg, ["--model.execute_steps=5"])
    Run(faster, resume=True)  # replanning more often needs no retraining: no "different config"
    assert eval_marker(faster, cfg.run_dir) == "eval"  # a run's own evaluation is eval/
    # eval/ done at the default cadence (an older marker without the field counts as 15): 5 goes beside it
    write_json(os.path.join(cfg.run_dir, "stages", "eval.json"), {"results": "x", "num_flow_steps": 10})
    assert [eval_marker(c, cfg.run_dir) for c in (cfg, faster)] == ["eval", "eval_exec5"]
    with pytest.raises(ValueError, match="--model.execute_steps=0: must be >= 1"):
        config_lib.apply_overrides(cfg, ["--model.execute_steps=0"])


def test_held_out_conditions_are_free_on_resume_and_evaluated_beside_the_runs_own(tmp_path):
    """A finished run re-evaluated under other conditions (held-out profiles, a user profile) writes them into
    eval_c<key>/ beside eval/; the same conditions again are that evaluation; an edited user profile is another."""
    from unitac_jax.pipeline.evaluate import conditions_key, eval_marker
    from unitac_jax.pipeline.run import write_json

    cfg = config_lib.apply_overrides(get_preset("quickstart"), [f"--run_dir={tmp_path / 'run'}"])
    _saved(cfg.run_dir, cfg)
    held_out = config_lib.apply_overrides(
        cfg, ["--eval.conditions=clean,heldout_up,up+physics", "--eval.profiles=up:base=default;direction=0,0,1"]
    )
    Run(held_out, resume=True)  # no "different config"
    run = cfg.run_dir
    write_json(os.path.join(run, "stages", "eval.json"), {"results": "x"})  # an older marker: the default conditions
    key = conditions_key(held_out.data, held_out.eval)
    assert eval_marker(cfg, run) == "eval" and eval_marker(held_out, run) == f"eval_c{key}"
    write_json(os.path.join(run, "stages", "eval.json"), {"results": "x", "conditions_key": key})
    assert eval_marker(held_out, run) == "eval"  # eval/ now holds these conditions
    edited = config_lib.apply_overrides(held_out, ["--eval.profiles=up:base=default;direction=0,1,0"])
    assert conditions_key(edited.data, edited.eval) != key and eval_marker(edited, run).startswith("eval_c")
