"""unitac_jax: a JAX/MuJoCo-MJX training stack for tactile vision-language-action policies (UniTacVLA).

Importing the package sets the CPU XLA flags (`unitac_jax._xla`): XLA reads them when jax creates its first
backend, not when jax is imported, so any `import unitac_jax...` before the first computation is enough.
"""

from unitac_jax import _quiet_imports, _xla

_xla.configure_cpu_flags()
_quiet_imports.install()

__version__ = "0.1.0"
