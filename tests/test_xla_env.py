"""The process environment `unitac_jax._xla` sets up before jax starts (XLA flags, CPU thread pool)."""

import os
import subprocess
import sys
import textwrap

import pytest

from unitac_jax import _xla

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.mark.parametrize(
    "cpus, preset, expected",
    [
        (2, {}, str(_xla.MIN_CPU_POOL)),  # the dev VM and CI: raised to the minimum
        (1, {}, str(_xla.MIN_CPU_POOL)),
        (_xla.MIN_CPU_POOL, {}, None),  # big enough already: jaxlib's own default (the core count)
        (16, {}, None),
        (2, {"PJRT_NPROC": "2"}, "2"),  # the user's choice stands
        (2, {"NPROC": "3"}, None),
    ],
)
def test_cpu_pool_size(monkeypatch, cpus, preset, expected):
    for name in ("PJRT_NPROC", "NPROC"):
        monkeypatch.delenv(name, raising=False)
    for name, value in preset.items():
        monkeypatch.setenv(name, value)
    monkeypatch.setattr(_xla, "available_cpus", lambda: cpus)
    _xla.configure_cpu_pool()
    assert os.environ.get("PJRT_NPROC") == expected


# Three independent batched Cholesky factorisations, each big enough for jaxlib's LAPACK kernel to split it
# over the thread pool and wait (192 x 20x20: 192 * 20**3 / 3 FLOP > 2e5): the shape of MJX's factorisations
# in a 192-episode synthesis step. On a pool of 2 or 3 threads this hangs at 0% CPU (jaxlib 0.10.2, dev VM).
_CHOLESKY_PROGRAM = textwrap.dedent("""
    from unitac_jax._xla import configure_cpu_flags
    configure_cpu_flags()
    import jax, jax.numpy as jnp
    def spd(k):
        a = jax.random.normal(jax.random.key(k), (192, 20, 20))
        return a @ jnp.swapaxes(a, -1, -2) + 20 * jnp.eye(20)
    mats = [spd(k) for k in range(3)]
    f = jax.jit(lambda a, b, c: sum(jax.scipy.linalg.cho_factor(m)[0].sum() for m in (a, b, 2 * c)))
    for i in range(200):
        f(mats[0] + i, mats[1], mats[2]).block_until_ready()
    print("done")
""")


def test_batched_cholesky_does_not_deadlock_the_cpu_pool():
    env = {k: v for k, v in os.environ.items() if k not in ("PJRT_NPROC", "NPROC")}
    try:
        out = subprocess.run(
            [sys.executable, "-c", _CHOLESKY_PROGRAM], env=env, cwd=REPO, capture_output=True, text=True, timeout=120
        )
    except subprocess.TimeoutExpired:
        pytest.fail(
            "independent batched Cholesky factorisations hung XLA:CPU's thread pool: "
            "unitac_jax._xla.configure_cpu_pool no longer keeps a pool thread free (see its comment)"
        )
    assert out.returncode == 0, out.stderr[-2000:]
    assert "done" in out.stdout
