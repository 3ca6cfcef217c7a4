"""Tests of unitac_jax.models.  `fit` is the shared short-training helper of the behaviour tests."""

import jax
import optax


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
