"""The writer process's side of the flight recorder (:mod:`wmr_rt.flightlog.recorder` is the controller's): the MCAP
file's schemas, channels and encoders, and the draining of the rings (:class:`~wmr_rt.flightlog.producer.telemetry.
BatchTaker`) and of the event and truth queues into it, a block of messages at a time (D73). Run by
:mod:`wmr_rt.flightlog.writer`'s ``__main__``; the log's topics and schemas are the recorder's
(:func:`~wmr_rt.flightlog.recorder.log_topics`).
"""

from __future__ import annotations

import queue
import struct
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from wmr_rt import status
from wmr_rt.drive.frame_io import REMOTE
from wmr_rt.flightlog.producer.telemetry import FRAME_PAYLOAD, N_SCALARS, SCALARS, SERIAL_PAYLOAD, BatchTaker
from wmr_rt.flightlog.recorder import (
    FRAME_SCHEMA,
    TOPIC_EVENTS,
    TOPIC_RX,
    TOPIC_SERIAL,
    TOPIC_TELEMETRY,
    TOPIC_TRUTH,
    TOPIC_TX,
    TRUTH_SCHEMA,
    log_topics,
    telemetry_schema,
)
from wmr_rt.flightlog.writer import cdr
from wmr_rt.flightlog.writer.mcap_block import BlockWriter


