"""experiments/bench/profile_chunk.py's HLO look-up: a GPU trace's kernel names map back to the fusions behind them."""

import re

import jax
import jax.numpy as jnp

from experiments.bench.profile_chunk import hlo_fusions


def _compiled_text():
    def f(x, w):
        y = jnp.tanh(x @ w) * 2.0 + 1.0
        return jax.nn.softmax(jnp.exp(y) - y.sum(), axis=-1), jnp.sin(y) * jnp.cos(y)

    return jax.jit(f).lower(jnp.ones((17, 64)), jnp.ones((64, 33))).compile().as_text()


def test_kernel_names_resolve_to_their_fused_computations():
    text = _compiled_text()
    fusions = re.findall(r"%([\w.\-]*fusion[\w.\-]*) = \S+ fusion\(", text)
    assert fusions, "the compiled module has no fusion to look up"
    kernel_names = [n.replace(".", "_") for n in fusions]  # how a GPU trace names them
    found = hlo_fusions(text, kernel_names + ["nvjet_sm90_not_an_hlo_op"])
    assert set(found) == set(kernel_names)  # every fusion found, the library kernel skipped
    for name, entry in found.items():
        called = re.search(r"calls=%?([\w.\-]+)", entry["instruction"]).group(1)
        assert entry["body"].startswith(f"%{called} "), (name, entry["body"][:80])
        assert "ROOT" in entry["body"] and "metadata" not in entry["body"]
        assert all(op.startswith("jit(f)") for op in entry["jax_ops"]) and entry["jax_ops"]
    # the ops fused somewhere include the exponential the function computes
    assert any("exponential(" in e["body"] for e in found.values())
