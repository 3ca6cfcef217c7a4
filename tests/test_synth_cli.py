"""The synth CLI speaks the training config's `--data.<field>=value` vocabulary and builds its scene, expert and
exploration noise with the pipeline's own functions (`pipeline.task_setup`), so a dataset it writes is the
one the synth stage would make with the same options."""

import numpy as np
import pytest

from unitac_jax import synth as cli
from unitac_jax.data import synth as synth_lib
from unitac_jax.pipeline import task_setup


def test_data_keys_set_the_task_the_counts_and_the_profile_mix():
    args = cli.parse_args(
        [
            "--out",
            "d",
            "--data.tasks=wipe_board",
            "--data.episodes_per_task=6",
            "--data.recovery_episodes_per_task=2",
            "--data.perturb_profile=strong",
            "--batch",
            "4",
        ]
    )
    assert (args.task, args.episodes, args.profiles, args.perturbed) == ("wipe_board", 8, ("clean", "strong"), 2)
    assert args.data.tasks == ("wipe_board",) and args.batch == 4
    only_clean = cli.parse_args(["--out", "d", "--data.recovery_episodes_per_task=0"])
    assert only_clean.profiles == ("clean",) and only_clean.perturbed is None
    only_pushed = cli.parse_args(["--out", "d", "--data.episodes_per_task=0", "--data.perturb_profile=default"])
    assert only_pushed.profiles == ("default",) and only_pushed.perturbed is None


@pytest.mark.parametrize(
    "argv,match",
    [
        (["--exploration-std", "0.01"], "unrecognized arguments|--data"),
        (["--data.exploration_std"], "--key=value"),
        (["--data.exploration_std=0.01"], "exploration_std_rad"),
        (["--data.tasks=insert_usb,wipe_board"], "one task per dataset"),
        (["--data.source=mcap"], "training-pipeline option"),
        (["--data.cache_dir=c"], "training-pipeline option"),
        (["--data.seed=3"], "pass --seed=3"),
        (["--data.episodes_per_task=0", "--data.recovery_episodes_per_task=0"], "at least one episode"),
    ],
)
def test_options_outside_the_vocabulary_are_refused_in_one_line(argv, match, capsys):
    with pytest.raises(SystemExit):
        cli.parse_args(["--out", "d", *argv])
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert "Traceback" not in err
    import re

    assert re.search(match, err), err


def test_every_prefix_holds_the_perturbed_share_exactly():
    for n, r in ((49, 1), (8, 4), (10, 3), (1000, 137), (7, 7)):
        which = synth_lib.profile_assignment(np.arange(n), n, r)
        assert which.sum() == r, (n, r)
        prefix = np.cumsum(which)
        assert np.all(prefix == (np.arange(1, n + 1) * r) // n)
    assert not synth_lib.profile_assignment(np.arange(5), 5, None).any()


def test_the_cli_builds_the_scene_expert_and_noise_the_synth_stage_builds(monkeypatch):
    import unitac_jax.data.experts as experts
    import unitac_jax.data.synth as synth_lib
    import unitac_jax.sim as sim

    seen = {}

    class Env:
        pass

    monkeypatch.setattr(sim, "make_env", lambda task, **kw: seen.setdefault("env", (task, kw)) and Env())
    monkeypatch.setattr(experts, "make_expert", lambda task, env, **kw: seen.setdefault("expert", (task, kw)))
    monkeypatch.setattr(synth_lib, "make_program", lambda *a, **kw: seen.setdefault("program", (a, kw)))
    data_args = [
        "--data.tasks=insert_usb",
        "--data.image_hw=16,16",
        "--data.tactile_hw=8,8",
        "--data.episode_steps=30",
        "--data.task_params.insert_usb.socket_yaw_range=0",
        "--data.expert_params.insert_usb.max_turn=0.03",
        "--data.exploration_std_rad=0.004",
        "--data.exploration_steps=20",
    ]
    args = cli.parse_args(["--out", "d", *data_args, "--env", "tactile=false", "--batch", "64"])
    cli.build_program(args)
    task, overrides = seen["env"]
    assert task == "insert_usb"
    assert overrides == {**task_setup.env_overrides(args.data, "insert_usb"), "tactile": "false"}
    assert overrides["camera.height"] == 16 and overrides["task.socket_yaw_range"] == 0
    assert overrides["episode_steps"] == 30
    assert seen["expert"] == ("insert_usb", {"max_turn": 0.03})
    (env, _, episodes, steps, profiles), kw = seen["program"]
    assert isinstance(env, Env) and episodes == 24 and steps is None and profiles == ("clean", "default")
    assert kw["exploration"] == task_setup.exploration_noise(args.data) and kw["exploration"].enabled
    assert kw["executor"] is None and kw["randomize"]
    with pytest.raises(SystemExit, match="executor_keep=all"):
        cli.build_program(cli.parse_args(["--out", "d", "--data.executor_params.insert_usb.miss_offset=0.0035"]))
