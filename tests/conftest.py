import os

# Must precede any jax import (SPEC §7): vmapped MJX on CPU is ~100x slower with fusion emitters on.
from unitac_jax._xla import configure_cpu_flags

configure_cpu_flags()
os.environ.setdefault("MPLBACKEND", "Agg")
