"""Model presets (sizes) and variants (baselines and ablation rungs) as configs of the one UniTacVLA code.

Sizes (`MODEL_PRESETS`, each the full UniTacVLA):
- `tiny`:  test-sized everything (compiles in seconds on a 2-core CPU).
- `small`: the sim default: 6-layer 256-wide VLM expert + 128-wide action expert, small SigLIP, K = 12.
- `pi05`:  π0.5 dimensions: Gemma-2B VLM expert (width 2048, depth 18, 8 heads, 1 kv head, head_dim 256,
           MLP 16384) + the 300M action expert (openpi's gemma_300m: width 1024, MLP 4096), SigLIP So400m/14
           on 224×224 frames, PaliGemma's 257,152-token embedding; sim-sized tactile heads.
- `paper`: `pi05` with the paper's heads: VMAE 12 layers/8 heads/192 wide on 240×320 fields, Qwen3-0.6B
           T-CoT head, DiT with 8 blocks, controller 6/192/3, coarse 2048 → 512 → 32.

Variants (`make_variant(name, size)`):
- `unitac` (= `abl_full`): everything on.
- `vision_only`: π0.5 with no tactile input at all (no VMAE, no queries, no heads).
- `tacvla`: tactile tokens in the prefix gated by the binary per-pad contact mask; no queries/prediction/T-CoT.
- `vla_touch`: the vision-only VLA left untouched + the interpolant (stochastic-bridge) chunk refiner,
  conditioned on a tactile force estimate (`bridge_kind="mlp"|"lstm"` for the alternatives).
- `tacmamba`: a selective-SSM tactile-history encoder whose output is a soft prompt in the prefix.
- `unitac_dagger` (UniTacVLA†): the full model, tactile input removed at inference. Its training is the full
  model's, so a study evaluates a trained `unitac` checkpoint with `--eval.drop_tactile=true` rather than
  training this copy.
- ablation ladder (`ABLATION_LADDER`), each rung the one below plus one component (`LADDER_COMPONENTS`):
  `abl_tactile_only` (tactile tokens in the prefix) → `abl_queries` (+ the 16·K unified tactile queries)
  → `abl_tcot` (+ T-CoT head) → `abl_coarse` (+ coarse predictor) → `abl_fine` (+ fine DiT) → `abl_full`
  (+ mixed controller).
"""

from __future__ import annotations

import dataclasses

from unitac_jax import schema
from unitac_jax.config import ConfigError, check_choice, select_preset
from unitac_jax.models.backbone import BackboneConfig
from unitac_jax.models.bridge import BridgeConfig
from unitac_jax.models.controller import CONTROLLER_PRESETS
from unitac_jax.models.dit import DIT_PRESETS
from unitac_jax.models.gemma import GEMMA_PRESETS
from unitac_jax.models.qwen3 import QWEN3_PRESETS
from unitac_jax.models.siglip import SIGLIP_PRESETS
from unitac_jax.models.ssm import SSM_PRESETS
from unitac_jax.models.unitac import UniTacVLAConfig
from unitac_jax.models.vmae import VMAE_PRESETS, num_patches
from unitac_jax.schema import ACTION_DIM, ACTION_HORIZON, PADS, TACTILE_HORIZON

PALIGEMMA_VOCAB_SIZE = 257_152


def _assemble(backbone: BackboneConfig, vmae, tcot, dit, controller, ssm, image_hw, **kw) -> UniTacVLAConfig:
    """Fill in the cross-part numbers (patch counts, widths, horizons) so every size is consistent."""
    k, w = backbone.tactile_horizon, backbone.vlm.width
    dit = dataclasses.replace(
        dit, num_patches=len(PADS) * num_patches(vmae), latent_dim=vmae.latent_dim, horizon=k, context_dim=w
    )
    controller = dataclasses.replace(
        controller,
        horizon=backbone.action_horizon,
        action_dim=backbone.action_dim,
        tactile_horizon=k,
        latent_dim=vmae.latent_dim,
    )
    ssm = dataclasses.replace(ssm, d_out=w, latent_dim=vmae.latent_dim)
    return UniTacVLAConfig(
        backbone=backbone, vmae=vmae, tcot=tcot, dit=dit, controller=controller, ssm=ssm, image_hw=image_hw, **kw
    )


