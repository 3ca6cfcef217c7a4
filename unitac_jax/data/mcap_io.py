"""Episodes as MCAP files: write, read back bit-exact by topic and time window, list a dataset directory.

Layout (docs/DATASET.md is the full reference): one file per episode; JSON messages with JSON-schema
schemas (Foxglove and every MCAP reader decode them); one message per control step on every topic,
log_time = publish_time = the step's time in ns, `sequence` = step index; messages are grouped by topic
(each topic's messages ascend in time; indexed readers merge them); the episode metadata is the Metadata
record "unitac.episode" written before any message (so a truncated file still says what it should hold);
the scene MJCF is the attachment "scene.xml"; chunks are zstd (or lz4) compressed with CRCs, and the data
section and summary CRCs are written too, so any damaged byte is detected on a full read.

Topics:
  /camera/wrist/image, /camera/first_person/image   foxglove.RawImage (rgb8, base64 data)
  /tactile/left, /tactile/right                     unitac.TactileField (base64 little-endian float32 HWC, or float16
                                                    where written with tactile_encoding="float16le")
  /joint_states                                     unitac.JointState (position 8, velocity 8)
  /action                                           unitac.JointCommand (joint-position targets 8)
  /labels                                           unitac.ContactLabels
  /pad_wrench                                       unitac.PadWrench
  /perturbation                                     unitac.Perturbation (wrenches + perturbed/recovery flags)
  /tcot                                             foxglove.Log (the T-CoT text of the step)
"""

from __future__ import annotations

import base64
import dataclasses
import io
import json
import os
import struct
import zlib
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator, Mapping, Sequence

import lz4.frame
import numpy as np
import zstandard
from mcap.data_stream import ReadDataStream, RecordBuilder
from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.records import (
    Attachment,
    AttachmentIndex,
    Channel,
    Chunk,
    ChunkIndex,
    DataEnd,
    Footer,
    Header,
    Message,
    MessageIndex,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)
from mcap.stream_reader import StreamReader

from unitac_jax import __version__
from unitac_jax.data import episode as ep_lib
from unitac_jax.data.episode import Episode, EpisodeBatch, EpisodeError, EpisodeMeta
from unitac_jax.data.shared_batch import SharedEpisode
from unitac_jax.data.tcot import render_tcot_episode
from unitac_jax.schema import CAMERAS, DOMINANT_MODALITIES, INTENSITIES, PADS, SLIP_RISKS, STAGES, TACTILE_CHANNELS, ObsSpec

MCAP_MAGIC = b"\x89MCAP0\r\n"
METADATA_NAME = "unitac.episode"
SCENE_ATTACHMENT = "scene.xml"
INDEX_FILE = "index.json"
INDEX_FORMAT = "unitac-dataset/1"
EPISODE_FILE = "episode_{:06d}.mcap"
_FOOTER_SIZE = 1 + 8 + 8 + 8 + 4
_DATA_END_SIZE = 1 + 8 + 4
_DATA_END_OPCODE = 0x0F
# Element types a /tactile/* message may carry. float16 halves a file (the gel fields are most of its bytes) and
# their compression time (the float32 -> float16 conversion costs a little more than it saves in base64); its rounding (relative 2^-11, under 0.001 mm at the default 2 mm saturation) sits far below the
# gel model's 0.01 mm noise floor, but it is not bit-exact, so float32 stays the default.
TACTILE_ENCODINGS = {"float32le": "<f4", "float16le": "<f2"}


class DatasetError(ValueError):
    """A dataset file is damaged or does not match the layout; names the file, the topic and the expectation."""

    def __init__(self, path: Any, topic: str | None, message: str):
        where = f"{path}" + (f", topic {topic!r}" if topic else "")
        super().__init__(f"{where}: {message}")
        self.path = str(path)
        self.topic = topic


# ---------------------------------------------------------------------------------------------------
# Schemas


