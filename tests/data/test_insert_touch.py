"""The observable insertion expert: inserts on a few seeds reading no simulator truth after reset, and its
actions do not change when every privileged field and the task bodies' poses are poisoned."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from unitac_jax.config import ConfigError
from unitac_jax.data.experts import insert_touch, make_expert
from unitac_jax.sim import make_env

STEPS = 300
SEEDS = 3


@functools.cache
def touch_env(stiction: bool = True):
    return make_env(
        "insert_usb",
        cameras=False,
        episode_steps=STEPS,
        **{"gel.height": 6, "gel.width": 8, "physics.stiction": stiction},
    )


@functools.cache
def touch_run(kind: str = "touch", stiction: bool = True):
    """(ever_success [SEEDS], phase trace [SEEDS, STEPS], camera estimate error [SEEDS, 3] m)."""
    env = touch_env(stiction)
    expert = make_expert("insert_usb", env, kind=kind)

    def episode(key):
        state = env.reset(key)
        es = expert.init(state)

        def body(carry, _):
            state, es = carry
            es, action = expert.act(es, state)
            return (env.step(state, action), es), es.phase

        (state, _), phases = jax.lax.scan(body, (state, es), None, length=STEPS)
        err = es.memory["mouth_est"] - env.privileged(env.reset(key))["target_pos"]
        return state.ever_success, phases, err

    out = jax.jit(jax.vmap(episode))(jax.random.split(jax.random.PRNGKey(0), SEEDS))
    return jax.device_get(out)


def test_touch_expert_inserts_by_touch():
    """Stick–slip friction on (without it the plug pressed on the face creeps up through the pads, which
    reads as a drop into the mouth). Seed 2's estimate is 2.2 mm off: its spiral needs more than 300 steps."""
    ok, phases, err = touch_run()
    assert ok.sum() >= SEEDS - 1, f"observable expert succeeded on {ok.sum()} of {SEEDS} seeds"
    # Every estimate was off by more than the clearance, and where it succeeded the mouth was found by the
    # touch search (the SEARCH phase ran, then INSERT), not by the estimate.
    off = np.linalg.norm(err[:, :2], axis=-1) > 0.0003
    searched = (phases == insert_touch.PHASES.index("search")).any(axis=1)
    inserted = (phases == insert_touch.PHASES.index("insert")).any(axis=1)
    assert off.all() and (searched & inserted)[ok].all()


class _PoisonedEnv:
    """The env with `privileged` answering NaN for every field: a policy that reads one acts on NaN."""

    def __init__(self, env):
        self._env = env

    def __getattr__(self, name):
        return getattr(self._env, name)

    def privileged(self, state, model=None):
        return jax.tree.map(lambda x: jnp.full_like(x, jnp.nan), self._env.privileged(state, model))


def _poison_task_bodies(env, state):
    """The sim state with the plug's and socket's poses, their sites and the socket mocap set to NaN
    (the arm's kinematics, the TCP and the sensor observations untouched)."""
    d = state.data
    ids = env.ids
    bodies = jnp.asarray([ids["object_body"], ids["socket_body"]])
    task_sites = jnp.asarray(list(ids["pin_end_sites"]) + list(ids["slot_sites"]) + [ids["mouth_site"]])
    nan = jnp.nan
    d = d.replace(
        xpos=d.xpos.at[bodies].set(nan),
        xquat=d.xquat.at[bodies].set(nan),
        xmat=d.xmat.at[bodies].set(nan),
        site_xpos=d.site_xpos.at[task_sites].set(nan),
        mocap_pos=d.mocap_pos.at[ids["socket_mocap"]].set(nan),
    )
    return state.replace(data=d)


def test_touch_expert_reads_no_privileged_field():
    import dataclasses

    env = touch_env()
    expert = make_expert("insert_usb", env, kind="touch")
    poisoned = dataclasses.replace(expert, env=_PoisonedEnv(env))
    state = jax.jit(env.reset)(jax.random.PRNGKey(1))  # jitted: eager MJX dispatches op by op
    es = jax.jit(expert.init)(state)  # the camera estimate: the one reading of the truth, at reset

    @jax.jit
    def compare(es, state):
        es_a, a = expert.act(es, state)
        es_b, b = poisoned.act(es, _poison_task_bodies(env, state))
        return es_a, a, b, es_b.phase

    step = jax.jit(env.step)  # one compile; an eager step re-lowers its substep loop on every call
    for _ in range(12):  # through APPROACH into DESCEND
        es_next, a, b, phase_b = compare(es, state)
        assert np.all(np.isfinite(np.asarray(b)))
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
        assert int(phase_b) == int(es_next.phase)
        state, es = step(state, a), es_next


def test_make_expert_kinds():
    env = touch_env()
    assert make_expert("insert_usb", env, kind="vision").name == "insert_usb_vision"
    with pytest.raises(ConfigError, match="Did you mean 'touch'"):
        make_expert("insert_usb", env, kind="tuch")
    with pytest.raises(ConfigError, match="no field"):
        make_expert("insert_usb", env, kind="touch", not_a_param=1.0)