def _tiny() -> UniTacVLAConfig:
    backbone = BackboneConfig(
        vlm=GEMMA_PRESETS["tiny"],
        action_expert=GEMMA_PRESETS["tiny_action"],
        vision=SIGLIP_PRESETS["tiny"],
        text_vocab_size=128,
        queries_per_step=4,
        tactile_horizon=2,
        action_horizon=4,
        action_dim=ACTION_DIM,
    )
    # One block per python-looped part keeps the compile of a full stage-1 step short on a 2-core CI box.
    one_block = lambda cfg: dataclasses.replace(cfg, depth=1)
    return _assemble(
        backbone,
        one_block(VMAE_PRESETS["tiny"]),
        QWEN3_PRESETS["tiny"],
        one_block(DIT_PRESETS["tiny"]),
        one_block(CONTROLLER_PRESETS["tiny"]),
        SSM_PRESETS["tiny"],
        image_hw=(16, 16),
        coarse_hidden=32,
        instruction_len=6,
        tcot_len=8,
        history_len=3,
        tcot_max_new_tokens=4,
    )


def _small() -> UniTacVLAConfig:
    backbone = BackboneConfig(
        vlm=GEMMA_PRESETS["small"],
        action_expert=GEMMA_PRESETS["small_action"],
        vision=SIGLIP_PRESETS["small"],
        text_vocab_size=512,
        queries_per_step=16,
        tactile_horizon=TACTILE_HORIZON,
        action_horizon=ACTION_HORIZON,
    )
    return _assemble(
        backbone,
        VMAE_PRESETS["small"],
        QWEN3_PRESETS["sim"],
        DIT_PRESETS["small"],
        CONTROLLER_PRESETS["paper"],
        SSM_PRESETS["small"],
        image_hw=(32, 32),
    )


def _pi05() -> UniTacVLAConfig:
    backbone = BackboneConfig(
        vlm=GEMMA_PRESETS["gemma_2b"],
        action_expert=GEMMA_PRESETS["gemma_300m"],
        vision=SIGLIP_PRESETS["So400m/14"],
        text_vocab_size=PALIGEMMA_VOCAB_SIZE - 256,
        queries_per_step=16,
        tactile_horizon=TACTILE_HORIZON,
        action_horizon=ACTION_HORIZON,
        remat=True,
    )
    return _assemble(
        backbone,
        VMAE_PRESETS["small"],
        QWEN3_PRESETS["sim"],
        DIT_PRESETS["small"],
        CONTROLLER_PRESETS["paper"],
        SSM_PRESETS["small"],
        image_hw=(224, 224),
        instruction_len=48,
        dtype="bfloat16",
    )


def _paper() -> UniTacVLAConfig:
    base = _pi05()
    return _assemble(
        base.backbone,
        VMAE_PRESETS["paper"],
        QWEN3_PRESETS["qwen3-0.6b"],
        DIT_PRESETS["paper"],
        CONTROLLER_PRESETS["paper"],
        SSM_PRESETS["paper"],
        image_hw=(224, 224),
        instruction_len=48,
        tcot_len=128,
        tcot_max_new_tokens=128,
        dtype="bfloat16",
    )


MODEL_PRESETS: dict[str, UniTacVLAConfig] = {"tiny": _tiny(), "small": _small(), "pi05": _pi05(), "paper": _paper()}

# The state embeddings sit after the text vocabulary: at pi05 size text + 256 state bins = PaliGemma's table.
assert (
    MODEL_PRESETS["pi05"].backbone.text_vocab_size + MODEL_PRESETS["pi05"].backbone.state_bins == PALIGEMMA_VOCAB_SIZE
)

_NO_HEADS = dict(use_tcot=False, use_coarse=False, use_fine=False, use_controller=False)


