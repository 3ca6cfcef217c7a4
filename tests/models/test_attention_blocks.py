"""Query-blocked attention (layers.dot_product_attention): the same values and gradients as one-shot
attention, with every mask shape the models pass, and a backward pass whose memory no longer holds Tq x Tk
scores (which is why the paper DiT, 7200 tokens of joint attention, needs it)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from unitac_jax.models import layers


def _qkv(tq=37, tk=29, b=2, h=3, d=8):
    k = jax.random.split(jax.random.key(0), 4)
    q = jax.random.normal(k[0], (b, tq, h, d))
    kk = jax.random.normal(k[1], (b, tk, h, d))
    v = jax.random.normal(k[2], (b, tk, h, d))
    mask = jax.random.bernoulli(k[3], 0.7, (b, 1, tq, tk)).at[..., 0].set(True)
    return q, kk, v, mask


@pytest.mark.parametrize("mask_kind", ["none", "per_row", "per_key"])
def test_blocked_attention_matches_one_shot_values_and_gradients(mask_kind):
    q, k, v, mask = _qkv()
    mask = {"none": None, "per_row": mask, "per_key": mask[:, :, :1]}[mask_kind]

    def loss(q, k, v, q_block):
        return jnp.sum(jnp.sin(layers.dot_product_attention(q, k, v, mask, q_block)))

    full = layers.dot_product_attention(q, k, v, mask, q_block=q.shape[1])
    blocked = layers.dot_product_attention(q, k, v, mask, q_block=8)  # 37 rows: 4 full blocks + a padded one
    np.testing.assert_allclose(blocked, full, atol=1e-6)
    g_full = jax.grad(loss, (0, 1, 2))(q, k, v, q.shape[1])
    g_blocked = jax.grad(loss, (0, 1, 2))(q, k, v, 8)
    for a, b in zip(g_blocked, g_full):
        np.testing.assert_allclose(a, b, atol=1e-5)


def test_query_block_size_keeps_scores_under_the_cap():
    assert layers.query_block_size(300, 300) == 300  # the paper VMAE (301 tokens) stays one shot
    bq = layers.query_block_size(7200, 7200)  # the paper DiT
    assert bq * 7200 <= layers.ATTENTION_BLOCK_SCORES
    blocks = -(-7200 // bq)
    # the fewest blocks under the cap, and equal ones: the padding is under one row per block
    assert (blocks - 1) * layers.ATTENTION_BLOCK_SCORES < 7200 * 7200
    assert blocks * bq - 7200 < blocks
    assert bq == 288  # 25 blocks of 288 = 7200 rows (the largest size that fits, 291, would pad to 7275)
    for tq in (37, 1000, 1153, 5000):  # any row count: fewest blocks, each under the cap, padding < one per block
        bq = layers.query_block_size(tq, 64, max_scores=64 * 100)
        n = -(-tq // bq)
        assert bq <= 100 and n == -(-tq // 100) and n * bq - tq < n


def test_query_block_size_also_caps_the_whole_batchs_score_bytes():
    # The sim-small DiT at batch 64 (1152 tokens, 4 heads): one shot would hold 1.27 GiB of fp32 scores per
    # tensor although each sample is under the per-sample cap.
    bq = layers.query_block_size(1152, 1152, batch_heads=64 * 4)
    assert 64 * 4 * bq * 1152 * 4 <= layers.ATTENTION_BLOCK_BYTES < 64 * 4 * (1152 // 2) * 1152 * 4
    assert bq == 384  # three blocks of 384 rows, none padded (two would be over the cap)
    assert layers.query_block_size(1152, 1152, batch_heads=4) == 1152  # batch 1 (inference) stays one shot
    # the paper DiT at its per-GPU batch of 8 (6 heads) keeps the per-sample cap's blocks
    assert layers.query_block_size(7200, 7200, batch_heads=8 * 6) == layers.query_block_size(7200, 7200)


def test_blocked_attention_backward_memory_does_not_hold_all_scores():
    tq = tk = 2048
    b, h, d = 1, 4, 16
    shapes = [jax.ShapeDtypeStruct((b, t, h, d), jnp.float32) for t in (tq, tk, tk)]
    scores_bytes = b * h * tq * tk * 4  # one fp32 score tensor: 64 MiB

    def temp_bytes(q_block):
        fn = jax.grad(lambda q, k, v: jnp.sum(layers.dot_product_attention(q, k, v, None, q_block) ** 2), (0, 1, 2))
        return jax.jit(fn).lower(*shapes).compile().memory_analysis().temp_size_in_bytes

    one_shot, blocked = temp_bytes(tq), temp_bytes(256)
    assert one_shot >= scores_bytes  # the one-shot backward keeps at least one full score tensor
    # blocked: a few 256-row blocks of scores in flight (8 MiB each), never the whole tensor
    assert blocked < scores_bytes and 4 * blocked < one_shot, (blocked, one_shot)


@pytest.mark.parametrize("rows", [None, 1, "array"])
def test_fused_qkv_block_computes_the_unfused_block(rows):
    """The inference layout (layers.fuse_block_params: q/k/v as one matmul) gives the training layout's
    block output, with and without the last block's row selection; fused cross-attention (k/v as one
    matmul) gives the unfused cross-attention."""
    x = jax.random.normal(jax.random.key(1), (2, 9, 24))
    rows = jnp.array([[0, 4], [8, 2]]) if rows == "array" else rows
    block = layers.TransformerBlock(num_heads=3)
    params = block.init(jax.random.key(2), x)
    fused_params = {"params": layers.fuse_block_params({"block_0": params["params"]})["block_0"]}
    assert sorted(fused_params["params"]["attn"]) == ["out", "qkv"]
    fused = layers.TransformerBlock(num_heads=3, fused=True)
    shapes = lambda t: jax.tree.map(lambda a: a.shape, t)
    assert shapes(fused.init(jax.random.key(2), x)) == shapes(fused_params)
    want = block.apply(params, x, rows=rows)
    np.testing.assert_allclose(fused.apply(fused_params, x, rows=rows), want, atol=1e-5)
    assert layers.fuse_attention_params(fused_params["params"]["attn"]) is fused_params["params"]["attn"]

    ctx = jax.random.normal(jax.random.key(3), (2, 5, 16))
    cross = layers.Attention(num_heads=3)
    cp = cross.init(jax.random.key(4), x, kv=ctx)
    fcp = {"params": layers.fuse_attention_params(cp["params"], cross=True)}
    assert sorted(fcp["params"]) == ["kv", "out", "query"]
    np.testing.assert_allclose(
        layers.Attention(num_heads=3, fused=True).apply(fcp, x, kv=ctx), cross.apply(cp, x, kv=ctx), atol=1e-5
    )
    with pytest.raises(ValueError, match="query_rows selects rows of a self-attention"):
        cross.apply(cp, x, kv=ctx, query_rows=1)


def test_attention_exports_with_a_symbolic_batch_and_gives_the_concrete_batchs_values():
    # Block sizes are static: a symbolic batch used to meet the byte cap's batch x heads product and fail
    # the export (InconclusiveDimensionOperation), so UniTacVLA artefacts had no symbolic-batch variant.
    from jax import export as jax_export

    q, k, v, mask = _qkv()
    b = jax_export.symbolic_shape("b")[0]
    specs = [jax.ShapeDtypeStruct((b, *x.shape[1:]), x.dtype) for x in (q, k, v, mask)]
    exported = jax_export.export(jax.jit(layers.dot_product_attention))(*specs)
    np.testing.assert_allclose(
        exported.call(q, k, v, mask), layers.dot_product_attention(q, k, v, mask), rtol=1e-6, atol=1e-6
    )
