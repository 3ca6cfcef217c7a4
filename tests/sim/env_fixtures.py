"""Compiled envs shared by the scene / env / perturbation / parity tests (fixtures: conftest.py).

MJX compiles are the cost on CI (tens of seconds each on 2 cores), so one compiled batched reset/step
per configuration is shared (`usb_sensing` in conftest.py) and physics-only envs are cached per task.
"""

from __future__ import annotations

import functools

import jax
import numpy as np

from unitac_jax.sim import make_env

BATCH = 2


class Compiled:
    """An env plus jitted, vmapped reset / step over a batch."""

    def __init__(self, env):
        self.env = env
        self.reset = jax.jit(jax.vmap(env.reset))
        self.step = jax.jit(jax.vmap(env.step))

    def keys(self, seed: int, n: int = BATCH):
        return jax.random.split(jax.random.PRNGKey(seed), n)

    def hold(self, states):
        """Actions holding each env's current targets (a batch [n, 8])."""
        return np.asarray(states.target)


@functools.lru_cache(maxsize=None)
def physics_only(task: str):
    return make_env(task, tactile=False, cameras=False)