class Sink:
    """The MCAP side: schemas, channels, encoders, and draining the rings and queues into the file."""

    def __init__(
        self,
        path: Path,
        ring: BatchTaker,
        frames: BatchTaker,
        n_models: int,
        channel: str,
        metadata: Mapping[str, Mapping[str, str]],
        events: Any,
        truth: Any,
        epoch_ns: int = 0,
        n_theta: int = 3,
        serial: BatchTaker | None = None,
    ) -> None:
        self.epoch_ns = epoch_ns  # log time of session time 0
        self.ring = ring
        self.frames = frames
        self.serial = serial  # the serial lines' ring (None: a writer without one)
        self._serial_part = b""  # a record's bytes so far, while its rows have ``more`` set
        self.n = n_models
        self.n_theta = n_theta  # entries of each model's theta_hat: 3, 7 with the friction terms (D83)
        self.channel = channel
        self.events = events
        self.truth = truth
        self.written = {"telemetry": 0, "frames": 0, "events": 0, "serial": 0}
        self._fh = path.open("wb")
        # zstd chunks, the data-section CRC (a reader verifies every chunk in one pass over the bytes, D36): the
        # file mcap's Writer writes, a block of messages per call (D73).
        self._w = BlockWriter(self._fh)
        self._w.start(profile="ros2", library="wmr-rt flight recorder")
        self._enc: dict[str, Any] = {}
        self._ch: dict[str, int] = {}
        for topic, name, text in log_topics(n_theta):  # the telemetry's comment names theta_hat's entries
            schema_id = self._w.register_schema(name, "ros2msg", text.encode())
            self._ch[topic] = self._w.register_channel(topic, "cdr", schema_id)
            self._enc[topic] = cdr.encoder(name, text)
        # The fixed-size channels, encoded a block of rows at a time (the events stay one message at a time).
        self._tel_layout = cdr.FixedLayout(
            "wmr_rt/msg/Telemetry",
            telemetry_schema(n_theta),
            lengths={"cost": n_models, "theta_hat": n_theta * n_models},
        )
        self._tel_columns = [(name, i) for i, name in enumerate(SCALARS)]
        self._i_stamp = SCALARS.index("stamp")
        self._frame_layout = cdr.FixedLayout("can_msgs/msg/Frame", FRAME_SCHEMA, strings={"header.frame_id": channel})
        self._truth_layout = cdr.FixedLayout("wmr_rt/msg/Pose", TRUTH_SCHEMA)
        for name, data in metadata.items():
            self._w.add_metadata(name, dict(data))
        # n_theta only when it is not the paper's 3 (a log without friction is byte for byte as before; readers take
        # the length from the messages themselves).
        models_meta = {"n_models": str(n_models)} | ({"n_theta": str(n_theta)} if n_theta != 3 else {})
        self._w.add_metadata("wmr_rt.models", models_meta)
        self._w.flush()  # header, schemas, channels, metadata on disk now
        self._fh.flush()  # and written to the OS: a full disk or /dev/full fails here, before the run starts
        self._last_status = 0
        self._last_active = 0
        self.live: Any = None  # a LiveView (wmr_rt.flightlog.writer.live): the same messages, served to Foxglove

    def run(self, stop: Callable[[], bool], chunk_seconds: float, poll_seconds: float) -> None:
        """Drain until ``stop()``; close a chunk at least every ``chunk_seconds``."""
        next_flush = time.monotonic() + chunk_seconds
        while not stop():
            self.drain(until_empty=False)
            now = time.monotonic()
            if now >= next_flush:
                self._w.flush()  # a SIGKILL loses at most ~chunk_seconds
                self._fh.flush()
                next_flush = now + chunk_seconds
            time.sleep(poll_seconds)
        self.drain()

    def _ns(self, t: float) -> int:
        """Log time [ns] of session time ``t`` [s]."""
        return max(0, self.epoch_ns + round(t * 1e9))

    def _write(self, topic: str, t: float, msg: dict[str, Any], ns: int | None = None) -> None:
        ns = self._ns(t) if ns is None else ns
        data = self._enc[topic](msg)
        self._w.add_message(self._ch[topic], log_time=ns, publish_time=ns, data=data, sequence=0)
        if self.live is not None:
            self.live.log(topic, data, ns)

    def drain(self, until_empty: bool = True) -> None:
        """What is available, a block of rows at a time: each block encoded at once into its messages' CDR bytes
        (:class:`~wmr_rt.flightlog.writer.cdr.FixedLayout`)
        and written as one block of MCAP records (D73). Between polls
        (``until_empty`` false) a ring is read again only while it gave a full block: a producer faster than the
        writer's poll would otherwise be followed a few rows per block, each block's fixed cost for a few messages."""
        ring_full = len(self.ring.out)
        frames_full = len(self.frames.out)
        while self._telemetry_block() >= ring_full or (until_empty and self.ring.pending()):
            pass
        while self._frame_block() >= frames_full or (until_empty and self.frames.pending()):
            pass
        serial = self.serial
        if serial is not None:
            while self._serial_block() >= len(serial.out) or (until_empty and serial.pending()):
                pass
        while True:
            try:
                t, kind, text = self.events.get_nowait()
            except queue.Empty:
                break
            self._event(t, kind, text)
        poses = []
        while True:
            try:
                poses.append(self.truth.get_nowait())
            except queue.Empty:
                break
        if poses:
            self._truth_block(np.concatenate(poses) if len(poses) > 1 else poses[0])

    def _truth_block(self, poses: Any) -> None:
        rec = self._truth_layout.empty(len(poses))
        for i, name in enumerate(("t", "x", "y", "phi")):
            rec[name] = poses[:, i]
        data = rec.tobytes()
        times = self._log_times(poses[:, 0])
        self._w.add_messages(self._ch[TOPIC_TRUTH], times, data)
        if self.live is not None:
            self.live.block(TOPIC_TRUTH, data, self._truth_layout.size, times.tolist())

    def _log_times(self, t: Any) -> np.ndarray[Any, Any]:
        """Log times [ns] of session times ``t`` [s], as :meth:`_ns` (round half to even, then the epoch)."""
        ns = np.rint(t * 1e9).astype(np.int64) + np.int64(self.epoch_ns)
        out: np.ndarray[Any, Any] = np.maximum(ns, 0)
        return out

    def _telemetry_block(self) -> int:
        rows = self.ring.take()
        k = len(rows)
        if k == 0:
            return 0
        lay = self._tel_layout
        rec = lay.empty(k)
        for name, col in self._tel_columns:
            rec[name] = rows[:, col]
        n = self.n
        rec["cost"] = rows[:, N_SCALARS : N_SCALARS + n]
        rec["theta_hat"] = rows[:, N_SCALARS + n : N_SCALARS + (1 + self.n_theta) * n]
        data = rec.tobytes()
        stamps = rows[:, self._i_stamp]
        times = self._log_times(stamps)
        self._w.add_messages(self._ch[TOPIC_TELEMETRY], times, data)
        if self.live is not None:
            self.live.block(TOPIC_TELEMETRY, data, lay.size, times.tolist())
        self.written["telemetry"] += k
        self._telemetry_events(rec, stamps)
        return k

    def _telemetry_events(self, rec: Any, stamps: Any) -> None:
        """Model switches and status changes within a block (and against the block before it)."""
        active = rec["active_model"].astype(np.int64)
        st = rec["status"].astype(np.int64)
        prev_active = np.concatenate(([self._last_active], active[:-1]))
        prev_status = np.concatenate(([self._last_status], st[:-1]))
        changed = np.flatnonzero(((prev_active != 0) & (active != prev_active)) | (st != prev_status))
        for i in changed.tolist():
            t = float(stamps[i])
            a, pa, code, pc = int(active[i]), int(prev_active[i]), int(st[i]), int(prev_status[i])
            if pa and a != pa:
                self._event(t, "switch", f"model {pa} -> {a}")
            if code != pc:
                self._event(t, "status", f"status {status.name(code)}")
        self._last_active = int(active[-1])
        self._last_status = int(st[-1])

    def _frame_block(self) -> int:
        rows = self.frames.take()
        k = len(rows)
        if k == 0:
            return 0
        lay = self._frame_layout
        rec = lay.empty(k)
        ns = self._log_times(rows[:, 0])
        direction = rows[:, 1].astype(np.int64)
        remote = direction >= REMOTE
        rec["header.stamp.sec"] = ns // 1_000_000_000
        rec["header.stamp.nanosec"] = ns % 1_000_000_000
        rec["id"] = (rows[:, 2].astype(np.int64) << 5) | rows[:, 3].astype(np.int64)
        rec["is_rtr"] = remote
        rec["is_extended"] = False
        rec["is_error"] = False
        rec["dlc"] = rows[:, 4]
        payload = np.ascontiguousarray(rows[:, FRAME_PAYLOAD]).view(np.uint8).reshape(k, 8)  # the bytes as stored
        rec["data"] = np.where(remote[:, None], 0, payload)
        data = rec.tobytes()
        size = lay.size
        sent = direction % REMOTE
        self._w.add_messages(np.where(sent != 0, self._ch[TOPIC_TX], self._ch[TOPIC_RX]).astype(np.uint16), ns, data)
        live = self.live
        if live is not None and (live.wants(TOPIC_TX) or live.wants(TOPIC_RX)):
            for i, (t_ns, is_tx) in enumerate(zip(ns.tolist(), sent.tolist(), strict=True)):
                live.log(TOPIC_TX if is_tx else TOPIC_RX, data[i * size : (i + 1) * size], t_ns)
        self.written["frames"] += k
        return k

    def _serial_block(self) -> int:
        """The serial ring's rows (:meth:`~wmr_rt.flightlog.producer.telemetry.TelemetrySource.serial_tap`) as
        ``/serial/lines`` messages, one per line: a TX record's lines split at their ``\\n``, an RX record is one
        line; a record's rows with ``more`` set are joined to the next (across blocks too)."""
        assert self.serial is not None
        rows = self.serial.take()
        k = len(rows)
        if k == 0:
            return 0
        payload = np.ascontiguousarray(rows[:, SERIAL_PAYLOAD:]).view(np.uint8).tobytes()
        width = len(payload) // k
        ch = self._ch[TOPIC_SERIAL]
        live = self.live
        port = self.channel.encode()
        head = _serial_head(port)
        n_lines = 0
        for i, (t, direction, n, more) in enumerate(rows[:, :SERIAL_PAYLOAD].tolist()):
            data = self._serial_part + payload[i * width : i * width + int(n)]
            if more:
                self._serial_part = data
                continue
            self._serial_part = b""
            tx = direction != 0.0
            ns = self._ns(t)
            if tx:
                lines = data.split(b"\n")
                if lines[-1] == b"":
                    lines.pop()  # the last line's ending
            else:
                lines = [data]
            for line in lines:
                msg = encode_serial_line(head, ns, tx, line)
                self._w.add_message(ch, log_time=ns, publish_time=ns, data=msg, sequence=0)
                if live is not None:
                    live.log(TOPIC_SERIAL, msg, ns)
                n_lines += 1
        self.written["serial"] += n_lines
        return k

    def _event(self, t: float, kind: str, text: str) -> None:
        self._write(TOPIC_EVENTS, t, {"t": t, "kind": kind, "text": text})
        self.written["events"] += 1

    def finish(self) -> None:
        """Drop counts, summary, indexes; close the file."""
        dropped = {"telemetry": str(int(self.ring.dropped)), "frames": str(int(self.frames.dropped))}
        if self.serial is not None and self.serial.c[0] > 0.0:  # a session with a serial port (CAN's: as before)
            dropped["serial"] = str(int(self.serial.dropped))
        self._w.add_metadata("wmr_rt.dropped", dropped)
        self._w.finish()
        self._fh.close()


