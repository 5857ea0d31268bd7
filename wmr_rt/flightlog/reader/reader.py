"""Reading wmr-rt flight logs (MCAP), finished or not, chunk by chunk with bounded memory.

:class:`LogFile` opens a log (only its magic is read before it is known to be MCAP; the file is never read whole)
and gives its summary, its metadata and, chunk by chunk (:meth:`LogFile.batches`), the decoded messages as numpy
arrays: each chunk is read, decompressed, checked against its CRC, walked once for the offsets of its records, and
the fixed-size messages of a channel (telemetry, CAN frames, truth) are decoded all at once as the records of a
:class:`~wmr_rt.flightlog.writer.cdr.FixedLayout` compiled from the channel's own schema; a message that does not fit
the layout (another frame_id, another size) and the events are decoded by mcap-ros2-support's generic decoder.
:func:`load` collects everything into a :class:`FlightLog` (the whole run in memory, for the figures and tests).

A finished file is read through its summary (checked against the footer's summary CRC) and chunk indexes; one that
was never finished (a crashed or killed run: no summary, maybe a cut last chunk) is walked record by record as far
as it goes and says so. A chunk whose CRC or decompression fails is noted with the time range it covered and
skipped. An empty, truncated-at-the-header or non-MCAP file, and an MCAP file without the flight log's channels (or
with other schemas on them), raise :class:`LogError` with one line naming it.
"""

from __future__ import annotations

import io
import os
import struct
import zlib
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from mcap.data_stream import ReadDataStream
from mcap.records import Channel, Chunk, ChunkIndex, Metadata, Schema
from mcap.stream_reader import get_chunk_data_stream
from mcap.summary import Summary

from wmr_rt.errors import WmrRtError
from wmr_rt.flightlog.producer.telemetry import SCALARS
from wmr_rt.flightlog.recorder import TOPIC_EVENTS, TOPIC_RX, TOPIC_SERIAL, TOPIC_TELEMETRY, TOPIC_TRUTH, TOPIC_TX
from wmr_rt.flightlog.writer.cdr import FixedLayout

MAGIC = b"\x89MCAP0\r\n"

#: The flight log's channels and their schemas (ros2msg, messages in cdr); other channels of a file are skipped.
SCHEMAS = {
    TOPIC_RX: "can_msgs/msg/Frame",
    TOPIC_TX: "can_msgs/msg/Frame",
    TOPIC_TELEMETRY: "wmr_rt/msg/Telemetry",
    TOPIC_EVENTS: "wmr_rt/msg/Event",
    TOPIC_TRUTH: "wmr_rt/msg/Pose",
    TOPIC_SERIAL: "wmr_rt/msg/SerialLine",
}
FRAME_TOPICS = (TOPIC_RX, TOPIC_TX)
ALL_TOPICS = frozenset(SCHEMAS)

# MCAP records (https://mcap.dev/spec): opcode u8, length u64, then the body.
_OP_HEADER, _OP_FOOTER, _OP_SCHEMA, _OP_CHANNEL, _OP_MESSAGE, _OP_CHUNK = 0x01, 0x02, 0x03, 0x04, 0x05, 0x06
_OP_METADATA, _OP_DATA_END = 0x0C, 0x0F
_RECORD = struct.Struct("<BQ")
_MESSAGE = struct.Struct("<BQH")  # + sequence u32, log_time u64, publish_time u64, then the data
_MESSAGE_DATA = 1 + 8 + 2 + 4 + 8 + 8  # a message record's data starts this far from its opcode
_CHUNK_HEAD = struct.Struct("<QQQII")  # start, end, uncompressed size, uncompressed crc, compression string length
_FOOTER = struct.Struct("<BQQQI")  # opcode, length, summary start, summary offset start, summary crc
_DATA_END = struct.Struct("<BQI")
_READ_BLOCK = 4 << 20  # bytes read at a time when a whole section is checked


class LogError(WmrRtError, ValueError):
    """The file cannot be read as a flight log; the message names it."""


@dataclass
class Frame:
    """One logged CAN frame."""

    t: float  # log time [s since the Unix epoch]
    tx: bool
    can_id: int
    dlc: int
    data: bytes
    channel: str
    rtr: bool = False


@dataclass
class Frames:
    """CAN frames in file order, as arrays (one chunk's, or a selection of them)."""

    t: np.ndarray  # header stamp [s since the Unix epoch], float64
    tx: np.ndarray  # bool
    can_id: np.ndarray  # uint32
    dlc: np.ndarray  # uint8
    data: np.ndarray  # (k, 8) uint8 (an RTR frame's payload is not data)
    rtr: np.ndarray  # bool
    channel: np.ndarray  # object: header.frame_id

    def __len__(self) -> int:
        return int(self.t.size)

    def take(self, index: Any) -> Frames:
        """The frames at ``index`` (a mask or indices)."""
        return Frames(*(getattr(self, f)[index] for f in _FRAME_FIELDS))

    def rows(self) -> Iterator[Frame]:
        """One :class:`Frame` per frame."""
        data = self.data.tobytes()
        for i, (t, tx, can_id, dlc, rtr, channel) in enumerate(
            zip(
                self.t.tolist(),
                self.tx.tolist(),
                self.can_id.tolist(),
                self.dlc.tolist(),
                self.rtr.tolist(),
                self.channel.tolist(),
                strict=True,
            )
        ):
            payload = b"" if rtr else data[8 * i : 8 * i + min(dlc, 8)]
            yield Frame(t, tx, can_id, dlc, payload, channel, rtr)

    @staticmethod
    def concat(parts: list[Frames]) -> Frames:
        """Frames of several batches, in order."""
        if not parts:
            return _no_frames()
        return Frames(*(np.concatenate([getattr(p, f) for p in parts]) for f in _FRAME_FIELDS))


_FRAME_FIELDS = ("t", "tx", "can_id", "dlc", "data", "rtr", "channel")


@dataclass
class SerialLine:
    """One logged line of the serial port (``/serial/lines``, the ASCII family)."""

    t: float  # header stamp [s since the Unix epoch]
    tx: bool  # written by the robot (else read from the board)
    data: bytes  # the line without its ending ``\\n``
    port: str  # header.frame_id


