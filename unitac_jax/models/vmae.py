"""Variational masked autoencoder (VMAE) for the gel pads' deformation fields (docs/CONTRACT.md).

One ViT encoder, shared by both pads (a learned pad embedding says which pad a token came from), turns each
H_T × W_T × 3 field (normal, shear_x, shear_y) into per-patch Gaussian latents (mean, log-variance) and a
global latent read from a class token.  Pretraining is MAE-style: a random `mask_ratio` of each pad's patches
is hidden from the encoder, a light decoder re-inserts learned mask tokens and reconstructs the field; the loss
is MSE on the masked patches plus `kl_weight` times the KL of every latent (patches + global) to N(0, I).

Parameters are split into `encoder` and `decoder` sub-trees, so a composed model can embed `VMAEEncoder`
alone and load `params["encoder"]` from a pretrained `TactileVMAE`.

Usage::

    model = TactileVMAE(VMAE_PRESETS["small"])
    params = model.init(key, fields, rng)                       # fields [B, 2, H, W, 3]
    loss, metrics = model.apply(params, fields, rng, method=TactileVMAE.pretrain_loss)
    out = model.apply(params, fields, method=TactileVMAE.encode)  # dict of latents
"""

from __future__ import annotations

import dataclasses

import flax.linen as nn
import jax
import jax.numpy as jnp

from unitac_jax.config import ConfigError
from unitac_jax.models.layers import LayerNorm, PatchEmbed, TransformerBlock, patchify, resolve_dtype, unpatchify
from unitac_jax.schema import PADS, TACTILE_CHANNELS

_LOGVAR_RANGE = (-12.0, 8.0)  # keeps exp(logvar) finite in bf16 and stops the KL from exploding early on


@dataclasses.dataclass(frozen=True)
class VMAEConfig:
    image_hw: tuple[int, int] = (24, 32)  # H_T × W_T of one pad's field (schema.ObsSpec.tactile_hw)
    channels: int = len(TACTILE_CHANNELS)
    num_pads: int = len(PADS)
    patch_size: int = 4
    width: int = 192
    depth: int = 12
    num_heads: int = 8
    mlp_ratio: float = 4.0
    latent_dim: int = 32
    mask_ratio: float = 0.25
    decoder_width: int = 128
    decoder_depth: int = 2
    decoder_heads: int = 4
    kl_weight: float = 1e-3
    compute_dtype: str = "float32"
    # Inference layout of the encoder's attention: q/k/v as one matmul (layers.Attention `fused`;
    # inference.per_layer_inference converts a trained encoder's params). Training keeps it off.
    fused_qkv: bool = False

    def __post_init__(self):
        h, w = self.image_hw
        if h % self.patch_size or w % self.patch_size:
            raise ConfigError(
                f"VMAEConfig: image_hw {self.image_hw} is not divisible by patch_size={self.patch_size}; "
                "choose a patch size that divides both sides (e.g. --patch_size=4 for 24x32)"
            )
        if self.width % self.num_heads or self.decoder_width % self.decoder_heads:
            raise ConfigError(
                f"VMAEConfig: width {self.width} / decoder_width {self.decoder_width} must be divisible by "
                f"num_heads {self.num_heads} / decoder_heads {self.decoder_heads}"
            )
        n = num_patches(self)
        m = num_masked(self)
        if not 0.0 <= self.mask_ratio < 1.0 or n - m < 1:
            raise ConfigError(f"VMAEConfig: mask_ratio={self.mask_ratio} must leave at least one visible patch of {n}")


