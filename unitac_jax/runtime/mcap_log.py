"""Session logging in the dataset layout, so a run can be replayed and retrained on.

An optional component: it writes through ``unitac_jax.data.mcap.write_episode`` (the dataset's own
writer, so the layout cannot drift), which imports mcap — hence this module is not imported by
``unitac_jax.runtime`` and the data package is imported only when a `SessionLogger` is created. A robot
computer that does not log needs neither.

A session becomes a directory of episodes ``episode_000000.mcap``, ``episode_000001.mcap`` … of at most
``segment_steps`` control steps each (default 60 s; the buffer of one segment is what the logger holds in
memory), named and laid out like a dataset directory. Each step's timestamp is the time of its observation
(``Robot.clock_ns()`` when it was read), the action is the one sent in reply. Beside each episode,
``chunks_000000.npz`` holds every action chunk and predicted future-latent sequence that became active
during it (time_ns, actions, future_latents): not part of the dataset layout, but what a replay of the
policy's own decisions needs.

Fields a real arm cannot measure (contact labels, pad wrenches, perturbations) come from the robot's
``step_extras()`` when it has one (the simulated robot does). Without them the episode is partial; writing
partial episodes needs ``write_episode(..., partial=True)`` support in unitac_jax.data.mcap, and the
logger refuses at construction, naming that, where the writer lacks it.
"""

from __future__ import annotations

import inspect
import os
from typing import Any, Mapping

import numpy as np

from unitac_jax.schema import CONTROL_HZ, ObsSpec

EXTRA_FIELDS = ("labels", "pad_wrench", "perturbation", "perturbed", "recovery")


class SessionLogger:
    """Implements the loop's SessionLogger protocol (log_step / log_chunk / close)."""

    def __init__(
        self,
        out_dir: str,
        obs_spec: ObsSpec,
        task: str,
        instruction: str,
        seed: int = 0,
        segment_steps: int = 60 * CONTROL_HZ,
        robot: Any = None,
        extra_meta: Mapping[str, str] | None = None,
        perturbation_profile: str = "clean",
    ):
        from unitac_jax.data import episode as ep_lib
        from unitac_jax.data import mcap

        self._ep_lib, self._mcap = ep_lib, mcap
        self._partial_supported = "partial" in inspect.signature(mcap.write_episode).parameters
        self._robot_has_extras = robot is not None and hasattr(robot, "step_extras")
        if not self._robot_has_extras and not self._partial_supported:
            raise NotImplementedError(
                "logging a robot without step_extras() (no contact labels / pad wrenches / perturbations) needs "
                "partial-episode support in unitac_jax.data.mcap.write_episode (a partial=True argument that "
                "skips topics whose fields are None), which the data part does not provide yet"
            )
        if segment_steps < 1:
            raise ValueError(f"segment_steps must be >= 1, got {segment_steps}")
        os.makedirs(out_dir, exist_ok=True)
        self.out_dir = out_dir
        self.obs_spec = obs_spec
        self.task, self.instruction, self.seed = task, instruction, seed
        self.segment_steps = segment_steps
        self.robot = robot
        self.extra_meta = {"source": "runtime", **(extra_meta or {})}
        self.perturbation_profile = perturbation_profile
        self.paths: list[str] = []
        self._steps: list[tuple[int, dict, np.ndarray, dict | None]] = []
        self._chunks: list[tuple[int, np.ndarray, np.ndarray]] = []
        self._closed = False

    def log_step(
        self,
        timestamp_ns: int,
        obs: Mapping[str, np.ndarray],
        action: np.ndarray,
        extras: Mapping[str, Any] | None = None,
    ) -> None:
        if self._closed:
            raise RuntimeError("SessionLogger is closed")
        if self._steps and timestamp_ns <= self._steps[-1][0]:
            raise ValueError(f"timestamps must increase: {timestamp_ns} after {self._steps[-1][0]}")
        self._steps.append(
            (
                int(timestamp_ns),
                {k: np.array(v) for k, v in obs.items()},
                np.array(action, np.float32),
                dict(extras) if extras is not None else None,
            )
        )
        if len(self._steps) >= self.segment_steps:
            self._flush()

    def log_chunk(self, timestamp_ns: int, actions: np.ndarray, future_latents: np.ndarray) -> None:
        self._chunks.append((int(timestamp_ns), np.array(actions, np.float32), np.array(future_latents, np.float32)))

    def _episode(self):
        ep_lib = self._ep_lib
        steps = self._steps
        stack = lambda key: np.stack([s[1][key] for s in steps])
        fields: dict[str, Any] = {
            "images": stack("images").astype(np.uint8),
            "tactile": stack("tactile").astype(np.float32),
            "proprio": stack("proprio").astype(np.float32),
            "action": np.stack([s[2] for s in steps]),
            "time_ns": np.array([s[0] for s in steps], np.int64),
        }
        if all(s[3] is not None for s in steps):
            for name in EXTRA_FIELDS:
                if name == "labels":
                    labels = [s[3]["labels"] for s in steps]
                    fields["labels"] = ep_lib.Labels(
                        **{f: np.stack([np.asarray(getattr(lab, f)) for lab in labels]) for f in ep_lib.LABEL_FIELDS}
                    )
                else:
                    fields[name] = np.stack([np.asarray(s[3][name]) for s in steps])
        else:
            fields.update({name: None for name in EXTRA_FIELDS})
        return ep_lib.Episode(**fields)

    def _flush(self) -> None:
        if not self._steps:
            return
        index = len(self.paths)
        episode = self._episode()
        success = bool(self.robot.success()) if self.robot is not None and hasattr(self.robot, "success") else False
        meta = self._ep_lib.EpisodeMeta(
            task=self.task,
            instruction=self.instruction,
            seed=self.seed,
            success=success,
            expert_success=False,
            perturbation_profile=self.perturbation_profile,
            obs_spec=self.obs_spec,
            control_hz=CONTROL_HZ,
            scene_mjcf=getattr(self.robot, "scene_mjcf", None),
            extra={**self.extra_meta, "segment": str(index)},
        )
        path = os.path.join(self.out_dir, self._mcap.EPISODE_FILE.format(index))
        kwargs = {"partial": True} if episode.labels is None else {}
        try:
            self._mcap.write_episode(path, episode, meta, **kwargs)
        except self._ep_lib.EpisodeError as e:
            # The dataset refuses it (e.g. a NaN from a sensor): keep the raw segment rather than lose the session.
            raw = os.path.join(self.out_dir, f"failed_segment_{index:06d}.npz")
            np.savez(raw, **{k: v for k, v in self._ep_lib.to_flat(episode).items() if v is not None})
            self._steps = []
            raise RuntimeError(
                f"segment {index} is not a valid dataset episode ({e}); its raw arrays are in {raw}"
            ) from e
        end = self._steps[-1][0]
        chunks = [c for c in self._chunks if c[0] <= end]
        if chunks:
            np.savez(
                os.path.join(self.out_dir, f"chunks_{index:06d}.npz"),
                time_ns=np.array([c[0] for c in chunks], np.int64),
                actions=np.stack([c[1] for c in chunks]),
                future_latents=np.stack([c[2] for c in chunks]),
            )
        self._chunks = [c for c in self._chunks if c[0] > end]
        self.paths.append(path)
        self._steps = []

    def close(self) -> None:
        if not self._closed:
            self._flush()
            self._closed = True
