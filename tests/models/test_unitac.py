"""The composed UniTacVLA: stage losses, inference functions, variants and their switches."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from unitac_jax.config import ConfigError
from unitac_jax.models import inference as inf
from unitac_jax.models.unitac import (
    UniTacVLA,
    abstract_params,
    dummy_batch,
    init_params,
    load_pretrained_vmae,
)
from unitac_jax.models.variants import ABLATION_LADDER, VARIANTS, make_variant, with_tactile_horizon
from unitac_jax.models.vmae import TactileVMAE, synthetic_tactile_fields

B = 2
CFG = make_variant("unitac", "tiny")


def random_batch(cfg, key, b=B):
    """A batch with every field random (docs/MODELS.md's layout), T-CoT and instruction ragged."""
    batch = dummy_batch(cfg, b)
    ks = iter(jax.random.split(key, 16))
    bc = cfg.backbone
    obs = batch["obs"]
    th, tw = cfg.vmae.image_hw
    batch["obs"] = dict(
        images=jax.random.randint(next(ks), obs["images"].shape, 0, 256).astype(jnp.uint8),
        tactile=synthetic_tactile_fields(next(ks), b, (th, tw)),
        proprio=jax.random.uniform(next(ks), obs["proprio"].shape, minval=-1, maxval=1),
    )
    li, lt = cfg.instruction_len, cfg.tcot_len
    lengths = jnp.array([li, li - 2])[:b]
    batch["instruction"] = dict(
        ids=jax.random.randint(next(ks), (b, li), 4, bc.text_vocab_size),
        mask=jnp.arange(li)[None] < lengths[:, None],
    )
    tl = jnp.array([lt, lt - 3])[:b]
    batch["tcot"] = dict(
        ids=jax.random.randint(next(ks), (b, lt), 1, cfg.tcot.vocab_size), mask=jnp.arange(lt)[None] < tl[:, None]
    )
    batch["actions"] = jax.random.uniform(next(ks), batch["actions"].shape, minval=-1, maxval=1)
    k = bc.tactile_horizon
    batch["future_tactile"] = synthetic_tactile_fields(next(ks), b * k, (th, tw)).reshape(b, k, 2, th, tw, 3)
    batch["base_actions"] = jax.random.uniform(next(ks), batch["base_actions"].shape, minval=-1, maxval=1)
    batch["expert_actions"] = batch["base_actions"] + 0.05 * jax.random.normal(next(ks), batch["base_actions"].shape)
    batch["force"] = jax.random.normal(next(ks), (b, 3))
    if "tactile_history" in batch:
        hist = synthetic_tactile_fields(next(ks), b * cfg.history_len, (th, tw))
        batch["tactile_history"] = hist.reshape(b, cfg.history_len, 2, th, tw, 3)
    return batch


def _randomise(params, key, scale=0.05):
    """Perturb every leaf, so zero-initialised gates/heads (adaLN-Zero, adaptive norms, controller head)
    carry signal and gradients reach every weight."""
    leaves, tree = jax.tree.flatten(params)
    keys = jax.random.split(key, len(leaves))
    return jax.tree.unflatten(tree, [p + scale * jax.random.normal(k, p.shape) for p, k in zip(leaves, keys)])


@pytest.fixture(scope="module")
def tiny():
    key = jax.random.key(0, impl="rbg")
    batch = random_batch(CFG, jax.random.key(1))
    params = jax.jit(lambda k: _randomise(init_params(CFG, k, batch), jax.random.fold_in(k, 1)))(key)
    return params, batch


def _group_norms(grads):
    return {
        k: float(jnp.sqrt(sum(jnp.sum(jnp.square(x)) for x in jax.tree.leaves(v)))) for k, v in grads["params"].items()
    }


def test_stage1_loss_is_the_weighted_sum_and_reaches_every_component(tiny):
    params, batch = tiny
    model = UniTacVLA(CFG)
    fn = jax.jit(jax.value_and_grad(lambda p, r: model.apply(p, batch, r, method=UniTacVLA.stage1_loss), has_aux=True))
    rng = jax.random.key(3)
    (loss, m), grads = fn(params, rng)
    assert set(m) == {"loss", "l_action", "l_sem", "l_coarse", "l_fine"}
    want = m["l_action"] + 0.1 * (m["l_sem"] + m["l_coarse"] + m["l_fine"])
    np.testing.assert_allclose(float(loss), float(want), rtol=1e-6)
    # T-CoT cross-entropy of an untrained head is about log(vocab).
    assert abs(float(m["l_sem"]) - np.log(CFG.tcot.vocab_size)) < 1.5
    norms = _group_norms(grads)
    assert all(np.isfinite(v) for v in norms.values()), norms
    # Everything but the stage-2 controller learns in stage 1.
    assert norms.pop("controller") == 0.0
    assert min(norms.values()) > 0.0, norms
    assert set(norms) == {
        "backbone",
        "tactile_encoder",
        "tcot",
        "tcot_in_proj",
        "coarse",
        "fine_dit",
        "tcot_context_proj",
    }
    # A small gradient step lowers the same loss (same noise/time draws).
    stepped = jax.tree.map(lambda p, g: p - 1e-3 * g, params, grads)
    assert float(fn(stepped, rng)[0][0]) < float(loss)


def test_stage2_trains_only_the_controller_toward_expert_minus_base(tiny):
    params, batch = tiny
    model = UniTacVLA(CFG)
    fn = jax.jit(
        jax.value_and_grad(
            lambda p: model.apply(p, batch, jax.random.key(0), method=UniTacVLA.stage2_loss), has_aux=True
        )
    )
    (loss, m), grads = fn(params)
    norms = _group_norms(grads)
    assert norms.pop("controller") > 0.0
    assert max(norms.values()) == 0.0, f"stage 2 must not move stage-1 weights: {norms}"
    # With a zero residual the loss is the base chunk's L1 error to the expert.
    zero_head = jax.tree.map(lambda x: x, params)
    zero_head["params"]["controller"]["head"]["kernel"] = jnp.zeros_like(
        params["params"]["controller"]["head"]["kernel"]
    )
    zero_head["params"]["controller"]["head"]["bias"] = jnp.zeros_like(params["params"]["controller"]["head"]["bias"])
    l0 = fn(zero_head)[0][0]
    np.testing.assert_allclose(
        float(l0), float(jnp.mean(jnp.abs(batch["expert_actions"] - batch["base_actions"]))), rtol=1e-5
    )


def test_sample_actions_from_cached_prefix_equals_uncached(tiny):
    params, batch = tiny
    noise = jax.random.normal(jax.random.key(4), batch["actions"].shape)
    args = (params, CFG, batch["obs"], batch["instruction"], jax.random.key(0))
    cached = inf.sample_actions(*args, noise=noise)
    uncached = inf.sample_actions_uncached(*args, noise=noise)
    assert cached.shape == (B, CFG.backbone.action_horizon, CFG.backbone.action_dim)
    assert float(jnp.abs(cached - noise).max()) > 1e-2  # the flow moved the sample
    np.testing.assert_allclose(np.asarray(cached), np.asarray(uncached), rtol=1e-4, atol=1e-5)


def test_infer_chunk_shares_one_context_and_predicts_future_tactile(tiny):
    params, batch = tiny
    key = jax.random.key(9)
    out = inf.infer_chunk(params, CFG, batch["obs"], batch["instruction"], key)
    k, p, lat = CFG.backbone.tactile_horizon, CFG.fine_num_patches, CFG.vmae.latent_dim
    assert out["coarse"].shape == (B, k, lat) and out["fine"].shape == (B, k, p, lat)
    np.testing.assert_array_equal(np.asarray(out["future_latents"]), np.asarray(out["coarse"]))
    assert bool(jnp.all(jnp.isfinite(out["fine"])))
    # T-CoT: <bos> then greedy tokens; the mask ends right after the first <eos>.
    ids, mask = np.asarray(out["tcot_ids"]), np.asarray(out["tcot_mask"])
    assert ids.shape == (B, 1 + CFG.tcot_max_new_tokens) and (ids[:, 0] == CFG.tcot_bos_id).all() and mask[:, 0].all()
    for row, mrow in zip(ids, mask):
        eos = np.flatnonzero(row[1:] == CFG.tcot_eos_id)
        n_valid = 1 + (eos[0] + 1 if eos.size else len(row) - 1)
        np.testing.assert_array_equal(mrow, np.arange(len(row)) < n_valid)
    # The chunk is the same as sample_actions with the same noise.
    k_act, _ = jax.random.split(key)
    noise = jax.random.normal(k_act, batch["actions"].shape, jnp.float32)
    same = inf.sample_actions(params, CFG, batch["obs"], batch["instruction"], key, noise=noise)
    np.testing.assert_allclose(np.asarray(out["actions"]), np.asarray(same), rtol=1e-5, atol=1e-6)


def test_controller_step_is_bounded_and_picks_the_current_step(tiny):
    params, batch = tiny
    bound = CFG.controller.residual_bound
    loud = jax.tree.map(lambda x: x, params)
    loud["params"]["controller"]["head"]["kernel"] = params["params"]["controller"]["head"]["kernel"] * 1e4
    base = batch["base_actions"]
    future = jax.random.normal(jax.random.key(1), (B, CFG.backbone.tactile_horizon, CFG.vmae.latent_dim))
    h = CFG.backbone.action_horizon
    diffs = []
    for i in range(h):
        a = inf.controller_step(loud, CFG, base, future, batch["obs"]["tactile"], i)
        diffs.append(np.asarray(a - base[:, i]))
    diffs = np.stack(diffs, 1)
    assert np.abs(diffs).max() <= bound + 1e-6
    assert np.abs(diffs).max() > 0.9 * bound  # saturated, so the bound is what held it
    per_row = inf.controller_step(loud, CFG, base, future, batch["obs"]["tactile"], jnp.array([0, 99]))
    np.testing.assert_allclose(
        np.asarray(per_row), np.asarray(base[:, [0, h - 1]][[0, 1], [0, 1]] + diffs[[0, 1], [0, h - 1]]), atol=1e-6
    )


def test_dagger_removes_tactile_only_at_inference_and_tacvla_gates_per_pad(tiny):
    params, batch = tiny
    dagger = dataclasses.replace(CFG, drop_tactile_at_inference=True)
    tacvla = make_variant("tacvla", "tiny")
    gated = dict(batch, contact=jnp.array([[True, False], [False, False]]))

    @jax.jit
    def inputs(params, batch):
        run = lambda cfg, inference: UniTacVLA(cfg).apply(params, batch, inference, method=UniTacVLA.backbone_inputs)
        return run(dagger, False), run(dagger, True), run(tacvla, False)

    train, infer, gate = inputs(params, gated)
    assert bool(train["tactile_mask"].all()) and not bool(infer["tactile_mask"].any())
    assert float(jnp.abs(infer["tactile"]).max()) == 0.0
    p = train["tactile"].shape[1] // 2
    np.testing.assert_array_equal(
        np.asarray(gate["tactile_mask"]), np.repeat([[True, False], [False, False]], p, axis=1)
    )
    assert float(jnp.abs(gate["tactile"][0, p:]).max()) == 0.0 and float(jnp.abs(gate["tactile"][0, :p]).max()) > 0.0


def test_every_variant_traces_both_stages_with_the_right_components():
    expect = {
        "vision_only": {"backbone"},
        "tacvla": {"backbone", "tactile_encoder"},
        "vla_touch": {"backbone", "bridge"},
        "tacmamba": {"backbone", "tactile_encoder", "history_encoder"},
        "abl_tactile_only": {"backbone", "tactile_encoder"},
        "abl_queries": {"backbone", "tactile_encoder"},
        "abl_tcot": {"backbone", "tactile_encoder", "tcot", "tcot_in_proj"},
        "abl_coarse": {"backbone", "tactile_encoder", "tcot", "tcot_in_proj", "coarse"},
        "abl_fine": {"backbone", "tactile_encoder", "tcot", "tcot_in_proj", "coarse", "fine_dit", "tcot_context_proj"},
    }
    full = expect["abl_fine"] | {"controller"}
    expect.update(unitac=full, abl_full=full, unitac_dagger=full)
    assert set(expect) == set(VARIANTS)
    for name in VARIANTS:
        cfg = make_variant(name, "tiny")
        params = abstract_params(cfg)
        assert set(params["params"]) == expect[name], name
        backbone = set(params["params"]["backbone"])
        assert ("tactile_in_proj" in backbone) == cfg.use_tactile_input, name
        assert ("tactile_queries" in backbone) == cfg.backbone.use_queries, name
        batch = dummy_batch(cfg, B)
        model = UniTacVLA(cfg)
        stage = lambda method: jax.eval_shape(
            lambda p, b: model.apply(p, b, jax.random.key(0), method=method), params, batch
        )
        loss, metrics = stage(UniTacVLA.stage1_loss)
        assert loss.shape == () and loss.dtype == jnp.float32, name
        if cfg.has_stage2:
            loss2, _ = stage(UniTacVLA.stage2_loss)
            assert loss2.shape == (), name
        else:
            with pytest.raises(ConfigError, match="no stage-2 component"):
                stage(UniTacVLA.stage2_loss)
    ladder_switches = [
        (c.backbone.use_queries, c.use_tcot, c.use_coarse, c.use_fine, c.use_controller)
        for c in map(lambda n: make_variant(n, "tiny"), ABLATION_LADDER)
    ]
    assert ladder_switches == [(0, 0, 0, 0, 0), (1, 0, 0, 0, 0), (1, 1, 0, 0, 0), (1, 1, 1, 0, 0)] + [
        (1, 1, 1, 1, 0),
        (1, 1, 1, 1, 1),
    ]


def test_vision_only_trains_without_tactile_and_vla_touch_bridge_refines():
    cfg = make_variant("vla_touch", "tiny")
    batch = random_batch(cfg, jax.random.key(5))
    del batch["obs"]["tactile"]  # vision-only stage 1 must not need tactile fields at all
    batch["force"] = jnp.ones((B, 3))
    key = jax.random.key(0, impl="rbg")

    @jax.jit
    def run(key):
        params = _randomise(init_params(cfg, key, batch), jax.random.fold_in(key, 1))
        model = UniTacVLA(cfg)
        s1 = model.apply(params, batch, key, method=UniTacVLA.stage1_loss)
        s2 = jax.value_and_grad(lambda p: model.apply(p, batch, key, method=UniTacVLA.stage2_loss)[0])(params)
        return s1, s2

    (l1, m1), (l2, g2) = run(key)
    assert set(m1) == {"loss", "l_action"} and np.isfinite(float(l1))
    norms = _group_norms(g2)
    assert norms["bridge"] > 0 and norms["backbone"] == 0.0 and np.isfinite(float(l2))


def test_config_validation_names_the_fix():
    with pytest.raises(ConfigError, match="use_fine needs use_coarse"):
        dataclasses.replace(CFG, use_coarse=False)
    with pytest.raises(ConfigError, match="use_queries"):
        dataclasses.replace(CFG, backbone=dataclasses.replace(CFG.backbone, use_queries=False))
    with pytest.raises(ConfigError, match="dit must match"):
        dataclasses.replace(CFG, dit=dataclasses.replace(CFG.dit, num_patches=7))
    with pytest.raises(ConfigError, match="one stage-2 refiner"):
        dataclasses.replace(CFG, bridge=make_variant("vla_touch", "tiny").bridge)
    with pytest.raises(ConfigError, match="unknown model variant"):
        make_variant("tacvlaa", "tiny")
    k16 = with_tactile_horizon(CFG, 16)
    assert (k16.backbone.num_queries, k16.dit.horizon, k16.controller.tactile_horizon) == (
        16 * CFG.backbone.queries_per_step,
        16,
        16,
    )


def test_pretrained_vmae_encoder_drops_in():
    params = abstract_params(CFG)
    vmae_shapes = jax.eval_shape(
        lambda: TactileVMAE(CFG.vmae).init(
            jax.random.key(0), jnp.zeros((1, 2, *CFG.vmae.image_hw, 3)), jax.random.key(1)
        )
    )
    vmae = jax.tree.map(lambda s: np.full(s.shape, 0.5, s.dtype), vmae_shapes)
    zeros = jax.tree.map(lambda s: np.zeros(s.shape, s.dtype), params)
    loaded = load_pretrained_vmae(zeros, vmae)
    assert all(float(x.min()) == 0.5 for x in jax.tree.leaves(loaded["params"]["tactile_encoder"]))
    assert all(float(np.abs(x).max()) == 0.0 for x in jax.tree.leaves(loaded["params"]["backbone"]))
    wrong = jax.eval_shape(
        lambda: TactileVMAE(dataclasses.replace(CFG.vmae, width=16)).init(
            jax.random.key(0), jnp.zeros((1, 2, *CFG.vmae.image_hw, 3)), jax.random.key(1)
        )
    )
    with pytest.raises(ValueError, match="does not match"):
        load_pretrained_vmae(zeros, jax.tree.map(lambda s: np.zeros(s.shape, s.dtype), wrong))


def test_config_round_trips_through_a_dict():
    from unitac_jax.config import from_dict, to_dict
    from unitac_jax.models.unitac import UniTacVLAConfig

    for name in ("unitac", "vla_touch", "tacmamba"):
        cfg = make_variant(name, "tiny")
        assert from_dict(UniTacVLAConfig, to_dict(cfg)) == cfg, name


def test_bf16_variant_and_predict_tactile_trace_with_fp32_outputs():
    """bf16 compute everywhere, fp32 losses and outputs (traced only: the numerics are tested on the backbone)."""
    from unitac_jax.models.variants import with_dtype

    for cfg in (with_dtype(CFG, "bfloat16"),):
        params = abstract_params(cfg)
        batch = dummy_batch(cfg, B)
        model = UniTacVLA(cfg)
        loss, _ = jax.eval_shape(
            lambda p, b: model.apply(p, b, jax.random.key(0), method=UniTacVLA.stage1_loss), params, batch
        )
        assert loss.dtype == jnp.float32
        obs, ins = batch["obs"], batch["instruction"]
        ctx = jax.eval_shape(lambda p: model.apply(p, batch, True, method=UniTacVLA.encode_context), params)
        assert ctx["kv_cache"][0].dtype == jnp.bfloat16
        out = jax.eval_shape(lambda p: inf.predict_tactile(p, cfg, obs, ins, jax.random.key(0)), params)
        k, lat = cfg.backbone.tactile_horizon, cfg.vmae.latent_dim
        assert out["coarse"].shape == (B, k, lat) and out["fine"].shape == (B, k, cfg.fine_num_patches, lat)
        assert out["fine"].dtype == jnp.float32 and out["coarse"].dtype == jnp.float32
        acts = jax.eval_shape(lambda p: inf.sample_actions(p, cfg, obs, ins, jax.random.key(0)), params)
        assert acts.dtype == jnp.float32 and acts.shape == batch["actions"].shape