def num_patches(cfg: VMAEConfig) -> int:
    """Patches per pad."""
    h, w = cfg.image_hw
    return (h // cfg.patch_size) * (w // cfg.patch_size)


def num_masked(cfg: VMAEConfig) -> int:
    """Patches per pad hidden from the encoder during pretraining."""
    return int(round(cfg.mask_ratio * num_patches(cfg)))


VMAE_PRESETS: dict[str, VMAEConfig] = {
    # tests: 12 patches of 8x8 per pad on the schema's default 24x32 field
    "tiny": VMAEConfig(
        patch_size=8, width=32, depth=2, num_heads=2, decoder_width=32, decoder_depth=1, decoder_heads=2
    ),
    # sim default: 48 patches of 4x4 per pad on 24x32
    "small": VMAEConfig(
        patch_size=4, width=128, depth=4, num_heads=4, decoder_width=64, decoder_depth=2, decoder_heads=2
    ),
    # paper: ViT-Small-like 12 layers / 8 heads / 192 wide, latent 32, 25% masking, on the DM-Tac 240x320 field
    "paper": VMAEConfig(image_hw=(240, 320), patch_size=16, width=192, depth=12, num_heads=8),
}


def _check_fields(fields: jax.Array, cfg: VMAEConfig, where: str) -> None:
    want = (cfg.num_pads, *cfg.image_hw, cfg.channels)
    if fields.ndim != 5 or tuple(fields.shape[1:]) != want:
        raise ValueError(
            f"{where}: tactile fields must be [B, {', '.join(map(str, want))}] (batch, pad, H_T, W_T, channel); "
            f"got {tuple(fields.shape)}. Set VMAEConfig.image_hw to the sensor resolution."
        )


class VMAEEncoder(nn.Module):
    """Shared-weight ViT over each pad's patches -> Gaussian latents per patch and per pad (class token)."""

    cfg: VMAEConfig

    @nn.compact
    def __call__(
        self, fields: jax.Array, keep_idx: jax.Array | None = None, global_only: bool = False
    ) -> dict[str, jax.Array]:
        """fields [B, pads, H, W, C]; keep_idx [B, pads, P_vis] (patch indices the encoder may see) or None.

        Returns patch_mean / patch_logvar [B, pads, P_vis (or P), latent], global_mean / global_logvar
        [B, pads, latent]. With `global_only` (the 30 Hz controller reads nothing else) the last block
        computes the class-token row alone (it still attends every patch) and only the global entries
        are returned: the same values, without the last block's patch rows.
        """
        cfg = self.cfg
        dtype = resolve_dtype(cfg.compute_dtype)
        b, pads = fields.shape[:2]
        n = num_patches(cfg)
        tokens = PatchEmbed(cfg.patch_size, cfg.width, dtype=dtype, name="patch_embed")(fields.astype(dtype))
        pos = self.param("pos_embed", nn.initializers.normal(0.02), (n, cfg.width))
        pad = self.param("pad_embed", nn.initializers.normal(0.02), (cfg.num_pads, cfg.width))
        tokens = tokens + pos.astype(dtype) + pad[:, None, :].astype(dtype)
        if keep_idx is not None:
            tokens = jnp.take_along_axis(tokens, keep_idx[..., None], axis=2)
        cls = self.param("cls_token", nn.initializers.normal(0.02), (cfg.width,))
        cls = jnp.broadcast_to((cls + pad).astype(dtype)[None, :, None, :], (b, pads, 1, cfg.width))
        x = jnp.concatenate([cls, tokens], axis=2).reshape(b * pads, -1, cfg.width)
        for i in range(cfg.depth):
            rows = 1 if global_only and i == cfg.depth - 1 else None
            x = TransformerBlock(cfg.num_heads, cfg.mlp_ratio, dtype=dtype, fused=cfg.fused_qkv, name=f"block_{i}")(
                x, rows=rows
            )
        if global_only:
            x = x[:, :1]  # depth 0: nothing ran the row selection
        x = LayerNorm(dtype=dtype, name="norm")(x).reshape(b, pads, -1, cfg.width)
        mean = nn.Dense(cfg.latent_dim, dtype=jnp.float32, name="to_mean")(x)
        logvar = jnp.clip(nn.Dense(cfg.latent_dim, dtype=jnp.float32, name="to_logvar")(x), *_LOGVAR_RANGE)
        if global_only:
            return {"global_mean": mean[:, :, 0], "global_logvar": logvar[:, :, 0]}
        return {
            "patch_mean": mean[:, :, 1:],
            "patch_logvar": logvar[:, :, 1:],
            "global_mean": mean[:, :, 0],
            "global_logvar": logvar[:, :, 0],
        }


class VMAEDecoder(nn.Module):
    """Light transformer that re-inserts mask tokens at hidden positions and predicts every patch's pixels."""

    cfg: VMAEConfig

    @nn.compact
    def __call__(self, z_visible: jax.Array, z_global: jax.Array, perm: jax.Array) -> jax.Array:
        """z_visible [B, pads, P_vis, latent] in `perm` order (first P_vis entries of perm are the visible
        patches); z_global [B, pads, latent]; perm [B, pads, P].  Returns patches [B, pads, P, p*p*C]."""
        cfg = self.cfg
        dtype = resolve_dtype(cfg.compute_dtype)
        b, pads, n_vis, _ = z_visible.shape
        n = num_patches(cfg)
        proj = nn.Dense(cfg.decoder_width, dtype=dtype, name="in_proj")
        vis = proj(z_visible.astype(dtype))
        glob = proj(z_global.astype(dtype))[:, :, None, :]
        mask_token = self.param("mask_token", nn.initializers.normal(0.02), (cfg.decoder_width,))
        hidden = jnp.broadcast_to(mask_token.astype(dtype), (b, pads, n - n_vis, cfg.decoder_width))
        shuffled = jnp.concatenate([vis, hidden], axis=2)
        # Undo the random permutation so every token sits at its own patch position again.
        tokens = jnp.take_along_axis(shuffled, jnp.argsort(perm, axis=-1)[..., None], axis=2)
        pos = self.param("pos_embed", nn.initializers.normal(0.02), (n, cfg.decoder_width))
        pad = self.param("pad_embed", nn.initializers.normal(0.02), (cfg.num_pads, cfg.decoder_width))
        tokens = tokens + pos.astype(dtype) + pad[:, None, :].astype(dtype)
        x = jnp.concatenate([glob, tokens], axis=2).reshape(b * pads, n + 1, cfg.decoder_width)
        for i in range(cfg.decoder_depth):
            x = TransformerBlock(cfg.decoder_heads, cfg.mlp_ratio, dtype=dtype, name=f"block_{i}")(x)
        x = LayerNorm(dtype=dtype, name="norm")(x)[:, 1:]
        out = nn.Dense(cfg.patch_size**2 * cfg.channels, dtype=jnp.float32, name="to_pixels")(x)
        return out.reshape(b, pads, n, -1)


def _gaussian_kl(mean: jax.Array, logvar: jax.Array) -> jax.Array:
    """KL(N(mean, exp(logvar)) || N(0, I)) averaged over the latent axis (nats per latent dimension, so the
    weight means the same thing whatever latent_dim is, as the reconstruction MSE is a per-pixel mean)."""
    return 0.5 * jnp.mean(jnp.square(mean) + jnp.exp(logvar) - 1.0 - logvar, axis=-1)


def _reparameterise(rng: jax.Array, mean: jax.Array, logvar: jax.Array) -> jax.Array:
    return mean + jnp.exp(0.5 * logvar) * jax.random.normal(rng, mean.shape, mean.dtype)


class TactileVMAE(nn.Module):
    cfg: VMAEConfig

    def setup(self):
        self.encoder = VMAEEncoder(self.cfg, name="encoder")
        self.decoder = VMAEDecoder(self.cfg, name="decoder")

    def __call__(self, fields: jax.Array, rng: jax.Array):
        """Same as `pretrain_loss` (so `init` creates encoder and decoder parameters)."""
        return self.pretrain_loss(fields, rng)

    def encode(self, fields: jax.Array, train: bool = False, rng: jax.Array | None = None) -> dict[str, jax.Array]:
        """All patches, no masking.  Returns patch_mean / patch_logvar / patch_latents [B, 2, P, latent] and
        global_mean / global_logvar / global_latent [B, 2, latent]; latents are samples when `train`
        (then `rng` is required), the means otherwise."""
        _check_fields(fields, self.cfg, "TactileVMAE.encode")
        out = dict(self.encoder(fields))
        if train:
            if rng is None:
                raise ValueError("TactileVMAE.encode(train=True) samples latents: pass rng=jax.random.key(...)")
            k1, k2 = jax.random.split(rng)
            out["patch_latents"] = _reparameterise(k1, out["patch_mean"], out["patch_logvar"])
            out["global_latent"] = _reparameterise(k2, out["global_mean"], out["global_logvar"])
        else:
            out["patch_latents"] = out["patch_mean"]
            out["global_latent"] = out["global_mean"]
        return out

    @nn.nowrap
    def random_perm(self, rng: jax.Array, batch: int) -> jax.Array:
        """An independent random patch permutation per (sample, pad): [B, pads, P] int32."""
        noise = jax.random.uniform(rng, (batch, self.cfg.num_pads, num_patches(self.cfg)))
        return jnp.argsort(noise, axis=-1).astype(jnp.int32)

    def masked_reconstruct(
        self, fields: jax.Array, perm: jax.Array, rng: jax.Array | None = None
    ) -> tuple[jax.Array, dict[str, jax.Array]]:
        """Encode the patches named by perm[..., :P_vis], decode all.  Latents are sampled when `rng` is
        given, the means otherwise.  Returns predicted patches [B, 2, P, p*p*C] and the encoder outputs."""
        n_vis = num_patches(self.cfg) - num_masked(self.cfg)
        enc = self.encoder(fields, keep_idx=perm[..., :n_vis])
        if rng is None:
            z_vis, z_glob = enc["patch_mean"], enc["global_mean"]
        else:
            k1, k2 = jax.random.split(rng)
            z_vis = _reparameterise(k1, enc["patch_mean"], enc["patch_logvar"])
            z_glob = _reparameterise(k2, enc["global_mean"], enc["global_logvar"])
        return self.decoder(z_vis, z_glob, perm), enc

    def pretrain_loss(self, fields: jax.Array, rng: jax.Array) -> tuple[jax.Array, dict[str, jax.Array]]:
        """Masked reconstruction MSE (masked patches only, per pixel) + kl_weight * KL (nats per latent dim,
        averaged over every patch and global latent).  Feed normalised fields (unit-scale channels)."""
        cfg = self.cfg
        _check_fields(fields, cfg, "TactileVMAE.pretrain_loss")
        mask_key, sample_key = jax.random.split(rng)
        perm = self.random_perm(mask_key, fields.shape[0])
        pred, enc = self.masked_reconstruct(fields, perm, sample_key)
        target = patchify(fields.astype(jnp.float32), cfg.patch_size)
        hidden = patch_mask(cfg, perm)
        per_patch = jnp.mean(jnp.square(pred - target), axis=-1)
        recon = jnp.sum(per_patch * hidden) / jnp.maximum(jnp.sum(hidden), 1.0)
        kl = jnp.concatenate(
            [
                _gaussian_kl(enc["patch_mean"], enc["patch_logvar"]).reshape(fields.shape[0], -1),
                _gaussian_kl(enc["global_mean"], enc["global_logvar"]),
            ],
            axis=-1,
        ).mean()
        loss = recon + cfg.kl_weight * kl
        return loss, {"loss": loss, "recon_mse": recon, "kl": kl}


def patch_mask(cfg: VMAEConfig, perm: jax.Array) -> jax.Array:
    """1.0 on the patches hidden by `perm` (its last num_masked entries), 0.0 elsewhere: [B, pads, P]."""
    n_vis = num_patches(cfg) - num_masked(cfg)
    return jnp.put_along_axis(jnp.zeros(perm.shape, jnp.float32), perm[..., n_vis:], 1.0, axis=-1, inplace=False)


def patches_to_fields(cfg: VMAEConfig, patches: jax.Array) -> jax.Array:
    """[B, pads, P, p*p*C] -> [B, pads, H, W, C]."""
    return unpatchify(patches, cfg.patch_size, cfg.image_hw, cfg.channels)


def synthetic_tactile_fields(
    key: jax.Array, batch: int, image_hw: tuple[int, int] = (24, 32), num_pads: int = 2, max_blobs: int = 3
) -> jax.Array:
    """Tactile-like fields for smoke tests and pretraining checks (not a sensor model): [B, pads, H, W, 3].

    Each pad gets 1..max_blobs Gaussian contact blobs of random centre, width (10–30% of the short side) and
    depth in the normal channel.  Shear is correlated with the normal field the way a gel's is: a random
    tangential load direction scaled by the local normal deformation (stick region drags with the object),
    plus a small term along the normal field's gradient (the gel bulging out of the indentation).
    """
    h, w = image_hw
    ks = jax.random.split(key, 6)
    shape = (batch, num_pads, max_blobs)
    cy = jax.random.uniform(ks[0], shape, minval=0.0, maxval=h)
    cx = jax.random.uniform(ks[1], shape, minval=0.0, maxval=w)
    sigma = jax.random.uniform(ks[2], shape, minval=0.1, maxval=0.3) * min(h, w)
    depth = jax.random.uniform(ks[3], shape, minval=0.3, maxval=1.0)
    n_blobs = jax.random.randint(ks[4], (batch, num_pads, 1), 1, max_blobs + 1)
    present = (jnp.arange(max_blobs) < n_blobs).astype(jnp.float32)
    yy = jnp.arange(h, dtype=jnp.float32)[:, None]
    xx = jnp.arange(w, dtype=jnp.float32)[None, :]
    d2 = (yy - cy[..., None, None]) ** 2 + (xx - cx[..., None, None]) ** 2
    blobs = (depth * present)[..., None, None] * jnp.exp(-0.5 * d2 / sigma[..., None, None] ** 2)
    normal = blobs.sum(axis=2)  # [B, pads, H, W]
    load = jax.random.normal(ks[5], (batch, num_pads, 2)) * 0.5
    gy, gx = jnp.gradient(normal, axis=(-2, -1))
    shear_x = load[..., 0, None, None] * normal - 0.5 * gx
    shear_y = load[..., 1, None, None] * normal - 0.5 * gy
    return jnp.stack([normal, shear_x, shear_y], axis=-1).astype(jnp.float32)
