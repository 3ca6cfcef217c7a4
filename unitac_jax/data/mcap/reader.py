"""MCAP file → episode: by topic and time window, the metadata alone, an index-only description, a full check."""

from __future__ import annotations

import os
import struct
from pathlib import Path
from typing import Any, Iterable

import numpy as np
from mcap.exceptions import McapError
from mcap.reader import make_reader

from unitac_jax.data import episode as ep_lib
from unitac_jax.data.episode import Episode, EpisodeError, EpisodeMeta
from unitac_jax.data.mcap.container import Opened, open_file, read_chunk, read_messages, verify_data_crc
from unitac_jax.data.mcap.decode import decode_json, decode_topic
from unitac_jax.data.mcap.layout import METADATA_NAME, SCENE_ATTACHMENT, DatasetError
from unitac_jax.data.mcap.schemas import ARRAY_TOPICS, CAMERA_TOPICS, FIELD_TOPICS, TACTILE_TOPICS, TCOT_TOPIC, TOPICS
from unitac_jax.schema import ObsSpec


def read_meta(path: str | os.PathLike) -> EpisodeMeta:
    """The episode metadata (and scene MJCF) of a file, without reading messages."""
    f = open_file(Path(path))
    try:
        return _meta(f)[0]
    finally:
        f.stream.close()


def _meta(f: Opened) -> tuple[EpisodeMeta, dict[str, str]]:
    """(parsed metadata, the raw string map) of an opened file."""
    reader = make_reader(f.stream)
    try:
        records = [m for m in reader.iter_metadata() if m.name == METADATA_NAME]
        scene = None
        for a in reader.iter_attachments():
            if a.name == SCENE_ATTACHMENT:
                scene = a.data.decode()
    except (McapError, struct.error, ValueError, UnicodeDecodeError) as e:
        raise DatasetError(
            f.path, None, f"metadata or attachment record unreadable ({type(e).__name__}: {e})"
        ) from None
    if not records:
        raise DatasetError(
            f.path, None, f"no {METADATA_NAME!r} metadata record; expected the episode metadata (docs/DATASET.md)"
        )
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
    f = open_file(path)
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
            raise DatasetError(
                path,
                missing[0],
                f"topic missing from the file; expected topics {list(TOPICS)}, file has {sorted(present)}",
            )
        full = set(ARRAY_TOPICS) <= set(wanted) and start_ns is None and end_ns is None
        raw = read_messages(f, set(wanted), start_ns, end_ns)
        if verify or (verify is None and full):
            verify_data_crc(f)
    finally:
        f.stream.close()
    out: dict[str, dict[str, np.ndarray]] = {}
    for topic in wanted:
        msgs = raw[topic]
        decoded = decode_topic(path, topic, [decode_json(path, topic, i, m[2]) for i, m in enumerate(msgs)], spec)
        decoded["time_ns"] = np.array([m[0] for m in msgs], dtype=np.int64)
        out[topic] = decoded
        expected = raw_meta.get("num_steps", "")
        if start_ns is None and end_ns is None and expected.isdigit() and len(msgs) != int(expected):
            raise DatasetError(
                path, topic, f"{len(msgs)} messages, expected {expected} (one per step, metadata num_steps)"
            )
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
                path,
                topic,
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


def read_tcot(
    path: str | os.PathLike, start_ns: int | None = None, end_ns: int | None = None
) -> tuple[np.ndarray, list[str]]:
    """(time_ns [n], texts) of the /tcot topic."""
    decoded, _ = read_topics(path, [TCOT_TOPIC], start_ns, end_ns)
    return decoded[TCOT_TOPIC]["time_ns"], list(decoded[TCOT_TOPIC]["text"])


def describe(path: str | os.PathLike) -> dict[str, Any]:
    """Summary of a file from its index (no message decoding): topics with counts, time range, metadata."""
    path = Path(path)
    f = open_file(path)
    try:
        meta, raw_meta = _meta(f)
        stats = f.summary.statistics
        schema_of = {
            cid: f.summary.schemas[ch.schema_id].name if ch.schema_id else "" for cid, ch in f.summary.channels.items()
        }
        topics = {
            f.topics[cid]: {
                "messages": int(stats.channel_message_counts.get(cid, 0)) if stats else None,
                "schema": schema_of[cid],
            }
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


def verify(path: str | os.PathLike) -> int:
    """Check a whole file without decoding a message: its structure and summary CRC, every chunk against its
    CRC, the data-section CRC, and its episode metadata; return the number of chunks.

    A summary reads only the index and some topics, so damage in the other topics' chunks goes unseen
    until something checks them all. Raises DatasetError naming the file and the damaged chunk's topics.
    """
    f = open_file(Path(path))
    try:
        _meta(f)
        for ci in f.summary.chunk_indexes:
            read_chunk(f, ci, set())
        verify_data_crc(f)
        return len(f.summary.chunk_indexes)
    finally:
        f.stream.close()
