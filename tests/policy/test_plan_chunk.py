"""`policy.plan.plan_chunk`, the one 2 Hz plan: a delta chunk comes back as the joint state plus the
unnormalised delta, and the closed-loop evaluation and the exported chunk function both plan through it."""

import dataclasses

import jax
import jax.extend
import jax.numpy as jnp
import numpy as np
import pytest

from unitac_jax import config as config_lib
from unitac_jax.data import episode as episode_lib
from unitac_jax.data.normstats import ARM_DIMS, compute_norm_stats
from unitac_jax.models import inference
from unitac_jax.models.unitac import init_params
from unitac_jax.models.variants import make_variant
from unitac_jax.pipeline.model_setup import fit_to_data
from unitac_jax.policy import plan as plan_lib
from unitac_jax.policy.text import build_tokenizer, encode_texts
from unitac_jax.schema import ObsSpec

SPEC = ObsSpec(image_hw=(16, 16), tactile_hw=(8, 8))
H = 15
FLOW_STEPS = 2
INSTRUCTIONS = ["insert the usb plug into the port"]


@pytest.fixture(scope="module")
def setup():
    rng = np.random.default_rng(0)
    batch = episode_lib.stack_episodes([episode_lib.random_episode(rng, n, SPEC) for n in (20, 30, 25)])
    norm = compute_norm_stats([batch], action_horizon=H)
    tok = build_tokenizer(INSTRUCTIONS)
    cfg = fit_to_data(
        make_variant("unitac", "tiny"),
        SPEC.image_hw,
        SPEC.tactile_hw,
        tok.vocab_size,
        H,
        instruction_len=12,
        tcot_len=72,
    )
    params = init_params(cfg, jax.random.PRNGKey(0))
    ids, mask = encode_texts(tok, INSTRUCTIONS * 2, cfg.instruction_len, "instruction")
    # Raw observations of two episodes' steps (mm fields, raw joint state), one of them in contact.
    ep = batch.episodes
    obs = {
        "images": jnp.asarray(ep.images[:2, 3]),
        "tactile": jnp.asarray(ep.tactile[:2, 3], jnp.float32),
        "proprio": jnp.asarray(ep.proprio[:2, 3], jnp.float32),
    }
    return dict(
        norm=norm, cfg=cfg, params=params, obs=obs, instruction={"ids": jnp.asarray(ids), "mask": jnp.asarray(mask)}
    )


@pytest.mark.parametrize("space", ["delta", "delta_step"])
def test_a_delta_plan_is_the_joint_state_plus_the_unnormalised_delta(setup, space):
    norm, obs, key = setup["norm"], setup["obs"], jax.random.PRNGKey(7)
    cfg = dataclasses.replace(setup["cfg"], action_space=space)
    stats = plan_lib.policy_stats(norm, space, H)
    got = plan_lib.plan_chunk(setup["params"], cfg, stats, obs, setup["instruction"], key, FLOW_STEPS, raw_actions=True)
    unit = plan_lib.plan_chunk(setup["params"], cfg, stats, obs, setup["instruction"], key, FLOW_STEPS)

    # By hand, in numpy: the model's input, its delta chunk, and the targets that chunk means.
    p = norm["proprio"]
    proprio_n = (np.asarray(obs["proprio"]) - p.q01) / (p.q99 - p.q01 + 1e-6) * 2 - 1
    tactile_n = np.asarray(obs["tactile"]) / np.maximum(norm["tactile"].std, 1e-2)
    contact = np.asarray(obs["tactile"])[..., 0].max(axis=(-2, -1)) > 0.1
    obs_n = dict(obs, proprio=jnp.asarray(proprio_n, jnp.float32), tactile=jnp.asarray(tactile_n, jnp.float32))
    delta = np.asarray(
        inference.infer_chunk(
            setup["params"],
            cfg,
            obs_n,
            setup["instruction"],
            key,
            num_steps=FLOW_STEPS,
            extras={"contact": jnp.asarray(contact)},
        )["actions"]
    )
    q = norm["action_delta_step" if space == "delta_step" else "action_delta"]
    lo, hi = (q.q01.reshape(H, -1), q.q99.reshape(H, -1)) if space == "delta_step" else (q.q01, q.q99)
    expect = (delta + 1) / 2 * (hi - lo + 1e-6) + lo
    expect[..., :ARM_DIMS] += np.asarray(obs["proprio"])[:, None, :ARM_DIMS]  # the gripper stays absolute

    np.testing.assert_allclose(np.asarray(got["actions"]), expect, rtol=1e-5, atol=1e-5)
    assert np.abs(expect[..., :ARM_DIMS] - delta[..., :ARM_DIMS]).max() > 0.1  # the anchor is not a no-op here
    # the controller's units: the same targets in absolute-normalised units
    a = norm["action"]
    np.testing.assert_allclose(
        np.asarray(unit["actions"]), (expect - a.q01) / (a.q99 - a.q01 + 1e-6) * 2 - 1, rtol=1e-4, atol=1e-4
    )
    np.testing.assert_array_equal(np.asarray(unit["future_latents"]), np.asarray(got["future_latents"]))


