"""How a run's data config becomes each task's scene, experts and episode metadata (`pipeline.task_setup`,
`pipeline.records`), as the synth stage, the evaluation and the synth CLI use them."""

import dataclasses

import numpy as np
import pytest

from unitac_jax.schema import ObsSpec

SPEC = ObsSpec(image_hw=(16, 16), tactile_hw=(8, 8))


def test_retried_episodes_come_from_the_metadata_the_synth_stage_writes():
    from unitac_jax.data.episode import EpisodeMeta
    from unitac_jax.pipeline.records import retried_episodes

    metas = [
        EpisodeMeta(
            task="insert_usb",
            instruction="x",
            seed=i,
            success=True,
            expert_success=True,
            obs_spec=SPEC,
            extra={"demonstrated_from_step": s} if s is not None else {},
        )
        for i, s in enumerate(["0", "41", None, "3"])
    ]
    back = [EpisodeMeta.from_strings(m.to_strings(10), where="test") for m in metas]  # as MCAP stores them
    np.testing.assert_array_equal(retried_episodes(back), [False, True, False, True])


def test_task_params_reach_the_scene_and_name_what_is_wrong():
    from unitac_jax.config import ConfigError
    from unitac_jax.pipeline import task_setup
    from unitac_jax.training.config import DataConfig, TrainConfig

    cfg = TrainConfig(
        data=DataConfig(
            tasks=("insert_usb",),
            task_params={"insert_usb": {"socket_yaw_range": 0, "socket_xy_range": (0.004, 0.002)}},
        )
    )
    got = task_setup.env_overrides(cfg.data, "insert_usb")
    assert got["task.socket_yaw_range"] == 0 and got["task.socket_xy_range"] == (0.004, 0.002)
    assert not any(k.startswith("task.") for k in task_setup.env_overrides(cfg.data, "wipe_board"))
    assert not any(k.startswith("task.") for k in task_setup.env_overrides(cfg.data))

    from unitac_jax.sim import make_env

    env = task_setup.task_env(make_env, cfg.data, "insert_usb", cameras=False, tactile=False)
    assert env.task.socket_yaw_range == 0.0 and env.task.socket_xy_range == (0.004, 0.002)
    bad = dataclasses.replace(cfg.data, task_params={"insert_usb": {"socket_yaw": 0}})
    with pytest.raises(ConfigError, match=r"--data.task_params: .*no field 'socket_yaw'.*socket_yaw_range"):
        task_setup.task_env(make_env, bad, "insert_usb", cameras=False, tactile=False)
    # the experiment scripts' one-task form: the same values, an error that names the script's option
    assert task_setup.single_task_fields("insert_usb", "socket_yaw_range=0,socket_xy_range=0.004:0.002") == {
        "socket_yaw_range": 0,
        "socket_xy_range": (0.004, 0.002),
    }
    assert task_setup.single_task_fields("insert_usb", "") == {}
    with pytest.raises(ValueError, match="--task-params: .*must be a number"):
        task_setup.single_task_fields("insert_usb", "socket_yaw_range=zero")


def test_executor_params_build_a_changed_executing_expert_and_name_what_is_wrong():
    from unitac_jax.data.experts import make_expert
    from unitac_jax.pipeline import task_setup
    from unitac_jax.sim import make_env
    from unitac_jax.training.config import DataConfig

    env = make_env("insert_usb", cameras=False, tactile=False)
    data = DataConfig(
        tasks=("insert_usb",),
        expert_params={"insert_usb": {"max_turn": 0.05}},
        executor_params={"insert_usb": {"miss_offset": 0.0035}},
    )
    expert, params, executor, executor_params = task_setup.task_experts(data, "insert_usb", env, make_expert)
    assert params == {"max_turn": 0.05} and executor_params == {"miss_offset": 0.0035}
    assert executor is not None and executor.env is env and expert.env is env
    plain = dataclasses.replace(data, executor_params={})
    assert task_setup.task_experts(plain, "insert_usb", env, make_expert)[2] is None
    for bad, match in (
        ({"miss": 0.003}, r"--data.executor_params for insert_usb: .*no field.*miss_offset"),
        ({"miss_offset": -0.001}, r"--data.executor_params for insert_usb: .*miss_offset"),
    ):
        wrong = dataclasses.replace(data, executor_params={"insert_usb": bad})
        with pytest.raises(ValueError, match=match):
            task_setup.task_experts(wrong, "insert_usb", env, make_expert)
