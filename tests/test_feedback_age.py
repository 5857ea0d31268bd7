"""The age of the encoder estimate each tick used [us]: receive times on the session's clock per FrameIO, the loop's
figure, the telemetry field in the flight log, and ``log info --full``'s percentiles."""

from __future__ import annotations

import socket
import struct
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from hil.hil_run import run_lockstep
from hil.inprocess_bus import InProcessBus
from hil.scenario import load_scenario
from wmr_rt.cli.main import main
from wmr_rt.drive import frame_io
from wmr_rt.drive.frame_io import CAN_FRAME_SIZE, PythonCanIO, RawCanIO
from wmr_rt.drive.odrive_can import Cmd
from wmr_rt.flightlog.producer.step_record import COLUMNS, TELEMETRY
from wmr_rt.flightlog.reader.reader import load

AGE = 250e-6  # [s] how old the emulator's encoder estimates are when they arrive, in the test's bus


class _OldEstimates(InProcessBus):
    """The emulator's side of an in-process pair whose encoder estimates arrive stamped ``AGE`` before the send: as a
    wire would stamp a frame that completed its transmission that long before the robot's tick."""

    def send_data(self, can_id: int, data: Any, timestamp: float | None = None) -> None:
        if timestamp is None and can_id & 0x1F == int(Cmd.GET_ENCODER_ESTIMATES):
            timestamp = self._stamp() - AGE
        super().send_data(can_id, data, timestamp)


def _pair(name: str) -> tuple[InProcessBus, InProcessBus]:
    return InProcessBus(channel=name, blocks=2), _OldEstimates(channel=name, blocks=2)


