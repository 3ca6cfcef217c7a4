"""Fit a model preset to a run's data: camera and tactile resolutions, the tokenizer's vocabulary, an
action horizon that covers one 2 Hz cycle. Cross-part sizes are kept consistent (DiT patches, controller
and bridge horizons) so every variant of every size trains on the run's data."""

from __future__ import annotations

import dataclasses

from unitac_jax import schema
from unitac_jax.config import ConfigError
from unitac_jax.models import variants
from unitac_jax.models.unitac import UniTacVLAConfig
from unitac_jax.models.vmae import num_patches


def fit_to_data(
    cfg: UniTacVLAConfig,
    image_hw,
    tactile_hw,
    vocab_size: int,
    min_action_horizon: int,
    instruction_len: int = 0,
    tcot_len: int = 0,
) -> UniTacVLAConfig:
    b = cfg.backbone
    horizon = max(b.action_horizon, min_action_horizon)
    backbone = dataclasses.replace(b, action_horizon=horizon, text_vocab_size=max(b.text_vocab_size, vocab_size))
    try:
        vmae = dataclasses.replace(cfg.vmae, image_hw=tuple(tactile_hw))
    except ConfigError as e:
        raise ConfigError(f"tactile resolution {tactile_hw} does not fit the VMAE: {e}") from None
    tcot = cfg.tcot
    if tcot.vocab_size < vocab_size:
        tcot = dataclasses.replace(tcot, vocab_size=vocab_size)
    dit = dataclasses.replace(cfg.dit, num_patches=len(schema.PADS) * num_patches(vmae))
    controller = dataclasses.replace(cfg.controller, horizon=horizon)
    bridge = None if cfg.bridge is None else dataclasses.replace(cfg.bridge, horizon=horizon)
    return dataclasses.replace(
        cfg,
        backbone=backbone,
        vmae=vmae,
        tcot=tcot,
        dit=dit,
        controller=controller,
        bridge=bridge,
        image_hw=tuple(image_hw),
        instruction_len=max(cfg.instruction_len, instruction_len),
        tcot_len=max(cfg.tcot_len, tcot_len),
        tcot_max_new_tokens=max(cfg.tcot_max_new_tokens, tcot_len),
    )


def model_config_for(train_cfg, tokenizer, instructions) -> UniTacVLAConfig:
    """The run's model: preset + variant, fitted to the data and to the longest instruction / T-CoT text."""
    from unitac_jax.data import tcot as tcot_lib
    from unitac_jax.training.batches import NUM_LABEL_CODES, decode_label_code

    m = train_cfg.model
    cfg = variants.make_variant(m.variant, m.size)
    if m.tactile_horizon:
        cfg = variants.with_tactile_horizon(cfg, m.tactile_horizon)
    cfg = variants.with_dtype(cfg, m.dtype)
    cfg = dataclasses.replace(cfg, action_space=m.action_space)  # validated by UniTacVLAConfig
    n_instr = max(len(tokenizer.encode(t, add_bos=True, add_eos=True)) for t in instructions)
    # The longest T-CoT rendering bounds the text length (paraphrase 0..2 of every clause, longest join).
    n_tcot = 0
    for code in range(NUM_LABEL_CODES):
        labels = decode_label_code(code)
        for v in range(0, tcot_lib.NUM_VARIANTS, 97):
            n_tcot = max(n_tcot, len(tokenizer.encode(tcot_lib.render_tcot(labels, v), add_bos=True, add_eos=True)))
    n_tcot += 8  # margin for renderings not sampled above; batches.tcot_table checks the real ones
    return fit_to_data(
        cfg,
        train_cfg.data.image_hw,
        train_cfg.data.tactile_hw,
        tokenizer.vocab_size,
        schema.ACTION_HORIZON,
        instruction_len=n_instr,
        tcot_len=n_tcot,
    )
