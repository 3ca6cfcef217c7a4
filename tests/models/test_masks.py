"""The attention rule (masks.py) and what it means inside the multi-expert transformer."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from unitac_jax.models import masks
from unitac_jax.models.gemma import GEMMA_PRESETS, MultiExpertTransformer

N_PREFIX, N_QUERIES, N_ACTIONS = 5, 3, 4
PAD_AT = 3  # one padding slot inside the prefix (e.g. an unused text position)


def test_block_visibility_table_is_the_documented_one():
    # rows: who attends; columns: to whom. prefix, queries, actions (docs/MODELS.md).
    table = masks.visibility_table([N_PREFIX, N_QUERIES, N_ACTIONS], [False, True, True])
    np.testing.assert_array_equal(table, [[1, 0, 0], [1, 1, 0], [1, 1, 1]])


def test_token_level_mask_matches_hand_written_rule():
    ar = masks.sequence_ar(N_PREFIX, N_QUERIES, N_ACTIONS)
    input_mask = np.ones((1, ar.size), bool)
    input_mask[0, PAD_AT] = False
    got = np.asarray(masks.make_attn_mask(jnp.asarray(input_mask), ar))[0]
    block = np.array([0] * N_PREFIX + [1] * N_QUERIES + [2] * N_ACTIONS)
    want = block[None, :] <= block[:, None]
    want &= input_mask[0][None, :] & input_mask[0][:, None]
    np.testing.assert_array_equal(got, want)
    assert not got[PAD_AT].any() and not got[:, PAD_AT].any(), "padding must neither see nor be seen"


def test_suffix_mask_equals_rows_of_full_mask():
    ar = masks.sequence_ar(N_PREFIX, N_QUERIES, N_ACTIONS)
    input_mask = np.ones((2, ar.size), bool)
    input_mask[1, PAD_AT] = False
    full = np.asarray(masks.make_attn_mask(jnp.asarray(input_mask), ar))
    n_ctx = N_PREFIX + N_QUERIES
    ctx_mask = jnp.asarray(input_mask[:, :n_ctx])
    suffix = masks.suffix_attn_mask(ctx_mask, jnp.ones((2, N_ACTIONS), bool), masks.block_ar(N_ACTIONS, True))
    np.testing.assert_array_equal(np.asarray(suffix), full[:, n_ctx:])


def test_positions_skip_padding():
    m = jnp.array([[1, 1, 0, 1], [1, 1, 1, 1]], bool)
    np.testing.assert_array_equal(masks.positions_from_mask(m), [[0, 1, 1, 2], [0, 1, 2, 3]])
    np.testing.assert_array_equal(masks.positions_from_mask(m, offset=jnp.array([3, 4])), [[3, 4, 4, 5], [4, 5, 6, 7]])


# ---- inside the transformer ---------------------------------------------------------------------------------

CFGS = (GEMMA_PRESETS["tiny"], GEMMA_PRESETS["tiny_action"])


@pytest.fixture(scope="module")
def transformer():
    model = MultiExpertTransformer(CFGS, adaptive=(False, True))
    k = jax.random.key(0)
    ctx = jax.random.normal(k, (1, N_PREFIX + N_QUERIES, CFGS[0].width))
    act = jax.random.normal(jax.random.fold_in(k, 1), (1, N_ACTIONS, CFGS[1].width))
    cond = jax.random.normal(jax.random.fold_in(k, 2), (1, CFGS[1].width))
    ar = masks.sequence_ar(N_PREFIX, N_QUERIES, N_ACTIONS)
    input_mask = np.ones((1, ar.size), bool)
    input_mask[0, PAD_AT] = False
    input_mask = jnp.asarray(input_mask)

    def run(params, ctx, act, ar=ar):
        attn = masks.make_attn_mask(input_mask, ar)
        (c, a), _ = model.apply(params, [ctx, act], masks.positions_from_mask(input_mask), attn, [None, cond])
        return jnp.concatenate([c, jnp.pad(a, ((0, 0), (0, 0), (0, c.shape[-1] - a.shape[-1])))], axis=1)

    @jax.jit
    def init(key):
        params = model.init(
            key, [ctx, act], masks.positions_from_mask(input_mask), masks.make_attn_mask(input_mask, ar), [None, cond]
        )
        # The adaptive norms start at zero (identity blocks): randomise so every path carries signal.
        leaves, tree = jax.tree.flatten(params)
        keys = jax.random.split(jax.random.fold_in(key, 7), len(leaves))
        return jax.tree.unflatten(tree, [p + 0.2 * jax.random.normal(k, p.shape) for p, k in zip(leaves, keys)])

    params = init(jax.random.key(1, impl="rbg"))
    return jax.jit(run, static_argnames=()), params, ctx, act


def _changed(a, b):
    """Which token outputs moved. The padding row is reported as unchanged: a row that may attend nothing
    gets a uniform softmax over everything, and its output is garbage that nobody reads."""
    moved = np.abs(np.asarray(a) - np.asarray(b)).max(axis=-1)[0] > 1e-4
    moved[PAD_AT] = False
    return moved


def _real(n_end, n_start=0):
    return [i for i in range(n_start, n_end) if i != PAD_AT]


def test_prefix_and_queries_cannot_see_actions(transformer):
    run, params, ctx, act = transformer
    base = run(params, ctx, act)
    for j in range(N_ACTIONS):
        out = run(params, ctx, act.at[0, j].add(3.0))
        changed = _changed(base, out)
        # Every prefix and query output is exactly unchanged ...
        ctx_rows = _real(N_PREFIX + N_QUERIES)
        np.testing.assert_array_equal(np.asarray(out[:, ctx_rows]), np.asarray(base[:, ctx_rows]))
        # ... and, the action block being bidirectional (π0/π0.5), every action output moves, earlier ones too.
        assert changed[N_PREFIX + N_QUERIES :].all(), changed


def test_queries_see_prefix_but_prefix_cannot_see_queries(transformer):
    run, params, ctx, act = transformer
    base = run(params, ctx, act)
    q = N_PREFIX + 1
    changed = _changed(base, run(params, ctx.at[0, q].add(3.0), act))
    assert not changed[:N_PREFIX].any(), "a query token leaked into the prefix"
    assert changed[N_PREFIX : N_PREFIX + N_QUERIES].all(), "queries attend each other bidirectionally"
    assert changed[N_PREFIX + N_QUERIES :].all(), "actions read the queries"
    changed = _changed(base, run(params, ctx.at[0, 0].add(3.0), act))
    assert changed[_real(N_PREFIX + N_QUERIES + N_ACTIONS)].all(), "everyone reads the prefix"


def test_padding_token_is_invisible(transformer):
    run, params, ctx, act = transformer
    base = run(params, ctx, act)
    out = run(params, ctx.at[0, PAD_AT].add(5.0), act)
    keep = _real(base.shape[1])
    np.testing.assert_array_equal(np.asarray(out[:, keep]), np.asarray(base[:, keep]))


def test_causal_blocks_future_token_changes_nothing_before_it(transformer):
    """With every token its own block (ar all True) the rule is plain causal attention."""
    run, params, ctx, act = transformer
    causal = np.ones(N_PREFIX + N_QUERIES + N_ACTIONS, bool)
    base = run(params, ctx, act, causal)
    j = N_PREFIX + N_QUERIES + 1  # an action token
    changed = _changed(base, run(params, ctx, act.at[0, 1].add(3.0), causal))
    assert not changed[:j].any(), changed
    assert changed[j:].all(), changed


def test_attention_refuses_a_mask_of_the_wrong_shape(transformer):
    _, params, ctx, act = transformer
    model = MultiExpertTransformer(CFGS, adaptive=(False, True))
    n = N_PREFIX + N_QUERIES + N_ACTIONS
    with pytest.raises(ValueError, match="attention mask has shape"):
        model.apply(
            params,
            [ctx, act],
            jnp.zeros((1, n), jnp.int32),
            jnp.ones((1, n, n - 1), bool),
            [None, jnp.zeros((1, CFGS[1].width))],
        )
