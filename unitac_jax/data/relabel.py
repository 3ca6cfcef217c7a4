"""Expert labels for states another policy reached (DAgger's relabelling).

A label of a visited state must be an action *chunk* the expert would execute from there: a policy is trained
on chunks (rows t..t+H-1) and executes them open loop, so one expert action per visited state, each from a
different state of the student's path, would ask for a chunk no single controller produces. `expert_continuation`
therefore restarts the expert on each state (`expert.init` on it: its phase machine re-enters at its first phase
and re-plans from the current poses, as it does after a push) and lets it run in the sim for `steps` control
steps: row 0 is the visited state with the expert's action from it, rows 1.. the states the expert's own
actions led to, so every chunk of the segment is one the expert executed.

The experts read privileged state (object and socket poses). For quantities the student cannot observe, the
observable expert would be the label where one exists; none exists yet, so the labels are the privileged
expert's.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp

from unitac_jax.data import episode as episode_lib
from unitac_jax.data.exploration import ExplorationNoise
from unitac_jax.data.synth import _episode_step


def expert_continuation(env, expert, labeler, states, steps: int, split: int, record: bool = True):
    """The expert restarted on each of a batch of env states [N] and run `steps` control steps in the sim.

    Returns (rows: `Episode` [N, steps] with int32 step indices in `time_ns`, counted from the visited
    state; the env states after the first `split` of those steps, [N]; the env states after all `steps`, [N]).
    The push schedule in each state carries on (a push under way goes on acting on the continuation)."""
    if not 1 <= split <= steps:
        raise ValueError(f"split must be in 1..{steps}, got {split}")
    es = jax.vmap(expert.init)(states)
    lcarry = jax.vmap(labeler.init)(states)
    step = jax.vmap(functools.partial(_episode_step, env, expert, labeler, record, ExplorationNoise(), None))

    def body(carry, _):
        (state, es, lcarry, _, _), (row, _) = step(carry, None)
        return (state, es, lcarry, None, None), row

    carry = (states, es, lcarry, None, None)
    carry, head = jax.lax.scan(body, carry, None, length=split)
    mid = carry[0]
    carry, tail = jax.lax.scan(body, carry, None, length=steps - split)
    rows = jax.tree.map(lambda a, b: jnp.swapaxes(jnp.concatenate([a, b], axis=0), 0, 1), head, tail)
    n = states.step.shape[0]
    rows = dataclasses.replace(rows, time_ns=jnp.broadcast_to(jnp.arange(steps, dtype=jnp.int32), (n, steps)))
    return rows, mid, carry[0]


def batch_of(rows: episode_lib.Episode, length: int) -> episode_lib.EpisodeBatch:
    """Relabelled segments as an EpisodeBatch of `length` rows each."""
    n = rows.proprio.shape[0]
    return episode_lib.EpisodeBatch(episodes=rows, length=jnp.full((n,), length, jnp.int32))
