"""The latency optimisations of the inference path compute what the reference paths compute.

- `inference_params` (weights at rest in the compute dtype where every use casts them): bit-identical outputs.
- `controller_step` (class-token-only last VMAE block, one-row last controller block) = `controller_step_reference`.
- The VMAE's `global_only` and the controller's `rows` = the same entries of the full computation.
- `generate(..., stop_at_eos=True)` (while_loop ending at <eos>) = the fixed-length scan.
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from unitac_jax.models import inference as inf
from unitac_jax.models.controller import CONTROLLER_PRESETS, MixedController
from unitac_jax.models.qwen3 import QWEN3_PRESETS, Qwen3, generate
from unitac_jax.models.unitac import UniTacVLA, dummy_batch, init_params, random_params
from unitac_jax.models.variants import make_variant, with_dtype
from unitac_jax.models.vmae import VMAE_PRESETS, VMAEEncoder, synthetic_tactile_fields

B = 2
CFG = make_variant("unitac", "tiny")


def _randomise(params, key, scale=0.05):
    leaves, tree = jax.tree.flatten(params)
    keys = jax.random.split(key, len(leaves))
    return jax.tree.unflatten(tree, [p + scale * jax.random.normal(k, p.shape) for p, k in zip(leaves, keys)])


def _inputs(cfg, key):
    batch = dummy_batch(cfg, B)
    ks = jax.random.split(key, 6)
    th, tw = cfg.vmae.image_hw
    obs = dict(
        images=jax.random.randint(ks[0], batch["obs"]["images"].shape, 0, 256).astype(jnp.uint8),
        tactile=synthetic_tactile_fields(ks[1], B, (th, tw)),
        proprio=jax.random.uniform(ks[2], batch["obs"]["proprio"].shape, minval=-1, maxval=1),
    )
    li = cfg.instruction_len
    ins = dict(
        ids=jax.random.randint(ks[3], (B, li), 4, cfg.backbone.text_vocab_size),
        mask=jnp.arange(li)[None] < jnp.array([li, li - 2])[:, None],
    )
    b = cfg.backbone
    chunk = jax.random.uniform(ks[4], (B, b.action_horizon, b.action_dim), minval=-1, maxval=1)
    future = jax.random.normal(ks[5], (B, b.tactile_horizon, cfg.vmae.latent_dim))
    return obs, ins, chunk, future


@pytest.fixture(scope="module")
def tiny_params():
    # Random values of init_params' shapes (no init compile, ~1 min on the CI's CPU): these tests compare two
    # computations of the same function, which must agree for any parameter values.
    return random_params(CFG, seed=0, scale=0.05)


def test_inference_params_are_bit_identical_in_bf16_and_keep_fp32_reads(tiny_params):
    cfg = with_dtype(CFG, "bfloat16")
    assert inf.inference_params(tiny_params, CFG) is tiny_params  # fp32 compute: nothing to do
    fast = inf.inference_params(tiny_params, cfg)
    flat = {jax.tree_util.keystr(p): x for p, x in jax.tree_util.tree_flatten_with_path(fast)[0]}
    bf16 = [k for k, x in flat.items() if x.dtype == jnp.bfloat16]
    assert len(bf16) > len(flat) // 2
    # read in fp32 somewhere, so they must stay fp32: norm scales, the fp32 heads, the scaled embedding table
    for k, x in flat.items():
        if any(
            s in k
            for s in (
                "['scale']",
                "['modulation']",
                "['input_embedding']",
                "['controller']['head']",
                "['to_mean']",
                "['time_mlp_in']",
                "['action_out_proj']",
                "['cls_token']",
            )
        ):
            assert x.dtype == jnp.float32, k
    assert any("q_einsum" in k for k in bf16) and any("['fc1']" in k for k in bf16)

    obs, ins, chunk, future = _inputs(cfg, jax.random.key(2))
    key = jax.random.key(3)
    ref, out = (inf.infer_chunk(p, cfg, obs, ins, key) for p in (tiny_params, fast))
    assert set(ref) == set(out)
    for k in ref:
        np.testing.assert_array_equal(np.asarray(out[k]), np.asarray(ref[k]), err_msg=k)
    np.testing.assert_array_equal(
        np.asarray(inf.sample_actions(fast, cfg, obs, ins, key)),
        np.asarray(inf.sample_actions(tiny_params, cfg, obs, ins, key)),
    )
    idx = jnp.array([1, 3])
    np.testing.assert_array_equal(
        np.asarray(inf.controller_step(fast, cfg, chunk, future, obs["tactile"], idx)),
        np.asarray(inf.controller_step(tiny_params, cfg, chunk, future, obs["tactile"], idx)),
    )


def _bf16_leaves(cfg):
    params = jax.eval_shape(lambda: init_params(cfg, jax.random.key(0)))
    fast = jax.eval_shape(lambda p: inf.inference_params(p, cfg), params)
    return {
        jax.tree_util.keystr(p) for p, x in jax.tree_util.tree_flatten_with_path(fast)[0] if x.dtype == jnp.bfloat16
    }


def test_rematerialised_layers_are_stored_in_bf16_too():
    # Every GPU preset trains with remat on, so the layer scan's body wraps each layer in jax.checkpoint
    # (primitive `remat2`). Until 2026-12-17 the cast analysis stopped there, and the pi05 preset kept 2.3 B of
    # its 3.4 B weights in fp32 at inference, re-cast on every call. remat must not change what is castable.
    base = with_dtype(CFG, "bfloat16")
    remat = dataclasses.replace(base, backbone=dataclasses.replace(base.backbone, remat=True))
    plain, rematted = _bf16_leaves(base), _bf16_leaves(remat)
    assert any("['layers']['mlp']['gating_einsum']" in k for k in plain)
    assert rematted == plain


def test_scan_operand_split_is_read_on_this_jax():
    # jax <= 0.10 gives num_consts/num_carry, jax 0.11 a flat tree ft_in; the cast analysis needs the split to
    # tell a carried operand (rewritten each step: not castable) from a constant or a scanned-over weight.
    def f(c, k, xs):
        return jax.lax.scan(lambda carry, x: (carry * c + x, carry), k, xs)

    jaxpr = jax.make_jaxpr(f)(jnp.ones(3), jnp.ones(3), jnp.ones((4, 3))).jaxpr
    (eqn,) = [e for e in jaxpr.eqns if e.primitive.name == "scan"]
    assert inf._scan_consts_carry(eqn.params) == (1, 1)


def test_precomputed_norm_modulations_equal_the_per_step_computation(tiny_params):
    # The sampler computes the action expert's adaptive-norm modulations of all 10 Euler steps up front
    # (they depend on t alone); the reference recomputes them from t inside every step.
    from unitac_jax.models import flow
    from unitac_jax.models.unitac import UniTacVLA

    model = UniTacVLA(CFG)
    obs, ins, _, _ = _inputs(CFG, jax.random.key(6))
    ctx = jax.jit(lambda p: model.apply(p, {"obs": obs, "instruction": ins}, True, method=UniTacVLA.encode_context))(
        tiny_params
    )
    noise = jax.random.normal(jax.random.key(7), (B, CFG.backbone.action_horizon, CFG.backbone.action_dim))

    def per_step(p):
        def velocity(x, t):
            return model.apply(p, ctx["kv_cache"], ctx["context_mask"], x, t, method=UniTacVLA.action_velocity)

        return flow.euler_sample(velocity, noise, 10)

    ref = jax.jit(per_step)(tiny_params)
    out = jax.jit(lambda p: inf._sample_from_context(p, CFG, ctx, noise, 10))(tiny_params)
    mod = tiny_params["params"]["backbone"]["transformer"]["layers"]["pre_ffw_norm_1"]["modulation"]
    assert float(jnp.max(jnp.abs(mod["kernel"]))) > 0.01  # random, not the zero init: the norms are modulated
    np.testing.assert_allclose(np.asarray(out), np.asarray(ref), rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("variant", ["unitac", "unitac_dagger"])
def test_one_row_controller_step_equals_the_full_reference(tiny_params, variant):
    cfg = dataclasses.replace(CFG, drop_tactile_at_inference=variant == "unitac_dagger")
    params = jax.tree.map(lambda x: x, tiny_params)
    # a loud head, so the residual is far from zero and from the tanh bound
    params["params"]["controller"]["head"]["kernel"] = tiny_params["params"]["controller"]["head"]["kernel"] * 20
    obs, _, chunk, future = _inputs(cfg, jax.random.key(4))
    h = cfg.backbone.action_horizon
    for idx in (0, h - 1, jnp.array([0, 2]), jnp.array([h + 5, -3])):
        fast = inf.controller_step(params, cfg, chunk, future, obs["tactile"], idx)
        ref = inf.controller_step_reference(params, cfg, chunk, future, obs["tactile"], idx)
        np.testing.assert_allclose(np.asarray(fast), np.asarray(ref), rtol=1e-5, atol=1e-6)
    picked = np.clip(np.broadcast_to(np.asarray(idx), (B,)), 0, h - 1)
    assert np.abs(np.asarray(fast) - np.asarray(chunk)[np.arange(B), picked]).max() > 1e-3  # it did correct
    # the controller sub-tree alone (what the runtime exports) gives the same action
    sub = {"params": {k: params["params"][k] for k in ("tactile_encoder", "controller")}}
    np.testing.assert_array_equal(
        np.asarray(inf.controller_step(sub, cfg, chunk, future, obs["tactile"], 2)),
        np.asarray(inf.controller_step(params, cfg, chunk, future, obs["tactile"], 2)),
    )


def test_controller_step_passes_through_and_bridges_as_before():
    for name in ("vision_only", "vla_touch"):
        cfg = make_variant(name, "tiny")
        params = random_params(cfg, seed=1, scale=0.05)
        obs, _, chunk, future = _inputs(cfg, jax.random.key(5))
        fast = inf.controller_step(params, cfg, chunk, future, obs["tactile"], jnp.array([1, 2]))
        ref = inf.controller_step_reference(params, cfg, chunk, future, obs["tactile"], jnp.array([1, 2]))
        np.testing.assert_array_equal(np.asarray(fast), np.asarray(ref))
        if name == "vision_only":
            np.testing.assert_array_equal(np.asarray(fast), np.asarray(chunk)[np.arange(B), [1, 2]])


def test_vmae_global_only_and_controller_rows_equal_the_full_computation():
    vcfg = dataclasses.replace(VMAE_PRESETS["tiny"], depth=3)
    enc = VMAEEncoder(vcfg)
    fields = synthetic_tactile_fields(jax.random.key(0), 3, vcfg.image_hw)
    vp = enc.init(jax.random.key(1), fields)
    full = enc.apply(vp, fields)
    glob = enc.apply(vp, fields, global_only=True)
    assert set(glob) == {"global_mean", "global_logvar"}
    for k in glob:
        np.testing.assert_allclose(np.asarray(glob[k]), np.asarray(full[k]), rtol=1e-5, atol=1e-6)

    ccfg = CONTROLLER_PRESETS["tiny"]
    ctl = MixedController(ccfg)
    ks = jax.random.split(jax.random.key(2), 3)
    base = jax.random.normal(ks[0], (3, ccfg.horizon, ccfg.action_dim))
    future = jax.random.normal(ks[1], (3, ccfg.tactile_horizon, ccfg.latent_dim))
    rt = jax.random.normal(ks[2], (3, ccfg.num_pads, ccfg.latent_dim))
    cp = _randomise(ctl.init(jax.random.key(3), base, future, rt), jax.random.key(4), 0.2)
    res = ctl.apply(cp, base, future, rt)
    rows = jnp.array([[0, 5], [14, 14], [7, 1]])
    sel = ctl.apply(cp, base, future, rt, rows=rows)
    assert sel.shape == (3, 2, ccfg.action_dim)
    np.testing.assert_allclose(
        np.asarray(sel), np.asarray(res)[np.arange(3)[:, None], np.asarray(rows)], rtol=1e-5, atol=1e-6
    )
    assert float(jnp.abs(res).max()) > 1e-3


def test_generate_stop_at_eos_equals_the_fixed_length_scan():
    config = QWEN3_PRESETS["tiny"]
    model = Qwen3(config)
    prefix = jax.random.normal(jax.random.key(0), (2, 5, config.hidden_size))
    prompt = jnp.ones((2, 1), jnp.int32)
    params = model.init(jax.random.key(1), prompt, prefix)
    params = _randomise(params, jax.random.key(2), 0.3)
    n = 12
    free = np.asarray(generate(model, params, prefix, prompt, n))
    assert len(set(free[0].tolist())) > 1
    # never stopping, an eos one row emits early, one that ends every row at different steps, an eos at step 0
    candidates = [-1, int(free[0, 3]), int(free[1, 1]), int(free[0, 0])]
    for eos in candidates:
        scan = np.asarray(generate(model, params, prefix, prompt, n, eos_id=eos, pad_id=-7))
        loop = np.asarray(generate(model, params, prefix, prompt, n, eos_id=eos, pad_id=-7, stop_at_eos=True))
        np.testing.assert_array_equal(loop, scan, err_msg=f"eos {eos}")
    for m in (1, 9):  # no decode block at all; blocks that end exactly at max_new_tokens
        np.testing.assert_array_equal(
            np.asarray(generate(model, params, prefix, prompt, m, stop_at_eos=True)), free[:, :m]
        )


def test_exported_policy_functions_store_bf16_weights_and_match_fp32(tiny_params):
    """The export factory hands the runtime bf16-at-rest weights for a bf16 model: same outputs as fp32 masters."""
    from unitac_jax import config as config_lib
    from unitac_jax.data import episode as episode_lib
    from unitac_jax.data.normstats import compute_norm_stats
    from unitac_jax.export.model_policy import make_policy_functions
    from unitac_jax.schema import ObsSpec

    cfg = with_dtype(CFG, "bfloat16")
    norm = compute_norm_stats(
        [
            episode_lib.stack_episodes(
                [episode_lib.random_episode(np.random.default_rng(0), 20, ObsSpec(image_hw=(16, 16)))]
            )
        ]
    )
    config = {"model": config_lib.to_dict(cfg), "train": {"model": {"variant": "unitac", "size": "tiny"}}}
    pf = make_policy_functions(config, tiny_params, norm.to_dict())
    dtypes = {jnp.dtype(x.dtype).name for x in jax.tree.leaves(pf.chunk_params["model"])}
    assert dtypes == {"bfloat16", "float32"}
    assert any(x.dtype == jnp.bfloat16 for x in jax.tree.leaves(pf.controller_params["model"]))
    ex = pf.example_inputs(batch=1, seed=0)
    chunk = jax.jit(pf.chunk_fn)
    out = chunk(pf.chunk_params, ex["obs"], ex["instruction_ids"], ex["rng"])
    # the chunk's transformer is exported with one parameter set per layer (inference.per_layer_inference)
    assert "layers_0" in pf.chunk_params["model"]["params"]["backbone"]["transformer"]
    fp32_per_layer, _ = inf.per_layer_inference(tiny_params, cfg)
    ref = chunk({**pf.chunk_params, "model": fp32_per_layer}, ex["obs"], ex["instruction_ids"], ex["rng"])
    for k in out:
        np.testing.assert_array_equal(np.asarray(out[k]), np.asarray(ref[k]), err_msg=k)
    ctrl = jax.jit(pf.controller_fn)
    args = (ex["base_chunk"], ex["future_latents"], ex["tactile"], ex["step_idx"])
    fp32_ctrl = {k: fp32_per_layer["params"][k] for k in ("tactile_encoder", "controller")}  # q/k/v fused too
    np.testing.assert_array_equal(
        np.asarray(ctrl(pf.controller_params, *args)),
        np.asarray(ctrl({**pf.controller_params, "model": {"params": fp32_ctrl}}, *args)),
    )


@pytest.mark.parametrize("fuse", [False, True], ids=["per_layer", "per_layer_fused"])
def test_per_layer_parameters_compute_the_stacked_models_chunk(tiny_params, fuse):
    """inference.per_layer_inference splits the layer-stacked transformer weights into one set per layer (no
    per-call slice copies on a GPU) and, with `fuse_projections`, puts q/k/v and the GeGLU halves side by side
    (one matmul each, no weight transposes): its config's own parameter tree, and the same chunk."""
    from unitac_jax.models.unitac import abstract_params

    per_layer, cfg_pl = inf.per_layer_inference(tiny_params, CFG, fuse_projections=fuse)
    assert cfg_pl.backbone.per_layer_params and not CFG.backbone.per_layer_params
    assert cfg_pl.backbone.fused_projections == fuse
    shapes = lambda t: jax.tree.map(lambda x: tuple(x.shape), t)
    assert shapes(abstract_params(cfg_pl)) == shapes(per_layer)  # the modules declare exactly the converted tree
    tr = per_layer["params"]["backbone"]["transformer"]
    vision = per_layer["params"]["backbone"]["image_encoder"]
    assert "blocks_0" in vision
    assert "layers" not in tr and sorted(k for k in tr if k.startswith("layers_")) == [
        f"layers_{i}" for i in range(CFG.backbone.vlm.depth)
    ]
    assert ("qkv_fused_1" in tr["layers_0"]["attn"]) == fuse and ("q_einsum" in tr["layers_0"]["attn"]) != fuse
    assert ("gating_fused" in tr["layers_0"]["mlp_1"]) == fuse and ("qkv" in vision["blocks_0"]["attn"]) == fuse
    for module in ("tactile_encoder", "controller"):  # and the 30 Hz path's blocks: q/k/v as one matmul
        assert ("qkv" in per_layer["params"][module]["block_0"]["attn"]) == fuse
        assert getattr(cfg_pl, "vmae" if module == "tactile_encoder" else "controller").fused_qkv == fuse
    assert inf.per_layer_inference(per_layer, cfg_pl, fuse_projections=fuse)[0] is per_layer  # idempotent
    if not fuse:  # an unfused per-layer model converts to the fused layout as a stacked one does
        fused, cfg_fu = inf.per_layer_inference(per_layer, cfg_pl)
        direct, _ = inf.per_layer_inference(tiny_params, CFG)
        assert cfg_fu.backbone.fused_projections
        jax.tree.map(np.testing.assert_array_equal, fused, direct)
    one = dummy_batch(CFG, 2)
    ks = jax.random.split(jax.random.key(5), 3)
    obs = dict(
        one["obs"],
        tactile=jax.random.normal(ks[0], one["obs"]["tactile"].shape),
        proprio=jax.random.uniform(ks[1], one["obs"]["proprio"].shape, minval=-1, maxval=1),
        images=jax.random.randint(ks[2], one["obs"]["images"].shape, 0, 256).astype(jnp.uint8),
    )
    key = jax.random.key(7)
    a = inf.infer_chunk(tiny_params, CFG, obs, one["instruction"], key)
    b = inf.infer_chunk(per_layer, cfg_pl, obs, one["instruction"], key)
    assert float(jnp.max(jnp.abs(a["actions"]))) > 0.1
    for k in a:
        np.testing.assert_allclose(np.asarray(b[k], np.float32), np.asarray(a[k], np.float32), atol=2e-5, err_msg=k)
    _, _, chunk, future = _inputs(CFG, jax.random.key(8))
    for idx in (0, jnp.array([3, 9])):
        want = inf.controller_step(tiny_params, CFG, chunk, future, obs["tactile"], idx)
        np.testing.assert_allclose(
            inf.controller_step(per_layer, cfg_pl, chunk, future, obs["tactile"], idx), want, atol=2e-5
        )
    # a stacked cache handed to the per-layer transformer is refused by name
    model = UniTacVLA(cfg_pl)
    ctx = UniTacVLA(CFG).apply(
        tiny_params, {"obs": obs, "instruction": one["instruction"]}, True, method=UniTacVLA.encode_context
    )
    x = jnp.zeros((2, CFG.backbone.action_horizon, CFG.backbone.action_dim))
    with pytest.raises(ValueError, match="kv_cache must be"):
        model.apply(
            per_layer, ctx["kv_cache"], ctx["context_mask"], x, jnp.ones((2,)), method=UniTacVLA.action_velocity
        )


