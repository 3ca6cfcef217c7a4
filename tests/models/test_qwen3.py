"""The T-CoT head: Qwen3 parity with Hugging Face (committed fixture), loader, masks, cache, counts, overfit."""

from __future__ import annotations

import dataclasses
import json
import os
import shutil

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from unitac_jax.config import ConfigError
from unitac_jax.models.hf_qwen3 import (
    CheckpointError,
    load_qwen3,
    params_from_hf,
    read_checkpoint_tensors,
    read_safetensors,
    save_qwen3,
)
from unitac_jax.models.qwen3 import (
    QWEN3_PRESETS,
    Qwen3,
    Qwen3Config,
    abstract_params,
    flops_per_token,
    generate,
    next_token_targets,
    num_params,
    qwen3_preset,
    tcot_loss,
)
from unitac_jax.models.tokenizer import SimTokenizer

FIXTURE = os.path.join(os.path.dirname(__file__), "..", "fixtures", "qwen3_tiny")
ATOL = 2e-5  # measured max |Δ| vs transformers 5.27 is 2.7e-6 (logits are O(1))


@pytest.fixture(scope="module")
def ref():
    return dict(np.load(os.path.join(FIXTURE, "reference.npz")))


@pytest.fixture(scope="module", params=["tied", "untied"])
def hf_model(request):
    # The builtin reader is what CI (no safetensors package) uses, so the parity tests go through it.
    config, params = load_qwen3(os.path.join(FIXTURE, request.param), backend="builtin")
    model = Qwen3(config)
    fwd = jax.jit(lambda p, ids, mask, prefix: model.apply({"params": p}, ids, prefix, attention_mask=mask))
    return request.param, config, params, fwd


# ------------------------------------------------------------------------------------ parity with HF


def test_logits_match_transformers(hf_model, ref):
    name, _, params, fwd = hf_model
    cases = {
        "plain": (ref["plain_ids"], None, None, None),
        "right": (ref["right_ids"], ref["right_mask"], None, ref["right_mask"]),
        "left": (ref["left_ids"], ref["left_mask"], None, ref["left_mask"]),
        "prefix": (ref["prefix_text_ids"], None, ref[f"{name}_prefix_embeds"], None),
    }
    for case, (ids, mask, prefix, valid) in cases.items():
        got = np.asarray(
            fwd(
                params,
                jnp.asarray(ids, jnp.int32),
                None if mask is None else jnp.asarray(mask),
                None if prefix is None else jnp.asarray(prefix),
            )
        )
        want = ref[f"{name}_{case}_logits"]
        assert got.shape == want.shape, case
        if valid is not None:  # padded query rows are undefined in both implementations
            got, want = got[valid], want[valid]
        err = np.abs(got - want).max()
        assert err < ATOL, f"{name}/{case}: max |logit diff| {err:.2e} vs transformers"
        assert np.abs(want).mean() > 0.3  # the comparison is not between near-zero numbers