def _no_frames() -> Frames:
    return Frames(
        np.zeros(0),
        np.zeros(0, bool),
        np.zeros(0, np.uint32),
        np.zeros(0, np.uint8),
        np.zeros((0, 8), np.uint8),
        np.zeros(0, bool),
        np.zeros(0, object),
    )


@dataclass
class Telemetry:
    """Telemetry messages of a batch: the scalars (float64, :data:`SCALARS` order) and the per-model arrays."""

    scalars: np.ndarray  # (k, len(SCALARS))
    cost: np.ndarray  # (k, N)
    theta_hat: np.ndarray  # (k, n_theta N): n_theta = 3, 7 with the friction terms (D83)
    log_time: np.ndarray = field(default_factory=lambda: np.zeros(0))  # (k,) [s since the Unix epoch]

    def __len__(self) -> int:
        return int(self.scalars.shape[0])

    def col(self, name: str) -> np.ndarray:
        """One scalar field."""
        out: np.ndarray = self.scalars[:, _SCALAR_INDEX[name]]
        return out


_SCALAR_INDEX = {name: i for i, name in enumerate(SCALARS)}


@dataclass
class Batch:
    """The flight log's messages of one chunk (the topics asked for), each topic in file order."""

    counts: dict[str, int]  # messages per topic of the flight log in the chunk (decoded or not)
    telemetry: Telemetry | None = None
    frames: Frames | None = None
    events: list[tuple[float, str, str]] = field(default_factory=list)
    truth: np.ndarray | None = None  # (k, 4): t, x, y, phi
    serial: list[SerialLine] = field(default_factory=list)  # in file order


@dataclass
class FlightLog:
    """Everything a log holds."""

    path: Path
    finished: bool
    telemetry: dict[str, np.ndarray]
    cost: np.ndarray  # (steps, N)
    theta_hat: np.ndarray  # (steps, n_theta N): n_theta = 3, 7 with the friction terms (D83)
    frames: list[Frame]
    events: list[tuple[float, str, str]]
    truth: dict[str, np.ndarray]
    metadata: dict[str, dict[str, str]]
    counts: dict[str, int] = field(default_factory=dict)
    problem: str = ""  # why reading stopped early, for an unfinished file
    # Chunks whose CRC (or decompression) failed: (first, last log time [s] they covered, why); skipped.
    damaged: list[tuple[float, float, str]] = field(default_factory=list)
    # Damage outside the chunks (the summary section failed its CRC...), one line each.
    damage_notes: list[str] = field(default_factory=list)
    serial: list[SerialLine] = field(default_factory=list)  # the serial port's lines (ASCII family), in file order

    @property
    def n_models(self) -> int:
        """Models in the bank."""
        return int(self.cost.shape[1]) if self.cost.ndim == 2 and self.cost.size else 0


def _why(exc: BaseException) -> str:
    """An exception as one short line."""
    text = " ".join(str(exc).split())
    return f"{type(exc).__name__}: {text[:200]}" if text else type(exc).__name__


