"""python-can MCAP support: ``can.Logger("run.mcap")``, ``can.LogReader("run.mcap")``, ``can_logger``, ``can_player``.

Registered through python-can's ``can.io.message_writer`` / ``can.io.message_reader`` entry points for the
``.mcap`` suffix. The layout is the flight recorder's: ``can_msgs/msg/Frame`` (ros2msg + cdr) on ``/can/rx`` and
``/can/tx``, the interface/channel in ``header.frame_id``; so a flight log can be replayed with ``can_player``
and a ``can_logger`` capture opened with ``wmr-rt log frames``.

Errors (decided): a cut file ends the iteration and a damaged chunk is skipped, each with a warning on the
``can.io.mcap`` logger, while a file that is not an MCAP log of ``can_msgs/msg/Frame`` raises
:class:`can.CanOperationError` naming it (:class:`OSError` if it cannot be opened, as python-can's own readers).
"""

from __future__ import annotations

import io
import logging
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import can
from can.io.generic import MessageReader, MessageWriter
from mcap.records import Channel, Chunk, DataEnd, Message, Schema
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.writer import CompressionType
from mcap.writer import Writer as McapWriter
from mcap_ros2.decoder import DecoderFactory

from wmr_rt.flightlog.recorder import FRAME_SCHEMA, TOPIC_RX, TOPIC_TX
from wmr_rt.flightlog.writer.cdr import encoder

_FRAME = "can_msgs/msg/Frame"
_CAN_TOPICS = (TOPIC_RX, TOPIC_TX)
MAGIC = b"\x89MCAP0\r\n"
#: Warnings of the reader (a cut file, a damaged chunk), under python-can's logger: its tools' verbosity applies.
_LOG = logging.getLogger("can.io.mcap")


class McapWriterPlugin(MessageWriter):
    """Writes python-can messages as ``can_msgs/msg/Frame`` to an MCAP file."""

    def __init__(self, file: Any, **kwargs: Any) -> None:
        self._fh = open(file, "wb") if isinstance(file, str | Path) else file  # noqa: SIM115 - closed in stop()
        self._own = isinstance(file, str | Path)
        # The data-section CRC lets a reader verify every chunk in one pass over the bytes (D36).
        self._w = McapWriter(self._fh, compression=CompressionType.ZSTD, enable_data_crcs=True)
        self._w.start(profile="ros2", library="wmr-rt python-can plugin")
        schema = self._w.register_schema(_FRAME, "ros2msg", FRAME_SCHEMA.encode())
        self._ch = {topic: self._w.register_channel(topic, "cdr", schema) for topic in (TOPIC_RX, TOPIC_TX)}
        self._enc = encoder(_FRAME, FRAME_SCHEMA)
        self._count = 0

    def on_message_received(self, msg: can.Message) -> None:
        """Write one message (python-can's Listener interface)."""
        t = float(msg.timestamp)
        sec = int(t)
        data = bytes(msg.data)[:8].ljust(8, b"\0")
        frame = {
            "header": {
                "stamp": {"sec": sec, "nanosec": round((t - sec) * 1e9) % 1_000_000_000},
                "frame_id": str(msg.channel if msg.channel is not None else ""),
            },
            "id": msg.arbitration_id,
            "is_rtr": msg.is_remote_frame,
            "is_extended": msg.is_extended_id,
            "is_error": msg.is_error_frame,
            "dlc": msg.dlc,
            "data": list(data),
        }
        ns = max(0, round(t * 1e9))
        topic = TOPIC_RX if msg.is_rx else TOPIC_TX
        self._w.add_message(self._ch[topic], log_time=ns, publish_time=ns, data=self._enc(frame), sequence=self._count)
        self._count += 1

    def file_size(self) -> int:
        """Bytes written so far."""
        return int(self._fh.tell())

    def stop(self) -> None:
        """Finish the file (summary and indexes)."""
        self._w.finish()  # type: ignore[no-untyped-call]
        if self._own:
            self._fh.close()


