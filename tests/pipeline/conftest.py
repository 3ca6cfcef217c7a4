"""The pipeline tests build the same MJX programs several times in one process (a study's seeds and cells, the
dagger stage's rounds and its resumed run, an evaluation of another checkpoint of one model): each build should
be read back from the run's XLA compilation cache (tests/conftest.py), not compiled again.

A persistent-cache hit needs the same lowered module, and JAX's lowering of a big program depends on the state
of its in-memory tracing caches: they are LRU caches, and a trace that starts with them holding an earlier
program's entries evicts at other points, so a jitted helper (`jnp.where` on scalars, `jnp.take`) is emitted as
one more private function and the module's names shift. Every build here therefore starts from empty in-memory
caches, as in a fresh process: a rebuilt program lowers to the same module and the cache serves it.
"""

import jax
import pytest

# (module, builder): every builder of a closed-loop MJX program the pipeline's stages call, found as a module
# attribute at call time, so patching the attribute reaches every stage.
_BUILDERS = (
    ("unitac_jax.data.synth", "make_program"),
    ("unitac_jax.evaluation.closed_loop", "make_rollout"),
    ("unitac_jax.pipeline.dagger", "make_dagger_rollout"),
)


def _from_empty_caches(build):
    def wrapped(*args, **kwargs):
        jax.clear_caches()
        return build(*args, **kwargs)

    wrapped.__wrapped__ = build
    return wrapped


# Module scope, so that it is in place before the module-scoped pipeline runs (autouse fixtures come first
# within their scope), and undone after each module: tests elsewhere keep their in-memory caches.
@pytest.fixture(scope="module", autouse=True)
def deterministic_program_builds():
    import importlib

    with pytest.MonkeyPatch.context() as mp:
        for module, name in _BUILDERS:
            mod = importlib.import_module(module)
            mp.setattr(mod, name, _from_empty_caches(getattr(mod, name)))
        yield


# Session scope: test_study and test_dagger synthesise the same micro data config (one xdist group, so one
# worker), and a study's seeds pin one data seed. Through one content-addressed dataset cache every synthesis
# after the first is a cache read, as in a study (docs/TRAINING.md); tracing the synthesis program again costs
# ~25 s on a 2-core VM even when its compile is a persistent-cache hit.
@pytest.fixture(scope="session")
def micro_data_cache(tmp_path_factory):
    return f"--data.cache_dir={tmp_path_factory.mktemp('micro_data_cache')}"
