"""The analytic stage-1 FLOP count that bench_train's MFU divides by agrees with XLA's own count of the compiled
step (`compiled.cost_analysis()`), with every scan and map unrolled so that XLA costs each layer, not one."""

import jax
import pytest

from experiments.bench.bench_models import (
    loops_with_matmuls,
    stage1_forward_flops,
    stage1_step_flops,
    unrolled_loops,
    xla_step_flops,
)
from unitac_jax.models.unitac import UniTacVLA, dummy_batch, random_params
from unitac_jax.models.variants import make_variant

# The formula counts matmuls and attention only; XLA also counts the norms, softmax and elementwise work, about
# one FLOP per element per op, a tenth of the total at the tiny preset's widths of 24-32 (a few % at sim-small).
FORWARD_TOLERANCE = 0.15
# The backward's multiplier is checked apart from that: the formula's step / forward ratio against XLA's. Counting
# the stop-gradient future-frame VMAE x3 like the rest, as the formula once did, is 17% off at the tiny preset.
STEP_TOLERANCE = 0.05


@pytest.mark.slow
@pytest.mark.parametrize("variant", ["unitac"])  # tacmamba passes too; left out of CI for its compile time
def test_formula_matches_xla_cost_analysis(variant):
    cfg = make_variant(variant, "tiny")
    batch = dummy_batch(cfg, 2)
    xla = xla_step_flops(cfg, random_params(cfg), batch)
    assert xla["loops_left_forward"] == 0 and xla["loops_left_step"] == 0, xla  # XLA counted every layer
    fwd_ratio = stage1_forward_flops(cfg, batch) / xla["forward"]
    step_ratio = stage1_step_flops(cfg, batch) / xla["step"]
    assert abs(fwd_ratio - 1.0) <= FORWARD_TOLERANCE, (fwd_ratio, xla)
    assert abs(step_ratio / fwd_ratio - 1.0) <= STEP_TOLERANCE, (step_ratio, fwd_ratio, xla)


def test_unrolled_loops_leave_no_layer_loop():
    """Without unrolling, the scanned layer stacks are loops XLA costs once; `unrolled_loops` removes them all."""
    cfg = make_variant("unitac", "tiny")
    model = UniTacVLA(cfg)
    params, batch, key = random_params(cfg), dummy_batch(cfg, 2), jax.random.key(0)

    def loss(p):
        return model.apply(p, batch, key, method=UniTacVLA.stage1_loss)[0]

    assert loops_with_matmuls(jax.make_jaxpr(jax.grad(loss))(params)) > 0
    with unrolled_loops():
        assert loops_with_matmuls(jax.make_jaxpr(jax.grad(loss))(params)) == 0
    assert loops_with_matmuls(jax.make_jaxpr(jax.grad(loss))(params)) > 0  # restored on exit
