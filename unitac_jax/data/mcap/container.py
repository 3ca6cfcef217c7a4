"""Opening an episode file: the footer, the summary and its CRC, each chunk decompressed and CRC-checked, the
data-section CRC; where the damage is when a check fails (the file, the topic, the record)."""

from __future__ import annotations

import dataclasses
import io
import struct
import zlib
from pathlib import Path
from typing import Any, Mapping

import lz4.frame
import zstandard
from mcap.data_stream import ReadDataStream, RecordBuilder
from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.records import Channel, Chunk, ChunkIndex, Footer, Message, MessageIndex, Metadata
from mcap.stream_reader import StreamReader, breakup_chunk

from unitac_jax.data.mcap.layout import (
    DATA_END_OPCODE,
    DATA_END_SIZE,
    FOOTER_SIZE,
    MCAP_MAGIC,
    MESSAGE_FIELDS,
    METADATA_NAME,
    RECORD_HEADER,
    DatasetError,
)
from unitac_jax.data.mcap.schemas import TOPICS


@dataclasses.dataclass(frozen=True)
class Opened:
    """An episode file whose footer and summary passed their checks; the caller closes `stream`."""

    path: Path
    stream: Any
    size: int
    summary: Any
    topics: dict[int, str]  # channel id → topic
    footer: Footer


def _scan_for_diagnosis(path: Path, data: bytes) -> tuple[dict[str, int], dict[str, str], int]:
    """Read records linearly as far as they go: message counts per topic, metadata, intact chunks.

    Chunks are taken apart here rather than by the stream reader, so that each one that is whole and
    matches its CRC is counted."""
    counts: dict[str, int] = {}
    meta: dict[str, str] = {}
    channels: dict[int, str] = {}
    chunks = 0

    def take(record: Any) -> None:
        if isinstance(record, Metadata) and record.name == METADATA_NAME:
            meta.update(record.metadata)
        elif isinstance(record, Channel):
            channels[record.id] = record.topic
            counts.setdefault(record.topic, 0)
        elif isinstance(record, Message):
            topic = channels.get(record.channel_id, f"channel {record.channel_id}")
            counts[topic] = counts.get(topic, 0) + 1

    try:
        for record in StreamReader(io.BytesIO(data), skip_magic=False, emit_chunks=True, validate_crcs=True).records:
            if isinstance(record, Chunk):
                inner = breakup_chunk(record, validate_crc=True)  # raises on a CRC mismatch
                chunks += 1
                for r in inner:
                    take(r)
            else:
                take(record)
    except Exception:  # noqa: BLE001 — the scan stops where the damage starts; that is its job
        pass
    return counts, meta, chunks


def _incomplete_report(counts: Mapping[str, int], meta: Mapping[str, str]) -> tuple[str | None, str]:
    """(first incomplete topic, per-topic counts of intact messages) for an error message."""
    expected = int(meta["num_steps"]) if meta.get("num_steps", "").isdigit() else None
    short = (
        [t for t in TOPICS if counts.get(t, 0) != expected]
        if expected is not None
        else [t for t in TOPICS if t not in counts]
    )
    suffix = f" of {expected}" if expected is not None else ""
    parts = ", ".join(f"topic {t!r} has {counts.get(t, 0)}{suffix}" for t in TOPICS)
    state = "messages are missing" if short else "every message is intact, only the end of the file is missing"
    return (short[0] if short else None), f"intact before the damage: {parts} ({state})"


def open_file(path: Path) -> Opened:
    if not path.exists():
        raise DatasetError(path, None, "no such file")
    size = path.stat().st_size
    stream = open(path, "rb")
    try:
        head = stream.read(len(MCAP_MAGIC))
        if head != MCAP_MAGIC:
            raise DatasetError(
                path, None, f"not an MCAP file: starts with {head!r}, expected the MCAP magic {MCAP_MAGIC!r}"
            )
        stream.seek(max(0, size - len(MCAP_MAGIC)))
        tail = stream.read()
        footer_ok = size >= len(MCAP_MAGIC) * 2 + FOOTER_SIZE and tail == MCAP_MAGIC
        if footer_ok:
            stream.seek(size - len(MCAP_MAGIC) - FOOTER_SIZE)
            raw = stream.read(FOOTER_SIZE)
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
        raise DatasetError(
            path, None, f"unreadable MCAP structure ({type(e).__name__}: {e}); expected an intact, indexed MCAP file"
        ) from None
    if summary is None or not summary.chunk_indexes:
        stream.close()
        raise DatasetError(
            path,
            None,
            "MCAP file has no summary/chunk index; expected a chunked, indexed file (re-write it with mcap's Writer defaults)",
        )
    topics = {cid: ch.topic for cid, ch in summary.channels.items()}
    return Opened(path, stream, size, summary, topics, Footer(summary_start, summary_offset_start, summary_crc))


