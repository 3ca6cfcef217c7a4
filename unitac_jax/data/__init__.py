"""Datasets: the episode layout, contact labels → T-CoT text, MCAP episode files, normalisation statistics.

The XLA CPU flag is set here, before `episode` imports jax, so every entry point under this package
(e.g. ``python -m unitac_jax.data.inspect``) gets it (SPEC §7).
"""

from unitac_jax import _xla

_xla.configure_cpu_flags()
