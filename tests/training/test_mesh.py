"""Sharded train step on 4 fake CPU devices computes what the single-device step computes."""

import os
import subprocess
import sys
import textwrap

SCRIPT = textwrap.dedent(
    """
    import os
    os.environ["XLA_FLAGS"] = os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=4"
    import jax, jax.numpy as jnp, numpy as np, optax
    from unitac_jax.training.mesh import make_mesh, shard_batch, replicated, param_shardings
    assert jax.device_count() == 4, jax.devices()
    k1, k2, k3 = jax.random.split(jax.random.PRNGKey(0), 3)
    params = {"w1": jax.random.normal(k1, (8, 32)) * 0.3, "w2": jax.random.normal(k2, (32, 2)) * 0.3}
    x = jax.random.normal(k3, (16, 8)); y = jnp.sin(x[:, :2])
    opt = optax.adamw(1e-2, weight_decay=0.01)
    def loss_fn(p, x, y):
        return jnp.mean((jnp.tanh(x @ p["w1"]) @ p["w2"] - y) ** 2)
    def step(p, s, x, y):
        l, g = jax.value_and_grad(loss_fn)(p, x, y)
        u, s = opt.update(g, s, p)
        return optax.apply_updates(p, u), s, l
    ref_p, ref_s = params, opt.init(params)
    single = jax.jit(step)
    for _ in range(5):
        ref_p, ref_s, ref_l = single(ref_p, ref_s, x, y)
    for fsdp in (1, 2):
        mesh = make_mesh(fsdp=fsdp)
        ps = param_shardings(params, mesh, min_size=1)
        p = jax.device_put(params, ps); s = opt.init(p)
        xs, ys = shard_batch((x, y), mesh)
        sharded = jax.jit(step)
        for _ in range(5):
            p, s, l = sharded(p, s, xs, ys)
        assert len(xs.sharding.device_set) == 4
        np.testing.assert_allclose(np.asarray(l), np.asarray(ref_l), rtol=1e-5, atol=1e-6)
        for k in params:
            np.testing.assert_allclose(np.asarray(p[k]), np.asarray(ref_p[k]), rtol=1e-5, atol=1e-6)
    print("OK")
    """
)


def test_sharded_step_matches_single_device():
    env = dict(os.environ)
    out = subprocess.run([sys.executable, "-c", SCRIPT], env=env, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0 and "OK" in out.stdout, out.stderr[-3000:]
