import os

# Must precede any jax import (SPEC §7): vmapped MJX on CPU is ~100x slower with fusion emitters on.
_flag = "--xla_cpu_use_fusion_emitters=false"
if _flag not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " " + _flag).strip()
os.environ.setdefault("MPLBACKEND", "Agg")
