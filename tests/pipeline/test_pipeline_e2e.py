"""The whole pipeline on a micro config, as `python -m unitac_jax.train` runs it: synthesis in the MJX scene →
VMAE → stage 1 → stage 2 → closed-loop evaluation in the scene → export; then the exported artefact drives
the simulated robot through the runtime's 30 Hz loop and the session log reads back as a dataset.

One module-scoped run (its MJX compiles dominate: synthesis, evaluation and the sim robot, about a minute
each on a 2-core CPU) shared by every test here.
"""

import json
import os

import numpy as np
import pytest

from unitac_jax import config as config_lib
from unitac_jax.training.config import get_preset

MICRO = [
    "--data.tasks=insert_usb",
    "--data.episodes_per_task=3",
    "--data.recovery_episodes_per_task=1",
    "--data.episode_steps=150",
    "--data.keep_failed_episodes=true",
    "--data.image_hw=16,16",
    "--data.tactile_hw=8,8",
    "--vmae.steps=4",
    "--vmae.batch_size=8",
    "--vmae.log_every=2",
    "--stage1.steps=6",
    "--stage1.batch_size=4",
    "--stage1.log_every=2",
    "--stage1.checkpoint_every=3",
    "--stage2.steps=4",
    "--stage2.batch_size=4",
    "--stage2.log_every=2",
    "--eval.episodes_per_task=2",
    "--eval.num_flow_steps=2",
    "--progress=false",
]


def micro_config(run_dir):
    return config_lib.apply_overrides(get_preset("quickstart"), MICRO + [f"--run_dir={run_dir}"])


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory):
    from unitac_jax.pipeline.run import run_pipeline

    run_dir = str(tmp_path_factory.mktemp("pipeline") / "run")
    cfg = micro_config(run_dir)
    results = run_pipeline(cfg)
    return run_dir, cfg, results


def test_every_stage_ran_and_left_its_outputs(finished_run):
    run_dir, cfg, results = finished_run
    assert list(results) == ["synth", "vmae", "stage1", "stage2", "eval", "export"]
    for stage in results:
        assert os.path.exists(os.path.join(run_dir, "stages", f"{stage}.json")), stage
    assert results["synth"]["episodes"] == 4 and results["synth"]["steps"] == 4 * 150
    assert len([f for f in os.listdir(os.path.join(run_dir, "data")) if f.endswith(".mcap")]) == 4  # one per episode
    assert results["stage1"]["steps"] == 6 and results["stage2"]["steps"] == 4
    # the run's own evaluation is eval/ at its configured flow step count, and its marker records the count
    assert results["eval"]["num_flow_steps"] == 2 and results["eval"]["results"] == os.path.join(
        run_dir, "eval", "eval.json"
    )
    for stage in ("vmae", "stage1", "stage2"):
        assert os.path.exists(os.path.join(run_dir, f"loss_{stage}.png")), stage
        with open(os.path.join(run_dir, f"metrics_{stage}.jsonl")) as f:
            rows = [json.loads(line) for line in f]
        assert rows and all(np.isfinite(r["loss"]) for r in rows), stage
    with open(os.path.join(run_dir, "config.json")) as f:
        assert json.load(f)["data"]["episode_steps"] == 150  # the resolved config is saved with the run