def test_config_from_hf_dict_both_layouts():
    fixture_cfg = json.load(open(os.path.join(FIXTURE, "tied", "config.json")))
    assert "rope_parameters" in fixture_cfg  # transformers 5 layout
    c = Qwen3Config.from_hf_dict(fixture_cfg)
    assert (c.hidden_size, c.head_dim, c.num_key_value_heads, c.rope_theta, c.tie_word_embeddings) == (
        64,
        32,
        2,
        1e6,
        True,
    )
    # Qwen/Qwen3-0.6B's config.json as published (transformers 4.51 layout).
    hub = {
        "architectures": ["Qwen3ForCausalLM"],
        "attention_bias": False,
        "attention_dropout": 0.0,
        "bos_token_id": 151643,
        "eos_token_id": 151645,
        "head_dim": 128,
        "hidden_act": "silu",
        "hidden_size": 1024,
        "initializer_range": 0.02,
        "intermediate_size": 3072,
        "max_position_embeddings": 40960,
        "max_window_layers": 28,
        "model_type": "qwen3",
        "num_attention_heads": 16,
        "num_hidden_layers": 28,
        "num_key_value_heads": 8,
        "rms_norm_eps": 1e-06,
        "rope_scaling": None,
        "rope_theta": 1000000,
        "sliding_window": None,
        "tie_word_embeddings": True,
        "torch_dtype": "bfloat16",
        "transformers_version": "4.51.0",
        "use_cache": True,
        "use_sliding_window": False,
        "vocab_size": 151936,
    }
    assert Qwen3Config.from_hf_dict(hub) == QWEN3_PRESETS["qwen3-0.6b"]
    assert Qwen3Config.from_hf_dict(QWEN3_PRESETS["sim"].to_hf_dict()) == QWEN3_PRESETS["sim"]
    for bad, word in [
        ({"attention_bias": True}, "attention_bias"),
        ({"use_sliding_window": True}, "sliding"),
        ({"rope_scaling": {"rope_type": "yarn", "factor": 4.0}}, "yarn"),
        ({"model_type": "llama"}, "llama"),
    ]:
        with pytest.raises(ConfigError, match=word):
            Qwen3Config.from_hf_dict({**hub, **bad})
    with pytest.raises(ConfigError, match="multiple of"):
        dataclasses.replace(QWEN3_PRESETS["tiny"], num_key_value_heads=3)


# ------------------------------------------------------------------------------------------- loader


def _copy_fixture(tmp_path, name, **config_changes):
    d = tmp_path / f"{name}_{len(list(tmp_path.iterdir()))}"
    shutil.copytree(os.path.join(FIXTURE, name), d)
    cfg = json.load(open(d / "config.json"))
    cfg.update(config_changes)
    json.dump(cfg, open(d / "config.json", "w"))
    return str(d)


def test_loader_refuses_shape_mismatch_naming_tensor_and_shapes(tmp_path):
    d = _copy_fixture(tmp_path, "tied", intermediate_size=100)
    with pytest.raises(CheckpointError) as e:
        load_qwen3(d, backend="builtin")
    msg = str(e.value)
    assert "model.layers.0.mlp.gate_proj.weight" in msg and "(128, 64)" in msg and "(100, 64)" in msg
    # An untied config over a tied checkpoint has no head to load.
    d = _copy_fixture(tmp_path, "tied", tie_word_embeddings=False)
    with pytest.raises(CheckpointError, match="lm_head.weight"):
        load_qwen3(d)
    d = _copy_fixture(tmp_path, "untied", num_hidden_layers=2)
    with pytest.raises(CheckpointError, match="model.layers.2"):
        load_qwen3(d)


def test_builtin_reader_reads_bf16_and_matches_safetensors_package():
    path = os.path.join(FIXTURE, "untied", "model.safetensors")
    builtin = read_safetensors(path, backend="builtin")
    assert builtin["model.embed_tokens.weight"].dtype.name == "bfloat16"
    pytest.importorskip("safetensors")
    package = read_safetensors(path, backend="safetensors")
    assert sorted(builtin) == sorted(package)
    for k in builtin:
        np.testing.assert_array_equal(builtin[k].astype(np.float32), package[k].astype(np.float32))


def test_save_then_load_roundtrip(tmp_path):
    config, params = load_qwen3(os.path.join(FIXTURE, "untied"))
    save_qwen3(str(tmp_path / "out"), config, params)
    config2, params2 = load_qwen3(str(tmp_path / "out"), backend="builtin")
    assert config2 == config
    jax.tree_util.tree_map(np.testing.assert_array_equal, params, params2)
    raw = read_checkpoint_tensors(str(tmp_path / "out"))
    assert raw["model.layers.1.self_attn.q_proj.weight"].shape == (6 * 16, 48)  # torch [out, in] layout
    with pytest.raises(CheckpointError, match="does not use"):
        params_from_hf(config, {**raw, "model.layers.0.self_attn.q_proj.bias": np.zeros(96, np.float32)})