class LogFile:
    """An open flight log: its summary and metadata at once, its messages chunk by chunk.

    ``finished``: the file has its summary, which passed the footer's CRC (then the statistics, the chunk indexes
    and the definitions come from it). ``damaged`` and ``damage_notes`` fill as chunks are read; ``problem`` says
    why an unfinished file's walk stopped (known at open: the records' headers are walked then, without reading
    their bodies).
    """

    def __init__(self, path: str | Path) -> None:
        p = Path(path)
        self.path = p
        try:
            fh = p.open("rb")
        except OSError as exc:
            raise LogError(f"{p}: {exc.strerror or exc}") from None
        self._fh = fh
        self._fd = fh.fileno()
        try:
            self._open()
        except BaseException:
            fh.close()
            raise

    def _open(self) -> None:
        p, fh = self.path, self._fh
        try:
            raw = fh.read(len(MAGIC))  # the magic first: a device or a pipe of something else is never read whole
            self.size = os.fstat(fh.fileno()).st_size
        except OSError as exc:
            raise LogError(f"{p}: {exc.strerror or exc}") from None
        if len(raw) == 0:
            raise LogError(f"{p}: empty file, not an MCAP log")
        if MAGIC.startswith(raw) and len(raw) < len(MAGIC):
            raise LogError(f"{p}: truncated MCAP file, no readable messages")
        if raw != MAGIC:
            raise LogError(f"{p}: not an MCAP file (bad magic)")
        self.damaged: list[tuple[float, float, str]] = []
        self.damage_notes: list[str] = []
        self.problem = ""
        self.metadata: dict[str, dict[str, str]] = {}
        self.schemas: dict[int, Schema] = {}
        self.channels: dict[int, Channel] = {}
        self.summary: Summary | None = None
        self._data_crc = 0  # the data section's CRC, when the writer wrote one
        self._decoders: dict[int, _Decoder | None] = {}
        self._bad: set[int] = set()  # offsets of the chunks found damaged
        self._records: list[tuple[int, int, int]] = []  # an unfinished file's records: (offset, opcode, length)
        self._ended = False  # the file ends with a footer that points to a summary, and the end magic
        self.summary = self._read_summary()
        # Finished: it has its summary and end magic (a summary that failed its CRC is damage inside the file).
        self.finished = self._ended
        if self.summary is not None:
            self.schemas = dict(self.summary.schemas)
            self.channels = dict(self.summary.channels)
            self._read_metadata(self.summary)
        else:
            self._walk_headers()
            if self.finished and self.problem:
                self.damage_notes.append(f"its data section is unreadable ({self.problem})")

    # --- the file's structure -------------------------------------------------------------------------------------

    def _pread(self, offset: int, n: int) -> bytes:
        return os.pread(self._fd, n, offset)

    def _crc32(self, start: int, length: int) -> int:
        """The CRC-32 of ``length`` bytes from ``start`` (fewer where the file ends first), read a block at a time
        (:data:`_READ_BLOCK`): the summary's and the data section's checks."""
        calc = 0
        self._fh.seek(start)
        left = length
        while left > 0:
            block = self._fh.read(min(left, _READ_BLOCK))
            if not block:
                break
            calc = zlib.crc32(block, calc)
            left -= len(block)
        return calc

    def _read_summary(self) -> Summary | None:
        """The summary, if the file ends with a footer and its magic and the summary passes the footer's CRC."""
        from mcap.reader import SeekingReader

        end = self.size - len(MAGIC) - _FOOTER.size
        if end < len(MAGIC) or self._pread(self.size - len(MAGIC), len(MAGIC)) != MAGIC:
            return None
        op, length, start, _offsets, crc = _FOOTER.unpack(self._pread(end, _FOOTER.size))
        if op != _OP_FOOTER or length != _FOOTER.size - 9 or start == 0:
            return None  # no footer, or one that says the file has no summary
        self._ended = True
        if not len(MAGIC) < start <= end:
            self.damage_notes.append(f"its footer points outside the file (summary at byte {start}): not used")
            return None
        if crc and self._crc32(start, end + _FOOTER.size - 4 - start) != crc:  # up to the footer's summary crc field
            self.damage_notes.append(
                "the summary section failed its CRC: not used (every record of the data section read instead)"
            )
            return None
        try:
            self._fh.seek(0)
            summary = SeekingReader(self._fh).get_summary()
        except Exception as exc:  # a summary that passed its CRC but does not parse: written by something else
            self.damage_notes.append(f"the summary section does not parse ({_why(exc)}): not used")
            return None
        if start >= len(MAGIC) + _DATA_END.size:
            op, length, dcrc = _DATA_END.unpack(self._pread(start - _DATA_END.size, _DATA_END.size))
            if op == _OP_DATA_END and length == 4:
                self._data_crc = dcrc
                self._data_end = start - _DATA_END.size
        return summary

    def _read_metadata(self, summary: Summary) -> None:
        for index in summary.metadata_indexes:
            try:
                self._fh.seek(index.offset)
                op, _length = _RECORD.unpack(self._fh.read(_RECORD.size))
                if op != _OP_METADATA:
                    raise ValueError(f"opcode {op:#04x}")
                rec = Metadata.read(ReadDataStream(self._fh))
            except Exception as exc:
                self.damage_notes.append(f"the metadata record at byte {index.offset} is unreadable ({_why(exc)})")
                continue
            self.metadata[rec.name] = dict(rec.metadata)

    def _walk_headers(self) -> None:
        """An unfinished file's records (offset, opcode, length), from their headers, up to where it was cut."""
        at = len(MAGIC)
        size = self.size
        fh = self._fh
        fh.seek(at)
        while True:
            if at == size:
                self.problem = f"cut at byte {size}"
                return
            head = fh.read(_RECORD.size)
            if len(head) < _RECORD.size:
                self.problem = f"cut at byte {size}, inside the record at byte {at}"
                return
            op, length = _RECORD.unpack(head)
            if at + _RECORD.size + length > size:
                self.problem = f"cut at byte {size}, inside the record at byte {at}"
                return
            self._records.append((at, op, length))
            at += _RECORD.size + length
            if op == _OP_FOOTER:  # then the magic (a file finished without a summary)
                if self._pread(at, len(MAGIC)) != MAGIC:
                    self.problem = f"cut at byte {size}, inside the record at byte {at}"
                elif at + len(MAGIC) < size:
                    self.problem = f"unreadable record at byte {at + len(MAGIC)}: bytes after the end magic"
                return
            fh.seek(at)

    def close(self) -> None:
        """Close the file."""
        self._fh.close()

    def __enter__(self) -> LogFile:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # --- what the summary says ------------------------------------------------------------------------------------

    def topic_ids(self, topics: Iterable[str]) -> set[int]:
        """The ids of the channels on ``topics``."""
        wanted = set(topics)
        return {cid for cid, ch in self.channels.items() if ch.topic in wanted}

    def summary_counts(self) -> dict[str, int] | None:
        """Messages per topic of the flight log from the summary's statistics (None: no statistics)."""
        stats = self.summary.statistics if self.summary is not None else None
        if stats is None:
            return None
        out: dict[str, int] = {}
        for cid, n in stats.channel_message_counts.items():
            ch = self.channels.get(cid)
            if ch is not None and ch.topic in SCHEMAS and n:
                out[ch.topic] = out.get(ch.topic, 0) + n
        return out

    def channel_counts(self) -> dict[int, int]:
        """Messages per channel id from the summary's statistics (empty: none)."""
        stats = self.summary.statistics if self.summary is not None else None
        return dict(stats.channel_message_counts) if stats is not None else {}

    def chunk_indexes(self) -> list[ChunkIndex]:
        """The summary's chunk indexes in file order."""
        if self.summary is None:
            return []
        return sorted(self.summary.chunk_indexes, key=lambda c: c.chunk_start_offset)

    def n_models(self) -> int | None:
        """The bank's size from the metadata (None: not recorded)."""
        try:
            return int(self.metadata["wmr_rt.models"]["n_models"])
        except (KeyError, ValueError):
            return None

    # --- checks -------------------------------------------------------------------------------------------------

    def check_foreign(self) -> None:
        """LogError for an MCAP file without the flight log's channels (those seen so far, for an unfinished one)."""
        ours = sorted({c.topic for c in self.channels.values() if c.topic in SCHEMAS})
        if not ours and not self.damaged and (self.channels or self.finished):
            others = ", ".join(sorted({c.topic for c in self.channels.values()})) or "none"
            raise LogError(
                f"{self.path}: not a wmr-rt flight log (an MCAP file without its channels; channels here: {others})"
            )

    def verify(self, skip: set[int] | None = None) -> None:
        """Check the data section of a finished file: by its own CRC when the writer wrote one (the bytes as they
        are, no decompression), else every chunk's CRC (but those whose offsets are in ``skip``: read, and so
        checked, by the caller); damaged chunks go to :attr:`damaged`."""
        if self.summary is None:
            return
        if self._data_crc and self._crc32(0, self._data_end) == self._data_crc:
            return
        found = len(self.damaged)
        self._check_chunks([ci for ci in self.chunk_indexes() if skip is None or ci.chunk_start_offset not in skip])
        if self._data_crc and len(self.damaged) == found:
            self.damage_notes.append("the data section failed its CRC outside the chunks (an index or a definition)")

    # --- reading chunks -------------------------------------------------------------------------------------------

    def _chunk(self, offset: int, length: int, ci: ChunkIndex | None) -> tuple[bytes, dict[int, list[int]]] | None:
        """A chunk's records, decompressed, checked and walked (None: damaged, noted)."""
        data = self._chunk_data(offset, length, ci)
        if data is None:
            return None
        try:
            return data, self._walk_chunk(data)
        except Exception as exc:  # records that do not parse in a chunk that decompressed
            start, end = (
                (ci.message_start_time, ci.message_end_time)
                if ci is not None
                else _CHUNK_HEAD.unpack_from(self._pread(offset + _RECORD.size, 16) + bytes(24))[:2]
            )
            self.damaged.append((start * 1e-9, end * 1e-9, _why(exc)))
            self._bad.add(offset)
            return None

    def _chunk_data(self, offset: int, length: int, ci: ChunkIndex | None) -> bytes | None:
        """A chunk's records, decompressed and checked (None: damaged, noted)."""
        if offset in self._bad:  # found damaged before: noted then
            return None
        return self._note(offset, _unpack_chunk(os.pread(self._fd, length, offset), length, ci))

    def _note(self, offset: int, got: tuple[bytes | BaseException, int, int]) -> bytes | None:
        data, start, end = got
        if isinstance(data, BaseException):
            self.damaged.append((start * 1e-9, end * 1e-9, _why(data)))
            self._bad.add(offset)
            return None
        return data

    def _check_chunks(self, cis: list[ChunkIndex]) -> None:
        """Check chunks' CRCs (two at a time: zstandard and zlib let go of the GIL), noting the damaged ones."""
        from concurrent.futures import ThreadPoolExecutor

        def check(ci: ChunkIndex) -> tuple[bytes | BaseException, int, int]:
            data, start, end = _unpack_chunk(os.pread(self._fd, ci.chunk_length, ci.chunk_start_offset), None, ci)
            return (b"" if isinstance(data, bytes) else data), start, end

        todo = [ci for ci in cis if ci.chunk_start_offset not in self._bad]
        with ThreadPoolExecutor(max_workers=2) as pool:
            for ci, got in zip(todo, pool.map(check, todo), strict=True):
                self._note(ci.chunk_start_offset, got)

    def indexed(self, needs: dict[int, dict[int, str]], topics: Iterable[str], check: bool = True) -> Iterator[Batch]:
        """Some messages of some chunks of a finished file, found by the message indexes: ``needs`` maps a chunk's
        offset to {channel id: "all", "first" or "last"}; the other chunks are only checked (their CRC), if
        ``check`` and the data section has no CRC of its own (then :meth:`verify` checks it at once)."""
        wanted = frozenset(topics)
        if check and not self._verify_data_section():
            self.verify(skip=set(needs))  # the chunks not read here (those read are checked as they are)
        for ci in self.chunk_indexes():
            need = needs.get(ci.chunk_start_offset)
            if need is None:
                continue
            data = self._chunk_data(ci.chunk_start_offset, ci.chunk_length, ci)
            if data is None:
                continue
            positions: dict[int, list[int]] = {}
            for cid, which in need.items():
                pos = self._index_positions(ci, data, cid)
                if pos is None:  # an index that does not match the chunk: walk it
                    got = self._chunk(ci.chunk_start_offset, ci.chunk_length, ci)
                    if got is None:
                        break
                    pos = got[1].get(cid, [])
                if pos:
                    positions[cid] = pos if which == "all" else [pos[0] if which == "first" else pos[-1]]
            else:
                yield self._decode_chunk(data, positions, wanted)

    def _index_positions(self, ci: ChunkIndex, data: bytes, cid: int) -> list[int] | None:
        """The offsets of a channel's messages in a chunk's records, from its message index (None: an index that
        does not point at that channel's message records)."""
        at = ci.message_index_offsets.get(cid)
        if at is None:
            return []
        head = self._pread(at, 15)
        try:
            op, length, ch, rlen = struct.unpack("<BQHI", head)
        except struct.error:
            return None
        if op != 0x07 or ch != cid or rlen != length - 6 or rlen % 16:
            return None
        pairs = np.frombuffer(self._pread(at + 15, rlen), "<u8")
        if pairs.size * 8 != rlen:
            return None
        pos = np.sort(pairs[1::2].astype(np.int64))
        buf = np.frombuffer(data, np.uint8)
        if pos.size and (pos[-1] + _MESSAGE_DATA > len(data) or pos[0] < 0):
            return None
        if pos.size:
            if not (buf[pos] == _OP_MESSAGE).all():
                return None
            ids = buf[pos + 9].astype(np.int64) | (buf[pos + 10].astype(np.int64) << 8)
            ends = pos + 9 + _u64_at(buf, pos + 1).astype(np.int64)
            if not (ids == cid).all() or (ends > len(data)).any():
                return None
        out: list[int] = pos.tolist()
        return out

    @property
    def has_data_crc(self) -> bool:
        """Whether the writer wrote the data section's CRC."""
        return bool(self._data_crc)

    def verified_at_once(self) -> bool:
        """Whether the file checks out without decompressing a chunk: its summary and data section pass their
        CRCs."""
        if self.summary is None or not self._data_crc:
            return False
        self.verify()
        return not (self.damaged or self.damage_notes)

    def _verify_data_section(self) -> bool:
        """Whether the data section has a CRC of its own and passes it (a failure lists the damaged chunks)."""
        if not self._data_crc:
            return False
        self.verify()
        return True

    def batches(
        self,
        topics: Iterable[str] = ALL_TOPICS,
        select: Callable[[ChunkIndex], bool] | None = None,
    ) -> Iterator[Batch]:
        """The messages of ``topics``, chunk by chunk in file order (a finished file's chunks for which ``select``
        is true, all by default); damaged chunks are noted and skipped."""
        wanted = frozenset(topics)
        if self.summary is not None:
            for ci in self.chunk_indexes():
                if select is not None and not select(ci):
                    continue
                got = self._chunk(ci.chunk_start_offset, ci.chunk_length, ci)
                if got is not None:
                    yield self._decode_chunk(*got, wanted)
            return
        for at, op, length in self._records:
            if op == _OP_DATA_END:
                return  # the summary section follows: definitions again, indexes, no messages
            if op == _OP_CHUNK:
                got = self._chunk(at, _RECORD.size + length, None)
                if got is not None:
                    yield self._decode_chunk(*got, wanted)
            elif op in (_OP_SCHEMA, _OP_CHANNEL, _OP_METADATA):
                self._fh.seek(at + _RECORD.size)
                try:
                    kinds: dict[int, Any] = {_OP_SCHEMA: Schema, _OP_CHANNEL: Channel, _OP_METADATA: Metadata}
                    rec = kinds[op].read(ReadDataStream(io.BytesIO(self._fh.read(length))))
                except Exception as exc:
                    self.problem = f"unreadable record at byte {at}: {_why(exc)}"
                    return
                self._define(rec)
            elif op == _OP_MESSAGE:  # a message outside any chunk
                data = self._pread(at, _RECORD.size + length)
                yield self._decode_chunk(data, self._walk_chunk(data), wanted)

    def _define(self, rec: Any) -> None:
        if isinstance(rec, Schema):
            self.schemas[rec.id] = rec
        elif isinstance(rec, Channel):
            self.channels[rec.id] = rec
            self._decoders.pop(rec.id, None)
        elif isinstance(rec, Metadata):
            self.metadata[rec.name] = dict(rec.metadata)

    def _walk_chunk(self, data: bytes) -> dict[int, list[int]]:
        """A chunk's records walked once: definitions taken, the offsets of the messages of each channel."""
        positions: dict[int, list[int]] = {}
        unpack = _MESSAGE.unpack_from
        pos = 0
        n = len(data)
        while pos < n:
            try:
                op, length, cid = unpack(data, pos)
            except struct.error:  # fewer than a message header's bytes left: a short record, or one cut
                op, length = _RECORD.unpack_from(data, pos)
                if op == _OP_MESSAGE:
                    raise ValueError(f"the message record at {pos} runs past the chunk's end") from None
            if op == _OP_MESSAGE:
                lst = positions.get(cid)
                if lst is None:
                    lst = positions[cid] = []
                lst.append(pos)
            elif op in (_OP_SCHEMA, _OP_CHANNEL):
                body = data[pos + _RECORD.size : pos + _RECORD.size + length]
                self._define((Schema if op == _OP_SCHEMA else Channel).read(ReadDataStream(io.BytesIO(body))))
            pos += _RECORD.size + length
        if pos != n:
            raise ValueError("the chunk's last record runs past its end")
        return positions

    def _decode_chunk(self, data: bytes, positions: dict[int, list[int]], wanted: frozenset[str]) -> Batch:
        """One chunk's messages, grouped by channel and decoded per topic."""
        buf = np.frombuffer(data, np.uint8)
        counts: dict[str, int] = {}
        parts: dict[str, list[tuple[np.ndarray, Any]]] = {}
        for cid, plist in positions.items():
            if cid not in self._decoders:
                ch = self.channels.get(cid)
                if ch is None:
                    if self.damaged:  # defined in a damaged chunk: lost with it
                        continue
                    raise self._corrupt(f"a message on channel {cid}, which the file never defines")
                self._decoders[cid] = _Decoder.make(self, ch) if ch.topic in SCHEMAS else None
            dec = self._decoders[cid]
            if dec is None:
                continue
            counts[dec.topic] = counts.get(dec.topic, 0) + len(plist)
            if dec.topic not in wanted:
                if not dec.probed:  # a channel not asked for: its first message must decode all the same
                    first = np.array(plist[:1], dtype=np.int64)
                    dec.decode(data, buf, first, _u64_at(buf, first + 1))
                continue
            pos_arr = np.array(plist, dtype=np.int64)
            lengths = _u64_at(buf, pos_arr + 1)
            parts.setdefault(dec.topic, []).append((pos_arr, dec.decode(data, buf, pos_arr, lengths)))
        batch = Batch(counts)
        for topic, got in parts.items():
            if topic in FRAME_TOPICS:
                continue
            value = got[0][1]
            if len(got) > 1:  # several channels on one topic: in file order
                order = np.argsort(np.concatenate([p for p, _ in got]), kind="stable")
                value = _take(topic, _concat(topic, [v for _, v in got]), order)
            if topic == TOPIC_TELEMETRY:
                batch.telemetry = value
            elif topic == TOPIC_TRUTH:
                batch.truth = value
            elif topic == TOPIC_EVENTS:
                batch.events = value
            elif topic == TOPIC_SERIAL:
                batch.serial = value
        fr = parts.get(TOPIC_RX, []) + parts.get(TOPIC_TX, [])
        if fr:
            frames = Frames.concat([v for _, v in fr])
            if len(fr) > 1:
                frames = frames.take(np.argsort(np.concatenate([p for p, _ in fr]), kind="stable"))
            batch.frames = frames
        return batch

    def _corrupt(self, what: str) -> LogError:
        return LogError(f"{self.path}: corrupt MCAP file ({what})")