class McapReaderPlugin(MessageReader):
    """Reads ``can_msgs/msg/Frame`` messages from ``/can/rx`` and ``/can/tx`` of an MCAP file, in file order.

    The file is read at open (:class:`OSError` if it cannot be, as python-can's own readers); iteration checks each
    chunk's CRC, skips a damaged chunk with a warning, ends with a warning where a cut file ends, and raises
    :class:`can.CanOperationError` for anything that is not such a log (module docstring).
    """

    def __init__(self, file: Any, **kwargs: Any) -> None:
        own = isinstance(file, str | Path)
        fh = open(file, "rb") if own else file  # noqa: SIM115 - closed below
        try:
            self._name = str(file) if own else str(getattr(file, "name", "MCAP stream"))
            # The magic first: a device or a pipe of something else is never read whole.
            head = bytes(fh.read(len(MAGIC)))
            if not head:
                raise can.CanOperationError(f"{self._name}: empty file, not an MCAP log")
            if head != MAGIC and not (len(head) < len(MAGIC) and MAGIC.startswith(head)):  # shorter: cut in the magic
                raise can.CanOperationError(f"{self._name}: not an MCAP file (bad magic)")
            self._raw = head + bytes(fh.read())
        finally:
            if own:
                fh.close()

    def __iter__(self) -> Iterator[can.Message]:
        name, raw = self._name, self._raw
        buf = io.BytesIO(raw)
        # A record that runs past the end reads as far as the file goes (a BytesIO allocates no more) and fails there.
        records = StreamReader(buf, skip_magic=False, emit_chunks=True).records
        schemas: dict[int, Schema] = {}
        channels: dict[int, Channel] = {}
        decoders: dict[int, Callable[[bytes], Any] | None] = {}  # None: a channel of another topic, skipped
        factory = DecoderFactory()
        damaged = lost = 0
        cut = False
        while True:
            at = buf.tell()
            try:
                rec = next(records)
            except StopIteration:
                break
            except Exception as exc:  # mcap raises EndOfFile, struct.error, UnicodeDecodeError... for a bad record
                if buf.tell() < len(raw):
                    raise can.CanOperationError(f"{name}: unreadable MCAP record at byte {at} ({_why(exc)})") from None
                inside = f", inside the record at byte {at}" if at < len(raw) else ""
                _LOG.warning(
                    "%s: cut at byte %d%s (a killed run or a copy in progress): read the messages of its complete "
                    "chunks",
                    name,
                    len(raw),
                    inside,
                )
                cut = True
                break
            if isinstance(rec, DataEnd):
                break  # the summary section follows: it repeats definitions and indexes, no messages
            if isinstance(rec, Chunk):
                try:
                    inner = breakup_chunk(rec, validate_crc=True)
                except Exception as exc:  # a CRC mismatch, or zstandard/lz4's own error for undecodable data
                    damaged += 1
                    _LOG.warning(
                        "%s: skipped a damaged chunk (messages logged from %.6f to %.6f s): %s",
                        name,
                        rec.message_start_time * 1e-9,
                        rec.message_end_time * 1e-9,
                        _why(exc),
                    )
                    continue
            else:
                inner = [rec]
            for r in inner:
                if isinstance(r, Schema):
                    schemas[r.id] = r
                elif isinstance(r, Channel):
                    channels[r.id] = r
                    decoders.pop(r.id, None)
                elif isinstance(r, Message):
                    if r.channel_id not in decoders:
                        ch = channels.get(r.channel_id)
                        if ch is None:  # its channel was defined in a damaged chunk
                            lost += 1
                            continue
                        decoders[r.channel_id] = self._decoder(ch, schemas, factory)
                    dec = decoders[r.channel_id]
                    if dec is not None:
                        yield self._message(dec, r, channels[r.channel_id].topic)
        if lost:
            _LOG.warning("%s: skipped %d messages whose channel was defined in a damaged chunk", name, lost)
        if damaged or any(ch.topic in _CAN_TOPICS for ch in channels.values()) or (cut and not channels):
            return  # (a file cut before its first chunk holds nothing to read, and the warning said so)
        topics = ", ".join(sorted({ch.topic for ch in channels.values()})) or "none"
        raise can.CanOperationError(
            f"{name}: an MCAP file without a /can/rx or /can/tx channel (its channels: {topics})"
        )

    def _decoder(
        self, ch: Channel, schemas: dict[int, Schema], factory: DecoderFactory
    ) -> Callable[[bytes], Any] | None:
        """The decoder of a CAN channel; None for a channel of another topic; refuses a foreign schema or encoding."""
        if ch.topic not in _CAN_TOPICS:
            return None
        schema = schemas.get(ch.schema_id)
        what = f"{schema.name} ({schema.encoding})" if schema is not None else f"schema {ch.schema_id} (undefined)"
        if schema is None or schema.name != _FRAME or schema.encoding != "ros2msg" or ch.message_encoding != "cdr":
            raise can.CanOperationError(
                f"{self._name}: channel {ch.topic} holds {what} in {ch.message_encoding or 'no encoding'}, "
                f"not {_FRAME} (ros2msg) in cdr"
            )
        try:
            dec = factory.decoder_for(ch.message_encoding, schema)
        except Exception as exc:  # mcap_ros2's parser raises its own and ValueError for a definition it cannot read
            raise can.CanOperationError(
                f"{self._name}: channel {ch.topic}: {_FRAME} schema unreadable ({_why(exc)})"
            ) from None
        if dec is None:  # pragma: no cover - the checks above are the factory's own conditions
            raise can.CanOperationError(f"{self._name}: channel {ch.topic}: no decoder for {what}")
        return dec

    def _message(self, dec: Callable[[bytes], Any], rec: Message, topic: str) -> can.Message:
        try:
            f = dec(rec.data)
            return can.Message(
                timestamp=f.header.stamp.sec + f.header.stamp.nanosec * 1e-9,
                arbitration_id=f.id,
                is_extended_id=f.is_extended,
                is_remote_frame=f.is_rtr,
                is_error_frame=f.is_error,
                dlc=f.dlc,
                data=bytes(f.data[: f.dlc]) if not f.is_rtr else None,
                channel=f.header.frame_id or None,
                is_rx=topic == TOPIC_RX,
            )
        except Exception as exc:  # the cdr decoder's struct.error, IndexError, UnicodeDecodeError...
            raise can.CanOperationError(
                f"{self._name}: the {_FRAME} on {topic} logged at {rec.log_time} ns does not decode ({_why(exc)})"
            ) from None

    def stop(self) -> None:
        """Nothing to release (the file was read at open)."""


def _why(exc: BaseException) -> str:
    """An exception as one short line."""
    text = " ".join(str(exc).split())
    return f"{type(exc).__name__}: {text[:200]}" if text else type(exc).__name__
