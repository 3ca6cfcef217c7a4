"""OptimConfig.flat_update: the update on one flattened vector is the per-leaf update, with and without a
trainable mask (stage 2)."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import optax

from unitac_jax.training.config import OptimConfig
from unitac_jax.training.steps import make_optimizer


def _run(tx, params, grads_seq):
    state = tx.init(params)
    for g in grads_seq:
        updates, state = tx.update(g, state, params)
        params = optax.apply_updates(params, updates)
    return params


def test_flat_update_equals_per_leaf_update():
    k = jax.random.split(jax.random.key(0), 4)
    params = {"a": {"w": jax.random.normal(k[0], (5, 3)), "b": jnp.zeros(3)}, "c": jax.random.normal(k[1], (7,))}
    # large gradients, so the global-norm clip is active
    grads_seq = [
        jax.tree.map(lambda x, i=i: 10.0 * jax.random.normal(jax.random.fold_in(k[2], i), x.shape), params)
        for i in range(4)
    ]
    cfg = OptimConfig(lr=1e-2, warmup_steps=1)
    flat = dataclasses.replace(cfg, flat_update=True)
    for mask in (None, {"a": {"w": True, "b": False}, "c": True}):
        ref = _run(make_optimizer(cfg, 10, trainable_mask=mask), params, grads_seq)
        got = _run(make_optimizer(flat, 10, trainable_mask=mask), params, grads_seq)
        for r, g, p in zip(jax.tree.leaves(ref), jax.tree.leaves(got), jax.tree.leaves(params)):
            np.testing.assert_allclose(g, r, rtol=1e-5, atol=1e-6)
        assert not np.allclose(ref["c"], params["c"])  # the update did something
        if mask is not None:
            np.testing.assert_array_equal(got["a"]["b"], params["a"]["b"])  # frozen leaf untouched
    state = make_optimizer(flat, 10).init(params)
    assert max(x.ndim for x in jax.tree.leaves(state)) == 1  # the moments are one vector each
