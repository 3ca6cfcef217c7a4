"""Parameter counts of the paper presets (by `jax.eval_shape`, nothing allocated) against hand derivations.

Building blocks (see unitac_jax.models.layers):
  dense(i, o) = i*o + o;  LayerNorm(d) = 2d;  attention(d) = 4 dense(d, d);
  transformer block(d, r=4) = 2 LayerNorm + attention + dense(d, 4d) + dense(4d, d).
"""

import jax
import jax.numpy as jnp

from unitac_jax.models.bridge import BRIDGE_PRESETS, init_bridge
from unitac_jax.models.controller import CONTROLLER_PRESETS, MixedController
from unitac_jax.models.dit import DIT_PRESETS, FineDiT
from unitac_jax.models.layers import count_params
from unitac_jax.models.predictors import CoarsePredictor
from unitac_jax.models.ssm import SSM_PRESETS, TacMambaEncoder
from unitac_jax.models.vmae import VMAE_PRESETS, TactileVMAE, num_patches


def dense(i, o):
    return i * o + o


def block(d):
    return 2 * (2 * d) + 4 * dense(d, d) + dense(d, 4 * d) + dense(4 * d, d)


def shapes_count(fn):
    return count_params(jax.eval_shape(fn))


def test_vmae_paper():
    cfg = VMAE_PRESETS["paper"]
    assert (cfg.depth, cfg.num_heads, cfg.width, cfg.latent_dim, cfg.mask_ratio) == (12, 8, 192, 32, 0.25)
    d, L, p, P, dd = 192, 32, 16, 300, 128  # 240x320 field, 16x16 patches -> 15*20 = 300 per pad
    assert num_patches(cfg) == P
    encoder = (
        dense(p * p * 3, d)  # patch embedding
        + P * d
        + 2 * d
        + d  # position table, pad embedding (2 pads), class token
        + 12 * block(d)
        + 2 * d  # final LayerNorm
        + 2 * dense(d, L)  # mean and log-variance heads
    )
    decoder = dense(L, dd) + dd + P * dd + 2 * dd + 2 * block(dd) + 2 * dd + dense(dd, p * p * 3)
    fields = jnp.zeros((1, 2, 240, 320, 3))
    params = jax.eval_shape(lambda: TactileVMAE(cfg).init(jax.random.key(0), fields, jax.random.key(1)))
    assert count_params(params["params"]["encoder"]) == encoder == 5_556_928
    assert count_params(params["params"]["decoder"]) == decoder


def test_dit_paper():
    cfg = DIT_PRESETS["paper"]
    assert cfg.depth == 8
    d, L, P, K, C = cfg.width, 32, cfg.num_patches, cfg.horizon, cfg.context_dim
    dit_block = dense(d, 9 * d) + 4 * dense(d, d) + 4 * dense(d, d) + dense(d, 4 * d) + dense(4 * d, d)
    want = (
        dense(L, d)
        + K * d
        + P * d  # input projection, step and patch position tables
        + dense(d, d) * 2  # time embedding MLP
        + dense(L, d)
        + dense(d, d)  # coarse embedding MLP
        + 2 * C
        + dense(C, d)  # context LayerNorm + projection
        + 8 * dit_block
        + dense(d, 2 * d)
        + dense(d, L)  # final adaLN + output projection
    )
    got = shapes_count(
        lambda: FineDiT(cfg).init(
            jax.random.key(0), jnp.zeros((1, K, P, L)), jnp.zeros(1), jnp.zeros((1, K, L)), jnp.zeros((1, 3, C))
        )
    )
    assert got == want


def test_controller_paper():
    cfg = CONTROLLER_PRESETS["paper"]
    assert (cfg.depth, cfg.width, cfg.num_heads) == (6, 192, 3)
    d, H, K, A, L = 192, cfg.horizon, cfg.tactile_horizon, cfg.action_dim, cfg.latent_dim
    want = dense(A, d) + 2 * dense(L, d) + H * d + K * d + 2 * d + 6 * block(d) + 2 * d + dense(d, A)
    got = shapes_count(
        lambda: MixedController(cfg).init(
            jax.random.key(0), jnp.zeros((1, H, A)), jnp.zeros((1, K, L)), jnp.zeros((1, 2, L))
        )
    )
    assert got == want


def test_coarse_predictor_at_pi05_width():
    got = shapes_count(lambda: CoarsePredictor().init(jax.random.key(0), jnp.zeros((1, 12, 16, 2048))))
    assert got == 2048 * 512 + 512 + 512 * 32 + 32


def test_tacmamba_paper():
    cfg = SSM_PRESETS["paper"]
    dm, di, n, r, k = cfg.d_model, cfg.d_inner, cfg.d_state, cfg.dt_rank, cfg.conv_kernel
    layer = dm + dm * 2 * di + k * di + di + di * (r + 2 * n) + dense(r, di) + di * n + di + di * dm
    want = dense(2 * cfg.latent_dim, dm) + cfg.n_layers * layer + dm + dense(dm, cfg.n_prompt * cfg.d_out)
    got = shapes_count(lambda: TacMambaEncoder(cfg).init(jax.random.key(0), jnp.zeros((1, 5, 2, cfg.latent_dim))))
    assert got == want


def test_bridge_interpolant_paper():
    cfg = BRIDGE_PRESETS["paper"]
    chunk = cfg.horizon * cfg.action_dim
    w = cfg.width
    want = dense(2 * chunk + 3 + cfg.time_embed_dim, w) + (cfg.depth - 1) * dense(w, w) + dense(w, chunk)
    assert shapes_count(lambda: init_bridge(cfg, jax.random.key(0))[1]) == want
