"""VMAE tactile encoder.

Data: `vmae.synthetic_tactile_fields` — random Gaussian contact blobs (random centre, width, depth) in the
normal channel and shear correlated with it (a random tangential load times the normal deformation, plus a
bulge term along the normal gradient).  Not a sensor model: it only gives the fields realistic spatial
structure, so a masked patch is predictable from its visible neighbours.  Fields are standardised per channel
(as the data pipeline's normalisation statistics do) before they reach the model.
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from unitac_jax.config import ConfigError
from unitac_jax.models import vmae
from unitac_jax.models.layers import patchify
from unitac_jax.models.vmae import VMAE_PRESETS, TactileVMAE

from . import fit

CFG = VMAE_PRESETS["tiny"]  # 24x32 fields, 12 patches of 8x8 per pad, 3 masked


@pytest.fixture(scope="module")
def model_and_params():
    model = TactileVMAE(CFG)
    fields = vmae.synthetic_tactile_fields(jax.random.key(0), 2, CFG.image_hw)
    return model, jax.jit(model.init)(jax.random.key(1), fields, jax.random.key(2))


def test_synthetic_fields_have_contact_structure():
    f = jax.jit(vmae.synthetic_tactile_fields, static_argnums=(1, 2))(jax.random.key(0), 64, (24, 32))
    assert f.shape == (64, 2, 24, 32, 3)
    normal = f[..., 0]
    assert float(normal.min()) >= 0.0 and float(normal.max()) > 0.5
    # shear is correlated with the normal field (it is drawn by the contact), not independent noise
    shear_mag = jnp.linalg.norm(f[..., 1:], axis=-1)
    assert float(jnp.corrcoef(normal.ravel(), shear_mag.ravel())[0, 1]) > 0.3


def test_encode_outputs_and_pad_embedding(model_and_params):
    model, params = model_and_params
    field = vmae.synthetic_tactile_fields(jax.random.key(3), 1, CFG.image_hw)[:, :1]
    same_on_both = jnp.concatenate([field, field], axis=1)
    encode = jax.jit(lambda f: model.apply(params, f, method=TactileVMAE.encode))
    out = encode(same_on_both)
    p = vmae.num_patches(CFG)
    assert out["patch_latents"].shape == (1, 2, p, CFG.latent_dim)
    assert out["global_latent"].shape == (1, 2, CFG.latent_dim)
    np.testing.assert_array_equal(out["patch_latents"], out["patch_mean"])  # eval mode: the mean
    # Shared weights, but the learned pad embedding tells the pads apart.
    assert not np.allclose(out["global_latent"][:, 0], out["global_latent"][:, 1])
    sampled = jax.jit(lambda f, k: model.apply(params, f, train=True, rng=k, method=TactileVMAE.encode))(
        same_on_both, jax.random.key(4)
    )
    assert not np.allclose(sampled["patch_latents"], out["patch_mean"])
    with pytest.raises(ValueError, match="rng"):
        model.apply(params, same_on_both, train=True, method=TactileVMAE.encode)


def test_bad_inputs_are_named(model_and_params):
    model, params = model_and_params
    with pytest.raises(ValueError, match="image_hw"):
        model.apply(params, jnp.zeros((1, 2, 16, 16, 3)), method=TactileVMAE.encode)
    with pytest.raises(ConfigError, match="patch_size"):
        dataclasses.replace(CFG, patch_size=5)


def test_masking_hides_a_quarter_of_each_pads_patches():
    perm = TactileVMAE(CFG).random_perm(jax.random.key(0), 4)
    mask = vmae.patch_mask(CFG, perm)
    np.testing.assert_array_equal(mask.sum(-1), np.full((4, 2), vmae.num_masked(CFG)))
    assert vmae.num_masked(CFG) == round(0.25 * vmae.num_patches(CFG))
    assert not np.array_equal(mask[0, 0], mask[0, 1])  # independent per pad (with overwhelming probability)


@pytest.fixture(scope="module")
def reference_fields():
    return vmae.synthetic_tactile_fields(jax.random.key(100), 1024, CFG.image_hw)


@pytest.fixture(scope="module")
def channel_stats(reference_fields):
    """Per-channel mean / std, computed once outside any jit (so no big array becomes a jit constant)."""
    return reference_fields.mean(axis=(0, 1, 2, 3)), reference_fields.std(axis=(0, 1, 2, 3))


def _standardise(fields, stats):
    return (fields - stats[0]) / stats[1]


@pytest.fixture(scope="module")
def trained(model_and_params, channel_stats):
    model, params = model_and_params

    def loss_fn(p, key):
        k_data, k_loss = jax.random.split(key)
        fields = _standardise(vmae.synthetic_tactile_fields(k_data, 32, CFG.image_hw), channel_stats)
        return model.apply(p, fields, k_loss, method=TactileVMAE.pretrain_loss)[0]

    params, losses = fit(loss_fn, params, steps=400, lr=2e-3)
    return params, np.asarray(losses)


def test_vmae_reconstructs_heldout_fields_better_than_mean_field(
    model_and_params, trained, reference_fields, channel_stats
):
    model, _ = model_and_params
    params, losses = trained
    assert losses[-50:].mean() < 0.7 * losses[:20].mean()
    mean_field = _standardise(reference_fields, channel_stats).mean(axis=0, keepdims=True)
    heldout = _standardise(vmae.synthetic_tactile_fields(jax.random.key(200), 256, CFG.image_hw), channel_stats)
    perm = model.random_perm(jax.random.key(300), heldout.shape[0])
    pred, _ = jax.jit(lambda f, pm: model.apply(params, f, pm, method=TactileVMAE.masked_reconstruct))(heldout, perm)
    target = patchify(heldout, CFG.patch_size)
    baseline = jnp.broadcast_to(patchify(mean_field, CFG.patch_size), target.shape)
    hidden = vmae.patch_mask(CFG, perm)[..., None]

    def masked_mse(p):
        return float(jnp.sum(hidden * (p - target) ** 2) / (jnp.sum(hidden) * target.shape[-1]))

    model_mse, mean_mse = masked_mse(pred), masked_mse(baseline)
    print(f"VMAE held-out masked-patch MSE {model_mse:.4f} vs mean field {mean_mse:.4f}")
    assert model_mse < 0.75 * mean_mse
    # the full field comes back through patches_to_fields in the original layout
    np.testing.assert_array_equal(vmae.patches_to_fields(CFG, target), heldout)