# ------------------------------------------------------------------------------------ prefix-LM rule


@pytest.fixture(scope="module")
def tiny():
    config = QWEN3_PRESETS["tiny"]
    model = Qwen3(config)
    ids = jnp.zeros((2, 8), jnp.int32)
    params = jax.jit(model.init)(jax.random.key(0), ids, jnp.zeros((2, 4, config.hidden_size)))
    # Larger weights than the init so that every dependency shows clearly above float noise.
    params = jax.tree_util.tree_map(lambda p: p * 5.0 if p.ndim >= 2 else p, params)
    hidden = jax.jit(lambda p, ids, pre, pm, am: model.apply(p, ids, pre, pm, am, method=Qwen3.hidden_states))
    return config, model, params, hidden


def test_prefix_lm_mask(tiny):
    config, model, params, hidden = tiny
    key = jax.random.key(3)
    ids = jax.random.randint(key, (2, 8), 4, config.vocab_size)
    prefix = jax.random.normal(key, (2, 4, config.hidden_size))
    ones = jnp.ones((2, 4), bool), jnp.ones((2, 8), bool)
    base = hidden(params, ids, prefix, *ones)  # [B, 4 + 8, D]
    # Changing text token 5 changes nothing before it (prefix included) and something from it on.
    changed = hidden(params, ids.at[:, 5].set((ids[:, 5] + 1) % config.vocab_size), prefix, *ones)
    diff = np.abs(np.asarray(changed - base)).max(axis=(0, 2))
    assert diff[: 4 + 5].max() == 0.0 and diff[4 + 5 :].min() > 1e-4
    # Changing the LAST prefix token changes the first prefix token's state: the prefix is bidirectional.
    changed = hidden(params, ids, prefix.at[:, 3].add(1.0), *ones)
    diff = np.abs(np.asarray(changed - base)).max(axis=(0, 2))
    assert diff.min() > 1e-4
    # A masked-out prefix token is invisible to everyone else.
    pmask = jnp.ones((2, 4), bool).at[:, 2].set(False)
    a = hidden(params, ids, prefix, pmask, ones[1])
    b = hidden(params, ids, prefix.at[:, 2].add(3.0), pmask, ones[1])
    keep = np.array([0, 1, 3] + list(range(4, 12)))
    np.testing.assert_array_equal(np.asarray(a)[:, keep], np.asarray(b)[:, keep])


def test_padding_does_not_change_real_positions(tiny):
    config, model, params, _ = tiny
    ids = jax.random.randint(jax.random.key(5), (1, 6), 4, config.vocab_size)
    alone = jax.jit(model.apply)(params, ids)
    # One batch: right padding, left padding, and right padding with other junk in the padded slots.
    real = jnp.arange(9) < 6
    rows = jnp.concatenate(
        [
            jnp.pad(ids, ((0, 0), (0, 3))),
            jnp.pad(ids, ((0, 0), (3, 0))),
            jnp.pad(ids, ((0, 0), (0, 3)), constant_values=9),
        ]
    )
    mask = jnp.stack([real, jnp.roll(real, 3), real])
    logits = jax.jit(lambda p, i, m: model.apply(p, i, attention_mask=m))(params, rows, mask)
    np.testing.assert_allclose(logits[0, :6], alone[0], atol=1e-5)
    np.testing.assert_allclose(logits[1, 3:], alone[0], atol=1e-5)
    np.testing.assert_allclose(logits[2, :6], alone[0], atol=1e-5)


def test_bad_inputs_raise_clear_errors(tiny):
    config, model, params, _ = tiny
    ids = jnp.zeros((2, 5), jnp.int32)
    with pytest.raises(ValueError, match="hidden_size=32"):
        model.apply(params, ids, jnp.zeros((2, 3, 16)))
    with pytest.raises(ValueError, match="attention_mask"):
        model.apply(params, ids, attention_mask=jnp.ones((2, 4), bool))
    with pytest.raises(ValueError, match="integer token ids"):
        model.apply(params, jnp.zeros((2, 5)))
    with pytest.raises(ValueError, match="max_position_embeddings=512"):
        model.apply(params, jnp.zeros((1, 510), jnp.int32), jnp.zeros((1, 3, 32)))
    with pytest.raises(ValueError, match="needs rng"):
        generate(model, params, None, ids, 3, temperature=0.5)


