"""The π0.5-style backbone: cached decoding, tactile-token masking, state tokens, flow matching, bf16."""

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from unitac_jax.models import flow
from unitac_jax.models.backbone import Backbone, BackboneConfig, discretize_state
from unitac_jax.models.gemma import GEMMA_PRESETS
from unitac_jax.models.siglip import SIGLIP_PRESETS
from unitac_jax.models.variants import MODEL_PRESETS

from . import TRAINING_COMPILE

CFG = MODEL_PRESETS["tiny"].backbone
B, L_TEXT, N_TACTILE, F_TACTILE = 2, 5, 6, 32


def _inputs(key, tactile=True):
    ks = jax.random.split(key, 4)
    h, w = MODEL_PRESETS["tiny"].image_hw
    text_mask = jnp.array([[1, 1, 1, 1, 1], [1, 1, 1, 0, 0]], bool)  # ragged instructions, right-padded
    inputs = dict(
        images=jax.random.randint(ks[0], (B, 2, h, w, 3), 0, 256).astype(jnp.uint8),
        text_ids=jax.random.randint(ks[1], (B, L_TEXT), 0, CFG.text_vocab_size),
        text_mask=text_mask,
        proprio=jax.random.uniform(ks[2], (B, CFG.state_dim), minval=-1, maxval=1),
    )
    if tactile:
        inputs["tactile"] = jax.random.normal(ks[3], (B, N_TACTILE, F_TACTILE))
        inputs["tactile_mask"] = jnp.ones((B, N_TACTILE), bool)
    return inputs


def _randomised_init(model, key, *args):
    """Init, then perturb every leaf: the zero-initialised adaptive-norm gates would otherwise make the
    action expert an identity map that ignores the context, and every equality test trivial."""

    @jax.jit
    def init(key):
        leaves, tree = jax.tree.flatten(model.init(key, *args))
        keys = jax.random.split(jax.random.fold_in(key, 1), len(leaves))
        return jax.tree.unflatten(tree, [p + 0.1 * jax.random.normal(k, p.shape) for p, k in zip(leaves, keys)])

    return init(key)


@pytest.fixture(scope="module")
def backbone():
    model = Backbone(CFG)
    inputs = _inputs(jax.random.key(0))
    x = jax.random.normal(jax.random.key(1), (B, CFG.action_horizon, CFG.action_dim))
    t = jnp.array([0.3, 0.8])
    params = _randomised_init(model, jax.random.key(2, impl="rbg"), inputs, x, t)
    full = jax.jit(lambda p, inp, x, t: model.apply(p, inp, x, t))

    @jax.jit
    def cached(p, inp, x, t):
        enc = model.apply(p, inp, method=Backbone.encode_context)
        return model.apply(p, enc["kv_cache"], enc["context_mask"], x, t, method=Backbone.velocity_from_cache), enc

    return model, params, inputs, x, t, full, cached


