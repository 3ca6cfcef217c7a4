"""Parameter counts of the π0.5-size backbone pieces (jax.eval_shape, nothing allocated) against numbers
derived by hand here from the published dimensions."""

import math

import jax
import pytest

from unitac_jax.models.layers import count_params
from unitac_jax.models.unitac import abstract_params
from unitac_jax.models.variants import MODEL_PRESETS, PALIGEMMA_VOCAB_SIZE, make_variant


def gemma_expert(width, depth, mlp, heads, kv_heads, head_dim, adaptive):
    """One expert's transformer weights: q, kv and output projections, GeGLU MLP (3 matrices), two norms per
    layer and a final norm; an adaptive norm is a Dense(width -> 3 width) with bias instead of a scale."""
    attn = heads * width * head_dim + 2 * kv_heads * width * head_dim + heads * head_dim * width
    ffn = 3 * width * mlp
    norm = (width * 3 * width + 3 * width) if adaptive else width
    return depth * (attn + ffn + 2 * norm) + norm


def siglip(patch, width, depth, mlp, hw, out_dim):
    tokens = (hw // patch) ** 2
    embed = patch * patch * 3 * width + width + tokens * width
    block = 2 * 2 * width + 4 * (width * width + width) + (width * mlp + mlp) + (mlp * width + width)
    return embed + depth * block + 2 * width + (width * out_dim + out_dim)


@pytest.fixture(scope="module")
def pi05():
    return abstract_params(make_variant("unitac", "pi05"))["params"]


def _split_experts(transformer):
    vlm, action = 0, 0
    for path, leaf in jax.tree_util.tree_flatten_with_path(transformer)[0]:
        n = math.prod(leaf.shape)
        if any(str(getattr(k, "key", "")).endswith("_1") for k in path):
            action += n
        else:
            vlm += n
    return vlm, action


def test_gemma_2b_vlm_expert_and_300m_action_expert(pi05):
    vlm, action = _split_experts(pi05["backbone"]["transformer"])
    want_vlm = gemma_expert(2048, 18, 16_384, 8, 1, 256, adaptive=False)
    assert want_vlm == 1_981_884_416  # Gemma-2B without its embedding table: ≈ 2B
    assert vlm == want_vlm
    plain_action = gemma_expert(1024, 18, 4096, 8, 1, 256, adaptive=False)
    assert plain_action == 311_464_960  # openpi's gemma_300m, "311M params"
    want_action = gemma_expert(1024, 18, 4096, 8, 1, 256, adaptive=True)
    assert action == want_action
    # adaRMS: 37 norms (2 per layer + final) each Dense(1024 -> 3072) + bias, replacing the 1024-wide scales.
    assert want_action - plain_action == 37 * (1024 * 3072 + 3072 - 1024)


def test_embedding_vision_and_action_io(pi05):
    bb = pi05["backbone"]
    assert count_params(bb["embedder"]) == PALIGEMMA_VOCAB_SIZE * 2048  # text + 256 state bins
    want_vision = siglip(14, 1152, 27, 4304, 224, 2048)
    assert count_params(bb["image_encoder"]) == want_vision
    assert 395e6 < want_vision < 435e6  # SigLIP-So400m/14 (≈400M) + its 1152 -> 2048 projection
    assert count_params(bb["action_in_proj"]) == 8 * 1024 + 1024
    assert count_params(bb["action_out_proj"]) == 1024 * 8 + 8
    assert count_params(bb["time_mlp_in"]) + count_params(bb["time_mlp_out"]) == 2 * (1024 * 1024 + 1024)
    assert bb["tactile_queries"].shape == (16 * 12, 2048)  # 16 x K unified tactile tokens, K = 12
    assert count_params(bb["tactile_in_proj"]) == 32 * 2048 + 2048  # VMAE latent -> VLM width


def test_coarse_predictor_at_pi05_width(pi05):
    assert count_params(pi05["coarse"]) == 2048 * 512 + 512 + 512 * 32 + 32 == 1_065_504


def test_total_is_about_pi05_size(pi05):
    total = count_params(pi05)
    backbone = count_params(pi05["backbone"])
    # PaliGemma 2B (≈2.9B with its table and SigLIP) + 300M expert ≈ 3.3B; the heads add little at sim size.
    assert 3.2e9 < backbone < 3.5e9, backbone
    assert total - backbone < 0.1e9, total - backbone


def test_paper_preset_swaps_in_the_paper_heads():
    paper = MODEL_PRESETS["paper"]
    assert (paper.vmae.depth, paper.vmae.num_heads, paper.vmae.width, paper.vmae.latent_dim) == (12, 8, 192, 32)
    assert paper.dit.depth == 8 and paper.tcot.hidden_size == 1024 and paper.tcot.num_hidden_layers == 28
    assert (paper.controller.depth, paper.controller.width, paper.controller.num_heads) == (6, 192, 3)
    params = abstract_params(paper)["params"]
    assert count_params(params["coarse"]) == 1_065_504
    assert 0.55e9 < count_params(params["tcot"]) < 0.65e9  # Qwen3-0.6B, tied embeddings
