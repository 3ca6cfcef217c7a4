"""Flax (linen) models of unitac_jax: UniTacVLA, its parts and its baselines. See docs/MODELS.md.

The main names are importable from here and resolved lazily (importing a single submodule, e.g.
`unitac_jax.models.qwen3`, does not pull in the rest):

    from unitac_jax.models import UniTacVLA, UniTacVLAConfig, make_variant, sample_actions
"""

from __future__ import annotations

import importlib

_EXPORTS = {
    "UniTacVLA": "unitac",
    "UniTacVLAConfig": "unitac",
    "dummy_batch": "unitac",
    "init_params": "unitac",
    "abstract_params": "unitac",
    "load_pretrained_vmae": "unitac",
    "MODEL_PRESETS": "variants",
    "VARIANTS": "variants",
    "BASELINES": "variants",
    "ABLATION_LADDER": "variants",
    "make_variant": "variants",
    "with_tactile_horizon": "variants",
    "with_dtype": "variants",
    "sample_actions": "inference",
    "sample_actions_uncached": "inference",
    "predict_tactile": "inference",
    "infer_chunk": "inference",
    "controller_step": "inference",
    "refine_chunk": "inference",
    "Backbone": "backbone",
    "BackboneConfig": "backbone",
    "GemmaConfig": "gemma",
    "GEMMA_PRESETS": "gemma",
    "SigLIPConfig": "siglip",
    "SIGLIP_PRESETS": "siglip",
    "make_attn_mask": "masks",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name in _EXPORTS:
        return getattr(importlib.import_module(f"{__name__}.{_EXPORTS[name]}"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
