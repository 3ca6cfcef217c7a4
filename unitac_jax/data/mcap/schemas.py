"""The JSON schemas of the message bodies and the topics: which schema each carries and which episode fields."""

from __future__ import annotations

import dataclasses
from typing import Mapping

from unitac_jax.data import episode as ep_lib
from unitac_jax.data.mcap.layout import TACTILE_ENCODINGS
from unitac_jax.schema import CAMERAS, DOMINANT_MODALITIES, INTENSITIES, PADS, SLIP_RISKS, STAGES, TACTILE_CHANNELS


def _time_schema(description: str) -> dict:
    return {
        "type": "object",
        "title": "Time",
        "description": description,
        "properties": {
            "sec": {"type": "integer", "minimum": 0},
            "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999},
        },
    }


def _float_array(n: int, description: str) -> dict:
    return {"type": "array", "items": {"type": "number"}, "minItems": n, "maxItems": n, "description": description}


def _object(title: str, description: str, properties: dict) -> dict:
    return {"title": title, "description": description, "type": "object", "properties": properties}


_TS = _time_schema("Control-step time (sim or robot clock); equals the message log_time")
SCHEMAS: dict[str, dict] = {
    "foxglove.RawImage": _object(
        "foxglove.RawImage",
        "A raw image",
        {
            "timestamp": _TS,
            "frame_id": {"type": "string", "description": "Camera frame"},
            "width": {"type": "integer", "minimum": 0, "description": "Image width"},
            "height": {"type": "integer", "minimum": 0, "description": "Image height"},
            "encoding": {"type": "string", "description": "Encoding of the raw image data (rgb8 here)"},
            "step": {"type": "integer", "minimum": 0, "description": "Byte length of a single row"},
            "data": {"type": "string", "contentEncoding": "base64", "description": "Raw image data"},
        },
    ),
    "unitac.TactileField": _object(
        "unitac.TactileField",
        "Gel-pad deformation field: height x width taxels x channels, row-major HWC, little-endian float32 or float16",
        {
            "timestamp": _TS,
            "frame_id": {"type": "string", "description": "Pad frame (left_pad / right_pad)"},
            "height": {"type": "integer", "minimum": 1},
            "width": {"type": "integer", "minimum": 1},
            "channels": {
                "type": "array",
                "items": {"type": "string"},
                "description": "Channel names, e.g. normal, shear_x, shear_y",
            },
            "encoding": {"type": "string", "enum": list(TACTILE_ENCODINGS), "description": "Element type of data"},
            "layout": {"type": "string", "const": "HWC"},
            "data": {
                "type": "string",
                "contentEncoding": "base64",
                "description": "height*width*len(channels) elements of `encoding`",
            },
        },
    ),
    "unitac.JointState": _object(
        "unitac.JointState",
        "Arm and gripper state; joint order in the channel metadata (joint1..joint7, gripper)",
        {
            "timestamp": _TS,
            "position": _float_array(8, "7 arm joint angles (rad) + gripper opening (m)"),
            "velocity": _float_array(8, "7 arm joint velocities (rad/s) + gripper opening rate (m/s)"),
        },
    ),
    "unitac.JointCommand": _object(
        "unitac.JointCommand",
        "Joint-position targets sent to the controller at this step",
        {"timestamp": _TS, "position": _float_array(8, "7 arm joint targets (rad) + gripper opening target (m)")},
    ),
    "unitac.ContactLabels": _object(
        "unitac.ContactLabels",
        "Ground-truth contact labels of the step (indices into the vocabularies; names for reading)",
        {
            "timestamp": _TS,
            "stage": {
                "type": "integer",
                "minimum": 0,
                "maximum": len(STAGES) - 1,
                "description": f"index into {list(STAGES)}",
            },
            "stage_name": {"type": "string", "enum": list(STAGES)},
            "intensity": {"type": "number", "minimum": 0, "maximum": 1, "description": "contact intensity"},
            "intensity_level": {
                "type": "integer",
                "minimum": 0,
                "maximum": len(INTENSITIES) - 1,
                "description": f"index into {list(INTENSITIES)}",
            },
            "intensity_level_name": {"type": "string", "enum": list(INTENSITIES)},
            "slip_risk": {
                "type": "integer",
                "minimum": 0,
                "maximum": len(SLIP_RISKS) - 1,
                "description": f"index into {list(SLIP_RISKS)}",
            },
            "slip_risk_name": {"type": "string", "enum": list(SLIP_RISKS)},
            "slip_score": {"type": "number", "description": "continuous slip measure behind slip_risk"},
            "visible": {
                "type": "array",
                "items": {"type": "boolean"},
                "minItems": 2,
                "maxItems": 2,
                "description": f"contact region visible from {list(CAMERAS)}",
            },
            "dominant": {
                "type": "integer",
                "minimum": 0,
                "maximum": len(DOMINANT_MODALITIES) - 1,
                "description": f"index into {list(DOMINANT_MODALITIES)}",
            },
            "dominant_name": {"type": "string", "enum": list(DOMINANT_MODALITIES)},
        },
    ),
    "unitac.PadWrench": _object(
        "unitac.PadWrench",
        "Contact force on each gel pad in the pad frame: [fx, fy, fn] (N), fn along the pad normal",
        {
            "timestamp": _TS,
            "left": _float_array(3, "left pad [fx, fy, fn]"),
            "right": _float_array(3, "right pad [fx, fy, fn]"),
        },
    ),
    "unitac.Perturbation": _object(
        "unitac.Perturbation",
        "External wrenches applied this step (world frame) and the perturbed / recovery flags",
        {
            "timestamp": _TS,
            "object_force": _float_array(3, "force on the held object (N)"),
            "object_torque": _float_array(3, "torque on the held object (N m)"),
            "hand_force": _float_array(3, "force on the hand (N)"),
            "hand_torque": _float_array(3, "torque on the hand (N m)"),
            "perturbed": {"type": "boolean", "description": "a perturbation wrench is applied"},
            "recovery": {"type": "boolean", "description": "the expert is recovering from a perturbation"},
        },
    ),
    "foxglove.Log": _object(
        "foxglove.Log",
        "A log message (here: the tactile chain of thought of the step)",
        {
            "timestamp": _TS,
            "level": {"type": "integer", "description": "Log level (2 = INFO)"},
            "message": {"type": "string", "description": "T-CoT text"},
            "name": {"type": "string", "description": "Source name"},
            "file": {"type": "string"},
            "line": {"type": "integer", "minimum": 0},
        },
    ),
}