def _unpack_chunk(body: bytes, length: int | None, ci: ChunkIndex | None) -> tuple[bytes | BaseException, int, int]:
    """A chunk record's records, decompressed and checked against its CRC (or the exception saying why not), and
    the first and last log time [ns] it covers (its index's, when there is one: the summary's CRC checked it)."""
    start = end = 0
    try:
        op, n = _RECORD.unpack_from(body)
        if length is None:
            length = len(body)
        if op != _OP_CHUNK or _RECORD.size + n != length or len(body) != length:
            raise ValueError(f"not a chunk record (opcode {op:#04x}, length {n})")
        start, end, usize, crc, clen = _CHUNK_HEAD.unpack_from(body, _RECORD.size)
        at = _RECORD.size + _CHUNK_HEAD.size
        compression = body[at : at + clen].decode()
        (rlen,) = struct.unpack_from("<Q", body, at + clen)
        at += clen + 8
        if at + rlen != length:
            raise ValueError("its records' length does not match the record's")
        if ci is not None:
            start, end = ci.message_start_time, ci.message_end_time
            if (compression, usize) != (ci.compression, ci.uncompressed_size):
                raise ValueError("its header does not match its index in the summary")
        if compression == "zstd":
            import zstandard

            data = zstandard.decompress(memoryview(body)[at:], max_output_size=usize)
            if crc and (calc := zlib.crc32(data)) != crc:
                raise ValueError(f"CRC mismatch: the chunk's is {crc:#010x}, its records' {calc:#010x}")
        else:  # lz4, none: mcap's own helper
            stream, size = get_chunk_data_stream(Chunk(compression, body[at:], end, start, crc, usize), True)
            data = stream.read(size) if size else b""
        if len(data) != usize:
            raise ValueError(f"{len(data)} bytes decompressed, {usize} expected")
        return data, start, end
    except Exception as exc:  # a CRC mismatch, zstandard/lz4's own errors, a header that does not parse
        if ci is not None:
            start, end = ci.message_start_time, ci.message_end_time
        return exc, start, end


