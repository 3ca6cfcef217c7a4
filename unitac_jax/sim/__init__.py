"""The simulated world: RM75 + gripper + gel pads in MJX, eight task scenes, sensors, perturbations.

`make_env(task, **overrides)` builds a pure, vmappable env (see `unitac_jax.sim.env`); `TASKS` lists the
task names it accepts.
"""

from unitac_jax.sim.tasks import REGISTRY as _REGISTRY

TASKS = tuple(_REGISTRY)


def make_env(task: str, **overrides):
    from unitac_jax.sim.env import make_env as _make_env

    return _make_env(task, **overrides)


__all__ = ["TASKS", "make_env"]
