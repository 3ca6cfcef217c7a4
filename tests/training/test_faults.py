"""Fault injection on the training loop: a stop signal, a kill, corrupt checkpoint bytes and NaN state, each
with its expected outcome; and the train CLI's one-line answer to bad input. Cheap: `run_stage` drives a tiny
pure step function (no model, no MJX), and the CLI cases fail before anything compiles."""

import json
import os
import signal
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from unitac_jax.training.loop import LoopConfig, NonFiniteError, StageInterrupted, run_stage
from unitac_jax.training.metrics import read_jsonl

STEPS = 8


def _problem(lr=0.1):
    """Least squares on a batch drawn from (seed, step), with Adam: the state a real stage has, in miniature."""
    tx = optax.adam(lr)
    data = {"x": jax.random.normal(jax.random.PRNGKey(0), (64, 3)), "w": jnp.array([1.0, -2.0, 0.5])}

    def init():
        params = {"w": jnp.zeros(3)}
        return {"params": params, "opt": tx.init(params)}

    @jax.jit
    def step_fn(state, data, step):
        idx = jax.random.randint(jax.random.fold_in(jax.random.PRNGKey(1), step), (8,), 0, 64)
        x = data["x"][idx]

        def loss_fn(p):
            return jnp.mean((x @ p["w"] - x @ data["w"]) ** 2)

        loss, grads = jax.value_and_grad(loss_fn)(state["params"])
        updates, opt = tx.update(grads, state["opt"], state["params"])
        return {"params": optax.apply_updates(state["params"], updates), "opt": opt}, {"loss": loss}

    return init, step_fn, data


def _run(run_dir, lr=0.1, step_fn=None, log_every=1, checkpoint_every=2, stop_after=None):
    init, plain, data = _problem(lr)
    loop = LoopConfig(
        steps=STEPS, log_every=log_every, checkpoint_every=checkpoint_every, progress=False, async_checkpoint=False
    )
    return run_stage(
        "stage1",
        str(run_dir),
        loop,
        init,
        step_fn or plain,
        data,
        lambda s: s["params"],
        {},
        {},
        resume=True,
        stop_after=stop_after,
    )


def _signalling_at(step_at, signum):
    """The plain step, with `signum` sent to this process while step `step_at` runs (as a scheduler would)."""
    _, plain, _ = _problem()

    def step_fn(state, data, step):
        if int(step) == step_at:
            os.kill(os.getpid(), signum)
        return plain(state, data, step)

    return step_fn


def _saved_steps(run_dir):
    d = os.path.join(run_dir, "checkpoints", "stage1")
    return sorted(int(s) for s in os.listdir(d) if s.isdigit())


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT])
def test_a_stop_signal_checkpoints_raises_and_resume_ends_equal_to_an_uninterrupted_run(tmp_path, signum):
    full, _ = _run(tmp_path / "full")
    with pytest.raises(StageInterrupted) as e:
        _run(tmp_path / "stopped", step_fn=_signalling_at(2, signum))
    assert (e.value.step, e.value.stage, e.value.exit_code) == (3, "stage1", 128 + signum)
    assert str(e.value).startswith("stopped at step 3 of stage1 (3/8") and "resume with --resume" in str(e.value)
    assert _saved_steps(tmp_path / "stopped")[-1] == 3  # the step it stopped at is checkpointed
    resumed, step = _run(tmp_path / "stopped")
    assert step == STEPS
    np.testing.assert_array_equal(np.asarray(resumed["params"]["w"]), np.asarray(full["params"]["w"]))
    # every step has one metrics row, as in the uninterrupted run
    assert [r["step"] for r in read_jsonl(tmp_path / "stopped" / "metrics_stage1.jsonl")] == list(range(1, STEPS + 1))


