"""The in-hand adjustment experts on small batches, above floors their 256-seed figures support
(experiments/results/expert_success/expert_success_256_adjust_held_cpu.json: adjust_tube 100% clean / 86% pushed,
adjust_pencil 100% / 85% at 180 steps), with the slide or turn itself checked, not only the predicate."""

import functools

import jax
import numpy as np
import pytest

from unitac_jax.data import synth as synth_lib
from unitac_jax.data.experts import make_expert
from unitac_jax.sim import make_env

EPISODES = 6
STEPS = 180


@functools.lru_cache(maxsize=None)
def _run(task: str):
    env = make_env(task, episode_steps=STEPS, tactile=False, cameras=False)
    expert = make_expert(task, env)
    prog = synth_lib.make_program(env, expert, EPISODES, STEPS, ("clean", "default"), record=False)
    key = jax.random.PRNGKey(0)  # the seeds of the 256-seed figures' first episodes
    outs = [prog(key, 0, np.full(EPISODES, k, np.int32)) for k in (0, 1)]
    return [synth_lib.to_host(o) for o in outs]


@pytest.mark.slow
@pytest.mark.parametrize("task", ["adjust_pencil", "adjust_tube"])
def test_adjust_expert_reaches_the_target_clean_and_mostly_under_pushes(task):
    clean, pushed = _run(task)
    # 256/256 clean: every one of these must succeed.
    assert clean.success.all(), clean.success
    # 85-86% pushed: 6 episodes at that rate have 4 or more successes with probability ≈ 0.95.
    assert pushed.success.sum() >= 4, pushed.success
    assert pushed.batch.episodes.perturbed.any(axis=1).all(), "every default-profile episode has pushes"


@pytest.mark.slow
def test_pencil_expert_slides_the_pencil_by_pushing_on_the_block():
    clean, _ = _run("adjust_pencil")
    phases = np.asarray(clean.trace["phase"])
    force = np.asarray(clean.trace["task_force"])
    push = phases == 1
    # The slide happens with the tip on the block: the pencil–block force is on in PUSH, off before it.
    assert (force[push] > 0.3).mean() > 0.7
    assert (force[phases == 0] < 0.05).mean() > 0.9
    assert (phases[:, -1] == 2).all(), "every clean episode ends in HOLD"