def test_the_exported_chunk_function_is_plan_chunk(setup):
    from unitac_jax.export.model_policy import make_policy_functions

    cfg = dataclasses.replace(setup["cfg"], action_space="delta")
    pf = make_policy_functions(
        {"model": config_lib.to_dict(cfg)}, setup["params"], setup["norm"].to_dict(), num_flow_steps=FLOW_STEPS
    )
    key = jax.random.PRNGKey(3)
    exported = jax.jit(pf.chunk_fn)(pf.chunk_params, setup["obs"], setup["instruction"]["ids"], key)
    # the exporter's params carry the statistics as arrays: exactly plan_chunk's
    stats = plan_lib.policy_stats(setup["norm"], "delta", H)
    for path, leaf in jax.tree_util.tree_leaves_with_path(stats):
        got = pf.chunk_params
        for k in path:
            got = got[k.key]
        np.testing.assert_array_equal(np.asarray(got), np.asarray(leaf), err_msg=str(path))
    direct = jax.jit(lambda p, o, i, k: plan_lib.plan_chunk(p, cfg, stats, o, i, k, FLOW_STEPS, raw_actions=True))(
        setup["params"], setup["obs"], setup["instruction"], key
    )
    # the artefact's weights are in the inference layout (fused projections): the same actions to rounding
    np.testing.assert_allclose(np.asarray(exported["actions"]), np.asarray(direct["actions"]), rtol=1e-5, atol=1e-5)


def test_the_closed_loop_plans_through_plan_chunk_with_the_runs_statistics(setup, monkeypatch):
    from unitac_jax.evaluation import closed_loop
    from unitac_jax.sim import make_env

    calls = []

    def spy(params, cfg, stats, obs, instruction, key, num_flow_steps, history=None, raw_actions=False):
        calls.append(dict(stats=stats, obs=obs, num_flow_steps=num_flow_steps, raw_actions=raw_actions))
        return plan_lib.plan_chunk(params, cfg, stats, obs, instruction, key, num_flow_steps, history, raw_actions)

    monkeypatch.setattr(closed_loop, "plan_chunk", spy)
    cfg = dataclasses.replace(setup["cfg"], action_space="delta")
    env = make_env(
        "insert_usb", **{"camera.height": 16, "camera.width": 16, "gel.height": 8, "gel.width": 8, "episode_steps": 15}
    )
    policy = closed_loop.PolicyBundle(cfg, setup["params"], setup["norm"], FLOW_STEPS)
    ids, mask = np.asarray(setup["instruction"]["ids"][0]), np.asarray(setup["instruction"]["mask"][0])
    fn = closed_loop.make_rollout(env, policy, ids, mask, 1)
    jax.make_jaxpr(fn.program)(setup["params"], fn.cell, jax.random.PRNGKey(0))  # traced, not compiled
    assert len(calls) == 1, "one 2 Hz plan in the scanned chunk body"
    call = calls[0]
    assert call["num_flow_steps"] == FLOW_STEPS and not call["raw_actions"]
    # the raw observation goes in (the plan normalises it), with the statistics of the policy's NormStats
    assert call["obs"]["proprio"].shape[-1] == setup["obs"]["proprio"].shape[-1]
    assert set(call["obs"]) >= {"images", "tactile", "proprio"}
    want = plan_lib.policy_stats(setup["norm"], "delta", H)
    assert jax.tree.structure(call["stats"]) == jax.tree.structure(want)
    # the statistics are the program's argument (not constants baked into it): the rollout passes its cell's
    for a, b, c in zip(jax.tree.leaves(call["stats"]), jax.tree.leaves(fn.cell["stats"]), jax.tree.leaves(want)):
        assert (a.shape, a.dtype) == (c.shape, c.dtype)
        np.testing.assert_array_equal(np.asarray(b), np.asarray(c))


