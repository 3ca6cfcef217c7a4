import json
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from unitac_jax.training.checkpoint import Checkpointer, CheckpointError, verify_step


def _state(width=4):
    k = jax.random.PRNGKey(0)
    params = {"dense": {"kernel": jax.random.normal(k, (3, width)), "bias": jnp.zeros((width,))}}
    return {"params": params, "opt": {"mu": jax.tree_util.tree_map(jnp.ones_like, params)}, "step": jnp.int32(7)}


def test_save_restore_roundtrip_and_assets(tmp_path):
    ck = Checkpointer(str(tmp_path / "ck"), keep=2)
    st = _state()
    for step in (1, 2, 3):
        ck.save(step, st, st["params"], {"proprio": {"mean": [0.0]}}, {"preset": "tiny", "step": step})
    ck.wait()
    assert ck.all_steps() == [2, 3]  # keep-N
    step, restored = ck.restore_train_state(jax.tree_util.tree_map(jnp.zeros_like, st))
    assert step == 3
    np.testing.assert_array_equal(restored["params"]["dense"]["kernel"], st["params"]["dense"]["kernel"])
    params = Checkpointer(str(tmp_path / "ck")).restore_params(jax.tree_util.tree_map(jnp.zeros_like, st["params"]))
    np.testing.assert_array_equal(params["dense"]["bias"], st["params"]["dense"]["bias"])
    norm, cfg = ck.restore_assets()
    assert norm == {"proprio": {"mean": [0.0]}} and cfg["step"] == 3
    ck.close()


def test_shape_mismatch_names_parameter(tmp_path):
    ck = Checkpointer(str(tmp_path / "ck"))
    st = _state(4)
    ck.save(0, st, st["params"], {}, {})
    ck.wait()
    with pytest.raises(CheckpointError, match=r"dense/bias.*\(4,\).*\(8,\)"):
        ck.restore_params(_state(8)["params"])
    other = {"dense": st["params"]["dense"], "extra": {"w": jnp.zeros(2)}}
    with pytest.raises(CheckpointError, match="missing from checkpoint"):
        ck.restore_params(other)
    ck.close()


def test_no_checkpoint_message(tmp_path):
    with pytest.raises(CheckpointError, match="nothing to resume"):
        Checkpointer(str(tmp_path / "empty")).restore_train_state(_state())


def _saved_steps(directory, steps=(1, 2, 3)):
    ck = Checkpointer(str(directory), keep=3)
    states = {}
    for step in steps:
        st = jax.tree_util.tree_map(lambda x: x + step, _state())
        ck.save(step, st, st["params"], {}, {"step": step})
        states[step] = st
    ck.close()
    return states


def _overwrite_bytes(step_dir, item="train_state", n=8):
    """Eight bytes in the middle of the item's largest data file, as a bad disk or a partial copy leaves them."""
    files = [os.path.join(r, f) for r, _, fs in os.walk(step_dir / item / "ocdbt.process_0" / "d") for f in fs]
    path = max(files, key=os.path.getsize)
    with open(path, "r+b") as f:
        f.seek(os.path.getsize(path) // 2)
        f.write(b"\xff" * n)


def test_every_step_carries_checksums_of_its_files(tmp_path):
    _saved_steps(tmp_path / "ck")
    sums = json.load(open(tmp_path / "ck" / "3" / "checksums.json"))
    assert any(k.startswith("train_state/ocdbt.process_0/d/") for k in sums) and "params/manifest.ocdbt" in sums
    assert verify_step(str(tmp_path / "ck" / "3")) is None


def test_corrupt_bytes_fall_back_to_the_previous_step_with_a_warning(tmp_path, capsys):
    states = _saved_steps(tmp_path / "ck")
    _overwrite_bytes(tmp_path / "ck" / "3")
    ck = Checkpointer(str(tmp_path / "ck"), keep=3)
    step, restored = ck.restore_train_state(jax.tree_util.tree_map(jnp.zeros_like, _state()))
    assert step == 2
    np.testing.assert_array_equal(restored["opt"]["mu"]["dense"]["kernel"], states[2]["opt"]["mu"]["dense"]["kernel"])
    err = capsys.readouterr().err
    assert "3 is damaged" in err and "does not match its checksum" in err
    # the damaged step is set aside, so training on from step 2 can save step 3 again
    assert ck.all_steps() == [1, 2] and (tmp_path / "ck.damaged" / "3").is_dir()
    ck.save(3, states[3], states[3]["params"], {}, {})
    ck.close()


def test_an_unreadable_step_without_checksums_falls_back_too(tmp_path, capsys):
    _saved_steps(tmp_path / "ck")
    os.remove(tmp_path / "ck" / "3" / "checksums.json")  # written by older code: read unverified
    open(tmp_path / "ck" / "3" / "train_state" / "manifest.ocdbt", "w").close()  # emptied
    ck = Checkpointer(str(tmp_path / "ck"))
    step, _ = ck.restore_train_state(jax.tree_util.tree_map(jnp.zeros_like, _state()))
    ck.close()
    assert step == 2 and "3 is damaged" in capsys.readouterr().err


def test_no_good_step_is_a_clear_error(tmp_path):
    _saved_steps(tmp_path / "ck", steps=(1, 2))
    for step in (1, 2):
        _overwrite_bytes(tmp_path / "ck" / str(step))
    with pytest.raises(CheckpointError, match=r"no usable checkpoint .*step 2: .*checksum; step 1: "):
        Checkpointer(str(tmp_path / "ck")).restore_train_state(_state())
    _saved_steps(tmp_path / "ck2", steps=(1, 2))
    _overwrite_bytes(tmp_path / "ck2" / "2", item="params")
    with pytest.raises(CheckpointError, match="step 2: .*checksum"):  # a step asked for by number: no fallback
        Checkpointer(str(tmp_path / "ck2")).restore_params(_state()["params"], step=2)
