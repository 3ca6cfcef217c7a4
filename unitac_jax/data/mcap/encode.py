"""Episode arrays → one JSON message body per step and topic, in the layout of `schemas.SCHEMAS`."""

from __future__ import annotations

import base64
import json
from typing import Any, Iterator, Sequence

import numpy as np

from unitac_jax.data.episode import Episode, EpisodeError
from unitac_jax.data.mcap.layout import TACTILE_ENCODINGS
from unitac_jax.data.mcap.schemas import CAMERA_TOPICS, TACTILE_TOPICS, TCOT_TOPIC
from unitac_jax.schema import CAMERAS, DOMINANT_MODALITIES, INTENSITIES, PADS, SLIP_RISKS, STAGES, TACTILE_CHANNELS


def timestamps(time_ns: np.ndarray) -> list[str]:
    sec, nsec = np.divmod(time_ns.astype(np.int64), 1_000_000_000)
    return [f'{{"sec":{s},"nsec":{n}}}' for s, n in zip(sec.tolist(), nsec.tolist())]


def dumps(value: Any) -> str:
    return json.dumps(value, separators=(",", ":"), allow_nan=False)


def _floats(n: int) -> str:
    """A %-format for n floats as a JSON array. 9 significant digits identify every float32 exactly (the
    reader parses float64 and rounds to float32: bit-exact, subnormals included); they are fewer digits
    than repr of the float64 the value widens to (up to 17) and three times cheaper to format. Pass the
    result through `_signed_zeros`."""
    return "[" + ",".join(["%.9g"] * n) + "]"


def _signed_zeros(text: str) -> bytes:
    """'%.9g' writes -0.0 as "-0", which JSON readers (Python's included) parse as the integer 0: write
    "-0.0". A float here is always followed by "," or "]", and "-0" then occurs only as negative zero
    (exponents have two digits, "1e-05")."""
    return text.replace("-0,", "-0.0,").replace("-0]", "-0.0]").encode()


_JOINT_STATE = '{"timestamp":%s,"position":' + _floats(8) + ',"velocity":' + _floats(8) + "}"
_JOINT_COMMAND = '{"timestamp":%s,"position":' + _floats(8) + "}"
_PAD_WRENCH = '{"timestamp":%s,"left":' + _floats(3) + ',"right":' + _floats(3) + "}"
_PERTURBATION = (
    '{"timestamp":%s,"object_force":'
    + _floats(3)
    + ',"object_torque":'
    + _floats(3)
    + ',"hand_force":'
    + _floats(3)
    + ',"hand_torque":'
    + _floats(3)
    + ',"perturbed":%s,"recovery":%s}'
)
_LABELS = (
    '{"timestamp":%s,"stage":%d,"stage_name":"%s","intensity":%.9g,"intensity_level":%d,"intensity_level_name":"%s",'
    '"slip_risk":%d,"slip_risk_name":"%s","slip_score":%.9g,"visible":%s,"dominant":%d,"dominant_name":"%s"}'
)
_JSON_BOOL = {True: "true", False: "false"}


def encode_topic(
    topic: str, ep: Episode, ts: list[str], tcot: Sequence[str] | None, tactile_encoding: str = "float32le"
) -> Iterator[bytes]:
    """Yield one JSON payload per step. Big arrays go through tobytes + base64 once per message; small
    ones through one %-format per message (`_floats`; validate() has refused NaN and inf, not valid JSON)."""
    t_steps = len(ts)
    if topic in CAMERA_TOPICS:
        slot = CAMERA_TOPICS.index(topic)
        imgs = np.ascontiguousarray(ep.images[:, slot])
        h, w = imgs.shape[1:3]
        head = f',"frame_id":"{CAMERAS[slot]}_camera","width":{w},"height":{h},"encoding":"rgb8","step":{w * 3},"data":"'.encode()
        for t in range(t_steps):
            yield b'{"timestamp":' + ts[t].encode() + head + base64.b64encode(imgs[t].tobytes()) + b'"}'
    elif topic in TACTILE_TOPICS:
        slot = TACTILE_TOPICS.index(topic)
        source = ep.tactile[:, slot]
        if tactile_encoding == "float16le":  # validate() saw finite float32: only a float16 overflow can fail here
            too_big = np.abs(source) >= 65520.0  # rounds to float16 infinity
            if too_big.any():
                t_bad = int(np.argwhere(too_big)[0, 0])
                raise EpisodeError(
                    f"{topic}: step {t_bad} holds a value beyond float16's range (|x| > 65504); "
                    "write this episode with tactile_encoding='float32le'"
                )
        fields = np.ascontiguousarray(source, dtype=TACTILE_ENCODINGS[tactile_encoding])
        h, w, c = fields.shape[1:]
        head = (
            f',"frame_id":"{PADS[slot]}_pad","height":{h},"width":{w},"channels":{dumps(list(TACTILE_CHANNELS))},'
            f'"encoding":"{tactile_encoding}","layout":"HWC","data":"'
        ).encode()
        for t in range(t_steps):
            yield b'{"timestamp":' + ts[t].encode() + head + base64.b64encode(fields[t].tobytes()) + b'"}'
    elif topic == "/joint_states":
        for t, row in enumerate(ep.proprio.tolist()):
            yield _signed_zeros(_JOINT_STATE % (ts[t], *row))
    elif topic == "/action":
        for t, row in enumerate(ep.action.tolist()):
            yield _signed_zeros(_JOINT_COMMAND % (ts[t], *row))
    elif topic == "/labels":
        lab = ep.labels
        stage, level, slip, dom = (
            np.asarray(a).tolist() for a in (lab.stage, lab.intensity_level, lab.slip_risk, lab.dominant)
        )
        inten, score, vis = lab.intensity.tolist(), lab.slip_score.tolist(), lab.visible.tolist()
        for t in range(t_steps):
            yield _signed_zeros(
                _LABELS
                % (
                    ts[t],
                    stage[t],
                    STAGES[stage[t]],
                    inten[t],
                    level[t],
                    INTENSITIES[level[t]],
                    slip[t],
                    SLIP_RISKS[slip[t]],
                    score[t],
                    dumps(vis[t]),
                    dom[t],
                    DOMINANT_MODALITIES[dom[t]],
                )
            )
    elif topic == "/pad_wrench":
        for t, row in enumerate(ep.pad_wrench.reshape(t_steps, 6).tolist()):
            yield _signed_zeros(_PAD_WRENCH % (ts[t], *row))
    elif topic == "/perturbation":
        pert, rec = ep.perturbed.tolist(), ep.recovery.tolist()
        for t, row in enumerate(ep.perturbation.reshape(t_steps, 12).tolist()):
            yield _signed_zeros(_PERTURBATION % (ts[t], *row, _JSON_BOOL[bool(pert[t])], _JSON_BOOL[bool(rec[t])]))
    elif topic == TCOT_TOPIC:
        for t in range(t_steps):
            yield f'{{"timestamp":{ts[t]},"level":2,"message":{dumps(tcot[t])},"name":"tcot","file":"","line":0}}'.encode()
    else:
        raise KeyError(topic)
