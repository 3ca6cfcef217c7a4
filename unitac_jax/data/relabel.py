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

from unitac_jax.data.synth import expert_row


def restart(expert, labeler, states):
    """(expert states, labeler carries) of the expert restarted on each of a batch of env states [N]."""
    return jax.vmap(expert.init)(states), jax.vmap(labeler.init)(states)


def label_step(expert, labeler, states, es, lcarry, record: bool = True):
    """One step of the expert's continuation on a batch [N], without the env step (a caller may batch it with
    other env steps): (expert states, labeler carries, rows [N], actions [N, 8]) — `synth.expert_row`."""
    return jax.vmap(functools.partial(expert_row, expert, labeler, record))(states, es, lcarry)


def expert_continuation(env, expert, labeler, states, steps: int, split: int, record: bool = True):
    """The expert restarted on each of a batch of env states [N] and run `steps` control steps in the sim.

    Returns (rows: `Episode` [N, steps] with int32 step indices in `time_ns`, counted from the visited
    state; the env states after the first `split` of those steps, [N]; the env states after all `steps`, [N]).
    The push schedule in each state carries on (a push under way goes on acting on the continuation)."""
    if not 1 <= split <= steps:
        raise ValueError(f"split must be in 1..{steps}, got {split}")
    step_env = jax.vmap(env.step)

    def body(carry, i):
        state, es, lcarry, mid = carry
        es, lcarry, row, action = label_step(expert, labeler, state, es, lcarry, record)
        state = step_env(state, action)
        mid = jax.tree.map(lambda a, b: jnp.where(i == split - 1, a, b), state, mid)
        return (state, es, lcarry, mid), row

    es, lcarry = restart(expert, labeler, states)
    (final, _, _, mid), rows = jax.lax.scan(body, (states, es, lcarry, states), jnp.arange(steps))
    return time_rows(rows), mid, final


def time_rows(rows):
    """Time-major rows [steps, N] of a scan → [N, steps], `time_ns` the step index from the visited state."""
    rows = jax.tree.map(lambda x: jnp.swapaxes(x, 0, 1), rows)
    n, steps = rows.proprio.shape[:2]
    return dataclasses.replace(rows, time_ns=jnp.broadcast_to(jnp.arange(steps, dtype=jnp.int32), (n, steps)))
