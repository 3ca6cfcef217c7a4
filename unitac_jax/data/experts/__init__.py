"""Scripted experts for the eight subtasks: `make_expert(task_name, env) -> Expert`.

Every expert is a phase machine over privileged sim state (see `common`), pure and vmappable:
    expert = make_expert("insert_usb", env)
    es = expert.init(state)
    es, action = expert.act(es, state)          # action: float32 [8] joint targets + gripper opening
docs/EXPERTS.md lists each expert's phases, the privileged state it reads, how it recovers from pushes
and its measured success.
"""

from __future__ import annotations

import dataclasses

from unitac_jax.config import ConfigError, check_choice, did_you_mean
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


# Observable experts (docs/EXPERTS.md): act on a camera-grade estimate, the gel fields and the joint state
# only; "vision" is the same expert with its touch channels replaced by the camera estimate.
EXPERT_KINDS = ("privileged", "touch", "vision")


def _observable_builders(kind: str):
    """{task: (builder(env, params), the parameter dataclass)} of the observable experts of `kind`."""
    from unitac_jax.data.experts import insert_touch, wipe_touch

    def bind(make, param_cls):
        return (lambda env, params: make(env, dataclasses.replace(params, touch=kind == "touch"))), param_cls

    insert = bind(insert_touch.make_touch_insert_expert, insert_touch.TouchInsertParams)
    wipe = bind(wipe_touch.make_touch_wipe_expert, wipe_touch.TouchWipeParams)
    return {"insert_usb": insert, "insert_plug": insert, "wipe_board": wipe, "wipe_vase": wipe}


def make_expert(task_name: str, env, kind: str = "privileged", **params) -> Expert:
    """The scripted expert for `task_name`, bound to `env` (built with `unitac_jax.sim.make_env(task_name)`).

    `kind`: "privileged" (reads simulator truth; the labeller), "touch" (the observable expert: camera-grade
    estimate, gel fields, joint state) or "vision" (the observable expert without touch), where one exists.
    `params` override the expert's parameter dataclass fields (e.g. `wipe_speed=0.002`).
    """
    check_choice(kind, EXPERT_KINDS, "make_expert kind")
    if kind != "privileged":
        builders = _observable_builders(kind)
        if task_name not in builders:
            raise ConfigError(f"no {kind!r} expert for {task_name!r}; observable experts exist for {sorted(builders)}")
        _check_env(task_name, env)
        build, cls = builders[task_name]
        names = {f.name for f in dataclasses.fields(cls)} - {"touch"}
        bad = sorted(set(params) - names)
        if bad:
            raise ConfigError(f"{cls.__name__} has no field(s) {bad}; known: {sorted(names)}")
        return build(env, cls(**params))
    builders = _builders()
    if task_name not in builders:
        if task_name in TASKS:
            raise NotImplementedError(
                f"no scripted expert for {task_name!r} yet: its scene is not implemented "
                "in unitac_jax.sim (experts exist for " + ", ".join(sorted(builders)) + ")"
            )
        raise ConfigError(f"unknown task {task_name!r}; known: {list(TASKS)}.{did_you_mean(task_name, TASKS)}")
    _check_env(task_name, env)
    builder = builders[task_name]
    if params:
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


def make_observable_expert(task_name: str, env, vision_only: bool = False, **params) -> Expert:
    """`make_expert(task_name, env, kind="touch")`, or kind "vision" with `vision_only`: the observable expert."""
    return make_expert(task_name, env, kind="vision" if vision_only else "touch", **params)


def _check_env(task_name: str, env) -> None:
    if getattr(env, "task", None) is None or env.task.name != task_name:
        got = getattr(getattr(env, "task", None), "name", type(env).__name__)
        raise ValueError(f"make_expert({task_name!r}, env): env is for {got!r}; build it with make_env({task_name!r})")


__all__ = ["EXPERT_KINDS", "Expert", "ExpertState", "make_expert", "make_observable_expert"]
