"""XLA flags that must be set before jax is imported.

On CPU, vmapped MJX is ~100x slower and compiles for minutes with XLA's fusion emitters on,
so importing `unitac_jax` calls `configure_cpu_flags()` (XLA reads the flags when jax creates its first backend).
The flag exists in the XLA of jaxlib 0.10 only: jaxlib 0.11 (the GPU image) aborts at start-up on an
unknown XLA flag, so it is set only where the installed jaxlib knows it.

`configure_cpu_flags()` also sizes XLA:CPU's thread pool (`configure_cpu_pool`): on a machine of fewer
than four cores jaxlib 0.10's batched LAPACK kernels can deadlock it (see there).

`configure_compile_cache()` turns on JAX's persistent compilation cache (the pipeline calls it before its first
compile, from `--compile_cache_dir`).
"""

import os
from importlib import metadata

_CPU_FLAG = "--xla_cpu_use_fusion_emitters=false"


def _jaxlib_version() -> tuple[int, ...]:
    try:
        return tuple(int(p) for p in metadata.version("jaxlib").split(".")[:2])
    except (metadata.PackageNotFoundError, ValueError):
        return (0, 0)


def cpu_flag_supported() -> bool:
    return _jaxlib_version() < (0, 11)


def configure_cpu_flags() -> None:
    flags = os.environ.get("XLA_FLAGS", "")
    if cpu_flag_supported() and _CPU_FLAG not in flags:
        os.environ["XLA_FLAGS"] = (flags + " " + _CPU_FLAG).strip()
    configure_cpu_pool()


# Why a minimum pool size: jaxlib 0.10's LAPACK kernels (Cholesky, LU, triangular solve, ...) split a batch
# whose work exceeds 2e5 FLOP into chunks, schedule the chunks on XLA:CPU's intra-op thread pool, and block
# the pool thread they run on until the chunks are done. XLA runs independent ops concurrently on that same
# pool, so when every pool thread is blocked in such a kernel at once, no thread is left to run the chunks
# and the process hangs for good at 0% CPU. MJX factorises the mass matrix and the Newton solver's Hessian
# with batched Cholesky (n³/3 FLOP each: split from 178 environments at nv = 15); the compiled 192-episode
# wipe_board synthesis holds seven of them, three in one loop body. On the 2-core dev VM that synthesis
# (the training pipeline's synth stage at 128 + 64 episodes) hung this way, and three independent
# factorisations hang a pool of 2 or 3 threads (tests/test_xla_env.py). With more pool threads than
# concurrent factorisations one thread is always free to run chunks. PJRT_NPROC is the pool size jaxlib
# reads when it creates the CPU client; four threads on two cores cost ~5% (synthesis, a train step).
MIN_CPU_POOL = 4


def available_cpus() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):  # not Linux
        return os.cpu_count() or 1


def configure_cpu_pool() -> None:
    """Give XLA:CPU at least `MIN_CPU_POOL` threads on a smaller machine (PJRT_NPROC), unless the user sized
    the pool already (PJRT_NPROC or NPROC set). Must run before jax creates its CPU client."""
    if "PJRT_NPROC" in os.environ or "NPROC" in os.environ:
        return
    if available_cpus() < MIN_CPU_POOL:
        os.environ["PJRT_NPROC"] = str(MIN_CPU_POOL)


# JAX's persistent compilation cache: a program compiled once (the MJX closed loop, a train step) is read back
# from disk by every later process that builds the same program (same HLO, compile options, jax version and
# device), so a second evaluation of a model, a resumed run or a study's next seed compiles nothing.
DEFAULT_COMPILE_CACHE = "~/.cache/unitac_jax/xla"
COMPILE_CACHE_ENV = "UNITAC_JAX_COMPILE_CACHE"  # a directory, or "off"; read by the "auto" setting
_OFF = ("", "off", "none")


def configure_compile_cache(setting: str = "auto") -> str | None:
    """Turn on JAX's persistent compilation cache before the first compile; returns its directory (None: off).

    `setting`: a directory; "off"; or "auto": $UNITAC_JAX_COMPILE_CACHE where set, else a directory jax was
    already given (JAX_COMPILATION_CACHE_DIR), else DEFAULT_COMPILE_CACHE on an accelerator and off on CPU
    (where the suite and the quickstart run and compiles are of a different kind).
    """
    import jax

    choice = setting.strip()
    if choice == "auto":
        env = os.environ.get(COMPILE_CACHE_ENV)
        if env is not None:
            choice = env.strip()
        elif jax.config.jax_compilation_cache_dir:
            return jax.config.jax_compilation_cache_dir
        else:
            choice = DEFAULT_COMPILE_CACHE if jax.default_backend() != "cpu" else "off"
    if choice.lower() in _OFF:
        jax.config.update("jax_compilation_cache_dir", None)
        return None
    path = os.path.abspath(os.path.expanduser(choice))
    os.makedirs(path, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", path)
    return path
