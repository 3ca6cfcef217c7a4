"""T-CoT tokenizers: the sim word-level tokenizer and the Hugging Face tokenizer.json wrapper."""

from __future__ import annotations

import builtins
import json
import os
import shutil

import numpy as np
import pytest

from unitac_jax.models.hf_qwen3 import CheckpointError, load_qwen3_pretrained, read_safetensors, write_safetensors
from unitac_jax.models.tokenizer import HFTokenizer, SimTokenizer

FIXTURE = os.path.join(os.path.dirname(__file__), "..", "fixtures", "qwen3_tiny")

TEXTS = [
    "stage: contact. intensity: moderate. slip risk: low.\nvisibility: wrist occluded, first_person clear.\n"
    "dominant: tactile. guidance: push 4.3 mm, keep shear below 1.05.",
    "stage: holding. intensity: light. slip risk: high.\nguidance: tighten the grip (slowly); re-check contact!",
    "stage: loose. intensity: none. slip risk: low. dominant: vision.",
]


@pytest.fixture(scope="module")
def tok():
    return SimTokenizer.from_texts(TEXTS)


def test_round_trip_is_exact_for_in_vocabulary_text(tok):
    for text in TEXTS:
        ids = tok.encode(text, add_bos=True, add_eos=True)
        assert ids[0] == tok.bos_id and ids[-1] == tok.eos_id and tok.unk_id not in ids
        assert tok.decode(ids) == text
    # Words, digits and punctuation are separate tokens; "4.3" needs no number tokens.
    assert [tok.tokens[i] for i in tok.encode("push 4.3 mm")] == ["push", "4", ".", "3", "mm"]
    # A new sentence of known tokens round-trips too, newlines, brackets and hyphens included.
    text = "slip risk: moderate.\nstage: contact (slowly), re-check 1.05!"
    assert tok.unknown_tokens(text) == [] and tok.decode(tok.encode(text)) == text


def test_vocabulary_from_a_word_list_decodes_running_text():
    # Building from a bare word list (as the training pipeline may) must still encode real sentences.
    words = sorted({w for t in TEXTS for w in SimTokenizer.normalize(t).replace("\n", " ").split()})
    from_words = SimTokenizer.from_texts([" ".join(words) + "\n"])
    for text in TEXTS:
        assert from_words.unknown_tokens(text) == []
        assert from_words.decode(from_words.encode(text)) == text


def test_normalisation_and_unknown_words(tok):
    assert tok.decode(tok.encode("  Stage :   CONTACT .  ")) == "stage: contact."
    assert SimTokenizer.normalize("Stage:\t CONTACT.  \n  slip risk : low") == "stage: contact.\nslip risk: low"
    ids = tok.encode("stage: wobbly contact")
    assert ids.count(tok.unk_id) == 1
    assert tok.decode(ids) == "stage: <unk> contact"
    with pytest.raises(ValueError, match="wobbly"):
        tok.encode("stage: wobbly contact", strict=True)
    assert tok.unknown_tokens("a wobbly zebra") == ["a", "wobbly", "zebra"]


def test_vocabulary_is_deterministic_and_ordered(tok):
    assert tok.tokens[:4] == ["<pad>", "<bos>", "<eos>", "<unk>"]
    assert SimTokenizer.from_texts(list(reversed(TEXTS))).tokens == tok.tokens
    # Most frequent first: '.' is the commonest piece in TEXTS.
    assert tok.tokens[4] == "."
    small = SimTokenizer.from_texts(TEXTS, max_size=10)
    assert small.vocab_size == 10 and small.tokens == tok.tokens[:10]


def test_save_load_json(tok, tmp_path):
    path = tmp_path / "tok.json"
    tok.save(str(path))
    again = SimTokenizer.load(str(path))
    assert again.tokens == tok.tokens
    assert again.encode(TEXTS[0]) == tok.encode(TEXTS[0])
    with pytest.raises(ValueError, match="HFTokenizer"):
        SimTokenizer.load(os.path.join(FIXTURE, "tokenizer.json"))


def test_encode_batch_padding(tok):
    ids, mask = tok.encode_batch(["stage: loose.", "stage: contact. intensity: light."])
    assert ids.dtype == np.int32 and ids.shape == mask.shape == (2, 10)
    assert mask[0].sum() == 6 and not mask[0, 6:].any() and (ids[0, 6:] == tok.pad_id).all()
    assert ids[0, 0] == tok.bos_id and ids[0, 5] == tok.eos_id
    left, lmask = tok.encode_batch(["stage: loose.", "stage: contact. intensity: light."], left_pad=True)
    np.testing.assert_array_equal(left[0, 4:], ids[0, :6])
    assert not lmask[0, :4].any() and lmask[0, 4:].all()
    with pytest.raises(ValueError, match="max_len=4"):
        tok.encode_batch(["stage: loose."], max_len=4)
    cut, _ = tok.encode_batch(["stage: loose."], max_len=4, truncate=True)
    assert cut.shape == (1, 4)


def test_hf_tokenizer_matches_fixture_ids():
    pytest.importorskip("tokenizers")
    ref = np.load(os.path.join(FIXTURE, "reference.npz"))
    hf = HFTokenizer(FIXTURE)
    assert hf.vocab_size == 320
    assert hf.eos_id == hf.token_to_id("<|im_end|>") and hf.pad_id == hf.token_to_id("<|endoftext|>")
    assert hf.bos_id is None
    for text, row, n in zip(ref["tok_texts"], ref["tok_ids"], ref["tok_lengths"]):
        ids = hf.encode(str(text))
        assert ids == row[:n].tolist()
        assert hf.decode(ids + [hf.eos_id, 5, 6]) == str(text)
    batch, mask = hf.encode_batch([str(t) for t in ref["tok_texts"][:2]])
    assert (batch[~mask] == hf.pad_id).all() and batch[0, mask[0].sum() - 1] == hf.eos_id


def test_load_pretrained_directory_with_tokenizer(tmp_path):
    pytest.importorskip("tokenizers")
    d = tmp_path / "qwen"
    shutil.copytree(os.path.join(FIXTURE, "tied"), d)
    for name in ("tokenizer.json", "tokenizer_config.json"):
        shutil.copy(os.path.join(FIXTURE, name), d / name)
    config, params, hf = load_qwen3_pretrained(str(d))
    assert hf.vocab_size == config.vocab_size == params["embed_tokens"]["embedding"].shape[0]
    cfg = json.load(open(d / "config.json"))
    json.dump({**cfg, "vocab_size": 300}, open(d / "config.json", "w"))
    # Shrink the checkpoint's embedding too, so the only disagreement left is the tokenizer's size.
    tensors = read_safetensors(str(d / "model.safetensors"))
    tensors["model.embed_tokens.weight"] = tensors["model.embed_tokens.weight"][:300]
    write_safetensors(str(d / "model.safetensors"), tensors)
    with pytest.raises(CheckpointError, match="320 tokens"):
        load_qwen3_pretrained(str(d))


def test_hf_tokenizer_without_package_names_the_extra(monkeypatch):
    real_import = builtins.__import__

    def no_tokenizers(name, *args, **kwargs):
        if name == "tokenizers" or name.startswith("tokenizers."):
            raise ImportError("No module named 'tokenizers'")
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_tokenizers)
    with pytest.raises(ImportError, match=r"pip install unitac_jax\[hf\]"):
        HFTokenizer(FIXTURE)
