"""An MCAP writer that takes a block of fixed-size messages at once (decision D73).

The flight recorder's channels are fixed-size per run (D46): a block of k telemetry rows, CAN frames or true poses
is k messages of one size S. ``mcap.writer.Writer`` takes one message per call and builds its record, its index
entry and its statistics in Python (about 3.5 us a message, most of the writer process's time). :class:`BlockWriter`
writes the same file: the same records in the same order, chunks closed at the same sizes, the same message
indexes, summary, statistics and CRCs, so a file it writes is byte for byte what ``mcap.writer.Writer`` writes for
the same messages in the same order (``tests/test_mcap_block.py`` compares them). The difference is the hot part:
the k Message records of a block are one numpy structured array (opcode, length, channel id, sequence, log time,
publish time, payload: the record's bytes as the MCAP spec lays them out), and their message-index entries two
integer arrays.

The records that are written a few times per file (header, schema, channel, metadata, chunk, chunk index,
statistics, summary offsets, footer) come from the ``mcap`` package's public record classes; only the Message
and MessageIndex records, the ones written per message, are laid out here. Compression is zstd, through the
``zstandard`` module as the ``mcap`` package calls it. Writes go straight to the stream: a write error (a full disk)
raises ``OSError`` from the call that wrote, as the recorder's contract needs (D35, D47).
"""

from __future__ import annotations

import struct
import zlib
from collections.abc import Mapping
from typing import IO, Any

import numpy as np
import zstandard
from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import (
    Channel,
    Chunk,
    ChunkIndex,
    DataEnd,
    Footer,
    Header,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)

MAGIC = b"\x89MCAP0\r\n"
_MESSAGE_HEAD = 1 + 8 + 2 + 4 + 8 + 8  # opcode, record length, channel id, sequence, log time, publish time
_MESSAGE = struct.Struct("<BQHIQQ")
_INDEX_HEAD = struct.Struct("<BQHI")  # opcode, record length, channel id, entries' byte length
_FOOTER_CRC_HEAD = struct.Struct("<BQQQ")
_INDEX_ENTRY = np.dtype([("log_time", "<u8"), ("offset", "<u8")])


def _record(record: Any) -> bytes:
    """One record of the ``mcap`` package's record classes, as its bytes."""
    rb = RecordBuilder()
    record.write(rb)
    data: bytes = rb.end()  # type: ignore[no-untyped-call]
    return data


def _record_dtype(size: int) -> np.dtype[Any]:
    """One Message record with an S-byte payload, packed (no padding), little-endian."""
    return np.dtype(
        [
            ("opcode", "u1"),
            ("length", "<u8"),
            ("channel_id", "<u2"),
            ("sequence", "<u4"),
            ("log_time", "<u8"),
            ("publish_time", "<u8"),
            ("data", f"V{size}"),
        ]
    )