def _scans(jaxpr, depth=0):
    """(depth, length, body) of every scan in `jaxpr`, the bodies of jit calls and scans searched too."""
    out = []
    for eqn in jaxpr.eqns:
        if eqn.primitive.name == "scan":
            out.append((depth, eqn.params["length"], eqn.params["jaxpr"].jaxpr))
        for sub in jax.extend.core.jaxprs_in_params(eqn.params):
            out.extend(_scans(sub, depth + (eqn.primitive.name == "scan")))
    return out


def _plan_cadence(setup, monkeypatch, execute_steps, episode_steps):
    """(plans traced per chunk body, chunks per episode, control steps per chunk) of the closed loop."""
    from unitac_jax.evaluation import closed_loop
    from unitac_jax.sim import make_env

    plans = []

    def spy(*args, **kwargs):
        plans.append(1)
        return plan_lib.plan_chunk(*args, **kwargs)

    monkeypatch.setattr(closed_loop, "plan_chunk", spy)
    env = make_env(
        "insert_usb",
        **{"camera.height": 16, "camera.width": 16, "gel.height": 8, "gel.width": 8, "episode_steps": episode_steps},
    )
    policy = closed_loop.PolicyBundle(setup["cfg"], setup["params"], setup["norm"], FLOW_STEPS, execute_steps)
    ids, mask = np.asarray(setup["instruction"]["ids"][0]), np.asarray(setup["instruction"]["mask"][0])
    fn = closed_loop.make_rollout(env, policy, ids, mask, 1)
    scans = _scans(jax.make_jaxpr(fn.program)(setup["params"], fn.cell, jax.random.PRNGKey(0)).jaxpr)
    # The control-step scan is the largest program (the MJX step inside), a direct child of the plan scan, whose
    # other children are the plan's own loops (flow steps, layers).
    nested = [(len(body.eqns), n, outer_n) for d, outer_n, b in scans if d == 0 for dd, n, body in _scans(b) if dd == 0]
    _, steps, chunks = max(nested)
    return len(plans), chunks, steps


def test_the_closed_loop_replans_every_execute_steps(setup, monkeypatch):
    plans, chunks, steps = _plan_cadence(setup, monkeypatch, 15, 30)
    assert (plans, chunks, steps) == (1, 2, 15)  # the 2 Hz default: two plans in a 30-step episode
    plans, chunks, steps = _plan_cadence(setup, monkeypatch, 5, 30)
    assert (plans, chunks, steps) == (1, 6, 5)  # three times as many plans, each executing 5 rows


@pytest.mark.parametrize("bad", [0, H + 1])
def test_execute_steps_outside_the_chunk_is_refused(setup, bad):
    with pytest.raises(config_lib.ConfigError, match=f"execute_steps={bad}.*1 <= N <= {H}"):
        plan_lib.check_execute_steps(bad, H)
    assert plan_lib.check_execute_steps(H, H) == H and plan_lib.check_execute_steps(1, H) == 1