def test_cached_context_gives_the_same_velocity_as_the_full_pass(backbone):
    model, params, inputs, x, t, full, cached = backbone
    out = full(params, inputs, x, t)
    v_cached, enc = cached(params, inputs, x, t)
    assert float(jnp.abs(out["velocity"]).max()) > 1e-2  # a real signal, not zeros
    np.testing.assert_allclose(np.asarray(v_cached), np.asarray(out["velocity"]), rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(np.asarray(enc["queries"]), np.asarray(out["queries"]), rtol=1e-4, atol=1e-5)
    k_cache = enc["kv_cache"][0]
    n_ctx = (
        2 * (MODEL_PRESETS["tiny"].image_hw[0] // CFG.vision.patch_size) ** 2
        + L_TEXT
        + CFG.state_dim
        + N_TACTILE
        + CFG.num_queries
    )
    assert k_cache.shape == (CFG.vlm.depth, B, n_ctx, CFG.vlm.num_kv_heads, CFG.vlm.head_dim)
    assert out["queries"].shape == (B, CFG.tactile_horizon, CFG.queries_per_step, CFG.vlm.width)


def test_velocity_depends_on_the_observation_and_time(backbone):
    model, params, inputs, x, t, full, _ = backbone
    base = full(params, inputs, x, t)["velocity"]
    other_images = dict(inputs, images=255 - inputs["images"])
    assert float(jnp.abs(full(params, other_images, x, t)["velocity"] - base).max()) > 1e-3
    assert float(jnp.abs(full(params, inputs, x, 1.0 - t)["velocity"] - base).max()) > 1e-3


def test_masked_tactile_tokens_are_the_same_as_removed_ones(backbone):
    """TacVLA's contact gate and UniTacVLA†'s inference drop both mask tactile tokens; masked tokens must be
    invisible (values don't matter) and leave RoPE positions as if they were not there."""
    model, params, inputs, x, t, full, _ = backbone
    masked = dict(inputs, tactile_mask=jnp.zeros((B, N_TACTILE), bool))
    v_masked = full(params, masked, x, t)["velocity"]
    v_other = full(params, dict(masked, tactile=masked["tactile"] * 7.0 + 1.0), x, t)["velocity"]
    np.testing.assert_array_equal(np.asarray(v_masked), np.asarray(v_other))
    removed = {k: v for k, v in inputs.items() if k not in ("tactile", "tactile_mask")}
    v_removed = jax.jit(lambda p, inp: model.apply(p, inp, x, t)["velocity"])(params, removed)
    np.testing.assert_allclose(np.asarray(v_masked), np.asarray(v_removed), rtol=1e-4, atol=1e-5)
    v_seen = full(params, inputs, x, t)["velocity"]
    assert float(jnp.abs(v_seen - v_masked).max()) > 1e-3, "unmasked tactile tokens must matter"


def test_padded_text_is_ignored(backbone):
    model, params, inputs, x, t, full, _ = backbone
    garbage = inputs["text_ids"].at[1, 3:].set(7)  # row 1 is padded from position 3
    v = full(params, dict(inputs, text_ids=garbage), x, t)["velocity"]
    np.testing.assert_array_equal(np.asarray(v[1]), np.asarray(full(params, inputs, x, t)["velocity"][1]))


def test_state_discretisation_uses_256_equal_bins():
    s = jnp.array([[-1.0, -0.99, 0.0, 0.5, 0.999, 1.0, -3.0, 3.0]])
    np.testing.assert_array_equal(discretize_state(s, 256), [[0, 1, 128, 192, 255, 255, 0, 255]])


def test_bad_inputs_name_the_problem(backbone):
    model, params, inputs, x, t, _, _ = backbone
    # eval_shape traces without computing: the checks fire at trace time, as they would under jit.
    with pytest.raises(ValueError, match="noisy actions must be"):
        jax.eval_shape(lambda: model.apply(params, inputs, x[:, :-1], t))
    with pytest.raises(ValueError, match="missing 'images'"):
        jax.eval_shape(lambda: model.apply(params, {k: v for k, v in inputs.items() if k != "images"}, x, t))
    with pytest.raises(ValueError, match="experts share attention"):
        BackboneConfig(vlm=GEMMA_PRESETS["tiny"], action_expert=GEMMA_PRESETS["small_action"])


def test_bf16_compute_stays_close_to_fp32(backbone):
    model, params, inputs, x, t, full, _ = backbone
    bf16 = Backbone(dataclasses.replace(CFG, dtype="bfloat16"))
    out = jax.jit(lambda p: bf16.apply(p, inputs, x, t))(params)
    ref = full(params, inputs, x, t)["velocity"]
    assert out["velocity"].dtype == jnp.float32 and out["context"].dtype == jnp.bfloat16
    err = float(jnp.abs(out["velocity"] - ref).max() / jnp.abs(ref).max())
    assert err < 0.1, err


def test_action_flow_matching_learns_a_2d_mixture_and_10_euler_steps_land_on_it():
    """Action head alone (fixed observation, action_dim 2, horizon 1): fit 4 Gaussian modes, then sample."""
    cfg = BackboneConfig(
        vlm=GEMMA_PRESETS["tiny"],
        action_expert=GEMMA_PRESETS["tiny_action"],
        vision=SIGLIP_PRESETS["tiny"],
        text_vocab_size=8,
        use_state_tokens=False,
        use_queries=False,
        action_horizon=1,
        action_dim=2,
    )
    model = Backbone(cfg)
    n = 128
    modes = jnp.array([[1.0, 1.0], [1.0, -1.0], [-1.0, 1.0], [-1.0, -1.0]])
    obs = dict(images=jnp.zeros((n, 2, 8, 8, 3), jnp.uint8), text_ids=jnp.ones((n, 1), jnp.int32))
    key = jax.random.key(0, impl="rbg")
    params = jax.jit(model.init)(key, obs, jnp.zeros((n, 1, 2)), jnp.zeros((n,)))
    opt = optax.adam(3e-3)

    def loss_fn(p, k):
        k1, k2, k3, k4 = jax.random.split(k, 4)
        x = (modes[jax.random.randint(k1, (n,), 0, 4)] + 0.1 * jax.random.normal(k2, (n, 2)))[:, None]
        noise = jax.random.normal(k3, x.shape)
        t = flow.sample_time(k4, (n,))
        return flow.flow_loss(model.apply(p, obs, flow.interpolate(x, noise, t), t)["velocity"], x, noise)

    @functools.partial(jax.jit, compiler_options=TRAINING_COMPILE)
    def fit(params, key):
        def step(carry, k):
            p, s = carry
            loss, g = jax.value_and_grad(loss_fn)(p, k)
            u, s = opt.update(g, s, p)
            return (optax.apply_updates(p, u), s), loss

        (params, _), losses = jax.lax.scan(step, (params, opt.init(params)), jax.random.split(key, 800))
        return params, losses

    # 800 steps: after 400 the samples' near-mode share was 0.836 on an AMD EPYC VM (2026-12-17; it had
    # passed 0.85 elsewhere), after 800 it is 0.95 there.
    params, losses = fit(params, jax.random.fold_in(key, 1))
    assert float(losses[-50:].mean()) < float(losses[:50].mean())

    @jax.jit
    def sample(params, noise):
        enc = model.apply(params, obs, method=Backbone.encode_context)
        vel = lambda x, t: model.apply(
            params, enc["kv_cache"], enc["context_mask"], x, t, method=Backbone.velocity_from_cache
        )
        return flow.euler_sample(vel, noise, 10)[:, 0]

    samples = sample(params, jax.random.normal(jax.random.key(5), (n, 1, 2)))
    dist = jnp.linalg.norm(samples[:, None] - modes[None], axis=-1)
    near = float((dist.min(axis=1) < 0.35).mean())
    counts = np.bincount(np.asarray(dist.argmin(axis=1)), minlength=4)
    assert near > 0.85, (near, counts)
    assert counts.min() >= n // 8, counts  # every mode is found, none collapses
    noise_near = float(
        (
            jnp.linalg.norm(jax.random.normal(jax.random.key(5), (n, 2))[:, None] - modes[None], axis=-1).min(1) < 0.35
        ).mean()
    )
    assert noise_near < 0.3  # the check is not trivially met by the starting noise
