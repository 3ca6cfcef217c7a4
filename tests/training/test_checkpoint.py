import jax
import jax.numpy as jnp
import numpy as np
import pytest

from unitac_jax.training.checkpoint import Checkpointer, CheckpointError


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