def _u64_at(buf: np.ndarray, at: np.ndarray) -> np.ndarray:
    """The little-endian uint64 at each offset of ``at`` in ``buf``."""
    idx = at[:, None] + np.arange(8)
    out: np.ndarray = buf[idx].view("<u8")[:, 0]
    return out


def _concat(topic: str, parts: list[Any]) -> Any:
    if topic == TOPIC_TELEMETRY:
        return Telemetry(
            *(np.concatenate([getattr(p, f) for p in parts]) for f in ("scalars", "cost", "theta_hat", "log_time"))
        )
    if topic == TOPIC_TRUTH:
        return np.concatenate(parts)
    return [e for p in parts for e in p]


def _take(topic: str, value: Any, order: np.ndarray) -> Any:
    if topic == TOPIC_TELEMETRY:
        return Telemetry(value.scalars[order], value.cost[order], value.theta_hat[order], value.log_time[order])
    if topic == TOPIC_TRUTH:
        return value[order]
    return [value[i] for i in order.tolist()]


def _check_schema(p: Path, channel: Channel, schemas: dict[int, Schema]) -> Schema:
    """The channel's schema, if it is the flight log's (ros2msg, in cdr); LogError otherwise."""
    expected = SCHEMAS[channel.topic]
    schema = schemas.get(channel.schema_id)
    if schema is None or schema.name != expected or schema.encoding != "ros2msg" or channel.message_encoding != "cdr":
        what = f"{schema.name} ({schema.encoding or 'no schema encoding'})" if schema is not None else "no schema"
        raise LogError(
            f"{p}: channel {channel.topic} holds {what} in {channel.message_encoding or 'no encoding'}, not "
            f"{expected} (ros2msg) in cdr: not a wmr-rt flight log"
        )
    return schema


