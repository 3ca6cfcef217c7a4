"""Session-scoped compiled envs shared by the scene / env / perturbation / parity tests.

MJX compiles are the cost on CI (tens of seconds each on 2 cores), so every test module imports these
fixtures and reuses one compiled batched reset/step per configuration.
"""

from __future__ import annotations

import functools

import jax
import numpy as np
import pytest

from unitac_jax.sim import make_env

BATCH = 2


class Compiled:
    """An env plus jitted, vmapped reset / step over a batch (and an unbatched rollout for parity)."""

    def __init__(self, env):
        self.env = env
        self.reset = jax.jit(jax.vmap(env.reset))
        self.step = jax.jit(jax.vmap(env.step))

    def keys(self, seed: int, n: int = BATCH):
        return jax.random.split(jax.random.PRNGKey(seed), n)

    def hold(self, states):
        """Actions holding each env's current targets (a batch [n, 8])."""
        return np.asarray(states.target)


@pytest.fixture(scope="session")
def usb_sensing():
    """insert_usb with tactile and cameras on (the default config)."""
    return Compiled(make_env("insert_usb"))


@functools.lru_cache(maxsize=None)
def physics_only(task: str):
    return make_env(task, tactile=False, cameras=False)
