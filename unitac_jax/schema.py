"""The one observation / action / label contract used by sim, datasets, models and runtime (docs/CONTRACT.md).

Shapes depend on a small number of resolution settings (`ObsSpec`); everything else is fixed here.
`check_obs` / `check_action` validate arrays at boundaries (dataset readers, runtime, env inputs) and
raise `SchemaError` naming the field, the expected and the actual shape/dtype.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Mapping

import numpy as np

ARM_DOF = 7
GRIPPER_DOF = 1
ACTION_DIM = ARM_DOF + GRIPPER_DOF  # joint-position targets: 7 arm joints (rad) + gripper opening (m)
PROPRIO_DIM = 2 * ACTION_DIM  # [q_arm(7), q_gripper(1), qd_arm(7), qd_gripper(1)]

CONTROL_HZ = 30  # actions, sensors and controller corrections (paper)
CHUNK_HZ = 2  # action chunks from the VLA backbone (paper)
STEPS_PER_CHUNK = CONTROL_HZ // CHUNK_HZ  # 15 control steps executed per chunk
# Default action-chunk length: one 2 Hz cycle (15 steps) + 2 steps of slack, so the 30 Hz loop still has an
# action for the ticks while the next chunk is being inferred (with exactly 15 the runtime holds the last
# action whenever a chunk arrives late).
CHUNK_SLACK_STEPS = 2
ACTION_HORIZON = STEPS_PER_CHUNK + CHUNK_SLACK_STEPS
TACTILE_HORIZON = 12  # K future tactile steps (paper: K = 12)

CAMERAS = ("wrist", "first_person")  # D405-like wrist camera, L515-like first-person camera
PADS = ("left", "right")
TACTILE_CHANNELS = ("normal", "shear_x", "shear_y")

# Contact labels: categorical fields and their vocabularies, in index order.
STAGES = ("loose", "holding", "contact")
INTENSITIES = ("none", "light", "moderate", "strong")
SLIP_RISKS = ("low", "medium", "high")
DOMINANT_MODALITIES = ("vision", "balanced", "tactile")

TASKS = (
    "adjust_pencil",
    "adjust_tube",
    "wipe_board",
    "wipe_vase",
    "insert_usb",
    "insert_plug",
    "assemble_gear_large",
    "assemble_gear_small",
)

# The names a config may give, here so that config (below sim and models) can type its fields with them
# (unitac_jax.config: Literal fields are checked at parse time); the registries (sim.perturb.PROFILES,
# models.variants.MODEL_PRESETS and VARIANTS) are keyed by exactly these, which tests/test_config.py checks.
PERTURB_PROFILES = ("clean", "default", "strong", "object_only", "hand_only", "contact", "bump")
HELD_OUT_PROFILES = (  # sim.perturb.HELD_OUT
    "heldout_up",
    "heldout_1p5x",
    "heldout_align",
    "heldout_along_pads",
    "heldout_bump_approach",
)
MODEL_SIZES = ("tiny", "small", "pi05", "paper")
MODEL_VARIANTS = (
    "unitac",
    "vision_only",
    "tacvla",
    "vla_touch",
    "tacmamba",
    "unitac_dagger",
    "abl_tactile_only",
    "abl_queries",
    "abl_tcot",
    "abl_coarse",
    "abl_fine",
    "abl_full",
)


class SchemaError(ValueError):
    """An array at a boundary does not match the contract; the message names field, expected, actual."""


@dataclasses.dataclass(frozen=True)
class ObsSpec:
    image_hw: tuple[int, int] = (32, 32)  # small default for speed; per camera
    tactile_hw: tuple[int, int] = (24, 32)  # small default; DM-Tac preset is (240, 320)

    def shapes(self) -> dict[str, tuple[tuple[int, ...], Any]]:
        h, w = self.image_hw
        th, tw = self.tactile_hw
        return {
            "images": ((len(CAMERAS), h, w, 3), np.uint8),
            "tactile": ((len(PADS), th, tw, len(TACTILE_CHANNELS)), np.float32),
            "proprio": ((PROPRIO_DIM,), np.float32),
        }


def _check(name: str, arr: Any, shape: tuple[int, ...], dtype: Any, batch_dims: int, where: str) -> None:
    got_shape = tuple(getattr(arr, "shape", ()))
    got_dtype = np.dtype(getattr(arr, "dtype", type(arr)))
    if len(got_shape) != batch_dims + len(shape) or got_shape[batch_dims:] != shape:
        raise SchemaError(
            f"{where}: field {name!r} has shape {got_shape}, expected {('…',) * batch_dims + shape} "
            f"({batch_dims} leading batch dims)"
        )
    if got_dtype != np.dtype(dtype) and not (np.dtype(dtype).kind == "f" and got_dtype.kind == "f"):
        raise SchemaError(f"{where}: field {name!r} has dtype {got_dtype}, expected {np.dtype(dtype)}")


def check_obs(
    obs: Mapping[str, Any], spec: ObsSpec = ObsSpec(), batch_dims: int = 0, where: str = "observation"
) -> None:
    shapes = spec.shapes()
    missing = [k for k in shapes if k not in obs]
    if missing:
        raise SchemaError(f"{where}: missing field(s) {missing}; expected {sorted(shapes)}")
    for k, (shape, dtype) in shapes.items():
        _check(k, obs[k], shape, dtype, batch_dims, where)


def check_action(action: Any, batch_dims: int = 0, where: str = "action") -> None:
    _check("action", action, (ACTION_DIM,), np.float32, batch_dims, where)
