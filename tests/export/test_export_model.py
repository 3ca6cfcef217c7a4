"""A UniTacVLA checkpoint (tiny, as training writes it) exports and the runtime reproduces it."""

import jax
import numpy as np
import pytest

from unitac_jax import config as config_lib
from unitac_jax.data import episode as episode_lib
from unitac_jax.data.normstats import compute_norm_stats
from unitac_jax.models.unitac import init_params
from unitac_jax.models.variants import make_variant
from unitac_jax.pipeline.model_setup import fit_to_data
from unitac_jax.policy.text import build_tokenizer
from unitac_jax.schema import ObsSpec
from unitac_jax.training.checkpoint import Checkpointer

SPEC = ObsSpec(image_hw=(16, 16), tactile_hw=(8, 8))


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    d = tmp_path_factory.mktemp("ckpt")
    rng = np.random.default_rng(0)
    norm = compute_norm_stats([episode_lib.stack_episodes([episode_lib.random_episode(rng, 40, SPEC)])])
    tok = build_tokenizer(["insert the usb plug"])
    cfg = fit_to_data(
        make_variant("unitac", "tiny"),
        SPEC.image_hw,
        SPEC.tactile_hw,
        tok.vocab_size,
        15,
        instruction_len=8,
        tcot_len=72,
    )
    params = init_params(cfg, jax.random.PRNGKey(0))
    ck = Checkpointer(str(d / "stage2"), async_save=False)
    ck.save(
        1,
        {"params": params},
        params,
        norm.to_dict(),
        {"model": config_lib.to_dict(cfg), "train": {"model": {"variant": "unitac", "size": "tiny"}}},
    )
    ck.close()
    return d / "stage2", cfg, params, norm


def test_checkpoint_exports_and_runtime_matches(checkpoint, tmp_path):
    from unitac_jax.export.exporter import export_from_checkpoint, restore_for_export
    from unitac_jax.export.model_policy import make_policy_functions
    from unitac_jax.runtime import load_artifact

    ckpt, cfg, params, norm = checkpoint
    manifest = export_from_checkpoint(str(ckpt), str(tmp_path / "art"), platforms=("cpu",))
    assert manifest["schema"]["action_horizon"] == 15 if "schema" in manifest else True
    policy = load_artifact(str(tmp_path / "art"))
    pf = make_policy_functions(*restore_for_export(str(ckpt)))
    ex = pf.example_inputs(batch=1, seed=3)
    ex["obs"]["proprio"] = np.zeros_like(ex["obs"]["proprio"])
    rt = policy.chunk(ex["obs"], ex["instruction_ids"], ex["rng"])
    ref = jax.jit(pf.chunk_fn)(pf.chunk_params, ex["obs"], ex["instruction_ids"], ex["rng"])
    np.testing.assert_allclose(np.asarray(rt["actions"]), np.asarray(ref["actions"]), rtol=1e-5, atol=1e-5)
    ctrl = policy.control(
        np.asarray(rt["actions"]), np.asarray(rt["future_latents"]), ex["obs"]["tactile"], np.zeros((1,), np.int32)
    )
    ref_c = jax.jit(pf.controller_fn)(
        pf.controller_params, ref["actions"], ref["future_latents"], ex["obs"]["tactile"], np.zeros((1,), np.int32)
    )
    np.testing.assert_allclose(np.asarray(ctrl), np.asarray(ref_c), rtol=1e-5, atol=1e-5)
    # Raw units: the chunk lives in the data's action range, not in [-1, 1] normalised units.
    lo, hi = norm["action"].q01, norm["action"].q99
    span = hi - lo
    a = np.asarray(rt["actions"])[0]
    assert np.all(a >= lo - 3 * span) and np.all(a <= hi + 3 * span)


def test_export_with_fewer_flow_steps_records_them_and_computes_with_them(checkpoint, tmp_path):
    from unitac_jax.export.exporter import export_from_checkpoint, restore_for_export
    from unitac_jax.export.model_policy import make_policy_functions
    from unitac_jax.runtime import load_artifact

    ckpt, cfg, params, norm = checkpoint
    # with the Euler loop's compile options too (an aligned cache, the loop unrolled): recorded, same actions
    manifest = export_from_checkpoint(
        str(ckpt), str(tmp_path / "art2"), platforms=("cpu",), num_flow_steps=2, kv_cache_align=8, flow_unroll=2
    )
    want = {"num_flow_steps": 2, "attention_impl": "xla", "kv_cache_align": 8, "flow_unroll": 2}
    assert manifest["inference"] == want
    policy = load_artifact(str(tmp_path / "art2"))
    assert policy.manifest["inference"] == want
    restored = restore_for_export(str(ckpt))
    two, ten = make_policy_functions(*restored, num_flow_steps=2), make_policy_functions(*restored)
    assert ten.inference == {
        "num_flow_steps": cfg.num_flow_steps,
        "attention_impl": "xla",
        "kv_cache_align": 1,
        "flow_unroll": 1,
    }
    ex = two.example_inputs(batch=1, seed=4)
    rt = policy.chunk(ex["obs"], ex["instruction_ids"], ex["rng"])["actions"]
    run = lambda pf: np.asarray(
        jax.jit(pf.chunk_fn)(pf.chunk_params, ex["obs"], ex["instruction_ids"], ex["rng"])["actions"]
    )
    np.testing.assert_allclose(np.asarray(rt), run(two), rtol=1e-5, atol=2e-5)
    assert np.max(np.abs(run(two) - run(ten))) > 1e-4  # the step count reaches the sampler
    with pytest.raises(ValueError, match="num_flow_steps must be >= 1"):
        make_policy_functions(*restored, num_flow_steps=0)


def test_cudnn_attention_is_a_cuda_only_export_and_refused_elsewhere(checkpoint, tmp_path):
    """--attention cudnn: the exporter asks for platforms=('cuda',) by name; on a host without cuDNN the
    chunk's trace names the option to change."""
    from unitac_jax.export.exporter import ExportError, export_policy, restore_for_export
    from unitac_jax.export.model_policy import make_policy_functions

    restored = restore_for_export(str(checkpoint[0]))
    with pytest.raises(ValueError, match="attention_impl must be 'xla' or 'cudnn'"):
        make_policy_functions(*restored, attention_impl="flash")
    pf = make_policy_functions(*restored, attention_impl="cudnn")
    assert pf.inference["attention_impl"] == "cudnn"
    with pytest.raises(ExportError, match=r"runs on CUDA only; export it with platforms=\('cuda',\)"):
        export_policy(pf, str(tmp_path / "art_cpu"), platforms=("cpu", "cuda"))
    if jax.default_backend() == "cpu":
        ex = pf.example_inputs(batch=1, seed=0)
        with pytest.raises(RuntimeError, match="attention_impl='cudnn'.*use attention_impl='xla'"):
            jax.jit(pf.chunk_fn)(pf.chunk_params, ex["obs"], ex["instruction_ids"], ex["rng"])