def test_lockstep_ages_are_the_stamped_ones(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    ages: list[tuple[float, float]] = []
    path = tmp_path / "age.mcap"

    def hook(t: float, emu: Any, loop: Any) -> None:
        ages.append((loop.feedback_age_right, loop.feedback_age_left))

    res = run_lockstep(
        load_scenario("paper-multi"), duration=0.3, buses=_pair("wmr-rt-age"), on_tick=hook, log_path=path
    )
    assert res.result == "completed"
    a = np.array(ages)
    assert len(a) == 301
    assert np.allclose(a, AGE * 1e6, atol=1e-3)  # the simulated times: 250 us, up to float rounding
    # The flight log's telemetry carries it, step by step.
    log = load(path)
    for side in ("right", "left"):
        col = log.telemetry[f"feedback_age_{side}"]
        assert col.size == 301
        assert np.allclose(col, AGE * 1e6, atol=1e-3)
    # log info --full prints its percentiles per wheel.
    capsys.readouterr()
    assert main(["log", "info", "--full", str(path)]) == 0
    out = capsys.readouterr().out
    line = next(x for x in out.splitlines() if x.startswith("feedback age [us]"))
    assert "right p50 250.0 p99 250.0 max 250.0" in line
    assert "left p50 250.0 p99 250.0 max 250.0" in line


def test_ages_without_the_wire_are_zero_in_lockstep() -> None:
    ages: list[float] = []
    run_lockstep(
        load_scenario("paper-multi"),
        duration=0.05,
        on_tick=lambda t, emu, loop: ages.append(loop.feedback_age_right),
    )
    assert ages == [0.0] * len(ages) and len(ages) == 51  # published at the period's end, read at its tick


def test_the_fields_are_telemetry_not_the_simulators_columns() -> None:
    assert "feedback_age_right" in TELEMETRY and "feedback_age_left" in TELEMETRY
    assert "feedback_age_right" not in COLUMNS  # the CSV and the offline record keep their columns


class _Msg:
    def __init__(self, ts: float, can_id: int = 0x009) -> None:
        self.arbitration_id = can_id
        self.is_extended_id = self.is_remote_frame = self.is_error_frame = False
        self.dlc = 8
        self.data = bytearray(8)
        self.timestamp = ts


class _ListBus:
    def __init__(self, msgs: list[_Msg]) -> None:
        self.msgs = msgs
        self.channel_info = "list"

    def recv(self, timeout: float | None = None) -> _Msg | None:
        return self.msgs.pop(0) if self.msgs else None


def _collector(io: Any, got: list[float]) -> Any:
    """A frame handler that keeps each frame's ``io.rx_time``."""

    def handler(node_id: int, cmd_id: int, data: Any, dlc: int) -> int:
        got.append(io.rx_time)
        return 0

    return handler


def _poll_times(io: PythonCanIO) -> list[float]:
    got: list[float] = []
    io.poll(_collector(io, got))
    return got


def test_python_can_epoch_stamps_map_to_the_session_clock(monkeypatch: pytest.MonkeyPatch) -> None:
    # time.time() reads 5000 s when the session's clock reads 10 s: an epoch stamp 2 ms old is 9.998 s.
    monkeypatch.setattr(frame_io, "_wall", lambda: 5000.0)
    io = PythonCanIO(_ListBus([_Msg(4999.998), _Msg(0.0)]))
    assert io.stamps == "epoch"
    io.set_clock(lambda: 10.0)
    t1, t2 = _poll_times(io)
    assert t1 == pytest.approx(9.998, abs=1e-9)
    assert t2 == 10.0  # no timestamp (0): the poll's time
    # In simulated time wall-clock stamps mean nothing: the poll's time.
    io = PythonCanIO(_ListBus([_Msg(4999.998)]))
    io.set_clock(lambda: 3.0, simulated=True)
    assert io.stamps == "poll" and _poll_times(io) == [3.0]
    # Stamps on the session's clock already (the lockstep in-process bus): as they are.
    io = PythonCanIO(_ListBus([_Msg(2.5)]), stamps="session")
    io.set_clock(lambda: 3.0, simulated=True)
    assert _poll_times(io) == [2.5]
    with pytest.raises(ValueError, match="stamps"):
        PythonCanIO(_ListBus([]), stamps="kernel")


def test_inprocess_bus_stamps() -> None:
    import can

    a = InProcessBus(channel="wmr-rt-stamps")
    b = InProcessBus(channel="wmr-rt-stamps")
    try:
        b.send_data(0x009, bytes(8), timestamp=1.25)
        msg = a.recv(0.0)
        assert msg is not None and msg.timestamp == 1.25
        b.stamp_with(lambda: 7.5)
        b.send_data(0x009, bytes(8))
        b.send(can.Message(arbitration_id=0x01, data=b"", is_extended_id=False))
        m1 = a.recv(0.0)
        assert m1 is not None and m1.timestamp == 7.5
        m2 = a.recv(0.0)
        assert m2 is not None and m2.timestamp == 7.5
    finally:
        a.shutdown()
        b.shutdown()


def test_raw_socket_stamps_in_the_receiver_on_the_session_clock() -> None:
    ours, theirs = socket.socketpair(socket.AF_UNIX, socket.SOCK_DGRAM)
    io = RawCanIO(ours)
    assert io.stamps == "receiver"
    io.set_clock(lambda: 42.0)
    try:
        theirs.send(struct.pack("=IB3x8s", 0x009, 8, bytes(8)))
        assert len(struct.pack("=IB3x8s", 0, 0, b"")) == CAN_FRAME_SIZE
        got: list[float] = []
        deadline = time.monotonic() + 10.0
        while not got and time.monotonic() < deadline:
            io.poll(_collector(io, got))
            time.sleep(0.001)
        assert got == [42.0]
    finally:
        io.close()
        theirs.close()


@pytest.mark.socketcan
@pytest.mark.parametrize("kind", ["socketcan", "raw"])
def test_socketcan_receive_times_on_the_session_clock(kind: str) -> None:
    """A frame's receive time on vcan0, kernel-stamped (python-can's socketcan) or by the receiver thread (raw),
    lies between the session clock's reading before the send and after the poll."""
    import can

    if not hasattr(socket, "AF_CAN"):
        pytest.skip("no AF_CAN")
    try:
        tx = can.Bus(interface="socketcan", channel="vcan0")
    except (OSError, can.CanError) as exc:
        pytest.skip(f"no vcan0: {exc}")
    clock = time.monotonic
    io: Any = (
        PythonCanIO(can.Bus(interface="socketcan", channel="vcan0"), own=True)
        if kind == "socketcan"
        else RawCanIO.open("vcan0")
    )
    io.set_clock(clock)
    try:
        if kind == "raw":
            io.start()
            time.sleep(0.05)
        before = clock()
        tx.send(can.Message(arbitration_id=0x009, data=bytes(8), is_extended_id=False))
        got: list[float] = []
        deadline = time.monotonic() + 10.0
        while not got and time.monotonic() < deadline:
            io.poll(_collector(io, got))
            time.sleep(0.001)
        after = clock()
        assert len(got) == 1
        slack = 0.005  # the epoch offset is taken at the poll: the wall and monotonic clocks' readings apart
        assert before - slack <= got[0] <= after + slack
    finally:
        io.close()
        tx.shutdown()
