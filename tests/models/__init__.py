"""Tests of unitac_jax.models.  `fit` is the shared short-training helper of the behaviour tests."""

import jax
import optax

# tests/conftest.py compiles at LLVM -O0 (the suite is compile-bound). A long training loop runs hundreds
# of steps after its compile, so it may ask for XLA's default backend optimisation back: the backbone's
# 400-step flow fit took 106 s at -O0 and 41-63 s at the default on the 2-core VM. `fit` below stays at
# -O0: its fits are short, and at level 3 the controller test missed its 0.4 loss-ratio bound by 0.03%.
TRAINING_COMPILE = {"xla_backend_optimization_level": 3}


def fit(loss_fn, params, steps: int, lr: float = 1e-3, seed: int = 0):
    """Adam on `loss_fn(params, key) -> scalar` for `steps` steps inside one jitted `lax.scan` (one compile).

    Returns (params, losses [steps]).
    """
    opt = optax.adam(lr)

    @jax.jit
    def run(params, key):
        def step(carry, key):
            params, state = carry
            loss, grads = jax.value_and_grad(loss_fn)(params, key)
            updates, state = opt.update(grads, state, params)
            return (optax.apply_updates(params, updates), state), loss

        (params, _), losses = jax.lax.scan(step, (params, opt.init(params)), jax.random.split(key, steps))
        return params, losses

    return run(params, jax.random.key(seed))
