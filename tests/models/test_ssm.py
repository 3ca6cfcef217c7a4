"""TacMamba selective SSM: scan vs a naive per-step Python reference, causality, order, streaming."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from unitac_jax.models import ssm
from unitac_jax.models.ssm import SSM_PRESETS, TacMambaEncoder

CFG = SSM_PRESETS["tiny"]


def _naive_scan(x, delta, A, B, C, D):
    """The S6 recurrence written out step by step in numpy (float64)."""
    x, delta, A, B, C, D = (np.asarray(a, np.float64) for a in (x, delta, A, B, C, D))
    bsz, T, di = x.shape
    h = np.zeros((bsz, di, A.shape[1]))
    ys = np.zeros_like(x)
    for b in range(bsz):
        for t in range(T):
            for c in range(di):
                for n in range(A.shape[1]):
                    h[b, c, n] = (
                        np.exp(delta[b, t, c] * A[c, n]) * h[b, c, n] + delta[b, t, c] * B[b, t, n] * x[b, t, c]
                    )
                ys[b, t, c] = np.dot(C[b, t], h[b, c]) + D[c] * x[b, t, c]
    return ys, h


@pytest.mark.parametrize("impl", ["sequential", "associative"])
def test_selective_scan_matches_naive_recurrence(impl):
    ks = jax.random.split(jax.random.key(0), 5)
    bsz, T, di, n = 2, 6, 3, 4
    x = jax.random.normal(ks[0], (bsz, T, di))
    delta = jax.nn.softplus(jax.random.normal(ks[1], (bsz, T, di)))
    A = -jnp.exp(jax.random.normal(ks[2], (di, n)))
    B = jax.random.normal(ks[3], (bsz, T, n))
    C = jax.random.normal(ks[4], (bsz, T, n))
    D = jnp.array([0.5, -1.0, 2.0])
    y, h = ssm.selective_scan(x, delta, A, B, C, D, impl=impl)
    y_ref, h_ref = _naive_scan(x, delta, A, B, C, D)
    np.testing.assert_allclose(y, y_ref, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(h, h_ref, rtol=1e-5, atol=1e-5)


@pytest.fixture(scope="module")
def encoder():
    model = TacMambaEncoder(CFG)
    history = jax.random.normal(jax.random.key(1), (2, 9, CFG.num_pads, CFG.latent_dim))
    return model, jax.jit(model.init)(jax.random.key(2), history), history


def test_history_encoder_is_causal_and_order_dependent(encoder):
    model, params, history = encoder
    sequence = jax.jit(lambda h: model.apply(params, h, method=TacMambaEncoder.sequence))
    seq, seq2 = sequence(history), sequence(history.at[:, 6:].set(5.0))
    np.testing.assert_array_equal(seq[:, :6], seq2[:, :6])  # steps before the change are untouched
    assert not np.allclose(seq[:, 6:], seq2[:, 6:])
    encode = jax.jit(lambda h: model.apply(params, h))
    prompt = encode(history)
    assert prompt.shape == (2, CFG.n_prompt, CFG.d_out)
    assert not np.allclose(prompt, encode(history[:, ::-1]))  # order matters, not just the set
    assert not np.allclose(prompt, encode(history.at[:, 0].set(0.0)))  # the oldest frame counts


def test_streaming_steps_match_parallel_pass(encoder):
    model, params, history = encoder
    state = model.init_state(history.shape[0])
    step = jax.jit(lambda f, s: model.apply(params, f, s, method=TacMambaEncoder.step))
    for t in range(history.shape[1]):
        prompt, state = step(history[:, t], state)
    np.testing.assert_allclose(prompt, jax.jit(model.apply)(params, history), rtol=1e-5, atol=1e-5)


def test_associative_and_sequential_encoders_agree(encoder):
    _, params, history = encoder
    assoc = TacMambaEncoder(dataclasses.replace(CFG, scan_impl="associative"))
    np.testing.assert_allclose(
        jax.jit(assoc.apply)(params, history),
        jax.jit(TacMambaEncoder(CFG).apply)(params, history),
        rtol=1e-5,
        atol=1e-5,
    )


def test_bad_history_shape_is_named(encoder):
    model, params, _ = encoder
    with pytest.raises(ValueError, match="tactile history"):
        model.apply(params, jnp.zeros((2, 5, CFG.latent_dim)))
