"""Checkpoint -> runtime artefact: `jax.export`-serialised chunk and controller functions + params + manifest.

`export_policy(policy_fns, out_dir)` works on any `PolicyFunctions`; `export_from_checkpoint(dir, out)` (and
`python -m unitac_jax.export --checkpoint DIR --out ARTIFACT_DIR`) builds them through the model side's
`unitac_jax.export.model_policy.make_policy_functions`. Layout and checks: docs/RUNTIME.md.
"""

from unitac_jax.export.exporter import ExportError, export_from_checkpoint, export_policy
from unitac_jax.export.policy_fns import PolicyFunctions

__all__ = ["ExportError", "PolicyFunctions", "export_from_checkpoint", "export_policy"]
