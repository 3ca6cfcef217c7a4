"""The artefact carries the run's tokenizer: the runtime's ids for an instruction are training's ids."""

import json
import os

import numpy as np
import pytest

from unitac_jax.runtime import ArtifactError, load_artifact
from unitac_jax.schema import ObsSpec, SchemaError

from . import rewrite_manifest

TINY_SPEC = ObsSpec(image_hw=(16, 16), tactile_hw=(8, 8))

INSTRUCTION_LEN = 16


@pytest.fixture(scope="module")
def trained_vocabulary():
    from unitac_jax.policy import text as text_lib
    from unitac_jax.sim.tasks import REGISTRY

    instructions = {t: REGISTRY[t].instruction for t in REGISTRY}
    return text_lib.build_tokenizer(list(instructions.values())), instructions


@pytest.fixture(scope="module")
def tokenized_artifact(trained_vocabulary, tmp_path_factory):
    from unitac_jax.export import export_policy
    from unitac_jax.export.selftest_policy import make_selftest_policy_functions

    tok, instructions = trained_vocabulary
    pf = make_selftest_policy_functions(obs_spec=TINY_SPEC, instruction_len=INSTRUCTION_LEN, width=8, seed=3)
    out = str(tmp_path_factory.mktemp("tok") / "art")
    export_policy(
        pf,
        out,
        platforms=("cpu",),
        symbolic_batch=False,
        tokenizer=json.loads(tok.to_json()),
        instructions=instructions,
        instruction_vocab_size=tok.vocab_size,
    )
    return out


def test_runtime_ids_for_each_task_instruction_equal_the_training_encoding(trained_vocabulary, tokenized_artifact):
    from unitac_jax.policy import text as text_lib

    tok, instructions = trained_vocabulary
    policy = load_artifact(tokenized_artifact)
    assert policy.tokenizer is not None and sorted(policy.tokenizer.instructions) == sorted(instructions)
    texts = list(instructions.values()) + ["Insert the USB, then 4.3 cm back/forth!"]
    want, _ = text_lib.encode_texts(tok, texts, INSTRUCTION_LEN, what="instruction")
    for text, ids in zip(texts, want):
        got = policy.instruction_ids(text)
        assert got.dtype == np.int32 and got.shape == (INSTRUCTION_LEN,)
        np.testing.assert_array_equal(got, ids, err_msg=text)
    for task, text in instructions.items():
        np.testing.assert_array_equal(policy.tokenizer.encode_task(task), policy.instruction_ids(text))
    ex = policy.example_inputs(1)
    out = policy.chunk(ex["obs"], policy.instruction_ids(instructions["insert_usb"])[None], ex["rng"])
    assert np.isfinite(out["actions"]).all()


def test_unknown_words_too_long_instructions_and_unknown_tasks(tokenized_artifact, artifact_dir):
    policy = load_artifact(tokenized_artifact)
    assert policy.instruction_ids("insert the zorblax")[3] == 3  # <unk>, as training encodes it
    with pytest.raises(SchemaError, match=r"not in the model's vocabulary: \['zorblax'\]"):
        policy.instruction_ids("insert the zorblax", strict=True)
    with pytest.raises(SchemaError, match=r"instruction needs 20 tokens, the model takes 16"):
        policy.instruction_ids(" ".join(["the"] * 18))
    with pytest.raises(Exception, match=r"task 'fly' is not one the model was trained on"):
        policy.tokenizer.encode_task("fly")
    with pytest.raises(SchemaError, match="this artefact carries no tokenizer"):
        load_artifact(artifact_dir).instruction_ids("insert the usb")


def test_an_edited_tokenizer_is_refused(tokenized_artifact, tmp_path):
    import shutil

    d = str(tmp_path / "copy")
    shutil.copytree(tokenized_artifact, d)
    path = os.path.join(d, "tokenizer.json")
    with open(path) as f:
        data = json.load(f)
    data["tokens"][10], data["tokens"][11] = data["tokens"][11], data["tokens"][10]
    with open(path, "w") as f:
        json.dump(data, f)
    with pytest.raises(ArtifactError, match=r"check 'sha256' failed: tokenizer.json has sha256"):
        load_artifact(d)
    from unitac_jax.runtime.artifact import _sha256

    data["type"] = "hf"
    with open(path, "w") as f:
        json.dump(data, f)
    rewrite_manifest(d, lambda m: m["files"]["tokenizer.json"].update(sha256=_sha256(path)))
    with pytest.raises(
        ArtifactError, match=r"check 'tokenizer' failed: tokenizer.json: .*not a unitac_jax.SimTokenizer"
    ):
        load_artifact(d)


def test_export_refuses_a_tokenizer_it_cannot_carry(tmp_path, trained_vocabulary):
    from unitac_jax.export import ExportError, export_policy
    from unitac_jax.export.selftest_policy import make_selftest_policy_functions

    tok, _ = trained_vocabulary
    pf = make_selftest_policy_functions(obs_spec=TINY_SPEC, instruction_len=8, width=8)
    with pytest.raises(ExportError, match="tokenizer must be a unitac_jax.SimTokenizer"):
        export_policy(pf, str(tmp_path / "a"), tokenizer={"type": "hf", "model": {}})
    with pytest.raises(
        ExportError,
        match=rf"the tokenizer has {tok.vocab_size} tokens, more than the model's text "
        r"vocabulary \(8\)",
    ):
        export_policy(pf, str(tmp_path / "b"), tokenizer=json.loads(tok.to_json()), instruction_vocab_size=8)
    assert not os.path.exists(tmp_path / "a") and not os.path.exists(tmp_path / "b")