def test_bf16_compute_tracks_fp32(tiny):
    config, model, params, _ = tiny
    ids = jax.random.randint(jax.random.key(6), (2, 8), 4, config.vocab_size)
    ref_logits = jax.jit(model.apply)(params, ids)
    bf16 = jax.jit(Qwen3(config, dtype=jnp.bfloat16).apply)(params, ids)
    assert bf16.dtype == jnp.float32
    rel = float(jnp.abs(bf16 - ref_logits).max() / jnp.abs(ref_logits).max())
    assert rel < 0.05, rel
    assert all(p.dtype == jnp.float32 for p in jax.tree_util.tree_leaves(params))


# ------------------------------------------------------------------------------------ KV-cache decode


def test_cached_generation_equals_full_reforward(ref):
    config, params = load_qwen3(os.path.join(FIXTURE, "tied"))
    model = Qwen3(config)
    params = {"params": params}
    prefix = jnp.asarray(ref["tied_prefix_embeds"])
    # Ragged prompts, left-padded, as generate() asks.
    prompt = jnp.asarray(ref["left_ids"][:2, -4:], jnp.int32)
    pmask = jnp.asarray([[True] * 4, [False, True, True, True]])
    n = 6
    out = np.asarray(generate(model, params, prefix, prompt, n, prompt_mask=pmask))
    # Reference: the full teacher-forced forward on a fixed-size buffer (one compile), right-padded with
    # the not-yet-generated slots masked out; causal attention makes those slots irrelevant.
    fwd = jax.jit(lambda ids, mask: model.apply(params, ids, prefix, attention_mask=mask))
    seq = jnp.concatenate([prompt, jnp.zeros((2, n), jnp.int32)], axis=1)
    for t in range(n):
        mask = jnp.concatenate([pmask, jnp.arange(n)[None].repeat(2, 0) < t], axis=1)
        nxt = jnp.argmax(fwd(seq, mask)[:, 4 + t - 1], axis=-1).astype(jnp.int32)
        assert np.array_equal(np.asarray(nxt), out[:, t]), f"step {t}: {nxt} vs {out[:, t]}"
        seq = seq.at[:, 4 + t].set(nxt)
    assert len(set(out[0].tolist())) > 1  # a real sequence, not one repeated token
    # eos handling: everything after a row's first eos is padding; eos and pad are traced (no recompile).
    eos = int(out[0, 2])
    first = out[0].tolist().index(eos)
    out_eos = np.asarray(generate(model, params, prefix, prompt, n, prompt_mask=pmask, eos_id=eos, pad_id=-1))
    assert out_eos[0, : first + 1].tolist() == out[0, : first + 1].tolist() and (out_eos[0, first + 1 :] == -1).all()
    sampled = generate(model, params, prefix, prompt, n, prompt_mask=pmask, temperature=1.0, rng=jax.random.key(1))
    assert sampled.shape == (2, n) and int(sampled.min()) >= 0 and int(sampled.max()) < config.vocab_size


# ------------------------------------------------------------------------------------ sizes and loss