def verify_data_crc(f: Opened) -> None:
    data_end = f.footer.summary_start - DATA_END_SIZE
    f.stream.seek(data_end)
    raw = f.stream.read(DATA_END_SIZE)
    opcode, length, expected = struct.unpack("<BQI", raw)
    if opcode != DATA_END_OPCODE or length != 4:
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
        raise DatasetError(
            f.path, topic, f"data section is corrupt (CRC {crc:#010x}, expected {expected:#010x}): {where}"
        )


def _serialise(record: Any) -> bytes:
    builder = RecordBuilder()
    record.write(builder)
    return builder.end()


def _locate_damage(f: Opened, data_end: int) -> tuple[str | None, str]:
    """Walk the data section and compare each record with what the (CRC-checked) chunks and summary imply."""
    f.stream.seek(0)
    data = f.stream.read(data_end)
    schema_topics: dict[int, list[str]] = {}
    for ch in f.summary.channels.values():
        schema_topics.setdefault(ch.schema_id, []).append(ch.topic)
    pos, chunk_index = len(MCAP_MAGIC), None
    while pos < data_end:
        if pos + RECORD_HEADER.size > data_end:
            return None, f"record at byte {pos} is cut short"
        opcode, length = RECORD_HEADER.unpack_from(data, pos)
        end = pos + RECORD_HEADER.size + length
        if end > data_end:
            return None, f"record at byte {pos} (opcode {opcode:#04x}) claims {length} bytes, past the data section"
        record = data[pos:end]
        body = RECORD_HEADER.size + pos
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
                return topic, f"message-index record at byte {pos} does not match its chunk" + (
                    "" if topic else f" (channel id {cid} unknown)"
                )
        elif opcode == 0x04:
            cid = struct.unpack_from("<H", data, body)[0]
            if cid not in f.summary.channels or record != _serialise(f.summary.channels[cid]):
                return f.topics.get(cid), f"channel record at byte {pos} differs from the summary's"
        elif opcode == 0x03:
            sid = struct.unpack_from("<H", data, body)[0]
            if sid not in f.summary.schemas or record != _serialise(f.summary.schemas[sid]):
                return ", ".join(
                    schema_topics.get(sid, [])
                ) or None, f"schema record at byte {pos} differs from the summary's"
        pos = end
    return None, "the damage is in the header, metadata or attachment record (no topic's records are affected)"


def _chunk_index_entries(content: bytes) -> list[tuple[int, int, int]]:
    """(channel id, log time, offset) of every message record in a chunk, in order."""
    out, pos, end = [], 0, len(content)
    while pos < end:
        opcode, length = RECORD_HEADER.unpack_from(content, pos)
        if opcode == 0x05:
            cid, _, log_time, _ = MESSAGE_FIELDS.unpack_from(content, pos + RECORD_HEADER.size)
            out.append((cid, log_time, pos))
        pos += RECORD_HEADER.size + length
    return out


def read_chunk(f: Opened, ci: ChunkIndex, wanted_ids: set[int]) -> list[tuple[int, int, int, bytes]]:
    """(channel id, sequence, log time, payload) of the wanted channels' messages in the chunk `ci` indexes,
    read only after the chunk matched its CRC and its records were found to tile it (so an empty
    `wanted_ids` checks the chunk). Raises DatasetError naming the file, the chunk's topics and its byte offset."""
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
        return _chunk_messages(content, wanted_ids)
    except Exception as e:  # noqa: BLE001 — zstd/lz4/CRC/struct errors all mean the same: damaged bytes
        raise DatasetError(
            f.path,
            ", ".join(t for t in chunk_topics),
            f"chunk at byte {ci.chunk_start_offset} (log time {ci.message_start_time}..{ci.message_end_time} ns) is corrupt "
            f"({type(e).__name__}: {e}); expected {ci.uncompressed_size} bytes matching the chunk CRC",
        ) from None


def read_messages(
    f: Opened, wanted: set[str], start_ns: int | None, end_ns: int | None
) -> dict[str, list[tuple[int, int, bytes]]]:
    out: dict[str, list[tuple[int, int, bytes]]] = {t: [] for t in wanted}
    wanted_ids = {cid for cid, t in f.topics.items() if t in wanted}
    for ci in f.summary.chunk_indexes:
        if start_ns is not None and ci.message_end_time < start_ns:
            continue
        if end_ns is not None and ci.message_start_time >= end_ns:
            continue
        if ci.message_index_offsets and not (set(ci.message_index_offsets) & wanted_ids):
            continue
        for channel_id, seq, log_time, data in read_chunk(f, ci, wanted_ids):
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
    unpack_record, unpack_message = RECORD_HEADER.unpack_from, MESSAGE_FIELDS.unpack_from
    while pos < end:
        opcode, length = unpack_record(content, pos)
        body = pos + RECORD_HEADER.size
        if body + length > end:
            raise McapError(f"record at chunk offset {pos} runs past the chunk end")
        if opcode == 0x05:
            channel_id, seq, log_time, _ = unpack_message(content, body)
            if channel_id in wanted_ids:
                out.append((channel_id, seq, log_time, bytes(view[body + MESSAGE_FIELDS.size : body + length])))
        pos = body + length
    return out
