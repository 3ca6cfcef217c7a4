"""Compiled synthesis programs shared by test_experts / test_labels / test_synth (one compile each).

MJX compiles dominate CI time on 2 cores, so each program is built once per pytest process
(functools.cache) and every module reads the same outputs.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import numpy as np

from unitac_jax.data import synth
from unitac_jax.data.experts import make_expert
from unitac_jax.sim import make_env

# insert_usb with both sensors on (tiny resolutions), 3 clean + 3 perturbed episodes in one program.
INSERT_STEPS = 150
INSERT_PROFILES = ("clean", "default")
INSERT_INDEX = np.array([0, 0, 0, 1, 1, 1], np.int32)
# long enough for the expert to finish the path with the stick-slip grasp and the randomised surface height
WIPE_STEPS = 180


@functools.cache
def insert_env():
    return make_env(
        "insert_usb",
        episode_steps=INSERT_STEPS,
        **{"camera.height": 12, "camera.width": 12, "gel.height": 6, "gel.width": 8},
    )


@functools.cache
def insert_program():
    env = insert_env()
    return synth.make_program(env, make_expert("insert_usb", env), len(INSERT_INDEX), INSERT_STEPS, INSERT_PROFILES)


@functools.cache
def insert_program_remembering_calls():
    """insert_program whose calls are kept by their arguments. The program is deterministic (checked by
    test_deterministic_for_a_seed_and_batch_independent), so a test that synthesises the same batches twice,
    e.g. the CLI's serial and pooled writers, runs the MJX program once per batch (each call costs ~25 s at
    the tests' -O0 on CI's 2 cores)."""
    prog = insert_program()
    kept: dict = {}

    def call(key, first_index, profile_index):
        arg = (
            np.asarray(
                jax.random.key_data(key) if jax.dtypes.issubdtype(key.dtype, jax.dtypes.prng_key) else key
            ).tobytes(),
            int(first_index),
            np.asarray(profile_index, np.int32).tobytes(),
        )
        if arg not in kept:
            kept[arg] = prog._fn(key, first_index, profile_index)
        return kept[arg]

    return dataclasses.replace(prog, _fn=call)


@functools.cache
def insert_run(seed: int = 0):
    """Host copy (time_ns filled) of one call of the insert program."""
    out = insert_program()(jax.random.PRNGKey(seed), 0, INSERT_INDEX)
    return synth.to_host(out)


@functools.cache
def wipe_run():
    """wipe_board, sensors off (success and labels only), 4 clean episodes."""
    env = make_env("wipe_board", episode_steps=WIPE_STEPS, tactile=False, cameras=False)
    prog = synth.make_program(env, make_expert("wipe_board", env), 4, WIPE_STEPS, "clean", record=False)
    return synth.to_host(prog(jax.random.PRNGKey(0)))
