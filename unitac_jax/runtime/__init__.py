"""The robot-side runtime: loads an exported artefact and runs it, with jax and numpy alone.

Nothing imported here may pull in Flax, Optax, Orbax, MuJoCo or MCAP (tests/runtime/test_runtime_imports.py
enforces it, in an interpreter where only the `runtime` extra's distributions can be imported). The artefact's
tokenizer (``unitac_jax.runtime.tokenizer``) turns an instruction into ids with the stdlib and numpy.
Optional pieces import their extra dependency lazily, on use:
  - ``unitac_jax.runtime.server`` / ``client``: msgpack (and websockets for the websocket transport);
  - ``unitac_jax.runtime.mcap_log``: mcap, only when a session logger is created;
  - ``unitac_jax.runtime.sim_robot``: the MuJoCo scene (a development tool, never on the robot).
"""

from unitac_jax.runtime.artifact import ArtifactError, Policy, load_artifact
from unitac_jax.runtime.loop import LoopConfig, LoopReport, Robot, run_control_loop

__all__ = ["ArtifactError", "Policy", "load_artifact", "LoopConfig", "LoopReport", "Robot", "run_control_loop"]