def test_closed_loop_eval_reports_both_conditions_on_the_same_seeds(finished_run):
    run_dir, cfg, results = finished_run
    with open(os.path.join(run_dir, "eval", "eval.json")) as f:
        rows = json.load(f)
    assert [(r["task"], r["condition"]) for r in rows] == [("insert_usb", "clean"), ("insert_usb", "default")]
    for r in rows:
        assert r["episodes"] == 2 and 0 <= r["successes"] <= 2
        assert 0.0 <= r["ci95_low"] <= r["success_rate"] <= r["ci95_high"] <= 1.0
        assert np.isfinite(r["mean_residual"])
        # physics-sanity counts travel with every row (see evaluation/closed_loop.py: launches are flagged)
        assert 0 <= r["episodes_with_sim_errors"] <= 2 and 0 <= r["episodes_object_launched"] <= 2
        assert np.isfinite(r["median_max_object_jump_mm"]) and r["median_max_object_jump_mm"] >= 0.0
        # where the plug ended and how close it came: the closest approach is never farther than the end
        assert 0.0 <= r["median_min_target_distance_mm"] <= r["median_final_target_distance_mm"]
        assert 0.0 <= r["median_final_lateral_mm"] <= r["median_final_target_distance_mm"]
    clean, perturbed = rows
    assert clean["mean_perturbed_steps"] == 0.0  # the clean condition is never pushed ...
    assert perturbed["mean_perturbed_steps"] > 0.0  # ... the default profile's pushes start within 4 s of 5
    with open(os.path.join(run_dir, "eval", "eval.md")) as f:
        table = f.read()
    assert "| insert_usb | clean |" in table and "| insert_usb | default |" in table
    with open(os.path.join(run_dir, "eval", "eval.png"), "rb") as f:
        assert f.read(8) == b"\x89PNG\r\n\x1a\n"
    # step-by-step traces of the first episodes (here both) of each condition, consistent with the rows
    trace = np.load(os.path.join(run_dir, "eval", "trace_insert_usb.npz"))
    assert list(trace["conditions"]) == ["clean", "default"]
    steps = cfg.data.episode_steps
    assert trace["target_distance_mm"].shape == trace["lateral_mm"].shape == trace["perturbed"].shape == (2, 2, steps)
    for ci, r in enumerate(rows):
        np.testing.assert_allclose(
            np.median(trace["target_distance_mm"][ci, :, -1]), r["median_final_target_distance_mm"], rtol=1e-5
        )
        np.testing.assert_allclose(
            np.median(trace["target_distance_mm"][ci].min(-1)), r["median_min_target_distance_mm"], rtol=1e-5
        )
        assert trace["success"][ci].sum() == r["successes"]
    assert not trace["perturbed"][0].any() and trace["perturbed"][1].any()
    assert trace["offset_mm"].shape == (2, 2, steps, 3)  # the vector, for which way the policy moved
    np.testing.assert_allclose(
        np.linalg.norm(trace["offset_mm"][..., :2], axis=-1), trace["lateral_mm"], rtol=1e-4, atol=1e-4
    )
    np.testing.assert_allclose(trace["offset_mm"][..., 2], trace["height_mm"], rtol=1e-5)
    # the grasp over time: its last step is the row's in-hand shift; the commanded opening and pad force are
    # physical (a 0-100 mm gripper, forces that do not pull)
    for ci, r in enumerate(rows):
        np.testing.assert_allclose(
            np.median(trace["in_hand_shift_mm"][ci, :, -1]), r["median_in_hand_shift_mm"], rtol=1e-4, atol=1e-4
        )
    assert trace["grip_command_mm"].shape == trace["grip_force_n"].shape == (2, 2, steps)
    assert np.all(np.abs(trace["grip_command_mm"]) < 200.0)
    grip = trace["grip_force_n"]
    # A pad's normal force is a compression: the contact forces' sum along the pad normal, where the friction of
    # a contact whose normal is tilted from the pad's (a part levered against the pad's edge) pulls the other
    # way by up to that contact's μ·fn: a few hundredths of a newton in most runs, -0.54 N in one quickstart run
    # (not traced to its contact), far below the 16 N grip. An episode whose physics diverged (the row's
    # episodes_with_sim_errors) may carry non-finite values, which say nothing about the sign.
    assert np.all(grip[np.isfinite(grip)] >= -1.0), grip.min()
    # what loads the grasp: the plug's force on the socket, its turn in the hand, and the stick-slip element's
    # load as fractions of the pads' Coulomb limits (non-negative; a turn is an angle in [0, 180])
    for key in ("task_force_n", "in_hand_turn_deg", "grasp_load_force", "grasp_load_torque"):
        x = trace[key]
        assert x.shape == (2, 2, steps), key
        assert np.all(x[np.isfinite(x)] >= 0.0), key
    assert np.all(trace["in_hand_turn_deg"][np.isfinite(trace["in_hand_turn_deg"])] <= 180.0)
    with open(os.path.join(run_dir, "eval", "trace_insert_usb.png"), "rb") as f:
        assert f.read(8) == b"\x89PNG\r\n\x1a\n"


