"""Instruction and T-CoT text → token ids, as training batches them and evaluation/export feed them."""

from __future__ import annotations

from typing import Sequence

import numpy as np

from unitac_jax.data import tcot as tcot_lib
from unitac_jax.models.tokenizer import SimTokenizer


def build_tokenizer(instructions: Sequence[str]) -> SimTokenizer:
    """The sim tokenizer: every word T-CoT can produce plus the task instructions."""
    texts = [" ".join(tcot_lib.tcot_vocabulary()), *instructions]
    return SimTokenizer.from_texts(texts)


def encode_texts(tokenizer: SimTokenizer, texts: Sequence[str], max_len: int, what: str):
    """(ids int32 [N, max_len] padded with the tokenizer's pad id, mask bool [N, max_len]) of `texts`, each
    with BOS and EOS; a text longer than `max_len` is refused, naming `what` it is."""
    rows = [tokenizer.encode(t, add_bos=True, add_eos=True) for t in texts]
    longest = max(len(r) for r in rows)
    if longest > max_len:
        raise ValueError(
            f"{what} needs {longest} tokens but the model's length is {max_len}: raise it (e.g. --model tcot_len)"
        )
    ids = np.full((len(rows), max_len), tokenizer.pad_id, np.int32)
    mask = np.zeros((len(rows), max_len), bool)
    for i, r in enumerate(rows):
        ids[i, : len(r)] = r
        mask[i, : len(r)] = True
    return ids, mask