#: Telemetry fields a log written before them does not have: read as NaN there.
OPTIONAL_SCALARS = frozenset({"feedback_age_right", "feedback_age_left", "tau_ff_right", "tau_ff_left"})

#: The fields a fast layout of each schema must have (else every message takes the generic decoder).
_NEEDS = {
    "can_msgs/msg/Frame": ("header.stamp.sec", "header.stamp.nanosec", "id", "is_rtr", "dlc", "data"),
    "wmr_rt/msg/Telemetry": (*(n for n in SCALARS if n not in OPTIONAL_SCALARS), "cost", "theta_hat"),
    "wmr_rt/msg/Pose": ("t", "x", "y", "phi"),
}


class _Decoder:
    """Decodes one channel's messages: all at once through a :class:`FixedLayout` of the channel's schema for those
    that fit it, one by one by mcap-ros2-support's generic decoder for the others (and for every event)."""

    def __init__(self, log: LogFile, channel: Channel, schema: Schema) -> None:
        self.log = log
        self.topic = channel.topic
        self.schema = schema
        self.channel = channel
        self.layout: FixedLayout | None = None
        self._template: np.ndarray | None = None
        self._constants: list[str] = []
        self._generic: Callable[[bytes], Any] | None = None
        self.n_models: int | None = None
        self.theta_len: int | None = None  # theta_hat's entries per message: 3 per model, 7 with friction (D83)
        self.probed = False  # a message decoded

    @staticmethod
    def make(log: LogFile, channel: Channel) -> _Decoder:
        return _Decoder(log, channel, _check_schema(log.path, channel, log.schemas))

    def _error(self, exc: BaseException) -> LogError:
        return LogError(
            f"{self.log.path}: a {SCHEMAS[self.topic]} message on {self.topic} does not decode as wmr-rt writes it "
            f"({_why(exc)}): not a wmr-rt flight log"
        )

    def _fit(self, first: bytes) -> None:
        """The fixed layout of this channel's messages, from its schema and its first message (None: not fixed)."""
        text = self.schema.data.decode(errors="replace")
        name = self.schema.name
        try:
            if name == "can_msgs/msg/Frame":
                (n,) = struct.unpack_from("<I", first, 12)  # header.frame_id's length, after the stamp
                frame_id = first[16 : 16 + n - 1].decode()
                layout = FixedLayout(name, text, strings={"header.frame_id": frame_id})
            elif name == "wmr_rt/msg/Telemetry":
                probe = FixedLayout(name, text, lengths={"cost": 0, "theta_hat": 0})
                at = probe.dtype.fields["cost._len"][1]  # type: ignore[index]
                (n,) = struct.unpack_from("<I", first, at)
                # theta_hat's length from the message too: 3 per model, 7 with the friction terms (D83)
                probe = FixedLayout(name, text, lengths={"cost": n, "theta_hat": 0})
                at = probe.dtype.fields["theta_hat._len"][1]  # type: ignore[index]
                (m,) = struct.unpack_from("<I", first, at)
                layout = FixedLayout(name, text, lengths={"cost": n, "theta_hat": m})
                self.n_models = n
                self.theta_len = m
            elif name == "wmr_rt/msg/Pose":
                layout = FixedLayout(name, text)
            else:
                return
        except (ValueError, struct.error, UnicodeDecodeError, KeyError, TypeError):
            return  # not a fixed-size message as we write it: the generic decoder decides
        if not set(_NEEDS[name]) <= set(layout.fields):
            return
        if name == "can_msgs/msg/Frame" and layout.dtype["data"].shape != (8,):
            return
        self.layout = layout
        self._template = layout.empty(1)
        self._constants = [n for n in layout.dtype.names or () if n not in layout.fields or n == "header.frame_id"]

    def generic(self, data: bytes) -> Any:
        if self._generic is None:
            from mcap_ros2.decoder import DecoderFactory

            try:
                dec = DecoderFactory().decoder_for(self.channel.message_encoding, self.schema)
            except Exception as exc:  # mcap_ros2 raises its own errors and ValueError for a definition it can't parse
                raise LogError(
                    f"{self.log.path}: channel {self.topic}: its {SCHEMAS[self.topic]} schema does not parse "
                    f"({_why(exc)})"
                ) from None
            if dec is None:  # pragma: no cover - _check_schema checked the factory's own conditions
                raise LogError(f"{self.log.path}: channel {self.topic}: no decoder for {self.channel.message_encoding}")
            self._generic = dec
        try:
            return self._generic(data)
        except Exception as exc:  # in a chunk whose CRC held: written by something else
            raise self._error(exc) from None

    def decode(self, data: bytes, buf: np.ndarray, pos: np.ndarray, lengths: np.ndarray) -> Any:
        """The messages whose records are at ``pos`` (their lengths ``lengths``) in the chunk's records ``data``."""
        sizes = lengths - (_MESSAGE_DATA - 9)
        self.probed = True
        if self.topic == TOPIC_SERIAL:
            return [
                self._serial(data[p + _MESSAGE_DATA : p + _MESSAGE_DATA + s])
                for p, s in zip(pos.tolist(), sizes.tolist(), strict=True)
            ]
        if self.topic == TOPIC_EVENTS:
            out = []
            for p, s in zip(pos.tolist(), sizes.tolist(), strict=True):
                dec = self.generic(data[p + _MESSAGE_DATA : p + _MESSAGE_DATA + s])
                try:
                    out.append((float(dec.t), str(dec.kind), str(dec.text)))
                except Exception as exc:
                    raise self._error(exc) from None
            return out
        if self.layout is None and self._template is None and pos.size:
            first = int(pos[0]) + _MESSAGE_DATA
            self._fit(data[first : first + int(sizes[0])])
            if self.layout is None:
                self._template = np.zeros(0)  # tried: no fixed layout
        fast = np.zeros(pos.size, bool)
        recs = None
        layout = self.layout
        if layout is not None:
            fast = sizes == layout.size
            if fast.any():
                start = pos[fast] + _MESSAGE_DATA
                recs = buf[start[:, None] + np.arange(layout.size)].view(layout.dtype)[:, 0]
                ok = np.ones(recs.size, bool)
                assert self._template is not None
                for name in self._constants:
                    good = recs[name] == self._template[name][0]
                    ok &= good.reshape(good.shape[0], -1).all(axis=1) if good.ndim > 1 else good
                if not ok.all():
                    idx = np.flatnonzero(fast)
                    fast[idx[~ok]] = False
                    recs = recs[ok]
        slow = np.flatnonzero(~fast)
        decoded = [
            self.generic(data[int(pos[i]) + _MESSAGE_DATA : int(pos[i]) + _MESSAGE_DATA + int(sizes[i])]) for i in slow
        ]
        try:
            if self.topic == TOPIC_TELEMETRY:
                tel = self._telemetry(fast, recs, slow, decoded)
                tel.log_time = _u64_at(buf, pos + 15).astype(np.int64) * 1e-9  # the record's log_time [ns]
                return tel
            if self.topic in FRAME_TOPICS:
                return self._frames(fast, recs, slow, decoded)
            return self._truth(fast, recs, slow, decoded)
        except LogError:
            raise
        except Exception as exc:  # a generic decode without the fields we need
            raise self._error(exc) from None

    def _serial(self, msg: bytes) -> SerialLine:
        """One ``wmr_rt/msg/SerialLine`` as the writer encodes it (``sink.encode_serial_line``: read here with struct),
        or by the generic decoder when it is not laid out so."""
        try:
            if msg[:4] == b"\x00\x01\x00\x00":
                sec, nsec, n = struct.unpack_from("<iII", msg, 4)
                at = 16 + n
                if n >= 1 and msg[at - 1] == 0 and msg[at] in (0, 1):
                    port = msg[16 : at - 1].decode()
                    tx = msg[at] == 1
                    at += 1 + (-(at - 3) % 4)  # the sequence's length: aligned to 4 from the payload's start
                    (k,) = struct.unpack_from("<I", msg, at)
                    if at + 4 + k == len(msg):
                        return SerialLine(sec + nsec * 1e-9, tx, msg[at + 4 :], port)
        except (struct.error, UnicodeDecodeError, IndexError):
            pass
        dec = self.generic(msg)
        try:
            stamp = dec.header.stamp
            return SerialLine(stamp.sec + stamp.nanosec * 1e-9, bool(dec.tx), bytes(dec.data), str(dec.header.frame_id))
        except Exception as exc:
            raise self._error(exc) from None

    def _telemetry(self, fast: np.ndarray, recs: Any, slow: np.ndarray, decoded: list[Any]) -> Telemetry:
        k = fast.size
        n = self.n_models
        if n is None:  # no layout: the first message's bank size
            n = self.n_models = len(decoded[0].cost) if decoded else 0
        scalars = np.empty((k, len(SCALARS)))
        cost = np.empty((k, n))
        m = self.theta_len
        if m is None:  # no layout: the first message's
            m = self.theta_len = len(decoded[0].theta_hat) if decoded else 3 * n
        theta = np.empty((k, m))
        if recs is not None and recs.size:
            names = recs.dtype.names or ()
            for i, name in enumerate(SCALARS):
                scalars[fast, i] = recs[name] if name in names else np.nan
            cost[fast] = recs["cost"]
            theta[fast] = recs["theta_hat"]
        for i, dec in zip(slow.tolist(), decoded, strict=True):
            row = [
                float(getattr(dec, name, np.nan) if name in OPTIONAL_SCALARS else getattr(dec, name))
                for name in SCALARS
            ]
            if len(dec.cost) != n or len(dec.theta_hat) != m:
                raise LogError(f"{self.log.path}: telemetry of different model banks in one file: not one run")
            scalars[i] = row
            cost[i] = list(dec.cost)
            theta[i] = list(dec.theta_hat)
        return Telemetry(scalars, cost, theta)

    def _frames(self, fast: np.ndarray, recs: Any, slow: np.ndarray, decoded: list[Any]) -> Frames:
        k = fast.size
        out = Frames(
            np.empty(k),
            np.full(k, self.topic == TOPIC_TX),
            np.empty(k, np.uint32),
            np.empty(k, np.uint8),
            np.zeros((k, 8), np.uint8),
            np.empty(k, bool),
            np.empty(k, object),
        )
        if recs is not None and recs.size:
            assert self.layout is not None
            out.t[fast] = recs["header.stamp.sec"].astype(np.float64) + recs["header.stamp.nanosec"] * 1e-9
            out.can_id[fast] = recs["id"]
            out.dlc[fast] = recs["dlc"]
            out.data[fast] = recs["data"]
            out.rtr[fast] = recs["is_rtr"]
            out.channel[fast] = self.layout.strings["header.frame_id"]
        for i, dec in zip(slow.tolist(), decoded, strict=True):
            out.t[i] = dec.header.stamp.sec + dec.header.stamp.nanosec * 1e-9
            out.can_id[i] = dec.id
            out.dlc[i] = dec.dlc
            payload = bytes(dec.data[:8])
            out.data[i, : len(payload)] = np.frombuffer(payload, np.uint8)
            out.rtr[i] = bool(dec.is_rtr)
            out.channel[i] = dec.header.frame_id
        return out

    def _truth(self, fast: np.ndarray, recs: Any, slow: np.ndarray, decoded: list[Any]) -> np.ndarray:
        out = np.empty((fast.size, 4))
        if recs is not None and recs.size:
            for i, name in enumerate(("t", "x", "y", "phi")):
                out[fast, i] = recs[name]
        for i, dec in zip(slow.tolist(), decoded, strict=True):
            out[i] = (dec.t, dec.x, dec.y, dec.phi)
        return out


