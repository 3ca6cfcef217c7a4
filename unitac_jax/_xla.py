"""XLA flags that must be set before jax is imported.

On CPU, vmapped MJX is ~100x slower and compiles for minutes with XLA's fusion emitters on,
so importing `unitac_jax` calls `configure_cpu_flags()` (XLA reads the flags when jax creates its first backend).
The flag exists in the XLA of jaxlib 0.10 only: jaxlib 0.11 (the GPU image) aborts at start-up on an
unknown XLA flag, so it is set only where the installed jaxlib knows it.

`configure_cpu_flags()` also sizes XLA:CPU's thread pool (`configure_cpu_pool`): on a machine of fewer
than four cores jaxlib 0.10's batched LAPACK kernels can deadlock it (see there).

`configure_compile_cache()` turns on JAX's persistent compilation cache (the pipeline calls it before its first
compile, from `--compile_cache_dir`). `exported_program()` keeps a traced program on disk next to it
(`program_cache_dir()`), so that a later process skips the tracing as well as the compile.
"""

import functools
import hashlib
import json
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


# Exported programs: tracing and lowering a big program (the MJX closed loop) costs as much Python time as the
# cache read of its compiled form saves, and the persistent cache cannot skip it (its key is the lowered
# module). `exported_program` keeps the lowered module itself (jax.export's serialisation) under a content key,
# so a later process with the same program reads it back instead of tracing, and the module it runs is
# byte-identical to the first process's, which the compilation cache then serves.
PROGRAM_CACHE_SUBDIR = "programs"  # jax's cache reads only its own "*-cache" files of the directory
_LOADED_MAX = 8  # programs kept in memory per process: each holds its compiled executables
_LOADED: dict[str, object] = {}


def program_cache_dir() -> str | None:
    """Where `exported_program` keeps programs: a folder in the persistent compilation cache's directory, so it is
    on exactly where that cache is and goes with it."""
    import jax

    path = jax.config.jax_compilation_cache_dir
    return os.path.join(os.path.abspath(path), PROGRAM_CACHE_SUBDIR) if path else None


@functools.lru_cache(maxsize=1)
def code_version() -> str:
    """A hash of every source file of the package and of the versions of the libraries that trace its programs:
    an exported program is valid only for the code that traced it."""
    root = os.path.dirname(os.path.abspath(__file__))
    h = hashlib.sha256()
    for dirpath, dirnames, filenames in os.walk(root):
        dirnames.sort()
        for name in sorted(f for f in filenames if f.endswith(".py")):
            path = os.path.join(dirpath, name)
            h.update(os.path.relpath(path, root).encode() + b"\0")
            with open(path, "rb") as f:
                h.update(f.read() + b"\0")
    for lib in ("jax", "jaxlib", "mujoco", "mujoco-mjx", "flax"):
        try:
            h.update(f"{lib}={metadata.version(lib)}\0".encode())
        except metadata.PackageNotFoundError:
            h.update(f"{lib}=none\0".encode())
    return h.hexdigest()


def program_key(parts: dict, args) -> str:
    """The content key of a program: `parts` (what the builder closes over: configs and the like, rendered
    with repr where not JSON), the tree, shapes and dtypes of its arguments `args`, the code version, the
    backend and the jax settings that change what tracing emits."""
    import jax
    import numpy as np

    leaves, treedef = jax.tree.flatten(args)
    dev = jax.devices()[0]
    record = {
        "parts": parts,
        "args": str(treedef),
        "avals": [[list(np.shape(x)), str(jax.numpy.result_type(x))] for x in leaves],
        "code": code_version(),
        "backend": [dev.platform, getattr(dev, "device_kind", "")],
        "jax": {k: str(getattr(jax.config, k)) for k in _TRACE_SETTINGS},
    }
    return hashlib.sha256(json.dumps(record, sort_keys=True, default=repr).encode()).hexdigest()[:32]


_TRACE_SETTINGS = ("jax_enable_x64", "jax_default_matmul_precision", "jax_threefry_partitionable")


def exported_program(name: str, jitted, args, key: str, cache_dir: str | None):
    """A jitted function of `args`' structure that runs `jitted`'s program as jax.export exports it: read from
    `cache_dir` when a file of `key` is there (no tracing), else traced once and written there for the next process
    (`cache_dir` None: traced, kept nowhere). In one process a key's program is built once and reused, compiled
    executables included. With or without the cache the module that runs is the exported one, so the cache changes
    no result."""
    import jax
    from jax import export

    path = os.path.join(cache_dir or "", f"{name}-{key}.jaxexport")
    if path in _LOADED:
        return _LOADED[path]
    exp = None
    if cache_dir and os.path.exists(path):
        with open(path, "rb") as f:
            data = f.read()
        try:
            exp = export.deserialize(bytearray(data))
        except Exception as e:  # a truncated or foreign file: traced anew and overwritten
            print(f"[xla] {path} unreadable ({type(e).__name__}: {e}); tracing the program again")
    if exp is None:
        specs = jax.tree.map(lambda x: jax.ShapeDtypeStruct(jax.numpy.shape(x), jax.numpy.result_type(x)), args)
        # The file is read back only by this code on this backend (the key says so), so jax.export's check that
        # every custom call has a compatibility guarantee (for programs shipped elsewhere) does not apply.
        try:
            exp = export.export(jitted, disabled_checks=[export.DisabledSafetyCheck.custom_call("ALL")])(*specs)
            data = exp.serialize()
        except Exception as e:  # a program or jax version export refuses: run it traced, as without the cache
            print(
                f"[xla] {name}: not exportable here ({type(e).__name__}: {str(e).splitlines()[0]}); traced, not cached"
            )
            exp = None
        if exp is not None and cache_dir:
            os.makedirs(cache_dir, exist_ok=True)
            tmp = f"{path}.{os.getpid()}.tmp"
            with open(tmp, "wb") as f:
                f.write(data)
            os.replace(tmp, path)  # atomic: a concurrent reader sees the whole file or none
    # Kept in memory either way, so a refused export is not attempted (and traced) again on the next call.
    program = jitted if exp is None else jax.jit(exp.call)
    while len(_LOADED) >= _LOADED_MAX:
        _LOADED.pop(next(iter(_LOADED)))
    _LOADED[path] = program
    return program