def test_qwen3_0p6b_param_count_by_hand():
    d, inter, layers, heads, kv, hd, vocab = 1024, 3072, 28, 16, 8, 128, 151936
    embed = vocab * d  # 155,582,464 (tied: also the LM head)
    attn = d * heads * hd + 2 * d * kv * hd + heads * hd * d + 2 * hd  # q, k, v, o + q_norm, k_norm
    mlp = 3 * d * inter  # gate, up, down
    norms = 2 * d  # input_layernorm, post_attention_layernorm
    total = embed + layers * (attn + mlp + norms) + d  # + final norm
    assert total == 596_049_920
    shapes = abstract_params(QWEN3_PRESETS["qwen3-0.6b"])
    assert num_params(shapes) == total
    assert "lm_head" not in shapes
    # Forward FLOPs: 2 per weight of every matmul (the tied head counts once more than the embedding
    # lookup, which is free) plus QK^T and AV over the context.
    assert flops_per_token(QWEN3_PRESETS["qwen3-0.6b"], 0) == 2 * total
    assert flops_per_token(QWEN3_PRESETS["qwen3-0.6b"], 100) == 2 * total + layers * 4 * heads * hd * 100
    untied = abstract_params(dataclasses.replace(QWEN3_PRESETS["tiny"], tie_word_embeddings=False))
    assert untied["lm_head"]["kernel"].shape == (32, 128)


def test_tcot_loss_is_masked_token_cross_entropy():
    logits = jnp.log(jnp.array([[[0.5, 0.25, 0.25], [0.1, 0.8, 0.1], [1 / 3, 1 / 3, 1 / 3]]]))
    targets = jnp.array([[0, 1, 2]])
    mask = jnp.array([[1, 1, 0]])
    want = -(np.log(0.5) + np.log(0.8)) / 2
    np.testing.assert_allclose(tcot_loss(logits, targets, mask), want, rtol=1e-6)
    # A masked position's logits do not matter.
    np.testing.assert_allclose(tcot_loss(logits.at[0, 2].set(9.0), targets, mask), want, rtol=1e-6)
    t, m = next_token_targets(jnp.array([[1, 7, 8, 2, 0]]), jnp.array([[1, 1, 1, 1, 0]]))
    assert t.tolist() == [[7, 8, 2, 0, 0]] and m.tolist() == [[True, True, True, False, False]]


TCOT_TEXTS = [
    "stage: contact. intensity: moderate. slip risk: low. tactile should dominate; push gently.",
    "stage: holding. intensity: light. slip risk: high. vision cannot see the contact; tighten the grip.",
    "stage: loose. intensity: none. slip risk: low. vision should dominate; approach the usb.",
    "stage: contact. intensity: strong. slip risk: medium. balanced; back off 2.5 mm and realign.",
]


def test_overfit_tcot_sentences_and_greedy_reproduces_them():
    tok = SimTokenizer.from_texts(TCOT_TEXTS)
    config = qwen3_preset("tiny", vocab_size=tok.vocab_size, hidden_size=64, intermediate_size=128, head_dim=16)
    model = Qwen3(config)
    ids, mask = tok.encode_batch(TCOT_TEXTS, add_bos=True, add_eos=True)
    ids, mask = jnp.asarray(ids), jnp.asarray(mask)
    targets, tmask = next_token_targets(ids, mask)
    # Each sentence gets its own "tactile" prefix: generation must read the prefix to pick its sentence.
    prefix = jax.random.normal(jax.random.key(7), (len(TCOT_TEXTS), 3, config.hidden_size))
    params = jax.jit(model.init)(jax.random.key(0), ids, prefix)
    opt = optax.adam(3e-3)
    state = opt.init(params)

    @jax.jit
    def step(params, state):
        loss, grads = jax.value_and_grad(
            lambda p: tcot_loss(model.apply(p, ids, prefix, attention_mask=mask), targets, tmask)
        )(params)
        updates, state = opt.update(grads, state)
        return optax.apply_updates(params, updates), state, loss

    losses = []
    for _ in range(150):
        params, state, loss = step(params, state)
        losses.append(float(loss))
    assert losses[-1] < 0.05 * losses[0], (losses[0], losses[-1])
    out = generate(model, params, prefix, ids[:, :1], int(ids.shape[1]), eos_id=tok.eos_id, pad_id=tok.pad_id)
    decoded = [tok.decode(row) for row in np.asarray(out)]
    assert decoded == TCOT_TEXTS
