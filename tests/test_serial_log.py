"""The flight log's serial channel (issue 29 item 5, the ASCII family's lines): ``/serial/lines`` records every line
the robot writes and reads on its port, with its time and direction; the bytes read back exactly (across the
serial ring's records, a long line in several), their CDR is the reference serializer's, ``wmr-rt log frames`` lists
them, and a log written before the channel (its lines as CAN-frame pieces with ids 0x800 + piece) still reads."""

from __future__ import annotations

import io
import random
from pathlib import Path

import pytest

from hil.rig import LoopbackRig
from hil.scenario import load_scenario
from wmr_rt.cli.main import main
from wmr_rt.drive.frame_io import RX, TX
from wmr_rt.flightlog.producer.telemetry import SERIAL_BYTES, SERIAL_NODE, TelemetrySource
from wmr_rt.flightlog.reader.reader import LogFile, SerialLine, load
from wmr_rt.flightlog.recorder import FRAME_SCHEMA, SERIAL_SCHEMA, TOPIC_SERIAL, TOPIC_TX, FlightRecorder
from wmr_rt.flightlog.writer.sink import _serial_head, encode_serial_line


def test_the_serial_line_encoder_writes_the_reference_serializers_bytes() -> None:
    """``encode_serial_line`` (the writer's hand-made CDR) against mcap-ros2-support's own writer on 300 random lines
    (empty ones, NUL and 0xFF bytes, up to 300 bytes; ports of every length mod 4 for the alignments), byte for
    byte; and the reader's decoding of them back."""
    from mcap.reader import make_reader
    from mcap_ros2.writer import Writer

    from wmr_rt.flightlog.reader.reader import _Decoder

    rng = random.Random(29)
    msgs = []
    for _ in range(300):
        port = rng.choice(["", "s", "se", "ser", "serial:/dev/ttyACM0@921600"])
        line = bytes(rng.randrange(256) for _ in range(rng.choice([0, 1, 2, 3, 17, 64, 65, 300])))
        ns = rng.randrange(2**62)
        msgs.append((port, ns, rng.random() < 0.5, line))
    buf = io.BytesIO()
    w = Writer(buf)
    schema = w.register_msgdef("wmr_rt/msg/SerialLine", SERIAL_SCHEMA)
    for i, (port, ns, tx, line) in enumerate(msgs):
        stamp = {"sec": ns // 10**9 % 2**31, "nanosec": ns % 10**9}
        w.write_message("/t", schema, {"header": {"stamp": stamp, "frame_id": port}, "tx": tx, "data": line}, i, i)
    w.finish()  # type: ignore[no-untyped-call]
    buf.seek(0)
    reference = [m.data for _, _, m in make_reader(buf).iter_messages()]
    mine = [
        encode_serial_line(_serial_head(port.encode()), ns // 10**9 % 2**31 * 10**9 + ns % 10**9, tx, line)
        for port, ns, tx, line in msgs
    ]
    assert mine == reference
    dec = _Decoder.__new__(_Decoder)  # the reader's struct path alone (no file behind it)
    back = [dec._serial(m) for m in mine]
    assert [(s.port, s.tx, s.data) for s in back] == [(p, tx, line) for p, _, tx, line in msgs]


def test_every_serial_line_reads_back_with_its_time_and_direction(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """The tap's records through the shared ring and the writer process into the file: a write of two lines, a reply
    with its ``\\r``, an empty line read, a 150-byte line read (three records) and a 200-byte write of four lines (four
    records), each message the exact bytes of one line without its ``\\n``, with its direction and the tap's time;
    no CAN frame carries them; ``log frames`` lists them in order."""
    rig = LoopbackRig(load_scenario("line"))
    now = [10.0]
    src = TelemetrySource(rig.controller, capacity=64, clock=lambda: now[0])
    src.set_clock(lambda: now[0], 10.0)
    path = tmp_path / "serial.mcap"
    rec = FlightRecorder(path, src, channel="serial:/dev/ttyX@921600", epoch_ns=1_700_000_000 * 10**9)
    long_rx = b"9" * 149 + b"\r"
    big_tx = b"".join(b"w axis0.config.some_long_property_name_xyz%02d 1*99\n" % k for k in range(4))  # 4 x 50 B
    assert len(big_tx) == 200 > 3 * SERIAL_BYTES
    line = bytearray(256)  # the drive's own line buffer: only its first n bytes are the line
    line[:13] = b"1.5 -0.25*41\r"
    writes: list[tuple[float, float, bytearray, int]] = [
        (0.001, TX, bytearray(b"c 0 +000.1000*123\nc 1 -000.1000*100\n"), 36),
        (0.002, RX, line, 13),
        (0.003, RX, bytearray(b""), 0),
        (0.004, RX, bytearray(long_rx), len(long_rx)),
        (0.005, TX, bytearray(big_tx), len(big_tx)),
    ]
    for at, direction, data, n in writes:
        now[0] = 10.0 + at
        src.serial_tap(direction, data, n)
    rec.close()
    log = load(path)
    assert log.frames == []
    t0 = 1_700_000_000.0
    port = "serial:/dev/ttyX@921600"
    expected = [
        SerialLine(t0 + 0.001, True, b"c 0 +000.1000*123", port),
        SerialLine(t0 + 0.001, True, b"c 1 -000.1000*100", port),
        SerialLine(t0 + 0.002, False, b"1.5 -0.25*41\r", port),
        SerialLine(t0 + 0.003, False, b"", port),
        SerialLine(t0 + 0.004, False, long_rx, port),
        *(SerialLine(t0 + 0.005, True, big_tx.split(b"\n")[k], port) for k in range(4)),
    ]
    assert [(s.tx, s.data, s.port) for s in log.serial] == [(s.tx, s.data, s.port) for s in expected]
    assert [round(s.t - t0, 9) for s in log.serial] == [round(s.t - t0, 9) for s in expected]
    assert log.counts[TOPIC_SERIAL] == 9
    assert log.metadata["wmr_rt.dropped"]["serial"] == "0"
    assert main(["log", "frames", str(path), "--limit", "3"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out == [
        f"({t0 + 0.001:17.6f}) {port} TX serial 'c 0 +000.1000*123'",
        f"({t0 + 0.001:17.6f}) {port} TX serial 'c 1 -000.1000*100'",
        f"({t0 + 0.002:17.6f}) {port} RX serial '1.5 -0.25*41\\r'",
    ]
    assert main(["log", "frames", str(path), "--filter", "00E:01F"]) == 0  # CAN ids only: no serial line
    assert capsys.readouterr().out == ""
    assert main(["log", "info", str(path)]) == 0
    info = capsys.readouterr().out.splitlines()
    assert "dropped records: telemetry 0, frames 0, serial lines 0" in info
    assert any(line.split()[:2] == [TOPIC_SERIAL, "9"] for line in info), info


def test_a_log_from_before_the_serial_channel_still_lists_its_lines(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """The old layout: each line as CAN frames of up to 8 bytes on /can/tx and /can/rx, ids 0x800 + the piece's
    index (a piece of 8 bytes continues, a shorter one ends the line): ``log frames`` puts the lines together
    (the reader's frames still hold the pieces), beside an ordinary frame."""
    from mcap_ros2.writer import Writer

    path = tmp_path / "old.mcap"
    t0 = 1_735_689_600
    with path.open("wb") as fh:
        w = Writer(fh)
        schema = w.register_msgdef("can_msgs/msg/Frame", FRAME_SCHEMA)

        def frame(topic: str, ns: int, can_id: int, data: bytes) -> None:
            stamp = {"sec": ns // 10**9, "nanosec": ns % 10**9}
            msg = {
                "header": {"stamp": stamp, "frame_id": "serial:/dev/pts/4"},
                "id": can_id,
                "is_rtr": False,
                "is_extended": False,
                "is_error": False,
                "dlc": len(data),
                "data": list(data.ljust(8, b"\0")),
            }
            w.write_message(topic, schema, msg, log_time=ns, publish_time=ns)

        line = b"r fw_version_major*66"  # 21 bytes: pieces of 8, 8, 5
        for k in range(3):
            frame(TOPIC_TX, t0 * 10**9, SERIAL_NODE << 5 | k, line[8 * k : 8 * k + 8])
        frame("/can/rx", t0 * 10**9 + 10**6, SERIAL_NODE << 5, b"0*48\r")
        frame("/can/rx", t0 * 10**9 + 2 * 10**6, 0x009, bytes(8))
        w.finish()  # type: ignore[no-untyped-call]
    with LogFile(path) as lf:
        lf.check_foreign()
    assert main(["log", "frames", str(path)]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[:2] == [
        f"({t0:17.6f}) serial:/dev/pts/4 TX serial 'r fw_version_major*66'",
        f"({t0 + 0.001:17.6f}) serial:/dev/pts/4 RX serial '0*48\\r'",
    ]
    assert len(out) == 3 and " RX 009 [8] 00 00 00 00 00 00 00 00" in out[2]
    assert [f.can_id for f in load(path).frames] == [0x800, 0x801, 0x802, 0x800, 0x009]