def check_readable(log: LogFile, counts: dict[str, int]) -> None:
    """After a whole walk: LogError for a file without the flight log's channels or without a readable message."""
    log.check_foreign()
    if not counts and not log.finished and not log.damaged:
        raise LogError(f"{log.path}: truncated MCAP file, no readable messages")


def load(path: str | Path, frames: bool = True) -> FlightLog:
    """Read a whole flight log into memory (``frames=False``: without its CAN frames and serial lines)."""
    with LogFile(path) as log:
        topics = ALL_TOPICS if frames else ALL_TOPICS - {*FRAME_TOPICS, TOPIC_SERIAL}
        tel: list[Telemetry] = []
        fr: list[Frames] = []
        events: list[tuple[float, str, str]] = []
        truth: list[np.ndarray] = []
        serial: list[SerialLine] = []
        counts: dict[str, int] = {}
        if log.has_data_crc:
            log.verify()  # the data section's CRC: a failure outside the chunks is a damage note, as export's
        for b in log.batches(topics):
            for k, v in b.counts.items():
                counts[k] = counts.get(k, 0) + v
            if b.telemetry is not None:
                tel.append(b.telemetry)
            if b.frames is not None:
                fr.append(b.frames)
            events.extend(b.events)
            if b.truth is not None:
                truth.append(b.truth)
            serial.extend(b.serial)
        check_readable(log, counts)
        widths = {t.cost.shape[1] for t in tel}
        if len(widths) > 1:  # banks of different sizes: two runs in one file
            raise LogError(f"{log.path}: telemetry of different model banks in one file: not one run")
        if tel:
            t_all = _concat(TOPIC_TELEMETRY, tel)
            arr, cost, theta = t_all.scalars, t_all.cost, t_all.theta_hat
        else:
            arr, cost, theta = np.zeros((0, len(SCALARS))), np.zeros((0, 0)), np.zeros((0, 0))
        tr = np.concatenate(truth) if truth else np.zeros((0, 4))
        return FlightLog(
            path=log.path,
            finished=log.finished,
            telemetry={name: arr[:, i] for i, name in enumerate(SCALARS)},
            cost=cost,
            theta_hat=theta,
            frames=[f for part in fr for f in part.rows()],
            events=events,
            truth={"t": tr[:, 0], "x": tr[:, 1], "y": tr[:, 2], "phi": tr[:, 3]},
            metadata=log.metadata,
            counts=counts,
            problem=log.problem,
            damaged=log.damaged,
            damage_notes=log.damage_notes,
            serial=serial,
        )