def test_inference_layout_options_are_validated():
    with pytest.raises(ValueError, match="fused_projections needs per_layer_params"):
        dataclasses.replace(CFG.backbone, fused_projections=True)
    with pytest.raises(ValueError, match="attention_impl must be 'xla' or 'cudnn'"):
        dataclasses.replace(CFG.backbone, attention_impl="flash")


def test_aligned_kv_cache_and_unrolled_flow_sample_the_same_actions(tiny_params):
    """BackboneConfig.kv_cache_align pads the cached context with masked keys (cache + action tokens a multiple
    of it), BackboneConfig.flow_unroll unrolls the Euler loop: the same chunk, in the stacked and the per-layer
    layout."""
    obs, ins, _, _ = _inputs(CFG, jax.random.key(11))
    noise = jax.random.normal(jax.random.key(12), (2, CFG.backbone.action_horizon, CFG.backbone.action_dim))
    ctx = UniTacVLA(CFG).apply(tiny_params, {"obs": obs, "instruction": ins}, True, method=UniTacVLA.encode_context)
    s, h = ctx["context_mask"].shape[1], CFG.backbone.action_horizon
    kv, mask = inf.align_kv_cache(ctx["kv_cache"], ctx["context_mask"], h, 64)
    assert (mask.shape[1] + h) % 64 == 0 and mask.shape[1] > s and not bool(jnp.any(mask[:, s:]))
    assert kv[0].shape[2] == mask.shape[1] and inf.align_kv_cache(kv, mask, h, 64)[1] is mask
    per_layer, cfg_pl = inf.per_layer_inference(tiny_params, CFG)
    for params, cfg in ((tiny_params, CFG), (per_layer, cfg_pl)):
        aligned = dataclasses.replace(cfg, backbone=dataclasses.replace(cfg.backbone, kv_cache_align=64))
        a = inf.sample_actions(params, cfg, obs, ins, None, noise=noise)
        b = inf.sample_actions(params, aligned, obs, ins, None, noise=noise)
        assert float(jnp.max(jnp.abs(a))) > 0.1
        np.testing.assert_allclose(np.asarray(b), np.asarray(a), atol=2e-5)
    unrolled = dataclasses.replace(aligned, backbone=dataclasses.replace(aligned.backbone, flow_unroll=10))
    np.testing.assert_allclose(
        np.asarray(inf.sample_actions(per_layer, unrolled, obs, ins, None, noise=noise, num_steps=10)),
        np.asarray(inf.sample_actions(per_layer, cfg_pl, obs, ins, None, noise=noise, num_steps=10)),
        atol=2e-5,
    )
    with pytest.raises(ValueError, match="kv_cache_align must be >= 1"):
        dataclasses.replace(CFG.backbone, kv_cache_align=0)
    with pytest.raises(ValueError, match="flow_unroll must be >= 1"):
        dataclasses.replace(CFG.backbone, flow_unroll=0)
