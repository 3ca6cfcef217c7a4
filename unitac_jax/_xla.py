"""XLA flags that must be set before jax is imported.

On CPU, vmapped MJX is ~100x slower and compiles for minutes with XLA's fusion emitters on
(SPEC §7), so every entry point (CLI, tests, benchmarks) calls `configure_cpu_flags()` first.
The flag exists in the XLA of jaxlib 0.10 only: jaxlib 0.11 (the GPU image) aborts at start-up on an
unknown XLA flag, so it is set only where the installed jaxlib knows it.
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
