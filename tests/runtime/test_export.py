"""Export -> artefact -> load: manifest contents, fresh-process equality, and refusal of bad artefacts."""

import json
import os
import shutil

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from unitac_jax.export import ExportError, export_policy
from unitac_jax.runtime import ArtifactError, load_artifact
from unitac_jax.runtime.artifact import _sha256
from unitac_jax.schema import ObsSpec, SchemaError

from . import rewrite_manifest


def _in_process(pf, inputs, b):
    p = f"b{b}."
    obs = {k: inputs[p + k] for k in ("images", "tactile", "proprio")}
    chunk = jax.jit(pf.chunk_fn)(pf.chunk_params, obs, inputs[p + "instruction_ids"], inputs[p + "rng"])
    act = jax.jit(pf.controller_fn)(
        pf.controller_params,
        inputs[p + "base_chunk"],
        inputs[p + "future_latents"],
        inputs[p + "tactile"],
        inputs[p + "step_idx"],
    )
    return {p + "actions": chunk["actions"], p + "future_latents": chunk["future_latents"], p + "action": act}


def test_manifest_describes_every_file_platform_and_rate(artifact_dir):
    with open(os.path.join(artifact_dir, "manifest.json")) as f:
        m = json.load(f)
    assert m["jax_export"]["platforms"] == ["cpu", "cuda"]
    assert m["exported_by"]["jax"] == jax.__version__
    assert m["rates"] == {"chunk_hz": 2, "control_hz": 30, "steps_per_chunk": 15}
    on_disk = sorted(f for f in os.listdir(artifact_dir) if f not in ("manifest.json", "manifest.sha256"))
    assert sorted(m["files"]) == on_disk
    for name, info in m["files"].items():
        assert info["sha256"] == _sha256(os.path.join(artifact_dir, name))
    chunk = m["functions"]["chunk"]["variants"]
    assert chunk["batch1"]["outputs"][0] == {"name": "actions", "shape": [1, 15, 8], "dtype": "float32"}
    # The symbolic batch lowers for these functions; the manifest says so with a symbolic shape.
    assert chunk["batchN"]["outputs"][0]["shape"] == ["b", 15, 8]
    assert m["functions"]["controller"]["variants"]["batchN"]["inputs"][0]["shape"][0] == "b"
    assert m["functions"]["controller"]["variants"]["batch1"]["outputs"] == [
        {"name": "action", "shape": [1, 8], "dtype": "float32"}
    ]
    # Params are arguments, not constants: the serialised function is much smaller than its weights would be
    # if they were baked in, and every weight is in the params file.
    n = m["functions"]["chunk"]["n_params"]
    assert n > 1000 and m["files"]["chunk_params.bin"]["bytes"] >= 4 * n


def test_fresh_process_gives_in_process_actions(selftest_pf, fresh_process_run):
    inputs, outputs, report = fresh_process_run
    assert report["reference_diff"] <= 1e-5
    for b in (1, 3):
        expected = _in_process(selftest_pf, inputs, b)
        for k, v in expected.items():
            np.testing.assert_allclose(outputs[k], np.asarray(v), rtol=1e-5, atol=1e-6, err_msg=k)
    np.testing.assert_allclose(outputs["remote.b1.actions"], outputs["b1.actions"], rtol=0, atol=0)
    # The rng reaches the flow head: another key gives another chunk.
    other = _in_process(selftest_pf, dict(inputs, **{"b1.rng": inputs["b1.rng"] + 1}), 1)
    assert np.abs(np.asarray(other["b1.actions"]) - outputs["b1.actions"]).max() > 1e-3


@pytest.fixture
def copy_of(artifact_dir, tmp_path):
    def make():
        dst = tmp_path / "copy"
        shutil.copytree(artifact_dir, dst)
        return str(dst)

    return make


_rewrite_manifest = rewrite_manifest