def test_resume_of_a_finished_run_skips_every_stage(finished_run, capsys):
    from unitac_jax.pipeline.run import PipelineError, run_pipeline

    run_dir, cfg, results = finished_run
    marker = lambda stage: os.path.join(run_dir, "stages", f"{stage}.json")
    before = {stage: os.path.getmtime(marker(stage)) for stage in results}
    again = run_pipeline(cfg, resume=True)
    assert list(again) == list(results)
    assert {stage: os.path.getmtime(marker(stage)) for stage in again} == before  # nothing re-ran
    assert all("finished" in summary for summary in again.values())  # the markers' summaries came back
    assert "synth: done earlier, skipped" in capsys.readouterr().out
    changed = config_lib.apply_overrides(cfg, ["--stage1.steps=7"])
    with pytest.raises(PipelineError, match="stage1.steps"):
        run_pipeline(changed, resume=True)
    with pytest.raises(PipelineError, match="--resume"):
        run_pipeline(cfg, resume=False)


def test_exported_checkpoint_drives_the_sim_robot_and_the_session_log_reads_back(finished_run, tmp_path):
    from unitac_jax.data import mcap
    from unitac_jax.data.episode import control_times_ns
    from unitac_jax.runtime import LoopConfig, load_artifact, run_control_loop
    from unitac_jax.runtime.mcap_log import SessionLogger
    from unitac_jax.runtime.sim_robot import SimRobot

    run_dir, cfg, results = finished_run
    robot = SimRobot("insert_usb", seed=3, **{"camera.height": 16, "camera.width": 16, "gel.height": 8, "gel.width": 8})
    policy = load_artifact(results["export"]["artifact"], expected_obs_spec=robot.obs_spec)
    assert policy.check_reference() < 1e-4  # the artefact reproduces the exporting process's outputs
    policy.warmup()
    from unitac_jax.models.tokenizer import SimTokenizer
    from unitac_jax.policy.text import encode_texts

    tok = SimTokenizer.load(os.path.join(run_dir, "tokenizer.json"))
    ids, _ = encode_texts(tok, [robot.env.task.instruction], policy.instruction_len, "instruction")
    ids = np.asarray(ids[0], np.int32)
    logger = SessionLogger(
        str(tmp_path / "log"),
        robot.obs_spec,
        task="insert_usb",
        instruction=robot.env.task.instruction,
        robot=robot,
        extra_meta={"source_robot": "sim"},
    )
    report = run_control_loop(policy, robot, ids, LoopConfig(duration_s=1.0, realtime=False), logger=logger)
    logger.close()
    assert report.ticks == 30 and report.nonfinite_observations == 0
    ep, meta = mcap.read_episode(logger.paths[0])
    assert ep.action.shape == (30, 8) and np.isfinite(ep.action).all()
    np.testing.assert_array_equal(ep.time_ns, control_times_ns(30))
    assert meta.task == "insert_usb" and ep.labels is not None


def test_eval_of_the_stage1_checkpoint_is_the_backbone_alone_and_keeps_the_final_eval(finished_run):
    """--stages=eval --eval.stage=stage1 --resume on a finished run: the full model's stage-1 checkpoint (its
    controller untrained, zero-initialised head: residual exactly 0) evaluated into eval_stage1/, on the
    same seeds, without touching the final evaluation or its marker."""
    from unitac_jax.pipeline.run import run_pipeline

    run_dir, cfg, _ = finished_run
    final_marker = os.path.join(run_dir, "stages", "eval.json")
    before = os.path.getmtime(final_marker)
    again = run_pipeline(config_lib.apply_overrides(cfg, ["--stages=eval", "--eval.stage=stage1"]), resume=True)
    assert list(again) == ["eval"] and os.path.exists(os.path.join(run_dir, "stages", "eval_stage1.json"))
    assert os.path.getmtime(final_marker) == before
    with open(os.path.join(run_dir, "eval_stage1", "eval.json")) as f:
        rows1 = json.load(f)
    with open(os.path.join(run_dir, "eval", "eval.json")) as f:
        rows2 = json.load(f)
    assert [r["policy"] for r in rows1] == ["unitac/stage1"] * 2 and [r["policy"] for r in rows2] == [
        "unitac/stage2"
    ] * 2
    assert [(r["task"], r["condition"], r["episodes"]) for r in rows1] == [
        (r["task"], r["condition"], r["episodes"]) for r in rows2
    ]
    assert all(r["mean_residual"] == 0.0 for r in rows1)  # the controller adds nothing before stage 2
    assert any(r["mean_residual"] != 0.0 for r in rows2)
    with pytest.raises(
        ValueError, match=r"--eval.stage=stage3: 'stage3' is not one of \['final', 'stage1', 'stage2'\]"
    ):
        config_lib.apply_overrides(cfg, ["--eval.stage=stage3"])
