"""unitac_jax: a JAX/MuJoCo-MJX training stack for tactile vision-language-action policies (UniTacVLA)."""

__version__ = "0.1.0"
