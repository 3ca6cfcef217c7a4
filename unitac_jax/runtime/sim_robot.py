"""A simulated `Robot` backed by the MJX scene (`unitac_jax.sim`): a development tool, never on the robot.

It imports MuJoCo/MJX and Flax (through the sim), so it is deliberately not exported by
``unitac_jax.runtime``. Each `send_joint_targets` advances the sim by one 30 Hz control step
(`env.step`, jitted with the model closed over, since passing an mjx.Model to a fresh jit each call is slow); `clock_ns` is sim time, so logs are stamped
like the dataset. On a CPU the sim may take longer than 33 ms a step: run the loop with
``LoopConfig(realtime=False)`` there, or read the sim's cost in the report's ``robot_send_ms``.

`step_extras()` gives the contact labels (`unitac_jax.data.labels`), pad wrenches and perturbation of the
state just observed, so a logged session is a complete episode in the dataset layout.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np


class SimRobot:
    def __init__(self, task: str, seed: int = 0, labels: bool = True, **env_overrides: Any):
        from unitac_jax.data.episode import control_times_ns
        from unitac_jax.sim.env import make_env

        self.env = make_env(task, **env_overrides)
        self.task = task
        self.obs_spec = self.env.obs_spec
        self._times = control_times_ns
        env = self.env
        labeler = None
        if labels:
            from unitac_jax.data.labels import make_labeler

            labeler = make_labeler(env)

        def extras(state, carry):
            if labeler is None:
                return carry, None
            carry, lab = labeler(carry, state)
            return carry, {
                "labels": lab,
                "pad_wrench": state.info["pad_wrench"],
                "perturbation": state.perturb.wrench,
                "perturbed": jnp.any(state.perturb.active) | state.perturb.fixture_active,
                "recovery": jnp.zeros((), bool),
            }

        def reset(key):
            state = env.reset(key)
            carry = labeler.init(state) if labeler is not None else jnp.zeros(())
            carry, ext = extras(state, carry)
            return state, carry, ext

        def step(state, carry, action):
            state = env.step(state, action)
            carry, ext = extras(state, carry)
            return state, carry, ext

        self._reset = jax.jit(reset)
        self.reset(seed)
        # Compiled ahead of time so the first control tick does not pay for it (tens of seconds on a CPU).
        action_spec = jax.ShapeDtypeStruct((8,), jnp.float32)
        self._step = jax.jit(step).lower(self._state, self._carry, action_spec).compile()

    def reset(self, seed: int) -> None:
        self._state, self._carry, self._extras = self._reset(jax.random.PRNGKey(seed))
        self.steps = 0

    def read_observation(self) -> dict[str, np.ndarray]:
        return {k: np.asarray(v) for k, v in self._state.obs.items()}

    def send_joint_targets(self, action: np.ndarray) -> None:
        action = np.asarray(action, np.float32)
        if action.shape != (8,):
            raise ValueError(f"SimRobot.send_joint_targets: action has shape {action.shape}, expected (8,)")
        self._state, self._carry, self._extras = self._step(self._state, self._carry, jnp.asarray(action))
        jax.block_until_ready(self._state.obs)  # the step's cost belongs to this call, not the next read
        self.steps += 1

    def clock_ns(self) -> int:
        return int(self._times(self.steps + 1)[-1])

    def step_extras(self) -> dict | None:
        if self._extras is None:
            return None
        return jax.tree_util.tree_map(np.asarray, self._extras)

    def success(self) -> bool:
        return bool(self._state.ever_success)

    @property
    def scene_mjcf(self) -> str | None:
        try:
            return self.env.spec.to_xml()
        except Exception:  # noqa: BLE001 — the scene text is optional metadata
            return None