@pytest.mark.parametrize("space", ["absolute", "delta"])
def test_realtime_chunking_inpaints_the_rows_that_overlap_the_previous_chunk(setup, space):
    cfg = dataclasses.replace(setup["cfg"], action_space=space)
    stats, obs, ins = plan_lib.policy_stats(setup["norm"], space, H), setup["obs"], setup["instruction"]
    steps, executed, frozen = 10, 5, 2

    def plan(key, previous=None):
        return plan_lib.plan_chunk(
            setup["params"],
            cfg,
            stats,
            obs,
            ins,
            jax.random.PRNGKey(key),
            steps,
            None,
            False,
            previous,
            executed,
            frozen,
        )["actions"]

    prev = plan(1)
    tail = np.asarray(prev)[:, executed:]
    free = np.asarray(plan(2))
    rtc = np.asarray(plan(2, {"actions": prev, "valid": jnp.array([True, True])}))
    # the rows in flight are the previous chunk's, exactly
    np.testing.assert_allclose(rtc[:, :frozen], tail[:, :frozen], atol=1e-6)
    # the guided rows after them agree with the previous chunk's unexecuted rows far better than an unguided plan,
    # weighted as the guidance weights them (1 where the chunks must agree, decaying to 0 at the previous one's end)
    w = np.asarray(plan_lib.rtc_weights(H, executed, frozen))
    soft = w[frozen : H - executed, None]
    assert 0 < soft.min() < soft.max() < 1

    def weighted(chunk):
        return float((np.abs(chunk[:, frozen : H - executed] - tail[:, frozen:]) * soft).sum())

    assert weighted(rtc) < 0.3 * weighted(free), (weighted(rtc), weighted(free))
    # rows past the previous chunk's end are free; before the first plan (valid False) nothing is guided
    assert w[H - executed :].max() == 0 and w[:frozen].min() == 1
    none = np.asarray(plan(2, {"actions": prev, "valid": jnp.array([False, False])}))
    np.testing.assert_allclose(none, free, atol=1e-5)


def test_the_closed_loop_carries_the_previous_chunk_into_each_plan_with_realtime_chunking(setup, monkeypatch):
    from unitac_jax.evaluation import closed_loop
    from unitac_jax.sim import make_env

    calls = []

    def spy(*args, **kwargs):
        calls.append(kwargs)
        return plan_lib.plan_chunk(*args, **kwargs)

    monkeypatch.setattr(closed_loop, "plan_chunk", spy)
    env = make_env(
        "insert_usb", **{"camera.height": 16, "camera.width": 16, "gel.height": 8, "gel.width": 8, "episode_steps": 15}
    )
    ids, mask = np.asarray(setup["instruction"]["ids"][0]), np.asarray(setup["instruction"]["mask"][0])
    policy = closed_loop.PolicyBundle(setup["cfg"], setup["params"], setup["norm"], FLOW_STEPS, 5, True, 2)
    fn = closed_loop.make_rollout(env, policy, ids, mask, 1)
    jax.make_jaxpr(fn.program)(setup["params"], fn.cell, jax.random.PRNGKey(0))
    (kw,) = calls
    assert kw["executed"] == 5 and kw["frozen"] == 2
    assert kw["previous"]["actions"].shape == (1, H, 8) and kw["previous"]["valid"].dtype == bool
    # off by default: plan_chunk gets no previous chunk
    calls.clear()
    fn = closed_loop.make_rollout(env, dataclasses.replace(policy, realtime_chunking=False), ids, mask, 1)
    jax.make_jaxpr(fn.program)(setup["params"], fn.cell, jax.random.PRNGKey(0))
    assert calls == [{}]
    with pytest.raises(config_lib.ConfigError, match="rtc_frozen_steps=11.*0 .. 10"):
        closed_loop.make_rollout(env, dataclasses.replace(policy, rtc_frozen_steps=11), ids, mask, 1)