class BlockWriter:
    """An MCAP file: zstd chunks of at most about ``chunk_size`` bytes (uncompressed), message indexes, a summary
    with schemas, channels, statistics, chunk and metadata indexes and summary offsets, data and summary CRCs.

    Same defaults as ``mcap.writer.Writer(stream, compression=ZSTD, enable_data_crcs=True)``: a chunk is closed
    after the message that takes it past ``chunk_size``, by :meth:`flush`, and by :meth:`finish`."""

    def __init__(self, stream: IO[bytes], chunk_size: int = 1024 * 1024) -> None:
        self._stream = stream
        self._chunk_size = chunk_size
        self._pos = 0  # bytes written to the stream
        self._crc = 0  # data-section CRC so far
        self._schemas: dict[int, Schema] = {}
        self._channels: dict[int, Channel] = {}
        self._chunk_indexes: list[ChunkIndex] = []
        self._metadata_indexes: list[MetadataIndex] = []
        self._dtypes: dict[int, np.dtype[Any]] = {}
        self._counts: dict[int, int] = {}  # messages per channel, in the order of each channel's first message
        self._message_count = 0
        self._start_time = 0
        self._end_time = 0
        self._metadata_count = 0
        # The chunk being built: its bytes (uncompressed), their count, per channel its index entries.
        self._parts: list[bytes] = []
        self._size = 0
        self._index: dict[int, list[np.ndarray[Any, Any]]] = {}
        self._chunk_messages = 0
        self._chunk_start = 0
        self._chunk_end = 0

    # --- the data section -----------------------------------------------------------------------------------

    def _write(self, data: bytes) -> None:
        self._crc = zlib.crc32(data, self._crc)
        self._stream.write(data)
        self._pos += len(data)

    def start(self, profile: str, library: str) -> None:
        """The magic and the header."""
        self._write(MAGIC)
        self._write(_record(Header(profile, library)))

    def _to_chunk(self, data: bytes) -> None:
        self._parts.append(data)
        self._size += len(data)

    def _maybe_close_chunk(self) -> None:
        if self._size > self._chunk_size:
            self._close_chunk()

    def register_schema(self, name: str, encoding: str, data: bytes) -> int:
        """A schema (in the current chunk, and repeated in the summary); returns its id (1, 2, ...)."""
        schema = Schema(id=len(self._schemas) + 1, data=data, encoding=encoding, name=name)
        self._schemas[schema.id] = schema
        self._to_chunk(_record(schema))
        self._maybe_close_chunk()
        return schema.id

    def register_channel(
        self, topic: str, message_encoding: str, schema_id: int, metadata: Mapping[str, str] | None = None
    ) -> int:
        """A channel (in the current chunk, and repeated in the summary); returns its id (1, 2, ...)."""
        channel = Channel(
            id=len(self._channels) + 1,
            topic=topic,
            message_encoding=message_encoding,
            schema_id=schema_id,
            metadata=dict(metadata or {}),
        )
        self._channels[channel.id] = channel
        self._to_chunk(_record(channel))
        self._maybe_close_chunk()
        return channel.id

    def add_metadata(self, name: str, data: Mapping[str, str]) -> None:
        """A metadata record, outside the chunks (and its index in the summary)."""
        record = _record(Metadata(name=name, metadata=dict(data)))
        self._metadata_count += 1
        self._metadata_indexes.append(MetadataIndex(offset=self._pos, length=len(record), name=name))
        self._write(record)

    def _count(self, channel_id: int, n: int, t_min: int, t_max: int) -> None:
        """Statistics and the chunk's time range for ``n`` messages of a channel logged in [t_min, t_max] [ns]."""
        if self._message_count == 0:
            self._start_time = t_min
        else:
            self._start_time = min(self._start_time, t_min)
        self._end_time = max(self._end_time, t_max)
        self._counts[channel_id] = self._counts.get(channel_id, 0) + n
        self._message_count += n
        if self._chunk_messages == 0:
            self._chunk_start = t_min
        else:
            self._chunk_start = min(self._chunk_start, t_min)
        self._chunk_end = max(self._chunk_end, t_max)
        self._chunk_messages += n

    def add_message(self, channel_id: int, log_time: int, data: bytes, publish_time: int, sequence: int = 0) -> None:
        """One message (any size): the rare ones (events)."""
        index = np.array([(log_time, self._size)], dtype=_INDEX_ENTRY)
        self._index.setdefault(channel_id, []).append(index)
        self._count(channel_id, 1, log_time, log_time)
        self._to_chunk(
            _MESSAGE.pack(Opcode.MESSAGE, _MESSAGE_HEAD - 9 + len(data), channel_id, sequence, log_time, publish_time)
            + bytes(data)
        )
        self._maybe_close_chunk()

    def add_messages(self, channel_ids: int | np.ndarray[Any, Any], log_times: np.ndarray[Any, Any], data: Any) -> None:
        """k messages of one payload size S at once: ``data`` holds their payloads back to back (k * S bytes, or an
        array whose rows are the payloads), ``log_times`` [ns] k integers (also their publish times; sequence 0),
        ``channel_ids`` one channel or k of them. The same file as k ``add_message`` calls in row order."""
        times = np.asarray(log_times, dtype=np.uint64)
        k = len(times)
        if k == 0:
            return
        raw = memoryview(data).cast("B")
        if len(raw) % k:
            raise ValueError(f"{len(raw)} bytes of payload do not divide into {k} messages")
        size = len(raw) // k
        dt = self._dtypes.get(size)
        if dt is None:
            dt = self._dtypes[size] = _record_dtype(size)
        rec = np.empty(k, dtype=dt)
        rec["opcode"] = Opcode.MESSAGE
        rec["length"] = _MESSAGE_HEAD - 9 + size
        rec["channel_id"] = channel_ids
        rec["sequence"] = 0
        rec["log_time"] = times
        rec["publish_time"] = times
        rec["data"] = np.frombuffer(raw, dtype=f"V{size}", count=k)
        per_channel = np.ndim(channel_ids) == 0
        ids = None if per_channel else np.asarray(channel_ids, dtype=np.int64)
        r = dt.itemsize
        i = 0
        while i < k:
            # As the one-at-a-time writer: the message that takes the chunk past chunk_size closes it.
            m = min(k - i, (self._chunk_size - self._size) // r + 1)
            part = rec[i : i + m]
            offsets = self._size + r * np.arange(m, dtype=np.uint64)
            t = times[i : i + m]
            if ids is None:
                self._add_index(int(channel_ids), t, offsets)
            else:
                block_ids = ids[i : i + m]
                # Channels in the order of their first message here (a dict keeps first-insertion order).
                _, first = np.unique(block_ids, return_index=True)
                for j in np.sort(first).tolist():
                    c = int(block_ids[j])
                    mask = block_ids == c
                    self._add_index(c, t[mask], offsets[mask])
            self._to_chunk(part.tobytes())
            i += m
            self._maybe_close_chunk()

    def _add_index(self, channel_id: int, times: np.ndarray[Any, Any], offsets: np.ndarray[Any, Any]) -> None:
        entries = np.empty(len(times), dtype=_INDEX_ENTRY)
        entries["log_time"] = times
        entries["offset"] = offsets
        self._index.setdefault(channel_id, []).append(entries)
        self._count(channel_id, len(times), int(times.min()), int(times.max()))

    def _close_chunk(self) -> None:
        """The chunk record, then its message indexes (one per channel, in first-message order)."""
        if self._chunk_messages == 0:
            return
        data = b"".join(self._parts)
        compressed = zstandard.compress(data)
        chunk = Chunk(
            compression="zstd",
            data=compressed,
            message_start_time=self._chunk_start,
            message_end_time=self._chunk_end,
            uncompressed_crc=zlib.crc32(data),
            uncompressed_size=len(data),
        )
        record = _record(chunk)
        chunk_start = self._pos
        self._write(record)
        index_start = self._pos
        offsets: dict[int, int] = {}
        pieces = []
        at = index_start
        for channel_id, parts in self._index.items():
            entries = parts[0] if len(parts) == 1 else np.concatenate(parts)
            body = entries.tobytes()
            head = _INDEX_HEAD.pack(Opcode.MESSAGE_INDEX, 2 + 4 + len(body), channel_id, len(body))
            offsets[channel_id] = at
            pieces.append(head)
            pieces.append(body)
            at += len(head) + len(body)
        indexes = b"".join(pieces)
        self._write(indexes)
        self._chunk_indexes.append(
            ChunkIndex(
                message_start_time=self._chunk_start,
                message_end_time=self._chunk_end,
                chunk_start_offset=chunk_start,
                chunk_length=len(record),
                message_index_offsets=offsets,
                message_index_length=len(indexes),
                compression="zstd",
                compressed_size=len(compressed),
                uncompressed_size=len(data),
            )
        )
        self._parts = []
        self._size = 0
        self._index = {}
        self._chunk_messages = 0
        self._chunk_start = 0
        self._chunk_end = 0

    def flush(self) -> None:
        """Close the chunk in progress (if it holds a message) and flush the stream: a reader sees every message
        written so far."""
        self._close_chunk()
        self._stream.flush()

    def finish(self) -> None:
        """The last chunk, the data end (with the data-section CRC), the summary, its offsets, the footer (with the
        summary CRC) and the closing magic. The stream stays open."""
        self._close_chunk()
        self._write(_record(DataEnd(self._crc)))
        summary_start = self._pos
        sb = RecordBuilder()
        groups: list[SummaryOffset] = []

        def group(opcode: Opcode, records: Any) -> None:
            start = sb.count
            for record in records:
                record.write(sb)
            groups.append(
                SummaryOffset(group_opcode=opcode, group_start=summary_start + start, group_length=sb.count - start)
            )

        group(Opcode.SCHEMA, self._schemas.values())
        group(Opcode.CHANNEL, self._channels.values())
        stats = Statistics(
            attachment_count=0,
            channel_count=len(self._channels),
            channel_message_counts=self._counts,
            chunk_count=len(self._chunk_indexes),
            message_count=self._message_count,
            metadata_count=self._metadata_count,
            message_start_time=self._start_time,
            message_end_time=self._end_time,
            schema_count=len(self._schemas),
        )
        group(Opcode.STATISTICS, [stats])
        group(Opcode.CHUNK_INDEX, self._chunk_indexes)
        group(Opcode.ATTACHMENT_INDEX, [])
        group(Opcode.METADATA_INDEX, self._metadata_indexes)
        summary_offset_start = summary_start + sb.count
        for offset in groups:
            offset.write(sb)
        summary: bytes = sb.end()  # type: ignore[no-untyped-call]
        crc = zlib.crc32(summary)
        crc = zlib.crc32(_FOOTER_CRC_HEAD.pack(Opcode.FOOTER, 8 + 8 + 4, summary_start, summary_offset_start), crc)
        self._stream.write(summary)
        footer = Footer(summary_start=summary_start, summary_offset_start=summary_offset_start, summary_crc=crc)
        self._stream.write(_record(footer))
        self._stream.write(MAGIC)
        self._stream.flush()