def _switches(cfg: UniTacVLAConfig, queries: bool, **kw) -> UniTacVLAConfig:
    return dataclasses.replace(cfg, backbone=dataclasses.replace(cfg.backbone, use_queries=queries), **kw)


def _variant(cfg: UniTacVLAConfig, name: str, bridge_kind: str) -> UniTacVLAConfig:
    if name in ("unitac", "abl_full"):
        return cfg
    if name == "unitac_dagger":
        return dataclasses.replace(cfg, drop_tactile_at_inference=True)
    if name == "vision_only":
        return _switches(cfg, False, use_tactile_input=False, **_NO_HEADS)
    if name == "tacvla":
        return _switches(cfg, False, use_tactile_input=True, tactile_gate="contact_mask", **_NO_HEADS)
    if name == "vla_touch":
        b = cfg.backbone
        bridge = BridgeConfig(kind=bridge_kind, horizon=b.action_horizon, action_dim=b.action_dim)
        return _switches(cfg, False, use_tactile_input=False, bridge=bridge, **_NO_HEADS)
    if name == "tacmamba":
        return _switches(cfg, False, use_tactile_input=False, tactile_history="ssm", **_NO_HEADS)
    # A rung switches on the components of every rung up to it, so each adds exactly its own one.
    on = set(LADDER_COMPONENTS[: ABLATION_LADDER.index(name) + 1])
    kw = {k: k in on for k in LADDER_COMPONENTS if k != "use_queries"}
    return _switches(cfg, "use_queries" in on, **kw)


VARIANTS = schema.MODEL_VARIANTS  # the names are the config's (unitac_jax.schema); _variant builds each
BASELINES = ("vision_only", "tacvla", "vla_touch", "tacmamba", "unitac_dagger")
ABLATION_LADDER = ("abl_tactile_only", "abl_queries", "abl_tcot", "abl_coarse", "abl_fine", "abl_full")
# The component each rung of ABLATION_LADDER adds to the rung below (the first: to the vision-only VLA).
# use_queries is the backbone's switch, the rest UniTacVLAConfig's.
LADDER_COMPONENTS = ("use_tactile_input", "use_queries", "use_tcot", "use_coarse", "use_fine", "use_controller")


def make_variant(name: str, size: str = "small", bridge_kind: str = "interpolant") -> UniTacVLAConfig:
    """The config of variant `name` (see VARIANTS) at model size `size` (see MODEL_PRESETS)."""
    cfg = select_preset(MODEL_PRESETS, size, "model size")
    select_preset({v: v for v in VARIANTS}, name, "model variant")
    check_choice(bridge_kind, ("interpolant", "mlp", "lstm"), "bridge_kind")
    return _variant(cfg, name, bridge_kind)


def with_tactile_horizon(cfg: UniTacVLAConfig, k: int) -> UniTacVLAConfig:
    """The same model predicting K = k future tactile steps (the paper's horizon sweep, K ∈ {4, 6, 12, 16, 20})."""
    if k < 1:
        raise ConfigError(f"tactile horizon must be >= 1, got {k}")
    return dataclasses.replace(
        cfg,
        backbone=dataclasses.replace(cfg.backbone, tactile_horizon=k),
        dit=dataclasses.replace(cfg.dit, horizon=max(k, 1)),
        controller=dataclasses.replace(cfg.controller, tactile_horizon=k),
    )


def with_dtype(cfg: UniTacVLAConfig, dtype: str) -> UniTacVLAConfig:
    """bf16 or fp32 compute for every part (parameters stay fp32)."""
    check_choice(dtype, ("float32", "bfloat16"), "dtype")
    return dataclasses.replace(cfg, dtype=dtype)


__all__ = [
    "MODEL_PRESETS",
    "VARIANTS",
    "BASELINES",
    "ABLATION_LADDER",
    "LADDER_COMPONENTS",
    "make_variant",
    "with_tactile_horizon",
    "with_dtype",
    "PALIGEMMA_VOCAB_SIZE",
]