def active_theta(log: FlightLog) -> np.ndarray:
    """The active model's theta_hat per step, shape (steps, 3), or (steps, 7) with the friction terms (D83)."""
    return theta_of_active(log.telemetry["active_model"], log.theta_hat, log.n_models)


def theta_of_active(active_model: np.ndarray, theta_hat: np.ndarray, n: int) -> np.ndarray:
    """The active model's theta_hat per step from the active models (1..n) and every model's estimates (3 entries
    per model, or 7 with the friction terms: read from ``theta_hat``'s width)."""
    if n == 0:
        return np.zeros((0, 3))
    idx = active_model.astype(int) - 1
    k = theta_hat.shape[1] // n if theta_hat.ndim == 2 else 0
    if k not in (3, 7) or theta_hat.shape != (len(idx), k * n) or (idx.size and (idx.min() < 0 or idx.max() >= n)):
        return np.zeros((0, 3))  # not one bank's estimates per step (a foreign file)
    th = theta_hat.reshape(len(idx), n, k)
    out: np.ndarray = th[np.arange(len(idx)), idx]
    return out


def position(log: FlightLog) -> tuple[np.ndarray, np.ndarray, str]:
    """(x, y) of Pa per step: the true pose when the log has one (simulation), else odometry."""
    t = log.telemetry["t"]
    if log.truth["t"].size == t.size and t.size:
        return log.truth["x"], log.truth["y"], "true pose"
    return log.telemetry["x_odo"], log.telemetry["y_odo"], "odometry"
