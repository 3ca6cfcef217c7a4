"""The in-hand adjustment experts on small batches with static friction on (the default), above floors their
figures support (experiments/results/expert_stiction/expert_success_stiction_8_cpu.json, seeds 0-7 at 180 steps:
adjust_tube 8/8 clean, 5/8 pushed; adjust_pencil 8/8 clean, 0/8 pushed: a 1-3 N push during the loosened slide
exceeds the pads' Coulomb limit and throws the pencil out, docs/EXPERTS.md), with the slide or turn itself
checked, not only the predicate."""

import functools

import jax
import jax.numpy as jnp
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
def test_adjust_expert_reaches_the_target_clean_and_the_tube_under_pushes(task):
    clean, pushed = _run(task)
    # 8/8 clean on seeds 0-7: every one of these must succeed.
    assert clean.success.all(), clean.success
    assert pushed.batch.episodes.perturbed.any(axis=1).all(), "every default-profile episode has pushes"
    if task == "adjust_tube":
        # 5/8 pushed on seeds 0-7, so at least 3 of the first 6.
        assert pushed.success.sum() >= 3, pushed.success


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


@pytest.mark.slow
def test_pencil_slide_shows_in_the_gel_shear_and_happens_below_the_grip_it_held_with():
    """The pencil slides because the expert loosens the grip until the block's push exceeds the pads'
    Coulomb limit: while it slides the gel's tangential field (kinetic friction ≈ the push) is larger than
    while it is held still at the firm grip (only its weight), and the slide starts at a grip below the
    approach's."""
    steps = STEPS
    env = make_env(
        "adjust_pencil",
        episode_steps=steps,
        cameras=False,
        **{"gel.height": 8, "gel.width": 8, "gel.noise_std": 0.0},
    )
    expert = make_expert("adjust_pencil", env)

    def episode(key):
        state = env.reset(key)
        es = expert.init(state)

        def body(carry, _):
            state, es = carry
            before = env.privileged(state)["measure"]
            es, action = expert.act(es, state)
            state = env.step(state, action)
            shear = jnp.mean(jnp.linalg.norm(state.obs["tactile"][..., 1:], axis=-1))
            moved = env.privileged(state)["measure"] - before
            return (state, es), (es.phase, moved, shear, action[7])

        return jax.lax.scan(body, (state, es), None, length=steps)[1]

    key = jax.random.fold_in(jax.random.PRNGKey(0), 0)  # episode 0 of the success figures
    phase, moved, shear, opening = (np.asarray(x) for x in jax.jit(episode)(key))
    sliding = (phase == 1) & (moved > 1e-4)
    held = (phase == 0) | ((phase == 2) & (np.abs(moved) < 2e-5))
    assert sliding.sum() >= 3 and held.sum() >= 3, (sliding.sum(), held.sum(), phase, moved)
    assert np.median(shear[sliding]) > 3.0 * np.median(shear[held]), (shear[sliding], shear[held])
    # A larger opening command is a looser grip: the pencil slides only once the grip has been opened.
    assert opening[sliding].min() > opening[phase == 0].max()
