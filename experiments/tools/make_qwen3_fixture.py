"""Make the Qwen3 parity fixture in tests/fixtures/qwen3_tiny/ with Hugging Face transformers.

Needs torch, transformers, tokenizers (not needed by the tests, which only read the committed outputs):

    pip install torch transformers safetensors tokenizers
    python experiments/tools/make_qwen3_fixture.py [--out tests/fixtures/qwen3_tiny]

What it writes:
- tokenizer.json + tokenizer_config.json: a tiny byte-level BPE (Qwen3's tokenizer family) trained on a few
  T-CoT-like sentences, with Qwen3's special-token names;
- tied/ and untied/: two tiny random Qwen3ForCausalLM checkpoints written by `save_pretrained`
  (config.json + model.safetensors). `tied` is GQA (4 query heads on 2 kv heads, head_dim*heads != hidden,
  like Qwen3-0.6B) with tied embeddings stored in fp32; `untied` has 3 query heads per kv head, 3 layers,
  a separate LM head, other rope_theta / eps, and is stored in bf16 (its reference logits are computed
  from the same bf16-rounded weights in fp32, so the bf16 reader path is checked exactly);
- reference.npz: inputs and fp32 reference logits for each checkpoint:
    plain_ids [2, L]                         -> {v}_plain_logits
    right_ids, right_mask (right padding)    -> {v}_right_logits
    left_ids, left_mask, left_positions      -> {v}_left_logits   (positions = cumsum(mask) - 1, HF generate)
    prefix_embeds [2, P, D_v], prefix_text_ids, prefix-LM 4-D mask -> {v}_prefix_logits (text positions)
    tok_texts / tok_ids / tok_lengths: the tokenizer's encodings of a few sentences
- manifest.json: library versions and shapes.

Weights are drawn with larger-than-default scales (std 0.1 projections, norm weights in [0.5, 1.5]) so that
logits are O(1) and every part of the forward (q/k norms especially) moves them measurably.
"""

from __future__ import annotations

import argparse
import json
import os
import platform

import numpy as np

SENTENCES = [
    "stage: contact. intensity: moderate. slip risk: low. the pad sees the usb edge; trust touch.",
    "stage: holding. intensity: light. slip risk: high. vision cannot see the contact; tactile should dominate.",
    "stage: loose. intensity: none. slip risk: low. the gripper is open; vision guides the approach.",
    "guidance: press gently, keep the plug aligned and slow down before insertion.",
    "the gear meshes: shear rises on the left pad, so rotate a little and push 4.3 mm.",
]


def make_tokenizer(out: str):
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers, trainers

    tok = Tokenizer(models.BPE())
    tok.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    tok.decoder = decoders.ByteLevel()
    specials = ["<|endoftext|>", "<|im_start|>", "<|im_end|>"]
    trainer = trainers.BpeTrainer(
        vocab_size=320,
        special_tokens=specials,
        min_frequency=2,
        initial_alphabet=pre_tokenizers.ByteLevel.alphabet(),
        show_progress=False,
    )
    tok.train_from_iterator(SENTENCES * 4, trainer)
    tok.save(os.path.join(out, "tokenizer.json"))
    with open(os.path.join(out, "tokenizer_config.json"), "w") as f:
        json.dump(
            {
                "eos_token": "<|im_end|>",
                "pad_token": "<|endoftext|>",
                "bos_token": None,
                "tokenizer_class": "PreTrainedTokenizerFast",
            },
            f,
            indent=2,
        )
    return tok


def randomise(model, torch, gen):
    with torch.no_grad():
        for name, p in model.named_parameters():
            if name.endswith("norm.weight"):
                p.copy_(0.5 + torch.rand(p.shape, generator=gen))
            else:
                p.copy_(0.1 * torch.randn(p.shape, generator=gen))


