"""XLA flags that must be set before jax is imported.

On CPU, vmapped MJX is ~100x slower and compiles for minutes with XLA's fusion emitters on
(SPEC §7), so every entry point (CLI, tests, benchmarks) calls `configure_cpu_flags()` first.
"""

import os

_CPU_FLAG = "--xla_cpu_use_fusion_emitters=false"


def configure_cpu_flags() -> None:
    flags = os.environ.get("XLA_FLAGS", "")
    if _CPU_FLAG not in flags:
        os.environ["XLA_FLAGS"] = (flags + " " + _CPU_FLAG).strip()
