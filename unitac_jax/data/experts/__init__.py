"""Scripted experts for the eight subtasks: `make_expert(task_name, env) -> Expert`.

Every expert is a phase machine over privileged sim state (see `common`), pure and vmappable:
    expert = make_expert("insert_usb", env)
    es = expert.init(state)
    es, action = expert.act(es, state)          # action: float32 [8] joint targets + gripper opening
docs/EXPERTS.md lists each expert's phases, the privileged state it reads, how it recovers from pushes
and its measured success.
"""

from __future__ import annotations

from unitac_jax.config import ConfigError, did_you_mean
from unitac_jax.data.experts.common import Expert, ExpertState
from unitac_jax.schema import TASKS


def _builders():
    from unitac_jax.data.experts import insert, wipe

    out = {
        "insert_usb": insert.make_insert_expert,
        "insert_plug": insert.make_insert_expert,
        "wipe_board": wipe.make_wipe_expert,
        "wipe_vase": wipe.make_wipe_expert,
    }
    try:
        from unitac_jax.data.experts import adjust

        out.update({"adjust_pencil": adjust.make_adjust_expert, "adjust_tube": adjust.make_adjust_expert})
    except ImportError:
        pass
    try:
        from unitac_jax.data.experts import assemble

        out.update(
            {"assemble_gear_large": assemble.make_assemble_expert, "assemble_gear_small": assemble.make_assemble_expert}
        )
    except ImportError:
        pass
    return out


def make_expert(task_name: str, env, **params) -> Expert:
    """The scripted expert for `task_name`, bound to `env` (built with `unitac_jax.sim.make_env(task_name)`).

    `params` override the expert's parameter dataclass fields (e.g. `wipe_speed=0.002`).
    """
    builders = _builders()
    if task_name not in builders:
        if task_name in TASKS:
            raise NotImplementedError(
                f"no scripted expert for {task_name!r} yet: its scene is not implemented "
                "in unitac_jax.sim (experts exist for " + ", ".join(sorted(builders)) + ")"
            )
        raise ConfigError(f"unknown task {task_name!r}; known: {list(TASKS)}.{did_you_mean(task_name, TASKS)}")
    if getattr(env, "task", None) is None or env.task.name != task_name:
        got = getattr(getattr(env, "task", None), "name", type(env).__name__)
        raise ValueError(f"make_expert({task_name!r}, env): env is for {got!r}; build it with make_env({task_name!r})")
    builder = builders[task_name]
    if params:
        import dataclasses
        import inspect

        param_cls = inspect.signature(builder).parameters["params"].default.__class__
        if task_name == "adjust_pencil":
            from unitac_jax.data.experts.adjust import PencilParams

            param_cls = PencilParams
        elif task_name == "adjust_tube":
            from unitac_jax.data.experts.adjust import TubeParams

            param_cls = TubeParams
        names = {f.name for f in dataclasses.fields(param_cls)}
        bad = sorted(set(params) - names)
        if bad:
            raise ConfigError(f"{param_cls.__name__} has no field(s) {bad}; known: {sorted(names)}")
        return builder(env, param_cls(**params))
    return builder(env)


def _observable_builders():
    from unitac_jax.data.experts import wipe_touch

    return {"wipe_board": wipe_touch.make_touch_wipe_expert, "wipe_vase": wipe_touch.make_touch_wipe_expert}


def make_observable_expert(task_name: str, env, vision_only: bool = False, **params) -> Expert:
    """The observable expert for `task_name` (camera-grade estimate, gel fields and joint state only, no
    privileged state), bound to `env`; `vision_only` replaces its touch channels by the camera estimate.
    `params` override its parameter dataclass fields. docs/EXPERTS.md says which expert labels what."""
    import dataclasses
    import inspect

    builders = _observable_builders()
    if task_name not in builders:
        raise ConfigError(
            f"no observable expert for {task_name!r}; they exist for {sorted(builders)} "
            "(make_expert gives the privileged one)"
        )
    if getattr(env, "task", None) is None or env.task.name != task_name:
        raise ValueError(f"make_observable_expert({task_name!r}, env): build env with make_env({task_name!r})")
    builder = builders[task_name]
    param_cls = inspect.signature(builder).parameters["params"].default.__class__
    names = {f.name for f in dataclasses.fields(param_cls)}
    bad = sorted(set(params) - names)
    if bad:
        raise ConfigError(f"{param_cls.__name__} has no field(s) {bad}; known: {sorted(names)}")
    return builder(env, param_cls(**{**params, "touch": not vision_only}))


__all__ = ["Expert", "ExpertState", "make_expert", "make_observable_expert"]