def test_a_kill_between_checkpoints_resumes_from_the_last_one_without_repeated_metric_rows(tmp_path):
    full, _ = _run(tmp_path / "full")
    _, step = _run(tmp_path / "killed", stop_after=5, checkpoint_every=4)  # logged 1-5, saved 4 and 5
    # a kill after logging step 7 and saving only step 4 (what a SIGKILL leaves behind)
    import shutil

    shutil.rmtree(tmp_path / "killed" / "checkpoints" / "stage1" / "5")
    with open(tmp_path / "killed" / "metrics_stage1.jsonl", "a") as f:
        f.write(json.dumps({"stage": "stage1", "step": 6, "loss": 1.0}) + "\n" + '{"stage": "stage1", "st')
    resumed, step = _run(tmp_path / "killed", checkpoint_every=4)
    np.testing.assert_array_equal(np.asarray(resumed["params"]["w"]), np.asarray(full["params"]["w"]))
    assert [r["step"] for r in read_jsonl(tmp_path / "killed" / "metrics_stage1.jsonl")] == list(range(1, STEPS + 1))


def test_corrupt_checkpoint_bytes_resume_from_the_previous_step_and_end_equal(tmp_path, capsys):
    full, _ = _run(tmp_path / "full")
    _run(tmp_path / "run", stop_after=6)  # steps 4 and 6 kept
    data_dir = tmp_path / "run" / "checkpoints" / "stage1" / "6" / "train_state" / "ocdbt.process_0" / "d"
    path = max((data_dir / f for f in os.listdir(data_dir)), key=os.path.getsize)
    with open(path, "r+b") as f:
        f.seek(os.path.getsize(path) // 2)
        f.write(b"\x00\x01\x02\x03\x04\x05\x06\x07")
    resumed, step = _run(tmp_path / "run")
    err = capsys.readouterr()
    assert "damaged" in err.err and "resumed from step 4" in err.out
    np.testing.assert_array_equal(np.asarray(resumed["params"]["w"]), np.asarray(full["params"]["w"]))


def test_a_nan_learning_rate_stops_the_stage_without_saving_nan_state(tmp_path):
    # log_every beyond the checkpoint: the NaN params the first update leaves (its loss is still finite) are
    # caught at the checkpoint, before the save
    with pytest.raises(
        NonFiniteError,
        match=r"\[stage1\] the loss or the train state is not finite at step 2: "
        r"stopped, no checkpoint was saved; lower --stage1.optim.lr",
    ):
        _run(tmp_path / "nan", lr=float("nan"), log_every=100)
    assert _saved_steps(tmp_path / "nan") == []


def test_a_nan_loss_at_a_log_step_stops_the_stage_and_keeps_the_last_good_checkpoint(tmp_path):
    _, plain, _ = _problem()

    def poisoned(state, data, step):  # the state turns NaN in step 5 (an overflow, a bad batch)
        state, metrics = plain(state, data, step)
        if int(step) == 4:
            state = jax.tree.map(lambda x: x * jnp.nan, state)
        return state, metrics

    with pytest.raises(NonFiniteError, match=r"loss is nan at step 6: stopped, its newest checkpoint \(step 4\)"):
        _run(tmp_path / "nan", step_fn=poisoned, checkpoint_every=2)
    assert _saved_steps(tmp_path / "nan") == [2, 4]


def _train_cli(*args, tmp_path):
    env = dict(os.environ, PYTHONPATH=os.getcwd(), JAX_PLATFORMS="cpu")
    return subprocess.run(
        [sys.executable, "-m", "unitac_jax.train", "--print_config", *args],
        capture_output=True,
        text=True,
        env=env,
        cwd=tmp_path,
    )


@pytest.mark.parametrize(
    "args, message",
    [
        (
            ["--eval.stage=stag1"],
            "--eval.stage=stag1: 'stag1' is not one of ['final', 'stage1', 'stage2']. Did you mean 'stage1'",
        ),
        (["--data.tasks=wipe_bord"], "Did you mean 'wipe_board'"),
        (["--data.task_params.insrt_usb.socket_yaw_range=0"], "Did you mean 'insert_usb'"),
        (["--data.task_params.wipe_board.wipe_speed=0"], "task 'wipe_board' is not in --data.tasks"),
        (["--data.task_params=insert_usb.socket_xy_range=0:0"], "--data.task_params.insert_usb.socket_xy_range=0,0"),
        (["--model.variant=vison_only"], "Did you mean 'vision_only'"),
        (["--data.perturb_profile=strnog"], "Did you mean 'strong'"),
        (["--eval.conditions=clean,heldout_upp"], "Did you mean 'heldout_up'"),
        (["--eval.conditions=up", "--eval.profiles=up:base=default;dirction=0,0,1"], "Did you mean 'direction'"),
        (["--stage1.batch_size=0"], "--stage1.batch_size=0: must be >= 1"),
        (["--stage1.steps=-1"], "--stage1.steps=-1: must be >= 1"),
        (["--vmae.log_every=0"], "--vmae.log_every=0: must be >= 1"),
        (["--stage2.checkpoint_every=0"], "--stage2.checkpoint_every=0: must be >= 1"),
        (["--vmae.optim.lr=nan"], "--vmae.optim.lr=nan: must be a finite number"),
        (["--clean_fraction=1.5"], "--clean_fraction=1.5: must be in [0, 1]"),
        (["--stage1.optim.ema_decay=1"], "--stage1.optim.ema_decay=1: must be in [0, 1)"),
        (["--config=sim-smal"], "Did you mean 'sim-small'?"),
    ],
)
def test_the_train_cli_answers_bad_input_with_one_line(tmp_path, args, message):
    out = _train_cli(*args, tmp_path=tmp_path)
    assert out.returncode == 2, out.stderr
    assert out.stderr.count("\n") == 1 and message in out.stderr and "Traceback" not in out.stderr, out.stderr


def test_the_train_cli_answers_an_unusable_run_dir_or_a_missing_checkpoint_with_one_line(tmp_path):
    env = dict(os.environ, PYTHONPATH=os.getcwd(), JAX_PLATFORMS="cpu")
    (tmp_path / "a_file").write_text("")
    for args, message in (
        ([f"--run_dir={tmp_path / 'a_file'}", "--stages=eval"], "a_file"),
        ([f"--run_dir={tmp_path / 'empty'}", "--stages=export"], "no checkpoints in"),
    ):
        out = subprocess.run(
            [sys.executable, "-m", "unitac_jax.train", "--progress=false", *args],
            capture_output=True,
            text=True,
            env=env,
            cwd=tmp_path,
        )
        err = [ln for ln in out.stderr.splitlines() if ln.startswith("error: ")]
        assert out.returncode == 1 and len(err) == 1 and message in err[0], out.stderr
        assert "Traceback" not in out.stderr and "--debug" in err[0]


def test_an_interrupted_stage_is_not_marked_done_and_resume_runs_it_again(tmp_path, monkeypatch):
    from unitac_jax import config as config_lib
    from unitac_jax.pipeline import train_stages
    from unitac_jax.pipeline.run import run_pipeline
    from unitac_jax.training.config import get_preset

    cfg = config_lib.apply_overrides(get_preset("quickstart"), [f"--run_dir={tmp_path / 'run'}", "--stages=vmae"])
    calls = []

    def interrupted(ctx):
        calls.append(ctx.resume)
        raise StageInterrupted("vmae", 3, 100, signal.SIGTERM)

    monkeypatch.setattr(train_stages, "run_vmae", interrupted)
    with pytest.raises(StageInterrupted):
        run_pipeline(cfg)
    assert not (tmp_path / "run" / "stages" / "vmae.json").exists()
    monkeypatch.setattr(train_stages, "run_vmae", lambda ctx: calls.append(ctx.resume) or {"steps": 100})
    run_pipeline(cfg, resume=True)
    assert calls == [False, True] and (tmp_path / "run" / "stages" / "vmae.json").exists()


def test_a_stopped_stage_under_the_cli_prints_one_line_and_exits_143(tmp_path, capsys):
    from unitac_jax.cli import run_cli

    assert run_cli(lambda argv: _run(tmp_path / "run", step_fn=_signalling_at(4, signal.SIGTERM)), []) == 143
    assert capsys.readouterr().err == "stopped at step 5 of stage1 (5/8, SIGTERM); resume with --resume\n"
    assert run_cli(lambda argv: _run(tmp_path / "nan", lr=float("nan")), []) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("error: [stage1] ") and "loss is nan at step 2" in err


def test_a_loop_with_a_zero_interval_or_no_steps_is_refused_before_it_compiles():
    from unitac_jax.config import ConfigError

    for kw, message in (
        (dict(steps=0), "steps=0: must be >= 1"),
        (dict(steps=4, log_every=0), "log_every=0"),
        (dict(steps=4, checkpoint_every=0), "checkpoint_every=0: must be >= 1"),
    ):
        with pytest.raises(ConfigError, match=message):
            LoopConfig(**kw)