_CDR_LE = b"\x00\x01\x00\x00"  # the CDR little-endian encapsulation header
_STAMP = struct.Struct("<iI")
_U32 = struct.Struct("<I")


def _serial_head(frame_id: bytes) -> tuple[bytes, int]:
    """What every ``/serial/lines`` message of a port shares after its stamp: header.frame_id as CDR (its length with
    the NUL, its bytes, the NUL), and where ``tx`` falls (the offset from the payload's start, after the 4-byte
    encapsulation header)."""
    fid = _U32.pack(len(frame_id) + 1) + frame_id + b"\x00"
    return fid, 8 + len(fid)


def encode_serial_line(head: tuple[bytes, int], ns: int, tx: bool, line: bytes) -> bytes:
    """One ``wmr_rt/msg/SerialLine`` (:data:`~wmr_rt.flightlog.recorder.SERIAL_SCHEMA`) in CDR, as
    :func:`~wmr_rt.flightlog.writer.cdr.encoder` writes it (a test compares them): the stamp of log time ``ns``,
    header.frame_id, ``tx``, then ``data`` (a uint8 sequence: aligned to 4, its length, its bytes)."""
    fid, at = head
    pad = -(at + 1) % 4  # the sequence's length is aligned to 4 from the payload's start
    return b"".join(
        (
            _CDR_LE,
            _STAMP.pack(ns // 1_000_000_000, ns % 1_000_000_000),
            fid,
            b"\x01" if tx else b"\x00",
            bytes(pad),
            _U32.pack(len(line)),
            line,
        )
    )