@pytest.mark.parametrize("victim", ["chunk_params.bin", "controller_batch1.jaxexport", "schema.json"])
def test_flipped_byte_is_refused_naming_the_file(copy_of, victim):
    d = copy_of()
    path = os.path.join(d, victim)
    data = bytearray(open(path, "rb").read())
    data[len(data) // 2] ^= 0x01
    open(path, "wb").write(bytes(data))
    with pytest.raises(ArtifactError, match=rf"check 'sha256' failed: {victim} has sha256") as e:
        load_artifact(d)
    assert e.value.check == "sha256"


def test_missing_file_is_refused_naming_the_file(copy_of):
    d = copy_of()
    os.remove(os.path.join(d, "controller_params.json"))
    with pytest.raises(ArtifactError, match=r"check 'files' failed: missing file\(s\) \['controller_params.json'\]"):
        load_artifact(d)
    os.remove(os.path.join(d, "manifest.json"))
    with pytest.raises(ArtifactError, match=r"check 'manifest' failed: manifest.json is missing"):
        load_artifact(d)


def test_wrong_observation_shape_is_refused(policy):
    ex = policy.example_inputs(1)
    obs = dict(ex["obs"], tactile=ex["obs"]["tactile"][:, :, :4])
    with pytest.raises(SchemaError, match=r"field 'tactile' has shape \(1, 2, 4, 8, 3\), expected"):
        policy.chunk(obs, ex["instruction_ids"], ex["rng"])
    with pytest.raises(SchemaError, match=r"missing field\(s\) \['proprio'\]"):
        policy.chunk({k: v for k, v in ex["obs"].items() if k != "proprio"}, ex["instruction_ids"], ex["rng"])
    with pytest.raises(SchemaError, match=r"instruction_ids has shape \(1, 3\)"):
        policy.chunk(ex["obs"], ex["instruction_ids"][:, :3], ex["rng"])
    with pytest.raises(SchemaError, match=r"control: field 'step_idx' has shape \(2,\)"):
        policy.control(np.zeros((1, 15, 8)), np.zeros((1, 12, 32)), ex["obs"]["tactile"], np.zeros(2))


def test_robot_schema_mismatch_is_refused_at_load(artifact_dir):
    with pytest.raises(ArtifactError, match=r"check 'schema' failed: the artefact's observation schema"):
        load_artifact(artifact_dir, expected_obs_spec=ObsSpec(image_hw=(32, 32), tactile_hw=(8, 8)))


@pytest.mark.parametrize(
    "edit, check, message",
    [
        (lambda m: m["exported_by"].update(jax="0.9.1"), "jax version", r"exporting jax 0.9.1 is outside"),
        (
            lambda m: m["jax_export"].update(calling_convention_version=99),
            "jax version",
            r"calling convention version 99",
        ),
        (lambda m: m["jax_export"].update(platforms=["tpu"]), "platform", r"lowered for \['tpu'\]"),
        (lambda m: m.update(format_version=7), "manifest", r"format_version 7"),
        (lambda m: m["files"].pop("norm_stats.json"), "files", r"no hash for \['norm_stats.json'\]"),
    ],
)
def test_incompatible_manifest_is_refused(copy_of, edit, check, message):
    d = copy_of()
    _rewrite_manifest(d, edit)
    with pytest.raises(ArtifactError, match=message) as e:
        load_artifact(d)
    assert e.value.check == check


def test_an_edited_manifest_is_refused_by_its_hash(copy_of):
    d = copy_of()
    _rewrite_manifest(
        d, lambda m: m["functions"]["chunk"]["variants"]["batch1"]["inputs"][-1].update(shape=[1, 9]), rehash=False
    )
    with pytest.raises(ArtifactError, match=r"check 'sha256' failed: manifest.json has sha256 .* manifest.sha256 says"):
        load_artifact(d)
    os.remove(os.path.join(d, "manifest.sha256"))
    with pytest.raises(ArtifactError, match=r"check 'files' failed: manifest.sha256 is missing"):
        load_artifact(d)


def _field(m, fn, variant, side, name):
    return next(e for e in m["functions"][fn]["variants"][variant][side] if e["name"] == name)


@pytest.mark.parametrize(
    "fn, variant, side, name, shape",
    [
        ("chunk", "batch1", "inputs", "instruction_ids", [1, 9]),
        ("chunk", "batch1", "outputs", "actions", [1, 16, 8]),
        ("chunk", "batchN", "outputs", "actions", ["b", 16, 8]),
        ("controller", "batch1", "inputs", "tactile", [1, 2, 8, 9, 3]),
    ],
)
def test_manifest_shapes_that_differ_from_the_exported_program_are_refused_naming_the_field(
    copy_of, fn, variant, side, name, shape
):
    d = copy_of()
    _rewrite_manifest(d, lambda m: _field(m, fn, variant, side, name).update(shape=shape))  # hash fixed up
    with pytest.raises(
        ArtifactError,
        match=rf"check 'signature' failed: manifest functions.{fn}.variants.{variant}."
        rf"{side} field '{name}' is shape \[{', '.join(map(repr, shape))}\]",
    ):
        load_artifact(d)


def test_a_manifest_dtype_that_differs_from_the_program_is_refused(copy_of):
    d = copy_of()
    _rewrite_manifest(d, lambda m: _field(m, "controller", "batch1", "inputs", "step_idx").update(dtype="int64"))
    with pytest.raises(ArtifactError, match=r"check 'signature' failed: .*'step_idx' is shape \[1\] int64"):
        load_artifact(d)


def test_schema_sizes_that_differ_from_the_programs_are_refused(copy_of):
    d = copy_of()
    path = os.path.join(d, "schema.json")
    with open(path) as f:
        info = json.load(f)
    info["instruction_len"] += 1  # the runtime would then demand ids the program cannot take
    with open(path, "w") as f:
        json.dump(info, f)
    _rewrite_manifest(d, lambda m: m["files"]["schema.json"].update(sha256=_sha256(path)))
    with pytest.raises(
        ArtifactError, match=r"check 'schema' failed: schema.json implies chunk input 'instruction_ids'"
    ):
        load_artifact(d)


def test_out_of_range_instruction_ids_and_step_indices_are_refused_not_clamped(policy):
    ex = policy.example_inputs(1)
    assert policy.instruction_vocab_size is not None
    for bad in (-1, policy.instruction_vocab_size):
        ids = ex["instruction_ids"].copy()
        ids[0, 2] = bad
        with pytest.raises(
            SchemaError,
            match=rf"instruction_ids holds .*outside the model's vocabulary "
            rf"\[0, {policy.instruction_vocab_size}\)",
        ):
            policy.chunk(ex["obs"], ids, ex["rng"])
    out = policy.chunk(ex["obs"], ex["instruction_ids"], ex["rng"])
    for bad in (-1, policy.action_horizon):
        with pytest.raises(
            SchemaError, match=rf"'step_idx' holds {bad}..{bad}, outside \[0, {policy.action_horizon}\)"
        ):
            policy.control(out["actions"], out["future_latents"], ex["obs"]["tactile"], np.array([bad], np.int32))
    last = policy.control(
        out["actions"], out["future_latents"], ex["obs"]["tactile"], np.array([policy.action_horizon - 1], np.int32)
    )
    assert np.isfinite(last).all()


def test_params_that_do_not_fit_the_function_are_refused(copy_of):
    d = copy_of()
    idx_path = os.path.join(d, "controller_params.json")
    with open(idx_path) as f:
        index = json.load(f)
    leaf = next(x for x in index["leaves"] if len(x["shape"]) == 2)
    leaf["shape"] = leaf["shape"][::-1]  # same bytes, transposed shape: only the signature check can see it
    with open(idx_path, "w") as f:
        json.dump(index, f)
    _rewrite_manifest(d, lambda m: m["files"]["controller_params.json"].update(sha256=_sha256(idx_path)))
    if leaf["shape"][0] == leaf["shape"][1]:
        pytest.skip("square leaf: transposition is invisible")
    with pytest.raises(ArtifactError, match=rf"check 'params' failed: controller parameter '{leaf['path']}'"):
        load_artifact(d)


def test_export_refuses_to_overwrite_silently(selftest_pf, artifact_dir):
    with pytest.raises(ExportError, match="exists and is not empty"):
        export_policy(selftest_pf, artifact_dir)


def test_symbolic_batch_that_does_not_lower_is_recorded_and_batch1_still_served(tmp_path):
    import jax.numpy as jnp

    from unitac_jax.export import PolicyFunctions
    from unitac_jax.schema import ACTION_DIM

    spec = ObsSpec(image_hw=(8, 8), tactile_hw=(4, 4))

    def chunk_fn(params, obs, ids, rng):
        b = obs["proprio"].shape[0]
        if b >= 2:  # a Python branch on the batch size: undecidable for a symbolic batch
            raise AssertionError("unreachable at batch 1")
        actions = jnp.broadcast_to(obs["proprio"][:, None, :ACTION_DIM] * params["w"], (b, 15, ACTION_DIM))
        return {
            "actions": actions,
            "future_latents": jnp.zeros((b, 12, 32), jnp.float32) + ids[:, :1].astype(jnp.float32),
        }

    def controller_fn(params, base_chunk, latents, tactile, step_idx):
        return jnp.take_along_axis(base_chunk, step_idx[:, None, None], axis=1)[:, 0] + params["b"]

    pf = PolicyFunctions(
        chunk_fn,
        controller_fn,
        {"w": jnp.full((ACTION_DIM,), 2.0)},
        {"b": jnp.ones((ACTION_DIM,))},
        {},
        spec,
        action_horizon=15,
        tactile_horizon=12,
        instruction_len=4,
        model_name="branchy",
    )
    manifest = export_policy(pf, str(tmp_path / "a"), platforms=("cpu",))
    assert "InconclusiveDimensionOperation" in manifest["functions"]["chunk"]["variants"]["batchN"]["error"]
    assert manifest["functions"]["controller"]["variants"]["batchN"]["batch"] == "b"
    policy = load_artifact(str(tmp_path / "a"))
    assert not policy.has_symbolic_batch
    ex = policy.example_inputs(1)
    out = policy.chunk(ex["obs"], ex["instruction_ids"], ex["rng"])
    np.testing.assert_allclose(out["actions"][0, 3], ex["obs"]["proprio"][0, :ACTION_DIM] * 2.0, rtol=1e-6)
    ex3 = policy.example_inputs(3)
    with pytest.raises(SchemaError, match="batch 3 needs the symbolic-batch export.*InconclusiveDimensionOperation"):
        policy.chunk(ex3["obs"], ex3["instruction_ids"], ex3["rng"])
    # The controller's symbolic export did lower, so it serves any batch.
    act = policy.control(np.ones((3, 15, 8)), np.zeros((3, 12, 32)), ex3["obs"]["tactile"], np.array([0, 1, 2]))
    np.testing.assert_allclose(act, np.full((3, 8), 2.0))


def test_artefact_from_a_newer_jax_in_the_window_loads_with_a_warning_or_is_refused_when_strict(copy_of):
    d = copy_of()
    _rewrite_manifest(d, lambda m: m["exported_by"].update(jax="0.11.99"))
    assert any("forward compatibility" in w for w in load_artifact(d).warnings)
    with pytest.raises(ArtifactError, match="newer than this jax") as e:
        load_artifact(d, strict=True)
    assert e.value.check == "jax version"


def test_controller_platform_places_the_controller_and_refuses_a_backend_this_process_lacks(artifact_dir, policy):
    split = load_artifact(artifact_dir, controller_platform="cpu")
    assert split.devices == {"chunk": "cpu:0", "controller": "cpu:0"}
    ex = split.example_inputs(1, seed=4)
    chunk = split.chunk(ex["obs"], ex["instruction_ids"], ex["rng"])
    args = (chunk["actions"], chunk["future_latents"], ex["obs"]["tactile"], np.array([3], np.int32))
    np.testing.assert_array_equal(split.control(*args), policy.control(*args))
    if "cuda" not in {d.platform for d in jax.devices()} and jax.default_backend() == "cpu":
        with pytest.raises(ArtifactError, match="no 'cuda' backend") as e:  # lowered for cuda, but no GPU here
            load_artifact(artifact_dir, controller_platform="gpu")
        assert e.value.check == "platform"
    with pytest.raises(ArtifactError, match="controller is to run on 'tpu'") as e:  # not lowered for it
        load_artifact(artifact_dir, controller_platform="tpu")
    assert e.value.check == "platform"


def test_a_staged_chunk_gives_the_numpy_path_actions_and_is_checked(policy):
    """The 30 Hz path keeps the chunk on the controller's device (stage_for_control): same actions as numpy
    inputs, the step index taken from the staged table; wrong shapes and dtypes are refused by name."""
    ex = policy.example_inputs(1, seed=5)
    chunk = policy.chunk(ex["obs"], ex["instruction_ids"], ex["rng"])
    staged = policy.stage_for_control(chunk["actions"], chunk["future_latents"])
    assert len(staged.step_indices) == policy.action_horizon
    assert isinstance(staged.actions, jax.Array) and staged.actions.devices() == {
        policy._variant("controller", 1).device
    }
    for i in (0, 6, policy.action_horizon - 1):
        want = policy.control(chunk["actions"], chunk["future_latents"], ex["obs"]["tactile"], np.array([i], np.int32))
        got = policy.control(staged.actions, staged.future_latents, ex["obs"]["tactile"], staged.step_indices[i])
        np.testing.assert_array_equal(got, want)
    assert not np.array_equal(  # the index is really used: another step gives another action
        policy.control(*staged[:2], ex["obs"]["tactile"], staged.step_indices[0]),
        policy.control(*staged[:2], ex["obs"]["tactile"], staged.step_indices[9]),
    )
    with pytest.raises(SchemaError, match=r"stage_for_control: field 'future_latents' has shape \(1, 3, 32\)"):
        policy.stage_for_control(chunk["actions"], chunk["future_latents"][:, :3])
    with pytest.raises(SchemaError, match="a jax array input has dtype int32, expected float32"):
        policy.control(
            staged.step_indices[0][:, None, None] + jnp.zeros((1, 15, 8), jnp.int32),
            staged.future_latents,
            ex["obs"]["tactile"],
            staged.step_indices[0],
        )


def test_controller_outputs_in_pinned_host_memory_match_and_fall_back_when_the_backend_cannot(policy):
    """ExportedFunction(host_output=True) (what load_artifact picks for a GPU controller) returns the same
    action from pinned host memory; a backend that cannot compile it falls back to device outputs at the first
    call and says why, and after one success a failing call is the call's own error, raised."""
    from unitac_jax.runtime.artifact import ExportedFunction

    assert policy.controller_host_output is False  # CPU: the host needs no pinned copy
    plain = policy._variant("controller", 1)
    ex = policy.example_inputs(1, seed=6)
    chunk = policy.chunk(ex["obs"], ex["instruction_ids"], ex["rng"])
    args = (chunk["actions"], chunk["future_latents"], ex["obs"]["tactile"], np.array([4], np.int32))
    want = np.asarray(plain(*args))
    pinned = ExportedFunction(plain.exported, plain.params, plain.device, host_output=True)
    out = pinned(*args)
    np.testing.assert_array_equal(np.asarray(out), want)
    assert pinned.host_output and pinned.host_output_error is None
    assert {s.memory_kind for s in [out.sharding]} == {"pinned_host"}

    def refuses(*a):
        raise RuntimeError("pinned_host is not supported here")

    broken = ExportedFunction(plain.exported, plain.params, plain.device, host_output=True)
    broken._host_call = refuses
    np.testing.assert_array_equal(np.asarray(broken(*args)), want)
    assert not broken.host_output and "pinned_host is not supported here" in broken.host_output_error
    pinned._host_call = refuses
    with pytest.raises(RuntimeError, match="pinned_host is not supported"):
        pinned(*args)
    # the chunk function's dict of outputs, too (load_artifact turns it on for both functions on a GPU)
    assert policy.chunk_host_output is False
    plain_chunk = policy._variant("chunk", 1)
    chunk_args = (
        {k: np.asarray(ex["obs"][k], d) for k, (_, d) in policy.obs_spec.shapes().items()},
        np.asarray(ex["instruction_ids"], np.int32),
        np.asarray(ex["rng"]),
    )
    pinned_chunk = ExportedFunction(plain_chunk.exported, plain_chunk.params, plain_chunk.device, host_output=True)
    got, want = pinned_chunk(*chunk_args), plain_chunk(*chunk_args)
    assert pinned_chunk.host_output and {v.sharding.memory_kind for v in got.values()} == {"pinned_host"}
    for k in want:
        np.testing.assert_array_equal(np.asarray(got[k]), np.asarray(want[k]), err_msg=k)


def test_packed_parameters_give_the_same_outputs_with_fewer_arrays(selftest_pf, policy, tmp_path):
    """export_policy(packed_params=("controller",)): the controller's parameters as one buffer per dtype (each
    piece aligned, its place in the manifest), the same actions as the per-leaf artefact; bad names refused."""
    from unitac_jax.export.exporter import PACK_ALIGN, pack_params

    flat = {
        "a/w": np.arange(6, dtype=np.float32).reshape(2, 3),
        "b": jnp.ones((5,), jnp.bfloat16) * 3,
        "c": np.full((3, 1), 7, np.float32),
    }
    buffers, layout, unpack = pack_params(flat)
    assert sorted(buffers) == ["packed_bfloat16", "packed_float32"]
    assert all(e["offset"] % PACK_ALIGN == 0 for e in layout)
    back = jax.jit(unpack)(buffers)
    for k, v in flat.items():
        np.testing.assert_array_equal(np.asarray(back[k]), np.asarray(v), err_msg=k)
        assert back[k].dtype == jnp.asarray(v).dtype

    out = str(tmp_path / "packed")
    m = export_policy(selftest_pf, out, platforms=("cpu",), symbolic_batch=False, packed_params=("controller",))
    assert {e["buffer"] for e in m["functions"]["controller"]["packed_params"]} == {"packed_float32"}
    assert m["functions"]["controller"]["n_params"] == sum(
        int(np.prod(e["shape"])) for e in m["functions"]["controller"]["packed_params"]
    )
    packed = load_artifact(out)
    assert list(packed._functions["controller"]["batch1"].params) == ["packed_float32"]
    assert len(policy._functions["controller"]["batch1"].params) > 3
    ex = policy.example_inputs(1, seed=8)
    chunk = policy.chunk(ex["obs"], ex["instruction_ids"], ex["rng"])
    args = (chunk["actions"], chunk["future_latents"], ex["obs"]["tactile"], np.array([2], np.int32))
    np.testing.assert_array_equal(packed.control(*args), policy.control(*args))
    with pytest.raises(ExportError, match="unknown function"):
        export_policy(selftest_pf, str(tmp_path / "bad"), platforms=("cpu",), packed_params=("controler",))
    assert not os.path.exists(tmp_path / "bad")