@dataclasses.dataclass(frozen=True)
class Topic:
    name: str
    schema: str
    fields: tuple[str, ...]  # episode field paths it carries (images/tactile: one slot each)
    metadata: Mapping[str, str]


CAMERA_TOPICS = tuple(f"/camera/{c}/image" for c in CAMERAS)
TACTILE_TOPICS = tuple(f"/tactile/{p}" for p in PADS)
TCOT_TOPIC = "/tcot"
TOPICS: dict[str, Topic] = {}
for _i, _c in enumerate(CAMERAS):
    TOPICS[CAMERA_TOPICS[_i]] = Topic(
        CAMERA_TOPICS[_i], "foxglove.RawImage", ("images",), {"camera": _c, "slot": str(_i)}
    )
for _i, _p in enumerate(PADS):
    TOPICS[TACTILE_TOPICS[_i]] = Topic(
        TACTILE_TOPICS[_i],
        "unitac.TactileField",
        ("tactile",),
        {"pad": _p, "slot": str(_i), "channels": ",".join(TACTILE_CHANNELS)},
    )
TOPICS["/joint_states"] = Topic(
    "/joint_states", "unitac.JointState", ("proprio",), {"joint_names": ",".join(ep_lib.ACTION_NAMES)}
)
TOPICS["/action"] = Topic("/action", "unitac.JointCommand", ("action",), {"joint_names": ",".join(ep_lib.ACTION_NAMES)})
TOPICS["/labels"] = Topic(
    "/labels", "unitac.ContactLabels", tuple("labels." + f for f in ep_lib.LABEL_FIELDS), {"cameras": ",".join(CAMERAS)}
)
TOPICS["/pad_wrench"] = Topic(
    "/pad_wrench",
    "unitac.PadWrench",
    ("pad_wrench",),
    {"frame": "pad", "components": ",".join(ep_lib.PAD_WRENCH_COMPONENTS)},
)
TOPICS["/perturbation"] = Topic(
    "/perturbation",
    "unitac.Perturbation",
    ("perturbation", "perturbed", "recovery"),
    {"frame": "world", "targets": ",".join(ep_lib.PERTURBATION_TARGETS)},
)
TOPICS[TCOT_TOPIC] = Topic(TCOT_TOPIC, "foxglove.Log", (), {"content": "tcot"})
ARRAY_TOPICS = tuple(t for t in TOPICS if t != TCOT_TOPIC)  # topics that fill Episode fields
FIELD_TOPICS = {path: [t for t in ARRAY_TOPICS if path in TOPICS[t].fields] for path in ep_lib.field_specs()}
