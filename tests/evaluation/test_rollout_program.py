"""The closed-loop evaluation's program, built once and shared: the program kept in a program cache
(`_xla.exported_program`) gives the results of the program traced without one bit for bit and is read back without
tracing, and two evaluations that differ only in their norm statistics (a study's cells, its seeds) run one
program: the statistics are arguments, not constants, and the second evaluation traces and compiles nothing."""

import os

import jax
import numpy as np
import pytest
from jax import monitoring

from unitac_jax import _xla
from unitac_jax.data import episode as episode_lib
from unitac_jax.data.normstats import compute_norm_stats
from unitac_jax.evaluation import closed_loop
from unitac_jax.models.unitac import init_params
from unitac_jax.models.variants import make_variant
from unitac_jax.pipeline.model_setup import fit_to_data
from unitac_jax.policy import plan as plan_lib
from unitac_jax.policy.text import build_tokenizer, encode_texts
from unitac_jax.schema import ObsSpec
from unitac_jax.sim import make_env

SPEC = ObsSpec(image_hw=(16, 16), tactile_hw=(8, 8))
H = 17
INSTRUCTION = "insert the usb plug into the socket"
CONDITIONS = ("clean", "default")

COMPILES = []  # one entry per XLA compile in this process (a persistent-cache hit is none)
monitoring.register_event_duration_secs_listener(
    lambda name, secs, **kw: COMPILES.append(name) if name.endswith("backend_compile_duration") else None
)


def _norm(seed):
    rng = np.random.default_rng(seed)
    batch = episode_lib.stack_episodes([episode_lib.random_episode(rng, n, SPEC) for n in (20, 25)])
    return compute_norm_stats([batch], action_horizon=H)


@pytest.fixture(scope="module")
def setup():
    # The sensors and the stiction weld are off (the fields read zero): what is checked is how the program is
    # built and reused, whatever its physics, and it compiles in a fraction of the time.
    env = make_env(
        "insert_usb",
        cameras=False,
        tactile=False,
        episode_steps=15,
        **{"camera.height": 16, "camera.width": 16, "gel.height": 8, "gel.width": 8, "physics.stiction": False},
    )
    tok = build_tokenizer([INSTRUCTION])
    mcfg = fit_to_data(make_variant("vision_only", "tiny"), SPEC.image_hw, SPEC.tactile_hw, tok.vocab_size, H, 12, 72)
    ids, mask = encode_texts(tok, [INSTRUCTION], mcfg.instruction_len, "instruction")
    params = init_params(mcfg, jax.random.PRNGKey(0))
    return dict(env=env, cfg=mcfg, params=params, ids=ids[0], mask=mask[0])


def _rollout(setup, norm, cache=None):
    policy = closed_loop.PolicyBundle(setup["cfg"], setup["params"], norm, 1)
    return closed_loop.make_rollout(
        setup["env"], policy, setup["ids"], setup["mask"], 1, CONDITIONS, program_cache=cache
    )


def _assert_identical(a, b):
    assert set(a) == set(b)
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k, strict=True)


def _counting_plans(monkeypatch):
    plans = []

    def spy(*args, **kwargs):
        plans.append(1)
        return plan_lib.plan_chunk(*args, **kwargs)

    monkeypatch.setattr(closed_loop, "plan_chunk", spy)
    return plans


def test_the_cached_program_is_read_back_without_tracing_and_gives_the_traced_programs_results(
    setup, tmp_path, monkeypatch
):
    # With or without a cache the program that runs is the exported one (`_xla.exported_program`); what the cache
    # adds is the file's round trip, checked here: a fresh build reads the file, traces nothing, and its results
    # are those of the program as traced, bit for bit.
    key = jax.random.PRNGKey(3)
    norm = _norm(0)
    cache = str(tmp_path / "programs")
    monkeypatch.setattr(_xla, "_LOADED", {})  # nothing built by an earlier test
    traced = jax.device_get(_rollout(setup, norm, cache)(setup["params"], key))
    (name,) = os.listdir(cache)
    assert name.startswith("closed_loop-") and name.endswith(".jaxexport")

    # another process (here: the in-memory programs dropped) reads the file back and traces nothing
    monkeypatch.setattr(_xla, "_LOADED", {})
    plans = _counting_plans(monkeypatch)
    again = jax.device_get(_rollout(setup, norm, cache)(setup["params"], key))
    assert plans == [], "the program was traced again instead of read from the cache"
    _assert_identical(again, traced)


def test_cells_that_differ_only_in_norm_stats_share_one_compiled_program(setup, tmp_path, monkeypatch):
    key = jax.random.PRNGKey(5)
    cache = str(tmp_path / "programs")
    a = _rollout(setup, _norm(1), cache)
    out_a = jax.device_get(a(setup["params"], key))
    b = _rollout(setup, _norm(2), cache)
    plans = _counting_plans(monkeypatch)
    n_compiles = len(COMPILES)
    out_b = jax.device_get(b(setup["params"], key))
    assert plans == [] and len(COMPILES) == n_compiles, "the second cell traced or compiled its own program"
    assert len(os.listdir(cache)) == 1
    assert b.resolved(setup["params"], key) is a.resolved(setup["params"], key)
    # the statistics reach the program: other action quantiles, other joint targets, other episodes
    assert not np.array_equal(out_a["final_target_distance_mm"], out_b["final_target_distance_mm"])
    # and a program of another shape is another entry
    c = closed_loop.make_rollout(
        setup["env"],
        closed_loop.PolicyBundle(setup["cfg"], setup["params"], _norm(1), 1),
        setup["ids"],
        setup["mask"],
        2,
        CONDITIONS,
        program_cache=cache,
    )
    assert _xla.program_key(c.key_parts, (setup["params"], c.cell, key)) != _xla.program_key(
        a.key_parts, (setup["params"], a.cell, key)
    )
