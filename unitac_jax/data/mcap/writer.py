"""Episode → MCAP file: a lean record writer for whole topics at a time, and `write_episode`."""

from __future__ import annotations

import os
import struct
import zlib
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

import lz4.frame
import numpy as np
import zstandard
from mcap.data_stream import RecordBuilder
from mcap.records import (
    Attachment,
    AttachmentIndex,
    Channel,
    Chunk,
    ChunkIndex,
    DataEnd,
    Header,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)

from unitac_jax import __version__
from unitac_jax.data import episode as ep_lib
from unitac_jax.data.episode import Episode, EpisodeError, EpisodeMeta
from unitac_jax.data.mcap.encode import dumps, encode_topic, timestamps
from unitac_jax.data.mcap.layout import MCAP_MAGIC, MESSAGE_HEADER, METADATA_NAME, SCENE_ATTACHMENT, TACTILE_ENCODINGS
from unitac_jax.data.mcap.schemas import SCHEMAS, TOPICS
from unitac_jax.data.tcot import render_tcot_episode


class EpisodeWriter:
    """A lean MCAP writer for whole topics at a time (spec-conformant: chunked, indexed, CRCs everywhere).

    Message records of a chunk are built with one struct.pack each and joined once (cheaper per message than
    mcap's Writer, whose per-record Python calls dominate); records other than messages are serialised by mcap's own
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
        offset, length = self._record(
            Attachment(create_time=0, log_time=log_time, name=name, media_type=media_type, data=data)
        )
        self.attachment_indexes.append(
            AttachmentIndex(
                offset=offset,
                length=length,
                log_time=log_time,
                create_time=0,
                data_size=len(data),
                name=name,
                media_type=media_type,
            )
        )

    def schema(self, name: str, data: bytes) -> int:
        schema = Schema(id=len(self.schemas) + 1, name=name, encoding="jsonschema", data=data)
        self.schemas.append(schema)
        self._record(schema)
        return schema.id

    def topic(
        self, topic: str, schema_id: int, metadata: Mapping[str, str], payloads: Iterable[bytes], times: Sequence[int]
    ) -> None:
        channel = Channel(
            id=len(self.channels) + 1,
            topic=topic,
            message_encoding="json",
            metadata=dict(metadata),
            schema_id=schema_id,
        )
        self.channels.append(channel)
        self._record(channel)
        pending: list[bytes] = []
        seqs: list[int] = []
        size = 0
        for seq, payload in enumerate(payloads):
            pending.append(payload)
            seqs.append(seq)
            size += len(payload) + MESSAGE_HEADER.size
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
        pack = MESSAGE_HEADER.pack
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
        index = message_index_record(channel_id, [times[s] for s in seqs], offsets)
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
            offsets.append(
                SummaryOffset(
                    group_opcode=opcode,
                    group_start=summary_start + group_start,
                    group_length=builder.count - group_start,
                )
            )
        summary_offset_start = summary_start + builder.count
        for o in offsets:
            o.write(builder)
        summary = builder.end()
        footer_prefix = struct.pack("<BQQQ", 0x02, 20, summary_start, summary_offset_start)
        summary_crc = zlib.crc32(footer_prefix, zlib.crc32(summary))
        self.stream.write(summary + footer_prefix + struct.pack("<I", summary_crc) + MCAP_MAGIC)


def message_index_record(channel_id: int, times: Sequence[int], offsets: Sequence[int]) -> bytes:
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
    zstd_level: int = 1,  # higher levels save little on base64 payloads for much more compression time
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
    ts = timestamps(ep.time_ns)
    tmp = path.with_name(path.name + ".partial")
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        with open(tmp, "wb") as f:
            writer = EpisodeWriter(f, compression, chunk_size, zstd_level)
            writer.metadata(METADATA_NAME, meta.to_strings(steps))
            if meta.scene_mjcf is not None:
                writer.attachment(SCENE_ATTACHMENT, "application/xml", meta.scene_mjcf.encode(), times[0])
            schema_ids: dict[str, int] = {}
            for name, topic in TOPICS.items():
                if topic.schema not in schema_ids:
                    schema_ids[topic.schema] = writer.schema(topic.schema, dumps(SCHEMAS[topic.schema]).encode())
                writer.topic(
                    name,
                    schema_ids[topic.schema],
                    topic.metadata,
                    encode_topic(name, ep, ts, tcot, tactile_encoding),
                    times,
                )
            writer.finish()
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return path
