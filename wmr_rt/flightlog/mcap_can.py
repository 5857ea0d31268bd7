"""python-can MCAP support: ``can.Logger("run.mcap")``, ``can.LogReader("run.mcap")``, ``can_logger``, ``can_player``.

Registered through python-can's ``can.io.message_writer`` / ``can.io.message_reader`` entry points for the
``.mcap`` suffix. The layout is the flight recorder's: ``can_msgs/msg/Frame`` (ros2msg + cdr) on ``/can/rx`` and
``/can/tx``, the interface/channel in ``header.frame_id``; so a flight log can be replayed with ``can_player``
and a ``can_logger`` capture opened with ``wmr-rt log frames``.
"""

from __future__ import annotations

import io
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import can
from can.io.generic import MessageReader, MessageWriter
from mcap.records import Channel, Message, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType
from mcap.writer import Writer as McapWriter
from mcap_ros2.decoder import DecoderFactory

from wmr_rt.flightlog.cdr import encoder
from wmr_rt.flightlog.recorder import FRAME_SCHEMA, TOPIC_RX, TOPIC_TX

_FRAME = "can_msgs/msg/Frame"


class McapWriterPlugin(MessageWriter):
    """Writes python-can messages as ``can_msgs/msg/Frame`` to an MCAP file."""

    def __init__(self, file: Any, **kwargs: Any) -> None:
        self._fh = open(file, "wb") if isinstance(file, str | Path) else file  # noqa: SIM115 - closed in stop()
        self._own = isinstance(file, str | Path)
        self._w = McapWriter(self._fh, compression=CompressionType.ZSTD)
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
    """Reads ``can_msgs/msg/Frame`` messages from ``/can/rx`` and ``/can/tx`` of an MCAP file, in file order."""

    def __init__(self, file: Any, **kwargs: Any) -> None:
        if isinstance(file, str | Path):
            self._raw = Path(file).read_bytes()
        else:
            self._raw = file.read()

    def __iter__(self) -> Iterator[can.Message]:
        schemas: dict[int, Schema] = {}
        channels: dict[int, Channel] = {}
        decoders: dict[int, Any] = {}
        factory = DecoderFactory()
        for rec in StreamReader(io.BytesIO(self._raw), skip_magic=False).records:
            if isinstance(rec, Schema):
                schemas[rec.id] = rec
            elif isinstance(rec, Channel):
                channels[rec.id] = rec
            elif isinstance(rec, Message):
                ch = channels[rec.channel_id]
                if ch.topic not in (TOPIC_RX, TOPIC_TX):
                    continue
                dec = decoders.get(rec.channel_id)
                if dec is None:
                    dec = factory.decoder_for(ch.message_encoding, schemas[ch.schema_id])
                    decoders[rec.channel_id] = dec
                assert dec is not None
                f = dec(rec.data)
                yield can.Message(
                    timestamp=f.header.stamp.sec + f.header.stamp.nanosec * 1e-9,
                    arbitration_id=f.id,
                    is_extended_id=f.is_extended,
                    is_remote_frame=f.is_rtr,
                    is_error_frame=f.is_error,
                    dlc=f.dlc,
                    data=bytes(f.data[: f.dlc]) if not f.is_rtr else None,
                    channel=f.header.frame_id or None,
                    is_rx=ch.topic == TOPIC_RX,
                )

    def stop(self) -> None:
        """Nothing to release (the file was read at open)."""
