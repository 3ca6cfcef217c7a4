"""How a run's data config becomes a task's environment, scripted expert and exploration noise: one set of
functions for the pipeline's synth stage, its closed-loop evaluation and the synth CLI, so that
`--data.<field>=value` means the same scene and the same expert in each of them."""

from __future__ import annotations

from unitac_jax.training.config import DataConfig


def env_overrides(data: DataConfig, task: str | None = None) -> dict:
    """make_env overrides from the data config; with `task`, also that task's `--data.task_params`."""
    d = data
    out = {
        "camera.height": d.image_hw[0],
        "camera.width": d.image_hw[1],
        "gel.height": d.tactile_hw[0],
        "gel.width": d.tactile_hw[1],
    }
    if d.episode_steps:
        out["episode_steps"] = d.episode_steps
    if task is not None:
        out.update({f"task.{field}": value for field, value in task_params(data, task).items()})
    return out


def task_params(data: DataConfig, task: str) -> dict:
    """`task`'s `--data.task_params` as {field: value}."""
    return dict(data.task_params.get(task, {}))


def user_profiles(data: DataConfig, eval_profiles: str = "") -> dict:
    """The run's user-defined perturbation profiles {name: PerturbProfile}: `--data.profiles`, and with
    `eval_profiles` (`--eval.profiles`) those too; a name defined in both must be the same profile."""
    from unitac_jax.sim.perturb import merge_profiles

    return merge_profiles(data.profiles, eval_profiles)


def task_env(make_env, data: DataConfig, task: str, **kw):
    """The env of `task` as this run's synthesis and evaluation build it (with `--data.profiles` as its user
    profiles unless `kw` gives them); a bad `--data.task_params` field is named with the option it came from."""
    from unitac_jax.config import ConfigError

    if "profiles" not in kw and data.profiles:
        kw["profiles"] = user_profiles(data)
    try:
        return make_env(task, **env_overrides(data, task), **kw)
    except ConfigError as e:
        if data.task_params and "has no field" in str(e):
            raise ConfigError(
                f"--data.task_params: {e} (the fields are those of the task's dataclass in unitac_jax/sim/tasks/)"
            ) from None
        raise


def exploration_noise(data: DataConfig):
    """The DART exploration noise of `--data.exploration_*`."""
    from unitac_jax.data.exploration import ExplorationNoise

    d = data
    try:
        return ExplorationNoise(
            std_rad=d.exploration_std_rad, tau_steps=d.exploration_tau_steps, steps=d.exploration_steps
        )
    except ValueError as e:
        raise ValueError(f"--data.exploration_*: {e}") from None


def task_field_overrides(
    entries, tasks, option: str = "--task-params", example: str = "insert_usb.max_turn=0.03"
) -> dict[str, dict[str, float]]:
    """A script option's entries "task.field=value" → {task: {field: value}} (numbers only; the training
    config's --data.task_params / expert_params / executor_params are mappings, config.FieldsByName)."""
    out: dict[str, dict[str, float]] = {}
    for entry in entries:
        head, sep, value = entry.partition("=")
        task, dot, field = head.partition(".")
        if not sep or not dot or not field:
            raise ValueError(f"{option}: {entry!r} is not task.field=value (e.g. {example})")
        if task not in tasks:
            raise ValueError(f"{option}: {entry!r} names task {task!r}, which is not in --data.tasks {list(tasks)}")
        try:
            # A tuple field takes its numbers joined by ":" (the CLI splits the option itself on ",").
            numbers = tuple(_number(v) for v in value.split(":"))
        except ValueError:
            raise ValueError(
                f"{option}: {entry!r}: the value must be a number, or numbers joined by ':' for "
                "a tuple field (e.g. insert_usb.socket_xy_range=0.004:0.004)"
            ) from None
        out.setdefault(task, {})[field] = numbers[0] if len(numbers) == 1 else numbers
    return out


def single_task_fields(task: str, spec: str, option: str = "--task-params") -> dict[str, float]:
    """A script option's "field=value,…" for the one `task` it runs (`--data.task_params` without the task
    prefix) → {field: value}, checked as `task_field_overrides` checks them; `make_env(task,
    **{f"task.{field}": value})` takes them."""
    entries = [f"{task}.{e}" for e in spec.split(",") if e]
    return task_field_overrides(entries, (task,), option, example="socket_yaw_range=0").get(task, {})


def _number(text: str) -> float | int:
    number = float(text)
    return int(number) if number.is_integer() and "." not in text and "e" not in text.lower() else number


def task_experts(data: DataConfig, task: str, env, make_expert):
    """(labelling expert, its --data.expert_params, executing expert or None, its --data.executor_params)
    for one task's synthesis; a bad field is named with the option it came from."""
    d = data
    params = dict(d.expert_params.get(task, {}))
    try:
        expert = make_expert(task, env, **params)
    except ValueError as e:  # an unknown field of the task's parameter dataclass (the message lists them)
        raise ValueError(f"--data.expert_params for {task}: {e}") from None
    executor_params = dict(d.executor_params.get(task, {}))
    executor = None
    if executor_params:
        try:
            executor = make_expert(task, env, **{**params, **executor_params})
        except ValueError as e:
            raise ValueError(f"--data.executor_params for {task}: {e}") from None
    return expert, params, executor, executor_params
