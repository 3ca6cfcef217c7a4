"""Attention masks for the backbone's token sequence, all derived from one rule.

The rule (big_vision / openpi `make_attn_mask`): every token carries a flag `ar`; a token *starts a new block*
when its flag is True, otherwise it joins the block of the token before it. With c = cumsum(ar), token i may
attend token j iff c[j] <= c[i] (and both are real, not padding). So a block sees itself bidirectionally
and every earlier block, never a later one.

UniTacVLA's sequence and its flags:

    [ images | text | state | tactile ]   [ queries ]      [ actions ]
      ar = 0  0 ... 0                      1 0 ... 0        1 0 ... 0
      block 0 (the prefix)                 block 1          block 2

    block 0 (prefix)  sees block 0                       (bidirectional; never queries or actions)
    block 1 (queries) sees blocks 0, 1                   (the prefix and each other, never actions)
    block 2 (actions) sees blocks 0, 1, 2                (everything; bidirectional within the chunk)

Padding (input_mask False, e.g. unused text slots or contact-gated tactile tokens) is invisible to everyone.
"""

from __future__ import annotations

from typing import Sequence

import jax.numpy as jnp
import numpy as np

BLOCK_NAMES = ("prefix", "queries", "actions")


def make_attn_mask(input_mask: jnp.ndarray, mask_ar: jnp.ndarray) -> jnp.ndarray:
    """bool [B, N, N]: entry [b, i, j] is True when token i may attend token j (the cumulative-sum rule)."""
    mask_ar = jnp.broadcast_to(jnp.asarray(mask_ar, jnp.int32), input_mask.shape)
    block = jnp.cumsum(mask_ar, axis=1)
    causal = block[:, None, :] <= block[:, :, None]
    valid = input_mask[:, None, :] & input_mask[:, :, None]
    return causal & valid


def block_ar(length: int, starts_new_block: bool) -> np.ndarray:
    """The `ar` flags of one contiguous segment: a leading True opens a new block, the rest join it."""
    ar = np.zeros((length,), bool)
    if length and starts_new_block:
        ar[0] = True
    return ar


def sequence_ar(prefix_len: int, num_queries: int, action_len: int) -> np.ndarray:
    """The flags of the whole [prefix | queries | actions] sequence (static: layout only, no batch)."""
    return np.concatenate([block_ar(prefix_len, False), block_ar(num_queries, True), block_ar(action_len, True)])


def suffix_attn_mask(context_mask: jnp.ndarray, suffix_mask: jnp.ndarray, suffix_ar: np.ndarray) -> jnp.ndarray:
    """Mask [B, T_suffix, N_context + T_suffix] for suffix tokens decoded against a cached context.

    The suffix opens a new block after everything cached, so it sees every real context token; within the
    suffix the same cumulative rule applies. This equals the corresponding rows of the full-sequence mask.
    """
    to_context = jnp.broadcast_to(
        context_mask[:, None, :], (suffix_mask.shape[0], suffix_mask.shape[1], context_mask.shape[1])
    )
    to_context = to_context & suffix_mask[:, :, None]
    return jnp.concatenate([to_context, make_attn_mask(suffix_mask, suffix_ar)], axis=-1)


def positions_from_mask(input_mask: jnp.ndarray, offset: jnp.ndarray | int = 0) -> jnp.ndarray:
    """RoPE positions: padding does not advance the position, as in openpi."""
    offset = jnp.asarray(offset)
    if offset.ndim == 1:
        offset = offset[:, None]
    return offset + jnp.cumsum(input_mask.astype(jnp.int32), axis=1) - 1


def visibility_table(block_lengths: Sequence[int], starts_new_block: Sequence[bool]) -> np.ndarray:
    """bool [n_blocks, n_blocks]: which block sees which under the rule (the table written in MODELS.md)."""
    ar = np.concatenate([block_ar(n, s) for n, s in zip(block_lengths, starts_new_block)])
    mask = np.asarray(make_attn_mask(jnp.ones((1, ar.size), bool), ar))[0]
    edges = np.cumsum([0, *block_lengths])
    return np.array([[mask[edges[i], edges[j]] for j in range(len(block_lengths))] for i in range(len(block_lengths))])