def prefix_lm_mask(torch, valid: np.ndarray, prefix_len: int):
    """Float 4-D mask [B, 1, T, T] (0 = attend, finfo.min = blocked): prefix bidirectional, text causal."""
    t = valid.shape[1]
    q = np.arange(t)[:, None]
    k = np.arange(t)[None, :]
    allowed = ((k < prefix_len) | (k <= q))[None] & valid[:, None, :] & valid[:, :, None]
    m = np.where(allowed, 0.0, np.finfo(np.float32).min).astype(np.float32)
    return torch.from_numpy(m[:, None])


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "--out", default=os.path.join(os.path.dirname(__file__), "..", "..", "tests", "fixtures", "qwen3_tiny")
    )
    args = ap.parse_args()
    out = os.path.abspath(args.out)
    os.makedirs(out, exist_ok=True)

    import tokenizers
    import torch
    import transformers
    from transformers import Qwen3Config, Qwen3ForCausalLM

    torch.manual_seed(0)
    gen = torch.Generator().manual_seed(1234)
    rng = np.random.default_rng(1234)
    tok = make_tokenizer(out)
    vocab = tok.get_vocab_size()

    ref: dict[str, np.ndarray] = {}
    tok_rows = [tok.encode(s, add_special_tokens=False).ids for s in SENTENCES]
    width = max(map(len, tok_rows))
    ref["tok_texts"] = np.array(SENTENCES)
    ref["tok_lengths"] = np.array([len(r) for r in tok_rows], np.int32)
    ref["tok_ids"] = np.array([r + [-1] * (width - len(r)) for r in tok_rows], np.int32)

    # Inputs shared by both checkpoints.
    length = 12
    plain = np.array([tok_rows[0][:length], tok_rows[1][:length]], np.int64)
    right_mask = np.ones((3, length), bool)
    right_mask[1, 7:] = False
    right_mask[2, 3:] = False
    right = rng.integers(0, vocab, (3, length))
    left_mask = right_mask[:, ::-1].copy()
    left = rng.integers(0, vocab, (3, length))
    left_pos = np.maximum(np.cumsum(left_mask, axis=1) - 1, 0)
    prefix_len, prefix_text = 5, rng.integers(0, vocab, (2, 9))
    ref.update(
        plain_ids=plain,
        right_ids=right,
        right_mask=right_mask,
        left_ids=left,
        left_mask=left_mask,
        left_positions=left_pos,
        prefix_text_ids=prefix_text,
    )

    variants = {
        "tied": dict(
            hidden_size=64,
            intermediate_size=128,
            num_hidden_layers=2,
            num_attention_heads=4,
            num_key_value_heads=2,
            head_dim=32,
            rope_theta=1_000_000.0,
            rms_norm_eps=1e-6,
            tie_word_embeddings=True,
            store=torch.float32,
        ),
        "untied": dict(
            hidden_size=48,
            intermediate_size=96,
            num_hidden_layers=3,
            num_attention_heads=6,
            num_key_value_heads=2,
            head_dim=16,
            rope_theta=10_000.0,
            rms_norm_eps=1e-5,
            tie_word_embeddings=False,
            store=torch.bfloat16,
        ),
    }
    manifest = {
        "made_by": "experiments/tools/make_qwen3_fixture.py",
        "torch": torch.__version__,
        "transformers": transformers.__version__,
        "tokenizers": tokenizers.__version__,
        "numpy": np.__version__,
        "python": platform.python_version(),
        "attn_implementation": "eager",
        "variants": {},
    }
    for name, spec in variants.items():
        store = spec.pop("store")
        cfg = Qwen3Config(
            vocab_size=vocab,
            max_position_embeddings=128,
            attention_bias=False,
            pad_token_id=tok.token_to_id("<|endoftext|>"),
            eos_token_id=tok.token_to_id("<|im_end|>"),
            **spec,
        )
        cfg._attn_implementation = "eager"
        model = Qwen3ForCausalLM(cfg).eval()
        randomise(model, torch, gen)
        if not cfg.tie_word_embeddings:
            assert model.lm_head.weight.data_ptr() != model.model.embed_tokens.weight.data_ptr()
        # Round the weights to the storage dtype first, so the fp32 reference uses exactly the stored
        # weights. (Not `model.to(bf16)`: that would also round the rotary inv_freq buffer.)
        with torch.no_grad():
            for p in model.parameters():
                p.copy_(p.to(store).to(torch.float32))

        def run(ids, mask=None, positions=None, embeds=None, mask4d=None):
            kw = {}
            if embeds is not None:
                kw["inputs_embeds"] = embeds
            else:
                kw["input_ids"] = torch.from_numpy(np.asarray(ids, np.int64))
            if mask4d is not None:
                kw["attention_mask"] = mask4d
            elif mask is not None:
                kw["attention_mask"] = torch.from_numpy(mask.astype(np.int64))
            if positions is not None:
                kw["position_ids"] = torch.from_numpy(np.array(positions, np.int64))
            with torch.no_grad():
                return model(**kw).logits.float().numpy()

        ref[f"{name}_plain_logits"] = run(plain)
        ref[f"{name}_right_logits"] = run(right, right_mask)
        ref[f"{name}_left_logits"] = run(left, left_mask, left_pos)
        prefix = rng.normal(size=(2, prefix_len, cfg.hidden_size)).astype(np.float32)
        with torch.no_grad():
            text_emb = model.model.embed_tokens(torch.from_numpy(prefix_text.astype(np.int64)))
        embeds = torch.cat([torch.from_numpy(prefix), text_emb], dim=1)
        valid = np.ones((2, prefix_len + prefix_text.shape[1]), bool)
        positions = np.broadcast_to(np.arange(valid.shape[1]), valid.shape)
        logits = run(None, positions=positions, embeds=embeds, mask4d=prefix_lm_mask(torch, valid, prefix_len))
        ref[f"{name}_prefix_embeds"] = prefix
        ref[f"{name}_prefix_logits"] = logits[:, prefix_len:]

        model.to(store).save_pretrained(os.path.join(out, name), safe_serialization=True)
        manifest["variants"][name] = {
            "stored_dtype": str(store).replace("torch.", ""),
            "vocab_size": vocab,
            **{k: v for k, v in spec.items()},
            "logit_abs_mean": float(np.abs(ref[f"{name}_plain_logits"]).mean()),
        }
        # transformers may write a generation_config.json; the fixture needs only config + weights.
        gc = os.path.join(out, name, "generation_config.json")
        if os.path.exists(gc):
            os.remove(gc)

    np.savez_compressed(os.path.join(out, "reference.npz"), **ref)
    with open(os.path.join(out, "manifest.json"), "w") as f:
        json.dump(manifest, f, indent=2)
    for name in variants:
        os.chmod(os.path.join(out, name, "model.safetensors"), 0o644)
    total = sum(os.path.getsize(os.path.join(d, f)) for d, _, fs in os.walk(out) for f in fs)
    print(f"wrote {out} ({total / 1e6:.2f} MB): {json.dumps(manifest, indent=1)}")


if __name__ == "__main__":
    main()
