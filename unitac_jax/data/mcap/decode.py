"""Message bodies → episode arrays, checked against the schemas and the file's observation spec."""

from __future__ import annotations

import base64
import json
from pathlib import Path
from typing import Any

import numpy as np

from unitac_jax.data.mcap.layout import TACTILE_ENCODINGS, DatasetError
from unitac_jax.data.mcap.schemas import CAMERA_TOPICS, TACTILE_TOPICS, TCOT_TOPIC, TOPICS
from unitac_jax.schema import CAMERAS, TACTILE_CHANNELS, ObsSpec


def decode_json(path: Path, topic: str, i: int, raw: bytes) -> dict:
    try:
        value = json.loads(raw)
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise DatasetError(
            path, topic, f"message {i} is not valid JSON ({e}); expected a {TOPICS[topic].schema} object"
        ) from None
    if not isinstance(value, dict):
        raise DatasetError(
            path, topic, f"message {i} is a JSON {type(value).__name__}, expected a {TOPICS[topic].schema} object"
        )
    return value


def _need(path: Path, topic: str, i: int, msg: dict, key: str) -> Any:
    if key not in msg:
        raise DatasetError(
            path,
            topic,
            f"message {i} lacks field {key!r}; expected the {TOPICS[topic].schema} schema (docs/DATASET.md)",
        )
    return msg[key]


def decode_topic(path: Path, topic: str, msgs: list[dict], spec: ObsSpec) -> dict[str, np.ndarray]:
    n = len(msgs)
    need = lambda i, k: _need(path, topic, i, msgs[i], k)
    if topic in CAMERA_TOPICS:
        h, w = spec.image_hw
        out = np.empty((n, h, w, 3), np.uint8)
        for i in range(n):
            got = (need(i, "height"), need(i, "width"), need(i, "encoding"))
            if got != (h, w, "rgb8"):
                raise DatasetError(
                    path,
                    topic,
                    f"message {i}: image is {got[0]}x{got[1]} {got[2]}, expected {h}x{w} rgb8 (obs_spec {spec})",
                )
            step = need(i, "step")
            raw = np.frombuffer(base64.b64decode(need(i, "data")), np.uint8)
            if step < w * 3 or raw.size != step * h:
                raise DatasetError(
                    path,
                    topic,
                    f"message {i}: {raw.size} data bytes with step {step}, expected {h} rows of >= {w * 3} bytes",
                )
            out[i] = raw.reshape(h, step)[:, : w * 3].reshape(h, w, 3)
        return {"image": out}
    if topic in TACTILE_TOPICS:
        h, w = spec.tactile_hw
        c = len(TACTILE_CHANNELS)
        out = np.empty((n, h, w, c), np.float32)
        for i in range(n):
            got = (
                need(i, "height"),
                need(i, "width"),
                tuple(need(i, "channels")),
                need(i, "encoding"),
                msgs[i].get("layout", "HWC"),
            )
            if got[:3] != (h, w, TACTILE_CHANNELS) or got[3] not in TACTILE_ENCODINGS or got[4] != "HWC":
                raise DatasetError(
                    path,
                    topic,
                    f"message {i}: field is {got[0]}x{got[1]} channels {list(got[2])} {got[3]} {got[4]}, "
                    f"expected {h}x{w} channels {list(TACTILE_CHANNELS)} {' or '.join(TACTILE_ENCODINGS)} HWC (obs_spec {spec})",
                )
            dtype = np.dtype(TACTILE_ENCODINGS[got[3]])
            raw = base64.b64decode(need(i, "data"))
            if len(raw) != h * w * c * dtype.itemsize:
                raise DatasetError(
                    path,
                    topic,
                    f"message {i}: {len(raw)} data bytes, expected {h}*{w}*{c}*{dtype.itemsize} = "
                    f"{h * w * c * dtype.itemsize} for {got[3]}",
                )
            out[i] = np.frombuffer(raw, dtype).reshape(h, w, c)
        return {"field": out}

    def floats(key: str, width: int) -> np.ndarray:
        rows = [need(i, key) for i in range(n)]
        bad = next((i for i, r in enumerate(rows) if not isinstance(r, list) or len(r) != width), None)
        if bad is not None:
            raise DatasetError(
                path, topic, f"message {bad}: {key!r} is {rows[bad]!r}, expected a list of {width} numbers"
            )
        return np.array(rows, dtype=np.float64).astype(np.float32).reshape(n, width)

    def column(key: str, dtype: Any) -> np.ndarray:
        return np.array([need(i, key) for i in range(n)], dtype=dtype).reshape(n)

    if topic == "/joint_states":
        return {"proprio": np.concatenate([floats("position", 8), floats("velocity", 8)], axis=1)}
    if topic == "/action":
        return {"action": floats("position", 8)}
    if topic == "/labels":
        vis = [need(i, "visible") for i in range(n)]
        if any(
            not isinstance(v, list) or len(v) != len(CAMERAS) or not all(isinstance(b, bool) for b in v) for v in vis
        ):
            bad = next(i for i, v in enumerate(vis) if not isinstance(v, list) or len(v) != len(CAMERAS))
            raise DatasetError(
                path, topic, f"message {bad}: 'visible' is {vis[bad]!r}, expected {len(CAMERAS)} booleans"
            )
        out = {"labels.visible": np.array(vis, dtype=bool).reshape(n, len(CAMERAS))}
        for key in ("stage", "intensity_level", "slip_risk", "dominant"):
            out["labels." + key] = _int8_column(path, topic, key, [need(i, key) for i in range(n)])
        out["labels.intensity"] = column("intensity", np.float64).astype(np.float32)
        out["labels.slip_score"] = column("slip_score", np.float64).astype(np.float32)
        return out
    if topic == "/pad_wrench":
        return {"pad_wrench": np.stack([floats("left", 3), floats("right", 3)], axis=1)}
    if topic == "/perturbation":
        obj = np.concatenate([floats("object_force", 3), floats("object_torque", 3)], axis=1)
        hand = np.concatenate([floats("hand_force", 3), floats("hand_torque", 3)], axis=1)
        return {
            "perturbation": np.stack([obj, hand], axis=1),
            "perturbed": column("perturbed", bool),
            "recovery": column("recovery", bool),
        }
    if topic == TCOT_TOPIC:
        return {"text": np.array([str(need(i, "message")) for i in range(n)], dtype=object)}
    raise KeyError(topic)


def _int8_column(path: Path, topic: str, key: str, values: list) -> np.ndarray:
    bad = next(
        (i for i, v in enumerate(values) if not isinstance(v, int) or isinstance(v, bool) or not -128 <= v < 128), None
    )
    if bad is not None:
        raise DatasetError(path, topic, f"message {bad}: {key!r} is {values[bad]!r}, expected a small integer index")
    return np.array(values, dtype=np.int8)