def _time_schema(description: str) -> dict:
    return {
        "type": "object",
        "title": "Time",
        "description": description,
        "properties": {"sec": {"type": "integer", "minimum": 0}, "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999}},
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
            "channels": {"type": "array", "items": {"type": "string"}, "description": "Channel names, e.g. normal, shear_x, shear_y"},
            "encoding": {"type": "string", "enum": list(TACTILE_ENCODINGS), "description": "Element type of data"},
            "layout": {"type": "string", "const": "HWC"},
            "data": {"type": "string", "contentEncoding": "base64", "description": "height*width*len(channels) elements of `encoding`"},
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
            "stage": {"type": "integer", "minimum": 0, "maximum": len(STAGES) - 1, "description": f"index into {list(STAGES)}"},
            "stage_name": {"type": "string", "enum": list(STAGES)},
            "intensity": {"type": "number", "minimum": 0, "maximum": 1, "description": "contact intensity"},
            "intensity_level": {"type": "integer", "minimum": 0, "maximum": len(INTENSITIES) - 1, "description": f"index into {list(INTENSITIES)}"},
            "intensity_level_name": {"type": "string", "enum": list(INTENSITIES)},
            "slip_risk": {"type": "integer", "minimum": 0, "maximum": len(SLIP_RISKS) - 1, "description": f"index into {list(SLIP_RISKS)}"},
            "slip_risk_name": {"type": "string", "enum": list(SLIP_RISKS)},
            "slip_score": {"type": "number", "description": "continuous slip measure behind slip_risk"},
            "visible": {"type": "array", "items": {"type": "boolean"}, "minItems": 2, "maxItems": 2, "description": f"contact region visible from {list(CAMERAS)}"},
            "dominant": {"type": "integer", "minimum": 0, "maximum": len(DOMINANT_MODALITIES) - 1, "description": f"index into {list(DOMINANT_MODALITIES)}"},
            "dominant_name": {"type": "string", "enum": list(DOMINANT_MODALITIES)},
        },
    ),
    "unitac.PadWrench": _object(
        "unitac.PadWrench",
        "Contact force on each gel pad in the pad frame: [fx, fy, fn] (N), fn along the pad normal",
        {"timestamp": _TS, "left": _float_array(3, "left pad [fx, fy, fn]"), "right": _float_array(3, "right pad [fx, fy, fn]")},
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


# ---------------------------------------------------------------------------------------------------
# Topics: each maps episode fields to messages and back.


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
    TOPICS[CAMERA_TOPICS[_i]] = Topic(CAMERA_TOPICS[_i], "foxglove.RawImage", ("images",), {"camera": _c, "slot": str(_i)})
for _i, _p in enumerate(PADS):
    TOPICS[TACTILE_TOPICS[_i]] = Topic(TACTILE_TOPICS[_i], "unitac.TactileField", ("tactile",), {"pad": _p, "slot": str(_i), "channels": ",".join(TACTILE_CHANNELS)})
TOPICS["/joint_states"] = Topic("/joint_states", "unitac.JointState", ("proprio",), {"joint_names": ",".join(ep_lib.ACTION_NAMES)})
TOPICS["/action"] = Topic("/action", "unitac.JointCommand", ("action",), {"joint_names": ",".join(ep_lib.ACTION_NAMES)})
TOPICS["/labels"] = Topic("/labels", "unitac.ContactLabels", tuple("labels." + f for f in ep_lib.LABEL_FIELDS), {"cameras": ",".join(CAMERAS)})
TOPICS["/pad_wrench"] = Topic("/pad_wrench", "unitac.PadWrench", ("pad_wrench",), {"frame": "pad", "components": ",".join(ep_lib.PAD_WRENCH_COMPONENTS)})
TOPICS["/perturbation"] = Topic("/perturbation", "unitac.Perturbation", ("perturbation", "perturbed", "recovery"), {"frame": "world", "targets": ",".join(ep_lib.PERTURBATION_TARGETS)})
TOPICS[TCOT_TOPIC] = Topic(TCOT_TOPIC, "foxglove.Log", (), {"content": "tcot"})
ARRAY_TOPICS = tuple(t for t in TOPICS if t != TCOT_TOPIC)  # topics that fill Episode fields
FIELD_TOPICS = {path: [t for t in ARRAY_TOPICS if path in TOPICS[t].fields] for path in ep_lib.field_specs()}


def _timestamps(time_ns: np.ndarray) -> list[str]:
    sec, nsec = np.divmod(time_ns.astype(np.int64), 1_000_000_000)
    return [f'{{"sec":{s},"nsec":{n}}}' for s, n in zip(sec.tolist(), nsec.tolist())]


def _dumps(value: Any) -> str:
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
_PERTURBATION = ('{"timestamp":%s,"object_force":' + _floats(3) + ',"object_torque":' + _floats(3) + ',"hand_force":'
                 + _floats(3) + ',"hand_torque":' + _floats(3) + ',"perturbed":%s,"recovery":%s}')
_LABELS = ('{"timestamp":%s,"stage":%d,"stage_name":"%s","intensity":%.9g,"intensity_level":%d,"intensity_level_name":"%s",'
           '"slip_risk":%d,"slip_risk_name":"%s","slip_score":%.9g,"visible":%s,"dominant":%d,"dominant_name":"%s"}')
_JSON_BOOL = {True: "true", False: "false"}


def _encode_topic(topic: str, ep: Episode, ts: list[str], tcot: Sequence[str] | None, tactile_encoding: str = "float32le") -> Iterator[bytes]:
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
                raise EpisodeError(f"{topic}: step {t_bad} holds a value beyond float16's range (|x| > 65504); "
                                   "write this episode with tactile_encoding='float32le'")
        fields = np.ascontiguousarray(source, dtype=TACTILE_ENCODINGS[tactile_encoding])
        h, w, c = fields.shape[1:]
        head = (
            f',"frame_id":"{PADS[slot]}_pad","height":{h},"width":{w},"channels":{_dumps(list(TACTILE_CHANNELS))},'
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
        stage, level, slip, dom = (np.asarray(a).tolist() for a in (lab.stage, lab.intensity_level, lab.slip_risk, lab.dominant))
        inten, score, vis = lab.intensity.tolist(), lab.slip_score.tolist(), lab.visible.tolist()
        for t in range(t_steps):
            yield _signed_zeros(_LABELS % (ts[t], stage[t], STAGES[stage[t]], inten[t], level[t], INTENSITIES[level[t]], slip[t],
                                           SLIP_RISKS[slip[t]], score[t], _dumps(vis[t]), dom[t], DOMINANT_MODALITIES[dom[t]]))
    elif topic == "/pad_wrench":
        for t, row in enumerate(ep.pad_wrench.reshape(t_steps, 6).tolist()):
            yield _signed_zeros(_PAD_WRENCH % (ts[t], *row))
    elif topic == "/perturbation":
        pert, rec = ep.perturbed.tolist(), ep.recovery.tolist()
        for t, row in enumerate(ep.perturbation.reshape(t_steps, 12).tolist()):
            yield _signed_zeros(_PERTURBATION % (ts[t], *row, _JSON_BOOL[bool(pert[t])], _JSON_BOOL[bool(rec[t])]))
    elif topic == TCOT_TOPIC:
        for t in range(t_steps):
            yield f'{{"timestamp":{ts[t]},"level":2,"message":{_dumps(tcot[t])},"name":"tcot","file":"","line":0}}'.encode()
    else:
        raise KeyError(topic)


class _EpisodeWriter:
    """A lean MCAP writer for whole topics at a time (spec-conformant: chunked, indexed, CRCs everywhere).

    Message records of a chunk are built with one struct.pack each and joined once (4.1 µs of CPU per
    message against 6.7 µs for mcap's Writer); records other than messages are serialised by mcap's own
    record classes. Each chunk holds one topic, so a topic-subset read decompresses only that topic's
    chunks; the zstd level is selectable; the data-section CRC is written.
    """

    def __init__(self, stream: Any, compression: str, chunk_size: int, zstd_level: int):
        if compression not in ("zstd", "lz4", "none"):
            raise ValueError(f"compression {compression!r} unknown; use zstd, lz4 or none")
        self.stream, self.compression, self.chunk_size = stream, compression, chunk_size
        self.zstd = zstandard.ZstdCompressor(level=zstd_level) if compression == "zstd" else None
        self.pos, self.crc = 0, 0
        self.schemas: list[Schema] = []
        self.channels: list[Channel] = []
        self.chunk_indexes: list[ChunkIndex] = []
        self.attachment_indexes: list[AttachmentIndex] = []
        self.metadata_indexes: list[MetadataIndex] = []
        self.counts: dict[int, int] = {}
        self.start_time: int | None = None
        self.end_time = 0
        self._emit(MCAP_MAGIC)
        self._record(Header(profile="", library=f"unitac_jax/{__version__}"))

    def _emit(self, data: bytes) -> None:
        self.stream.write(data)
        self.crc = zlib.crc32(data, self.crc)
        self.pos += len(data)

    def _record(self, record: Any) -> tuple[int, int]:
        builder = RecordBuilder()
        record.write(builder)
        data = builder.end()
        offset = self.pos
        self._emit(data)
        return offset, len(data)

    def metadata(self, name: str, values: Mapping[str, str]) -> None:
        offset, length = self._record(Metadata(name=name, metadata=dict(values)))
        self.metadata_indexes.append(MetadataIndex(offset=offset, length=length, name=name))

    def attachment(self, name: str, media_type: str, data: bytes, log_time: int) -> None:
        offset, length = self._record(Attachment(create_time=0, log_time=log_time, name=name, media_type=media_type, data=data))
        self.attachment_indexes.append(
            AttachmentIndex(offset=offset, length=length, log_time=log_time, create_time=0, data_size=len(data), name=name, media_type=media_type)
        )

    def schema(self, name: str, data: bytes) -> int:
        schema = Schema(id=len(self.schemas) + 1, name=name, encoding="jsonschema", data=data)
        self.schemas.append(schema)
        self._record(schema)
        return schema.id

    def topic(self, topic: str, schema_id: int, metadata: Mapping[str, str], payloads: Iterable[bytes], times: Sequence[int]) -> None:
        channel = Channel(id=len(self.channels) + 1, topic=topic, message_encoding="json", metadata=dict(metadata), schema_id=schema_id)
        self.channels.append(channel)
        self._record(channel)
        pending: list[bytes] = []
        seqs: list[int] = []
        size = 0
        for seq, payload in enumerate(payloads):
            pending.append(payload)
            seqs.append(seq)
            size += len(payload) + _MESSAGE_HEADER.size
            if size >= self.chunk_size:
                self._chunk(channel.id, pending, seqs, times)
                pending, seqs, size = [], [], 0
        if pending:
            self._chunk(channel.id, pending, seqs, times)
        self.counts[channel.id] = len(times)
        if times:
            self.start_time = times[0] if self.start_time is None else min(self.start_time, times[0])
            self.end_time = max(self.end_time, times[-1])

    def _chunk(self, channel_id: int, payloads: list[bytes], seqs: list[int], times: Sequence[int]) -> None:
        parts, offsets, offset = [], [], 0
        pack = _MESSAGE_HEADER.pack
        for payload, seq in zip(payloads, seqs):
            t = times[seq]
            header = pack(0x05, 2 + 4 + 8 + 8 + len(payload), channel_id, seq, t, t)
            parts.append(header)
            parts.append(payload)
            offsets.append(offset)
            offset += len(header) + len(payload)
        content = b"".join(parts)
        if self.compression == "zstd":
            data = self.zstd.compress(content)
        elif self.compression == "lz4":
            data = lz4.frame.compress(content)
        else:
            data = content
        start_t, end_t = times[seqs[0]], times[seqs[-1]]
        chunk = Chunk(
            compression="" if self.compression == "none" else self.compression,
            data=data,
            message_start_time=start_t,
            message_end_time=end_t,
            uncompressed_crc=zlib.crc32(content),
            uncompressed_size=len(content),
        )
        chunk_offset, chunk_length = self._record(chunk)
        index = _message_index(channel_id, [times[s] for s in seqs], offsets)
        index_offset, index_length = self.pos, len(index)
        self._emit(index)
        self.chunk_indexes.append(
            ChunkIndex(
                message_start_time=start_t,
                message_end_time=end_t,
                chunk_start_offset=chunk_offset,
                chunk_length=chunk_length,
                message_index_offsets={channel_id: index_offset},
                message_index_length=index_length,
                compression=chunk.compression,
                compressed_size=len(data),
                uncompressed_size=len(content),
            )
        )

    def finish(self) -> None:
        self._record(DataEnd(data_section_crc=self.crc))
        summary_start = self.pos
        builder = RecordBuilder()
        offsets = []
        groups = [
            (0x03, self.schemas),
            (0x04, self.channels),
            (
                0x0B,
                [
                    Statistics(
                        message_count=sum(self.counts.values()),
                        schema_count=len(self.schemas),
                        channel_count=len(self.channels),
                        attachment_count=len(self.attachment_indexes),
                        metadata_count=len(self.metadata_indexes),
                        chunk_count=len(self.chunk_indexes),
                        message_start_time=self.start_time or 0,
                        message_end_time=self.end_time,
                        channel_message_counts=dict(self.counts),
                    )
                ],
            ),
            (0x08, self.chunk_indexes),
            (0x0A, self.attachment_indexes),
            (0x0D, self.metadata_indexes),
        ]
        for opcode, records in groups:
            if not records:
                continue
            group_start = builder.count
            for r in records:
                r.write(builder)
            offsets.append(SummaryOffset(group_opcode=opcode, group_start=summary_start + group_start, group_length=builder.count - group_start))
        summary_offset_start = summary_start + builder.count
        for o in offsets:
            o.write(builder)
        summary = builder.end()
        footer_prefix = struct.pack("<BQQQ", 0x02, 20, summary_start, summary_offset_start)
        summary_crc = zlib.crc32(footer_prefix, zlib.crc32(summary))
        self.stream.write(summary + footer_prefix + struct.pack("<I", summary_crc) + MCAP_MAGIC)


_MESSAGE_HEADER = struct.Struct("<BQHIQQ")  # opcode, record length, channel id, sequence, log time, publish time


def _message_index(channel_id: int, times: Sequence[int], offsets: Sequence[int]) -> bytes:
    """A MessageIndex record (opcode 0x07) in one struct.pack: the same bytes as mcap's MessageIndex.write
    (tested), without its per-entry Python calls."""
    n = len(times)
    entries = [v for pair in zip(times, offsets) for v in pair]
    return struct.pack(f"<BQHI{2 * n}Q", 0x07, 2 + 4 + 16 * n, channel_id, 16 * n, *entries)


def write_episode(
    path: str | os.PathLike,
    episode: Episode,
    meta: EpisodeMeta,
    *,
    tcot: Sequence[str] | None = None,
    compression: str = "zstd",
    zstd_level: int = 1,  # level 3 saved 0.3-0.8% of a file's bytes for 1.5x the compression time (2026-12-17)
    chunk_size: int = 1 << 20,
    tactile_encoding: str = "float32le",
) -> Path:
    """Write one episode (validated against `meta.obs_spec`) to an MCAP file; return its path.

    `tcot`: one text per step; if None it is rendered from the labels with variants drawn from
    `meta.seed`. `tactile_encoding`: "float32le" (bit-exact) or "float16le" (half the bytes; reads back
    as the float16 rounding). The file appears atomically (written as *.partial, then renamed).
    """
    path = Path(path)
    if tactile_encoding not in TACTILE_ENCODINGS:
        raise ValueError(f"tactile_encoding {tactile_encoding!r} unknown; use one of {sorted(TACTILE_ENCODINGS)}")
    ep = ep_lib.to_numpy(episode)
    steps = ep_lib.validate(ep, meta.obs_spec, where=f"write_episode({path})")
    if tcot is None:
        tcot = render_tcot_episode(ep.labels, np.random.default_rng(meta.seed))
    elif len(tcot) != steps:
        raise EpisodeError(f"write_episode({path}): {len(tcot)} T-CoT texts for {steps} steps")
    times = ep.time_ns.tolist()
    ts = _timestamps(ep.time_ns)
    tmp = path.with_name(path.name + ".partial")
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        with open(tmp, "wb") as f:
            writer = _EpisodeWriter(f, compression, chunk_size, zstd_level)
            writer.metadata(METADATA_NAME, meta.to_strings(steps))
            if meta.scene_mjcf is not None:
                writer.attachment(SCENE_ATTACHMENT, "application/xml", meta.scene_mjcf.encode(), times[0])
            schema_ids: dict[str, int] = {}
            for name, topic in TOPICS.items():
                if topic.schema not in schema_ids:
                    schema_ids[topic.schema] = writer.schema(topic.schema, _dumps(SCHEMAS[topic.schema]).encode())
                writer.topic(name, schema_ids[topic.schema], topic.metadata, _encode_topic(name, ep, ts, tcot, tactile_encoding), times)
            writer.finish()
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return path


# ---------------------------------------------------------------------------------------------------
# Reading


@dataclasses.dataclass
class _Opened:
    path: Path
    stream: Any
    size: int
    summary: Any
    topics: dict[int, str]  # channel id → topic
    footer: Footer


def _scan_for_diagnosis(path: Path, data: bytes) -> tuple[dict[str, int], dict[str, str], int]:
    """Read records linearly as far as they go: message counts per topic, metadata, chunks read."""
    counts: dict[str, int] = {}
    meta: dict[str, str] = {}
    channels: dict[int, str] = {}
    chunks = 0
    try:
        for record in StreamReader(io.BytesIO(data), skip_magic=False, validate_crcs=True).records:
            if isinstance(record, Metadata) and record.name == METADATA_NAME:
                meta = dict(record.metadata)
            elif isinstance(record, Channel):
                channels[record.id] = record.topic
                counts.setdefault(record.topic, 0)
            elif isinstance(record, Message):
                topic = channels.get(record.channel_id, f"channel {record.channel_id}")
                counts[topic] = counts.get(topic, 0) + 1
            elif isinstance(record, Chunk):
                chunks += 1
    except Exception:  # noqa: BLE001 — the scan stops where the damage starts; that is its job
        pass
    return counts, meta, chunks


def _incomplete_report(counts: Mapping[str, int], meta: Mapping[str, str]) -> tuple[str | None, str]:
    """(first incomplete topic, per-topic counts of intact messages) for an error message."""
    expected = int(meta["num_steps"]) if meta.get("num_steps", "").isdigit() else None
    short = [t for t in TOPICS if counts.get(t, 0) != expected] if expected is not None else [t for t in TOPICS if t not in counts]
    suffix = f" of {expected}" if expected is not None else ""
    parts = ", ".join(f"topic {t!r} has {counts.get(t, 0)}{suffix}" for t in TOPICS)
    state = "messages are missing" if short else "every message is intact, only the end of the file is missing"
    return (short[0] if short else None), f"intact before the damage: {parts} ({state})"


def _open(path: Path) -> _Opened:
    if not path.exists():
        raise DatasetError(path, None, "no such file")
    size = path.stat().st_size
    stream = open(path, "rb")
    try:
        head = stream.read(len(MCAP_MAGIC))
        if head != MCAP_MAGIC:
            raise DatasetError(path, None, f"not an MCAP file: starts with {head!r}, expected the MCAP magic {MCAP_MAGIC!r}")
        stream.seek(max(0, size - len(MCAP_MAGIC)))
        tail = stream.read()
        footer_ok = size >= len(MCAP_MAGIC) * 2 + _FOOTER_SIZE and tail == MCAP_MAGIC
        if footer_ok:
            stream.seek(size - len(MCAP_MAGIC) - _FOOTER_SIZE)
            raw = stream.read(_FOOTER_SIZE)
            opcode, length, summary_start, summary_offset_start, summary_crc = struct.unpack("<BQQQI", raw)
            footer_ok = opcode == 0x02 and length == 20 and 0 < summary_start < size
        if not footer_ok:
            stream.seek(0)
            counts, meta, chunks = _scan_for_diagnosis(path, stream.read())
            topic, report = _incomplete_report(counts, meta)
            raise DatasetError(
                path,
                topic,
                f"truncated or damaged MCAP file ({size} bytes): expected it to end with a footer and the MCAP magic "
                f"(the writer was interrupted or the copy is incomplete); {chunks} intact chunks, {report}",
            )
        stream.seek(summary_start)
        summary_bytes = stream.read(size - len(MCAP_MAGIC) - 4 - summary_start)
        computed = zlib.crc32(summary_bytes)
        if summary_crc != 0 and computed != summary_crc:
            stream.seek(0)
            counts, meta, _ = _scan_for_diagnosis(path, stream.read(summary_start))
            raise DatasetError(
                path,
                ", ".join(sorted(counts)) or None,
                f"summary section (chunk and channel index) is corrupt: CRC {computed:#010x}, expected {summary_crc:#010x}",
            )
        stream.seek(0)
        summary = make_reader(stream).get_summary()
    except DatasetError:
        stream.close()
        raise
    except (McapError, struct.error, ValueError, KeyError, OSError) as e:
        stream.close()
        raise DatasetError(path, None, f"unreadable MCAP structure ({type(e).__name__}: {e}); expected an intact, indexed MCAP file") from None
    if summary is None or not summary.chunk_indexes:
        stream.close()
        raise DatasetError(path, None, "MCAP file has no summary/chunk index; expected a chunked, indexed file (re-write it with mcap's Writer defaults)")
    topics = {cid: ch.topic for cid, ch in summary.channels.items()}
    return _Opened(path, stream, size, summary, topics, Footer(summary_start, summary_offset_start, summary_crc))


def _verify_data_crc(f: _Opened) -> None:
    data_end = f.footer.summary_start - _DATA_END_SIZE
    f.stream.seek(data_end)
    raw = f.stream.read(_DATA_END_SIZE)
    opcode, length, expected = struct.unpack("<BQI", raw)
    if opcode != _DATA_END_OPCODE or length != 4:
        raise DatasetError(f.path, None, "no DataEnd record before the summary; expected an intact MCAP data section")
    if expected == 0:
        return  # writer did not compute a data CRC (e.g. a recording from another tool)
    f.stream.seek(0)
    crc, left = 0, data_end
    while left:
        block = f.stream.read(min(left, 16 << 20))
        crc = zlib.crc32(block, crc)
        left -= len(block)
    if crc != expected:
        topic, where = _locate_damage(f, data_end)
        raise DatasetError(f.path, topic, f"data section is corrupt (CRC {crc:#010x}, expected {expected:#010x}): {where}")


def _serialise(record: Any) -> bytes:
    builder = RecordBuilder()
    record.write(builder)
    return builder.end()


def _locate_damage(f: _Opened, data_end: int) -> tuple[str | None, str]:
    """Walk the data section and compare each record with what the (CRC-checked) chunks and summary imply."""
    f.stream.seek(0)
    data = f.stream.read(data_end)
    schema_topics: dict[int, list[str]] = {}
    for ch in f.summary.channels.values():
        schema_topics.setdefault(ch.schema_id, []).append(ch.topic)
    pos, chunk_index = len(MCAP_MAGIC), None
    while pos < data_end:
        if pos + _RECORD_HEADER.size > data_end:
            return None, f"record at byte {pos} is cut short"
        opcode, length = _RECORD_HEADER.unpack_from(data, pos)
        end = pos + _RECORD_HEADER.size + length
        if end > data_end:
            return None, f"record at byte {pos} (opcode {opcode:#04x}) claims {length} bytes, past the data section"
        record = data[pos:end]
        body = _RECORD_HEADER.size + pos
        if opcode == 0x06:
            try:
                chunk = Chunk.read(ReadDataStream(io.BytesIO(data[body:end])))
                content = _decompress(chunk)
            except Exception:  # noqa: BLE001
                return None, f"chunk record at byte {pos} is unreadable"
            chunk_index = {}
            for cid, t, offset in _chunk_index_entries(content):
                chunk_index.setdefault(cid, []).append((t, offset))
        elif opcode == 0x07:
            cid = struct.unpack_from("<H", data, body)[0]
            want = _serialise(MessageIndex(channel_id=cid, records=(chunk_index or {}).get(cid, [])))
            if record != want:
                topic = f.topics.get(cid)
                return topic, f"message-index record at byte {pos} does not match its chunk" + ("" if topic else f" (channel id {cid} unknown)")
        elif opcode == 0x04:
            cid = struct.unpack_from("<H", data, body)[0]
            if cid not in f.summary.channels or record != _serialise(f.summary.channels[cid]):
                return f.topics.get(cid), f"channel record at byte {pos} differs from the summary's"
        elif opcode == 0x03:
            sid = struct.unpack_from("<H", data, body)[0]
            if sid not in f.summary.schemas or record != _serialise(f.summary.schemas[sid]):
                return ", ".join(schema_topics.get(sid, [])) or None, f"schema record at byte {pos} differs from the summary's"
        pos = end
    return None, "the damage is in the header, metadata or attachment record (no topic's records are affected)"


def _chunk_index_entries(content: bytes) -> list[tuple[int, int, int]]:
    """(channel id, log time, offset) of every message record in a chunk, in order."""
    out, pos, end = [], 0, len(content)
    while pos < end:
        opcode, length = _RECORD_HEADER.unpack_from(content, pos)
        if opcode == 0x05:
            cid, _, log_time, _ = _MESSAGE_FIELDS.unpack_from(content, pos + _RECORD_HEADER.size)
            out.append((cid, log_time, pos))
        pos += _RECORD_HEADER.size + length
    return out


def _read_messages(f: _Opened, wanted: set[str], start_ns: int | None, end_ns: int | None) -> dict[str, list[tuple[int, int, bytes]]]:
    out: dict[str, list[tuple[int, int, bytes]]] = {t: [] for t in wanted}
    wanted_ids = {cid for cid, t in f.topics.items() if t in wanted}
    for ci in f.summary.chunk_indexes:
        if start_ns is not None and ci.message_end_time < start_ns:
            continue
        if end_ns is not None and ci.message_start_time >= end_ns:
            continue
        if ci.message_index_offsets and not (set(ci.message_index_offsets) & wanted_ids):
            continue
        chunk_topics = sorted({f.topics.get(c, f"channel {c}") for c in ci.message_index_offsets}) or ["unknown"]
        try:
            f.stream.seek(ci.chunk_start_offset)
            opcode = f.stream.read(1)
            if opcode != b"\x06":
                raise McapError(f"expected a chunk record (opcode 0x06), found {opcode!r}")
            f.stream.seek(ci.chunk_start_offset + 1 + 8)
            chunk = Chunk.read(ReadDataStream(f.stream))
            content = _decompress(chunk)
            if chunk.uncompressed_crc and zlib.crc32(content) != chunk.uncompressed_crc:
                raise McapError(f"chunk CRC {zlib.crc32(content):#010x} != recorded {chunk.uncompressed_crc:#010x}")
            messages = _chunk_messages(content, wanted_ids)
        except Exception as e:  # noqa: BLE001 — zstd/lz4/CRC/struct errors all mean the same: damaged bytes
            raise DatasetError(
                f.path,
                ", ".join(t for t in chunk_topics),
                f"chunk at byte {ci.chunk_start_offset} (log time {ci.message_start_time}..{ci.message_end_time} ns) is corrupt "
                f"({type(e).__name__}: {e}); expected {ci.uncompressed_size} bytes matching the chunk CRC",
            ) from None
        for channel_id, seq, log_time, data in messages:
            if start_ns is not None and log_time < start_ns:
                continue
            if end_ns is not None and log_time >= end_ns:
                continue
            out[f.topics[channel_id]].append((log_time, seq, data))
    for msgs in out.values():
        msgs.sort(key=lambda m: (m[0], m[1]))
    return out


def _decompress(chunk: Chunk) -> bytes:
    if chunk.compression == "zstd":
        return zstandard.ZstdDecompressor().decompress(chunk.data, max_output_size=chunk.uncompressed_size)
    if chunk.compression == "lz4":
        return lz4.frame.decompress(chunk.data)
    if chunk.compression == "":
        return chunk.data
    raise McapError(f"unsupported chunk compression {chunk.compression!r}")


def _chunk_messages(content: bytes, wanted_ids: set[int]) -> list[tuple[int, int, int, bytes]]:
    """(channel id, sequence, log time, payload) of the wanted channels' messages in a chunk's records.

    Other record kinds (schemas, channels a different writer put in the chunk) are skipped.
    """
    out = []
    view = memoryview(content)
    pos, end = 0, len(content)
    unpack_record, unpack_message = _RECORD_HEADER.unpack_from, _MESSAGE_FIELDS.unpack_from
    while pos < end:
        opcode, length = unpack_record(content, pos)
        body = pos + _RECORD_HEADER.size
        if body + length > end:
            raise McapError(f"record at chunk offset {pos} runs past the chunk end")
        if opcode == 0x05:
            channel_id, seq, log_time, _ = unpack_message(content, body)
            if channel_id in wanted_ids:
                out.append((channel_id, seq, log_time, bytes(view[body + _MESSAGE_FIELDS.size : body + length])))
        pos = body + length
    return out


_RECORD_HEADER = struct.Struct("<BQ")
_MESSAGE_FIELDS = struct.Struct("<HIQQ")


def _decode_json(path: Path, topic: str, i: int, raw: bytes) -> dict:
    try:
        value = json.loads(raw)
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise DatasetError(path, topic, f"message {i} is not valid JSON ({e}); expected a {TOPICS[topic].schema} object") from None
    if not isinstance(value, dict):
        raise DatasetError(path, topic, f"message {i} is a JSON {type(value).__name__}, expected a {TOPICS[topic].schema} object")
    return value


def _need(path: Path, topic: str, i: int, msg: dict, key: str) -> Any:
    if key not in msg:
        raise DatasetError(path, topic, f"message {i} lacks field {key!r}; expected the {TOPICS[topic].schema} schema (docs/DATASET.md)")
    return msg[key]


def _decode_topic(path: Path, topic: str, msgs: list[dict], spec: ObsSpec) -> dict[str, np.ndarray]:
    n = len(msgs)
    need = lambda i, k: _need(path, topic, i, msgs[i], k)  # noqa: E731
    if topic in CAMERA_TOPICS:
        h, w = spec.image_hw
        out = np.empty((n, h, w, 3), np.uint8)
        for i in range(n):
            got = (need(i, "height"), need(i, "width"), need(i, "encoding"))
            if got != (h, w, "rgb8"):
                raise DatasetError(path, topic, f"message {i}: image is {got[0]}x{got[1]} {got[2]}, expected {h}x{w} rgb8 (obs_spec {spec})")
            step = need(i, "step")
            raw = np.frombuffer(base64.b64decode(need(i, "data")), np.uint8)
            if step < w * 3 or raw.size != step * h:
                raise DatasetError(path, topic, f"message {i}: {raw.size} data bytes with step {step}, expected {h} rows of >= {w * 3} bytes")
            out[i] = raw.reshape(h, step)[:, : w * 3].reshape(h, w, 3)
        return {"image": out}
    if topic in TACTILE_TOPICS:
        h, w = spec.tactile_hw
        c = len(TACTILE_CHANNELS)
        out = np.empty((n, h, w, c), np.float32)
        for i in range(n):
            got = (need(i, "height"), need(i, "width"), tuple(need(i, "channels")), need(i, "encoding"), msgs[i].get("layout", "HWC"))
            if got[:3] != (h, w, TACTILE_CHANNELS) or got[3] not in TACTILE_ENCODINGS or got[4] != "HWC":
                raise DatasetError(
                    path, topic, f"message {i}: field is {got[0]}x{got[1]} channels {list(got[2])} {got[3]} {got[4]}, "
                    f"expected {h}x{w} channels {list(TACTILE_CHANNELS)} {' or '.join(TACTILE_ENCODINGS)} HWC (obs_spec {spec})"
                )
            dtype = np.dtype(TACTILE_ENCODINGS[got[3]])
            raw = base64.b64decode(need(i, "data"))
            if len(raw) != h * w * c * dtype.itemsize:
                raise DatasetError(path, topic, f"message {i}: {len(raw)} data bytes, expected {h}*{w}*{c}*{dtype.itemsize} = "
                                   f"{h * w * c * dtype.itemsize} for {got[3]}")
            out[i] = np.frombuffer(raw, dtype).reshape(h, w, c)
        return {"field": out}

    def floats(key: str, width: int) -> np.ndarray:
        rows = [need(i, key) for i in range(n)]
        bad = next((i for i, r in enumerate(rows) if not isinstance(r, list) or len(r) != width), None)
        if bad is not None:
            raise DatasetError(path, topic, f"message {bad}: {key!r} is {rows[bad]!r}, expected a list of {width} numbers")
        return np.array(rows, dtype=np.float64).astype(np.float32).reshape(n, width)

    def column(key: str, dtype: Any) -> np.ndarray:
        return np.array([need(i, key) for i in range(n)], dtype=dtype).reshape(n)

    if topic == "/joint_states":
        return {"proprio": np.concatenate([floats("position", 8), floats("velocity", 8)], axis=1)}
    if topic == "/action":
        return {"action": floats("position", 8)}
    if topic == "/labels":
        vis = [need(i, "visible") for i in range(n)]
        if any(not isinstance(v, list) or len(v) != len(CAMERAS) or not all(isinstance(b, bool) for b in v) for v in vis):
            bad = next(i for i, v in enumerate(vis) if not isinstance(v, list) or len(v) != len(CAMERAS))
            raise DatasetError(path, topic, f"message {bad}: 'visible' is {vis[bad]!r}, expected {len(CAMERAS)} booleans")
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
        return {"perturbation": np.stack([obj, hand], axis=1), "perturbed": column("perturbed", bool), "recovery": column("recovery", bool)}
    if topic == TCOT_TOPIC:
        return {"text": np.array([str(need(i, "message")) for i in range(n)], dtype=object)}
    raise KeyError(topic)


def _int8_column(path: Path, topic: str, key: str, values: list) -> np.ndarray:
    bad = next((i for i, v in enumerate(values) if not isinstance(v, int) or isinstance(v, bool) or not -128 <= v < 128), None)
    if bad is not None:
        raise DatasetError(path, topic, f"message {bad}: {key!r} is {values[bad]!r}, expected a small integer index")
    return np.array(values, dtype=np.int8)


def read_meta(path: str | os.PathLike) -> EpisodeMeta:
    """The episode metadata (and scene MJCF) of a file, without reading messages."""
    f = _open(Path(path))
    try:
        return _meta(f)[0]
    finally:
        f.stream.close()


def _meta(f: _Opened) -> tuple[EpisodeMeta, dict[str, str]]:
    """(parsed metadata, the raw string map) of an opened file."""
    reader = make_reader(f.stream)
    try:
        records = [m for m in reader.iter_metadata() if m.name == METADATA_NAME]
        scene = None
        for a in reader.iter_attachments():
            if a.name == SCENE_ATTACHMENT:
                scene = a.data.decode()
    except (McapError, struct.error, ValueError, UnicodeDecodeError) as e:
        raise DatasetError(f.path, None, f"metadata or attachment record unreadable ({type(e).__name__}: {e})") from None
    if not records:
        raise DatasetError(f.path, None, f"no {METADATA_NAME!r} metadata record; expected the episode metadata (docs/DATASET.md)")
    raw = dict(records[0].metadata)
    try:
        return EpisodeMeta.from_strings(raw, scene_mjcf=scene, where=str(f.path)), raw
    except EpisodeError as e:
        raise DatasetError(f.path, None, str(e)) from None


def read_topics(
    path: str | os.PathLike,
    topics: Iterable[str] | None = None,
    start_ns: int | None = None,
    end_ns: int | None = None,
    spec: ObsSpec | None = None,
    verify: bool | None = None,
) -> tuple[dict[str, dict[str, np.ndarray]], EpisodeMeta]:
    """Decode topics into arrays: {topic: {"time_ns": [n], <field>: [n, ...]}} for log times in [start_ns, end_ns).

    `spec` (default: the file's own obs_spec) is what images/tactile must match. `verify` checks the whole
    data-section CRC (default: only when reading every array topic without a time window).
    """
    path = Path(path)
    f = _open(path)
    try:
        meta, raw_meta = _meta(f)
        spec = meta.obs_spec if spec is None else spec
        if spec != meta.obs_spec:
            raise DatasetError(path, None, f"file was recorded with {meta.obs_spec}, expected {spec}")
        wanted = list(TOPICS) if topics is None else list(dict.fromkeys(topics))
        unknown = [t for t in wanted if t not in TOPICS]
        if unknown:
            raise DatasetError(path, unknown[0], f"not a topic of this layout; known topics: {list(TOPICS)}")
        present = set(f.topics.values())
        missing = [t for t in wanted if t not in present]
        if missing:
            raise DatasetError(path, missing[0], f"topic missing from the file; expected topics {list(TOPICS)}, file has {sorted(present)}")
        full = set(ARRAY_TOPICS) <= set(wanted) and start_ns is None and end_ns is None
        raw = _read_messages(f, set(wanted), start_ns, end_ns)
        if verify or (verify is None and full):
            _verify_data_crc(f)
    finally:
        f.stream.close()
    out: dict[str, dict[str, np.ndarray]] = {}
    for topic in wanted:
        msgs = raw[topic]
        decoded = _decode_topic(path, topic, [_decode_json(path, topic, i, m[2]) for i, m in enumerate(msgs)], spec)
        decoded["time_ns"] = np.array([m[0] for m in msgs], dtype=np.int64)
        out[topic] = decoded
        expected = raw_meta.get("num_steps", "")
        if start_ns is None and end_ns is None and expected.isdigit() and len(msgs) != int(expected):
            raise DatasetError(path, topic, f"{len(msgs)} messages, expected {expected} (one per step, metadata num_steps)")
    return out, meta


def read_episode(
    path: str | os.PathLike,
    topics: Iterable[str] | None = None,
    start_ns: int | None = None,
    end_ns: int | None = None,
    spec: ObsSpec | None = None,
    verify: bool | None = None,
) -> tuple[Episode, EpisodeMeta]:
    """Read an episode back into exactly the arrays that were written (all topics by default).

    With a topic subset, fields whose topics were not all read are None (images need both camera
    topics, tactile both pads); `time_ns` is always filled. Time window: log times in [start_ns, end_ns).
    """
    path = Path(path)
    wanted = [t for t in (list(TOPICS) if topics is None else topics) if t != TCOT_TOPIC]
    if not wanted:
        raise DatasetError(path, TCOT_TOPIC, "no array topics requested; use read_tcot for the text")
    decoded, meta = read_topics(path, wanted, start_ns, end_ns, spec, verify)
    ref_topic = wanted[0]
    time_ns = decoded[ref_topic]["time_ns"]
    for topic in wanted[1:]:
        other = decoded[topic]["time_ns"]
        if other.shape != time_ns.shape or not np.array_equal(other, time_ns):
            raise DatasetError(
                path, topic,
                f"{other.size} messages at times not matching {ref_topic!r} ({time_ns.size} messages); expected one message "
                "per control step on every topic, stamped with the step time",
            )
    if time_ns.size == 0:
        raise DatasetError(path, ref_topic, f"no messages in the time window [{start_ns}, {end_ns}) ns")
    fields: dict[str, Any] = {"time_ns": time_ns}
    for topic in wanted:
        d = decoded[topic]
        if topic in CAMERA_TOPICS or topic in TACTILE_TOPICS:
            continue
        fields.update({k: v for k, v in d.items() if k != "time_ns"})
    if all(t in wanted for t in CAMERA_TOPICS):
        fields["images"] = np.stack([decoded[t]["image"] for t in CAMERA_TOPICS], axis=1)
    if all(t in wanted for t in TACTILE_TOPICS):
        fields["tactile"] = np.stack([decoded[t]["field"] for t in TACTILE_TOPICS], axis=1)
    episode = ep_lib.from_flat(fields)
    try:
        ep_lib.validate(episode, meta.obs_spec, partial=True, where="decoded episode")
    except EpisodeError as e:
        field = str(e).split("'")[1] if "'" in str(e) else ""
        topic = next(iter(FIELD_TOPICS.get(field, [])), None)
        raise DatasetError(path, topic, str(e)) from None
    return episode, meta


def read_tcot(path: str | os.PathLike, start_ns: int | None = None, end_ns: int | None = None) -> tuple[np.ndarray, list[str]]:
    """(time_ns [n], texts) of the /tcot topic."""
    decoded, _ = read_topics(path, [TCOT_TOPIC], start_ns, end_ns)
    return decoded[TCOT_TOPIC]["time_ns"], list(decoded[TCOT_TOPIC]["text"])


def describe(path: str | os.PathLike) -> dict[str, Any]:
    """Summary of a file from its index (no message decoding): topics with counts, time range, metadata."""
    path = Path(path)
    f = _open(path)
    try:
        meta, raw_meta = _meta(f)
        stats = f.summary.statistics
        schema_of = {cid: f.summary.schemas[ch.schema_id].name if ch.schema_id else "" for cid, ch in f.summary.channels.items()}
        topics = {
            f.topics[cid]: {"messages": int(stats.channel_message_counts.get(cid, 0)) if stats else None, "schema": schema_of[cid]}
            for cid in sorted(f.topics)
        }
        return {
            "path": str(path),
            "bytes": f.size,
            "chunks": len(f.summary.chunk_indexes),
            "start_ns": int(stats.message_start_time) if stats else None,
            "end_ns": int(stats.message_end_time) if stats else None,
            "topics": topics,
            "metadata": raw_meta,
            "attachments": [a.name for a in f.summary.attachment_indexes],
            "meta": meta,
        }
    finally:
        f.stream.close()


# ---------------------------------------------------------------------------------------------------
# Datasets: a directory of episode files plus index.json


@dataclasses.dataclass(frozen=True)
class DatasetEntry:
    file: str  # relative to the dataset directory
    task: str
    num_steps: int
    duration_ns: int
    success: bool
    expert_success: bool
    perturbation_profile: str
    seed: int
    bytes: int


def _entry(directory: Path, path: Path) -> DatasetEntry:
    info = describe(path)
    meta: EpisodeMeta = info["meta"]
    return DatasetEntry(
        file=str(path.relative_to(directory)),
        task=meta.task,
        num_steps=int(info["metadata"].get("num_steps", 0)),
        duration_ns=int(info["end_ns"] - info["start_ns"]) if info["start_ns"] is not None else 0,
        success=meta.success,
        expert_success=meta.expert_success,
        perturbation_profile=meta.perturbation_profile,
        seed=meta.seed,
        bytes=info["bytes"],
    )


def _write_index(directory: Path, entries: Sequence[DatasetEntry]) -> None:
    tmp = directory / (INDEX_FILE + ".partial")
    tmp.write_text(json.dumps({"format": INDEX_FORMAT, "episodes": [dataclasses.asdict(e) for e in entries]}, indent=1))
    os.replace(tmp, directory / INDEX_FILE)


def _load_index(directory: Path) -> list[DatasetEntry]:
    path = directory / INDEX_FILE
    try:
        data = json.loads(path.read_text())
        if data.get("format") != INDEX_FORMAT:
            raise DatasetError(path, None, f"index format {data.get('format')!r}, expected {INDEX_FORMAT!r}")
        return [DatasetEntry(**e) for e in data["episodes"]]
    except (json.JSONDecodeError, KeyError, TypeError) as e:
        raise DatasetError(path, None, f"unreadable dataset index ({e}); rebuild it with Dataset.reindex(directory)") from None


_WRITER_ENV = {"JAX_PLATFORMS": "cpu", "XLA_PYTHON_CLIENT_PREALLOCATE": "false"}


def writer_pool(workers: int) -> Any:
    """A process pool for `write_episodes(executor=...)`; spawned, not forked (the parent may hold JAX's threads).

    Its processes are started with JAX_PLATFORMS=cpu: they only encode numpy arrays, but their imports pull in
    jax, and a JAX process on a GPU host preallocates 75% of the GPU's memory at its first array. Twelve
    writers beside the synthesis program on one H200 ran out of memory (2026-12-17). The parent's own JAX is
    already initialised and keeps its device."""
    import concurrent.futures
    import multiprocessing

    class CpuOnlyWriterPool(concurrent.futures.ProcessPoolExecutor):
        def submit(self, *args, **kwargs):  # workers are spawned inside submit: give them the CPU-only env
            saved = {k: os.environ.get(k) for k in _WRITER_ENV}
            os.environ.update(_WRITER_ENV)
            try:
                return super().submit(*args, **kwargs)
            finally:
                for k, v in saved.items():
                    if v is None:
                        os.environ.pop(k, None)
                    else:
                        os.environ[k] = v

    return CpuOnlyWriterPool(workers, mp_context=multiprocessing.get_context("spawn"))


def _write_one(job: tuple) -> str:
    """A pool job: the episode comes as arrays or as a `shared_batch.SharedEpisode` to read in place."""
    path, episode, meta, tcot, compression, tactile_encoding = job
    if isinstance(episode, SharedEpisode):
        episode = episode.load()
    return str(write_episode(path, episode, meta, tcot=tcot, compression=compression, tactile_encoding=tactile_encoding))


def _write_one_with_stats(job: tuple) -> tuple[str, dict]:
    """A pool job that writes the episode and returns (path, {field: RunningStats}) of the fields `job[6]`
    names, computed from the arrays in hand: the tactile statistics cover every gel pixel (about 14 ms per
    180-step episode on one core), too much for the parent to do for every episode at synthesis rates."""
    from unitac_jax.data.normstats import field_running_stats

    path, episode, meta, tcot, compression, tactile_encoding, stats_fields = job
    if isinstance(episode, SharedEpisode):
        episode = episode.load()
    stats = {name: field_running_stats(episode, name) for name in stats_fields}
    return str(write_episode(path, episode, meta, tcot=tcot, compression=compression,
                             tactile_encoding=tactile_encoding)), stats


def write_episodes(
    directory: str | os.PathLike,
    batch: EpisodeBatch | Sequence[Episode],
    metas: Sequence[EpisodeMeta],
    *,
    tcot: Sequence[Sequence[str]] | None = None,
    compression: str = "zstd",
    executor: Any = None,
    tactile_encoding: str = "float32le",
) -> list[Path]:
    """Write each episode of a (padded) batch to its own file `episode_NNNNNN.mcap` and update index.json.

    Numbering continues after the episodes already in the directory's index. Encoding and compression
    are CPU-bound Python, one core per file: pass `executor` (e.g. `writer_pool(n)`, kept open across
    batches, since each spawned worker pays a few seconds of imports once) to write files in parallel.
    """
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    episodes = ep_lib.unstack_episodes(batch) if isinstance(batch, EpisodeBatch) else [ep_lib.to_numpy(e) for e in batch]
    if len(metas) != len(episodes):
        raise EpisodeError(f"write_episodes: {len(episodes)} episodes but {len(metas)} metadata entries")
    if tcot is not None and len(tcot) != len(episodes):
        raise EpisodeError(f"write_episodes: {len(episodes)} episodes but {len(tcot)} T-CoT text lists")
    entries = _load_index(directory) if (directory / INDEX_FILE).exists() else []
    numbers = [int(Path(e.file).stem.split("_")[-1]) for e in entries if Path(e.file).stem.split("_")[-1].isdigit()]
    start = 1 + max(numbers, default=-1)
    jobs = [
        (directory / EPISODE_FILE.format(start + i), episode, meta, None if tcot is None else tcot[i], compression, tactile_encoding)
        for i, (episode, meta) in enumerate(zip(episodes, metas))
    ]
    if executor is not None:
        paths = [Path(p) for p in executor.map(_write_one, jobs)]
    else:
        paths = [Path(_write_one(job)) for job in jobs]
    entries += [_entry(directory, p) for p in paths]
    _write_index(directory, entries)
    return paths


def prune_to_tasks(directory: str | os.PathLike, tasks: set[str] | frozenset[str]) -> int:
    """Keep only the indexed episode files of `tasks` in a dataset directory: delete every other `*.mcap`
    (those of other tasks, and files an interrupted `write_episodes` left unindexed) and rewrite the index.
    Returns the number of files removed."""
    directory = Path(directory)
    if not directory.is_dir():
        return 0
    index = directory / INDEX_FILE
    keep = [e for e in (_load_index(directory) if index.exists() else []) if e.task in tasks]
    listed = {e.file for e in keep}
    removed = 0
    for path in directory.glob("*.mcap"):
        if str(path.relative_to(directory)) not in listed:
            path.unlink()
            removed += 1
    if keep:
        _write_index(directory, keep)
    elif index.exists():
        index.unlink()
    return removed


class Dataset:
    """A directory of episode files; lists them from index.json (or by scanning, if there is none)."""

    def __init__(self, directory: str | os.PathLike):
        self.directory = Path(directory)
        if not self.directory.is_dir():
            raise DatasetError(self.directory, None, "dataset directory does not exist")
        if (self.directory / INDEX_FILE).exists():
            self.entries = _load_index(self.directory)
            for e in self.entries:
                if not (self.directory / e.file).exists():
                    raise DatasetError(self.directory / e.file, None, f"listed in {INDEX_FILE} but missing; rebuild with Dataset.reindex")
        else:
            self.entries = [_entry(self.directory, p) for p in sorted(self.directory.glob("*.mcap"))]

    @staticmethod
    def reindex(directory: str | os.PathLike) -> "Dataset":
        directory = Path(directory)
        _write_index(directory, [_entry(directory, p) for p in sorted(directory.glob("*.mcap"))])
        return Dataset(directory)

    def __len__(self) -> int:
        return len(self.entries)

    def path(self, i: int) -> Path:
        return self.directory / self.entries[i].file

    @property
    def paths(self) -> list[Path]:
        return [self.path(i) for i in range(len(self))]

    @property
    def total_steps(self) -> int:
        return sum(e.num_steps for e in self.entries)

    def __getitem__(self, i: int) -> tuple[Episode, EpisodeMeta]:
        return read_episode(self.path(i))

    def read(self, i: int, **kwargs: Any) -> tuple[Episode, EpisodeMeta]:
        return read_episode(self.path(i), **kwargs)

    def iter_episodes(self, **kwargs: Any) -> Iterator[tuple[Episode, EpisodeMeta]]:
        for i in range(len(self)):
            yield self.read(i, **kwargs)

    def select(self, predicate: Callable[[DatasetEntry], bool]) -> list[int]:
        return [i for i, e in enumerate(self.entries) if predicate(e)]
