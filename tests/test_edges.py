"""Hot-path edges: the raw socket's close and receive errors, a full telemetry ring, non-finite torque commands,
the receiver thread's real-time policy, and the loop statistics' memory (host tests; the vcan side of the raw
socket is in tests/test_socketcan.py)."""

from __future__ import annotations

import dataclasses
import errno
import math
import mmap
import multiprocessing
import os
import queue
import socket
import struct
import threading
import time
import tracemalloc
from typing import Any

import numpy as np
import pytest

from hil.hil_run import robot_config_for
from hil.loopback_io import LoopbackIO
from hil.scenario import load_scenario
from wmr_rt.config.controller import WheelConfig
from wmr_rt.config.robot import BusConfig
from wmr_rt.config.trajectory import make_trajectory
from wmr_rt.drive.bringup import Bus
from wmr_rt.drive.frame_io import CAN_FRAME_SIZE, PythonCanIO, RawCanIO
from wmr_rt.drive.odrive_can import ENCODER_ESTIMATES, INPUT_TORQUE, Cmd, arbitration_id
from wmr_rt.drive.wheels import DriveIO
from wmr_rt.flightlog.producer.telemetry import SCALARS, Ring, TelemetrySource, rings_over
from wmr_rt.law.controller import Controller
from wmr_rt.loop import rt_setup
from wmr_rt.loop.control_loop import ControlLoop
from wmr_rt.loop.stats import LoopStats
from wmr_rt.status import Status

_ENC_ID = arbitration_id(0, Cmd.GET_ENCODER_ESTIMATES)


def _frame(can_id: int, data: bytes) -> bytes:
    return struct.pack("=IB3x8s", can_id, len(data), data)


class ScriptedSocket:
    """A stand-in for a raw CAN socket: ``recv_into`` plays a script (frames, or OSErrors to raise), then blocks
    as a silent bus does (raising BlockingIOError when its receive timeout expires). Like AF_CAN it has no
    shutdown (EOPNOTSUPP)."""

    def __init__(self, script: list[bytes | OSError], repeat_last: bool = False) -> None:
        self.script: queue.Queue[bytes | OSError] = queue.Queue()
        for item in script:
            self.script.put(item)
        self.repeat_last = repeat_last
        self.last: bytes | OSError | None = None
        self.timeout = 0.5
        self.sent: list[bytes] = []
        self.recv_calls = 0
        self.raised: list[tuple[float, float]] = []  # (when a recv_into that raised an OSError began, when it raised)

    def setblocking(self, flag: bool) -> None:
        pass

    def setsockopt(self, level: int, opt: int, value: bytes) -> None:
        if level == socket.SOL_SOCKET and opt == socket.SO_RCVTIMEO:
            sec, usec = struct.unpack("@ll", value)
            self.timeout = sec + usec * 1e-6

    def recv_into(self, buf: Any, n: int) -> int:
        self.recv_calls += 1
        began = time.monotonic()
        try:
            item = self.script.get(timeout=self.timeout)
        except queue.Empty:
            if self.repeat_last and self.last is not None:
                item = self.last
            else:
                raise BlockingIOError(errno.EAGAIN, os.strerror(errno.EAGAIN)) from None
        self.last = item
        if isinstance(item, OSError):
            self.raised.append((began, time.monotonic()))
            raise item
        buf[: len(item)] = item
        return len(item)

    def send(self, data: Any) -> int:
        self.sent.append(bytes(data))
        return len(data)

    def shutdown(self, how: int) -> None:
        raise OSError(errno.EOPNOTSUPP, os.strerror(errno.EOPNOTSUPP))

    def close(self) -> None:
        pass


class NoShutdownSocket:
    """A real datagram socket whose shutdown fails as a raw CAN socket's does (EOPNOTSUPP)."""

    def __init__(self, sock: socket.socket) -> None:
        self._sock = sock

    def __getattr__(self, name: str) -> Any:
        return getattr(self._sock, name)

    def shutdown(self, how: int) -> None:
        raise OSError(errno.EOPNOTSUPP, os.strerror(errno.EOPNOTSUPP))


def _enetdown() -> OSError:
    return OSError(errno.ENETDOWN, os.strerror(errno.ENETDOWN))


def _wait(cond: Any, timeout: float = 5.0) -> bool:
    deadline = time.monotonic() + timeout
    while not cond():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.005)
    return True


# --- 1. close() of the raw socket is bounded ------------------------------------------------------------------


def test_raw_close_is_bounded_on_a_socket_without_shutdown() -> None:
    a, b = socket.socketpair(socket.AF_UNIX, socket.SOCK_DGRAM)
    io = RawCanIO(NoShutdownSocket(b))  # type: ignore[arg-type]
    try:
        io.poll(lambda *f: 0)  # starts the receiver, which blocks in recv_into: nothing is sent
        rx = io._thread
        assert rx is not None and rx.is_alive()
        time.sleep(0.05)
        t0 = time.monotonic()
        io.close()
        took = time.monotonic() - t0
        assert not rx.is_alive(), "the receiver thread outlived close()"
        assert took < 2.0, f"close() took {took:.3f} s"  # its receive timeout is 0.1 s: a margin for a busy machine
    finally:
        a.close()
        b.close()


# --- 2. receive errors ------------------------------------------------------------------------------------------


def test_raw_receiver_survives_transient_receive_errors() -> None:
    enc = ENCODER_ESTIMATES.pack(1.0, 0.5)
    sock = ScriptedSocket([_frame(_ENC_ID, enc), _enetdown(), _enetdown(), _enetdown(), _frame(_ENC_ID, enc)])
    io = RawCanIO(sock)  # type: ignore[arg-type]
    got: list[int] = []
    try:

        def handler(node: int, cmd: int, data: Any, dlc: int) -> int:
            got.append(cmd)
            return 0

        assert _wait(lambda: (io.poll(handler), len(got) >= 2)[1]), (io.rx_errors, io.last_error)
        assert io.rx_errors == 3.0
        assert io.rx_error == "[Errno 100] Network is down"
        assert io.last_error == "receive error: [Errno 100] Network is down (3 receive errors, 1 frames received since)"
        rx = io._thread
        assert rx is not None and rx.is_alive()
    finally:
        io.close()


def _stale_rig(io: Any) -> ControlLoop:
    sc = load_scenario("paper-single")
    drive = DriveIO(io, sc.wheels.right, sc.wheels.left)
    ctrl = Controller(sc.robot, sc.controller, make_trajectory(sc.trajectory))
    loop = ControlLoop(ctrl, drive, stale_ticks=5)
    loop.activate(sc.initial.x, sc.initial.y, sc.initial.heading)
    return loop


def test_persistent_receive_error_is_named_by_the_stale_feedback_stop() -> None:
    """The receiver keeps failing (backing off between attempts): the stale-feedback stop says why."""
    sock = ScriptedSocket([_enetdown()], repeat_last=True)
    io = RawCanIO(sock)  # type: ignore[arg-type]
    try:
        loop = _stale_rig(io)
        io.poll(loop.on_frame)  # starts the receiver
        assert _wait(lambda: io.rx_errors >= 3.0)
        codes = [loop.tick(k * 0.001) for k in range(7)]
        assert codes[-1] == Status.STALE_FEEDBACK
        reason = loop.describe_stop()
        assert reason.startswith("stale_feedback: node 0 (right wheel): no encoder estimate for 6 periods"), reason
        assert "receive error: [Errno 100] Network is down (" in reason, reason
        assert "receive errors, none received since)" in reason, reason
        # Backing off: a persistent failure is retried after a wait that doubles from BACKOFF_MIN (1 ms) up to
        # BACKOFF_MAX (0.1 s), not in a busy loop: between the raise of failure i (1-based) and the next attempt, at
        # least min(0.001 * 2^(i-1), 0.1) s. Waits for the event (8 failures), and load only lengthens the gaps.
        assert _wait(lambda: len(sock.raised) >= 8, timeout=60.0)
        raised = list(sock.raised)
        for i in range(1, len(raised)):
            gap = raised[i][0] - raised[i - 1][1]
            assert gap >= min(0.001 * 2 ** (i - 1), 0.1) - 1e-6, (i, gap, raised)
    finally:
        io.close()
    assert loop.counters()["rx_errors"] >= 3.0


def test_python_can_receive_error_is_in_last_error_with_its_count() -> None:
    import can

    from wmr_rt.drive.frame_io import PythonCanIO

    class Failing:
        channel_info = "fake"

        def recv(self, timeout: float) -> None:
            raise can.CanOperationError("adapter gone")

    io = PythonCanIO(Failing(), name="slcan:/dev/fake")
    io.poll(lambda *f: 0)
    io.poll(lambda *f: 0)
    assert io.rx_errors == 2.0
    assert io.last_error == "receive error: slcan:/dev/fake: adapter gone (2 receive errors, none received since)"
    io.last_error = "send 0x00e: failed"
    assert io.last_error.startswith("send 0x00e: failed; receive error: slcan:/dev/fake: adapter gone")


def test_python_can_send_error_names_its_cause() -> None:
    """python-can's slcan wraps every write failure in one text ("Could not write to serial device"): the stop
    reason names what failed underneath, the adapter gone (EIO) here."""
    import can

    from wmr_rt.drive.frame_io import SEND_FAILED, PythonCanIO

    class Gone:
        channel_info = "fake"

        def recv(self, timeout: float) -> None:
            return None

        def send(self, msg: object, timeout: float | None = None) -> None:
            try:
                raise OSError(5, "Input/output error")
            except OSError as exc:
                raise can.CanOperationError("Could not write to serial device") from exc

    io = PythonCanIO(Gone(), name="slcan:/dev/fake")
    assert io.send(io.tx_slot(0x00C, 8)) == SEND_FAILED and io.send_errors == 1.0
    assert io.last_error == "slcan:/dev/fake: Could not write to serial device ([Errno 5] Input/output error)"


# --- 3. a full telemetry ring keeps the newest rows ---------------------------------------------------------------


def _reader_view(src: TelemetrySource) -> tuple[Any, Ring, Ring]:
    """The writer process's view of the shared buffer (a second mapping of the memfd, as writer.py makes)."""
    mm = mmap.mmap(src.fd, src.size)
    ring, frames = rings_over(memoryview(mm), src.n_models, src.capacity)
    return mm, ring, frames


def test_full_ring_keeps_the_stop_row_and_counts_the_drops() -> None:
    sc = load_scenario("paper-single")
    ctrl = Controller(sc.robot, sc.controller, make_trajectory(sc.trajectory))
    cap = 16
    src = TelemetrySource(ctrl, capacity=cap, shared=True)
    mm, ring, _ = _reader_view(src)
    try:
        n_ok = 3 * cap + 5  # the writer stalls: nothing is read while the loop runs on
        for k in range(n_ok):
            src.record_step(k * 0.001, Status.OK, 0.0, 0.0)
        src.record_step(n_ok * 0.001, Status.STALE_FEEDBACK, 0.0, 0.0)  # the safe stop's row
        written = n_ok + 1
        dropped_before_read = src.ring.dropped  # as the producer's side sees it
        i_status, i_t = SCALARS.index("status"), SCALARS.index("t")
        rows = []
        while (row := ring.take()) is not None:
            rows.append(row.tolist())
            ring.release()
        assert rows and rows[-1][i_status] == Status.STALE_FEEDBACK  # the stop row is there
        assert len(rows) == cap
        assert src.ring.written == written
        assert dropped_before_read == written - cap
        assert [round(r[i_t] * 1000) for r in rows] == list(range(written - cap, written))  # the newest, in order
        assert ring.dropped == src.ring.dropped == written - cap
        assert ring.read == written
    finally:
        src.release_shared()
    del ring, mm  # the reader's mapping goes with its views


def test_ring_overwrite_race_delivers_intact_rows_and_counts_every_loss() -> None:
    """A producer process writing as fast as it can into a small shared ring, a slow reader here: every row
    delivered is intact (all its fields from one write), in order, and delivered + dropped = written."""
    width, cap, n = 64, 8, 20000
    size = 8 * (4 + cap * width)
    fd = os.memfd_create("ring-race")
    os.ftruncate(fd, size)
    mm = mmap.mmap(fd, size)
    d = memoryview(mm).cast("d")

    def ring_over() -> Ring:
        return Ring(width, cap, [d[4 + i * width : 4 + (i + 1) * width] for i in range(cap)], d[0:4])

    def produce() -> None:
        r = ring_over()
        k = 0.0
        while k < n:
            row = r.claim()
            j = 0
            while j < width:
                row[j] = k
                j += 1
            r.publish()
            k += 1.0
        os._exit(0)

    proc = multiprocessing.get_context("fork").Process(target=produce)
    reader = ring_over()
    proc.start()
    seen: list[float] = []
    while True:
        row = reader.take()
        if row is None:
            if not proc.is_alive() and reader.read >= reader.written:
                break
            time.sleep(0.0001)
            continue
        vals = row.tolist()
        assert vals == [vals[0]] * width, "a torn row was delivered"
        seen.append(vals[0])
        reader.release()
        if len(seen) % 16 == 0:
            time.sleep(0.0002)  # a slow writer: the producer laps it
    proc.join()
    assert proc.exitcode == 0
    assert seen == sorted(seen) and len(set(seen)) == len(seen)
    assert reader.written == n
    assert len(seen) + reader.dropped == n, (len(seen), reader.dropped)
    assert reader.dropped > 0  # the race was exercised
    assert seen[-1] == n - 1  # the newest row is kept
    os.close(fd)


# --- 4. non-finite torque commands ----------------------------------------------------------------------------


def test_encoder_sends_zero_for_nan_and_infinite_torques() -> None:
    io = LoopbackIO()
    drive = DriveIO(
        io,
        WheelConfig(node_id=0, direction=1, gear_ratio=4.0, torque_limit=2.0),
        WheelConfig(node_id=1, direction=-1, torque_limit=10.0),
    )

    def wire() -> tuple[float, float]:
        r = INPUT_TORQUE.unpack(bytes(drive.right.slot.data))[0]
        lft = INPUT_TORQUE.unpack(bytes(drive.left.slot.data))[0]
        return r, lft

    drive.encode(math.nan, math.nan)
    assert wire() == (0.0, 0.0)
    assert (drive.right.applied, drive.left.applied) == (0.0, 0.0)
    assert drive.right.nonfinite_commands == drive.left.nonfinite_commands == 1.0

    def saturated() -> tuple[bool, bool]:
        return drive.right.saturated, drive.left.saturated

    drive.encode(math.inf, -math.inf)
    assert wire() == (0.0, 0.0)
    assert saturated() == (False, False)
    assert drive.right.nonfinite_commands == 2.0
    drive.encode(100.0, -1e300)  # finite beyond the limit: clamped to it
    assert wire() == (2.0, 10.0)  # the left wheel is mirrored
    assert saturated() == (True, True)
    drive.encode(4.0, 3.0)
    assert wire() == (1.0, -3.0) and saturated() == (False, False)


# --- 5. the receiver thread gets the real-time policy ---------------------------------------------------------


class _FakeSched:
    """Records the scheduling calls rt_setup makes (no privileges needed, nothing changes)."""

    def __init__(self, monkeypatch: pytest.MonkeyPatch) -> None:
        self.calls: list[tuple[Any, ...]] = []
        self.policy: dict[int, tuple[int, int]] = {}
        self.affinity: dict[int, set[int]] = {}
        m = os  # the module rt_setup calls
        monkeypatch.setattr(m, "sched_setscheduler", self.setscheduler)
        monkeypatch.setattr(m, "sched_getscheduler", lambda tid: self.policy.get(tid, (os.SCHED_OTHER, 0))[0])
        monkeypatch.setattr(
            m, "sched_getparam", lambda tid: os.sched_param(self.policy.get(tid, (os.SCHED_OTHER, 0))[1])
        )
        monkeypatch.setattr(m, "sched_setaffinity", self.setaffinity)
        monkeypatch.setattr(m, "sched_getaffinity", lambda tid: self.affinity.get(tid, {0, 1}))

    def setscheduler(self, tid: int, policy: int, param: Any) -> None:
        self.calls.append(("policy", tid, policy, param.sched_priority))
        self.policy[tid] = (policy, param.sched_priority)

    def setaffinity(self, tid: int, cpus: set[int]) -> None:
        self.calls.append(("affinity", tid, set(cpus)))
        self.affinity[tid] = set(cpus)


_NO_PROCESS_WIDE = {"mlock": False, "dma_latency": False, "freeze_gc": False}


def test_rt_setup_gives_io_threads_fifo_one_above_the_loop_and_its_cpu(monkeypatch: pytest.MonkeyPatch) -> None:
    fake = _FakeSched(monkeypatch)
    req = rt_setup.RtRequest(realtime=True, priority=80, cpu=1, **_NO_PROCESS_WIDE)
    rep = rt_setup.apply(req, [("CAN receiver wmr-rt-can-rx", 4242)])
    assert ("policy", 4242, os.SCHED_FIFO, 81) in fake.calls
    assert ("affinity", 4242, {1}) in fake.calls
    assert "CAN receiver wmr-rt-can-rx (thread 4242): SCHED_FIFO priority 81" in rep.applied
    assert "CAN receiver wmr-rt-can-rx (thread 4242): CPU affinity {1}" in rep.applied
    rt_setup.restore(rep)
    assert fake.policy[4242] == (os.SCHED_OTHER, 0) and fake.affinity[4242] == {0, 1}
    assert rt_setup.io_priority(99) == 99


def test_rt_setup_names_the_thread_it_could_not_set(monkeypatch: pytest.MonkeyPatch) -> None:
    def refuse(tid: int, policy: int, param: Any) -> None:
        raise PermissionError(errno.EPERM, "Operation not permitted")

    monkeypatch.setattr(os, "sched_setscheduler", refuse)
    rep = rt_setup.apply(rt_setup.RtRequest(realtime=True, priority=50, **_NO_PROCESS_WIDE), [("CAN receiver x", 7)])
    assert any(w.startswith("CAN receiver x (thread 7): SCHED_FIFO priority 51: not applied") for w in rep.warnings)


def test_session_gives_the_raw_receiver_the_rt_policy(monkeypatch: pytest.MonkeyPatch) -> None:
    """RobotSession.activate starts the raw socket's receiver and hands its native id to the RT set-up; the report
    lists what it got."""
    import wmr_rt.session as session_mod
    from wmr_rt.session import Harness, RobotSession

    fake = _FakeSched(monkeypatch)
    monkeypatch.setattr(Bus, "bring_up", lambda bus: [])
    sc = load_scenario("paper-single")
    cfg = robot_config_for(sc, bus=BusConfig(interface="raw", channel="fake"))
    cfg = dataclasses.replace(cfg, loop=dataclasses.replace(cfg.loop, realtime=True, priority=70, cpu=0))
    monkeypatch.setattr(rt_setup, "RtRequest", _no_process_wide(rt_setup.RtRequest))
    monkeypatch.setattr(session_mod, "RtRequest", rt_setup.RtRequest)
    io = RawCanIO(ScriptedSocket([]))  # type: ignore[arg-type]
    s = RobotSession(cfg, Harness(io=io, signals=False), log=lambda m: None)
    try:
        s.configure()
        assert _receiver(io) is None  # not started before the RT set-up
        s.activate()
        rx = _receiver(io)
        assert rx is not None and rx.is_alive() and rx.native_id is not None
        assert ("policy", rx.native_id, os.SCHED_FIFO, 71) in fake.calls
        assert s.rt_report is not None
        assert f"CAN receiver wmr-rt-can-rx (thread {rx.native_id}): SCHED_FIFO priority 71" in s.rt_report.applied
        assert f"CAN receiver wmr-rt-can-rx (thread {rx.native_id}): CPU affinity {{0}}" in s.rt_report.applied
    finally:
        io.close()
        if s.rt_report is not None:
            rt_setup.restore(s.rt_report)


def _receiver(io: RawCanIO) -> threading.Thread | None:
    return io.receiver


def _no_process_wide(cls: Any) -> Any:
    def make(**kw: Any) -> Any:
        return cls(**{**kw, **_NO_PROCESS_WIDE})

    return make


def test_raw_receiver_starts_with_a_small_stack() -> None:
    a, b = socket.socketpair(socket.AF_UNIX, socket.SOCK_DGRAM)
    io = RawCanIO(b)
    before = threading.stack_size()
    try:
        names = io.own_threads()
        assert len(names) == 1 and names[0][0] == "CAN receiver wmr-rt-can-rx"
        assert io.own_threads() == names  # started once
        assert threading.stack_size() == before
        a.send(_frame(_ENC_ID, bytes(8)))
        got: list[int] = []

        def handler(node: int, cmd: int, data: Any, dlc: int) -> int:
            got.append(dlc)
            return 0

        assert _wait(lambda: (io.poll(handler), got)[1] == [8])
    finally:
        io.close()
        a.close()
        b.close()


# --- 6. bounded loop statistics -------------------------------------------------------------------------------


def test_loop_stats_memory_is_bounded() -> None:
    tracemalloc.start()
    try:
        base = tracemalloc.get_traced_memory()[0]
        stats = LoopStats(0.001, 1 << 20)  # the scheduler's default capacity
        used = tracemalloc.get_traced_memory()[0] - base
    finally:
        tracemalloc.stop()
    assert used < 512 * 1024, f"LoopStats takes {used / 2**20:.2f} MiB"
    assert stats.capacity == 4096


def test_loop_stats_percentiles_from_the_histogram_match_the_exact_ones() -> None:
    rng = np.random.default_rng(1)
    n = 50_000
    lat = np.concatenate([rng.lognormal(np.log(20e-6), 0.6, n - 60), [0.0, 3e-3, 7e-3, 0.05, 12.0] * 12])
    dur = rng.gamma(4.0, 15e-6, n)
    rng.shuffle(lat)
    stats = LoopStats(0.001)
    for a, b in zip(lat.tolist(), dur.tolist(), strict=True):
        stats.record(a, b, 0.0, False, 0.001 + a)
    s = stats.summary()
    for got, q in ((s.lateness_median, 50), (s.lateness_p99, 99), (s.lateness_p999, 99.9)):
        assert got == pytest.approx(np.percentile(lat, q), rel=0.01), q
    for got, q in ((s.duration_median, 50), (s.duration_p99, 99), (s.duration_p999, 99.9)):
        assert got == pytest.approx(np.percentile(dur, q), rel=0.01), q
    assert s.lateness_max == lat.max() and s.duration_max == dur.max()
    assert s.lateness_mean == pytest.approx(lat.mean()) and s.duration_mean == pytest.approx(dur.mean())
    assert s.ticks == n and s.over_100us == int(np.sum(lat > 100e-6)) and s.over_period == int(np.sum(lat > 1e-3))
    edges = np.array([0, 10, 20, 50, 100, 200, 500, 1000, 2000, 5000, 10000]) * 1e-6
    exact = [int(np.sum((lat >= lo) & (lat < hi))) for lo, hi in zip(edges, [*edges[1:], np.inf], strict=True)]
    assert [c for _, c in s.histogram] == exact
    assert s.gap_max == pytest.approx(0.001 + lat.max())
    text = s.format()
    assert "wake lateness [us]" in text and "mean" in text
    lat_recent, _, _ = stats.recorded()
    np.testing.assert_array_equal(lat_recent, lat[-4096:])


def test_loop_stats_take_odd_values_without_raising() -> None:
    stats = LoopStats(0.001)
    for x in (-1e-6, 0.0, 1e-6, 2.0**-20, 1e3, math.inf, math.nan):
        stats.record(x, x, 0.0, False)
    s = stats.summary()
    assert s.ticks == 7 and not math.isnan(s.lateness_median)
    assert LoopStats(0.001).summary().ticks == 0


def test_raw_frame_size() -> None:
    assert CAN_FRAME_SIZE == 16


def test_a_poll_ends_when_input_keeps_coming_as_fast_as_it_is_read() -> None:
    """slcan under load: the port always has a byte more (``pending()`` true) and each read parses only part of a
    line (None). The poll must still return, after :data:`POLL_READS` reads, so the tick can send its commands and
    see a stop request; the frames after the cap are read at the next poll."""
    from wmr_rt.drive.frame_io import POLL_READS

    class Flood:
        channel_info = "slcan:/dev/flood"

        def __init__(self) -> None:
            self.reads = 0

        def recv(self, timeout: float = 0.0) -> Any:
            self.reads += 1
            if self.reads > 100 * POLL_READS:
                raise AssertionError("the poll did not end")  # fail loudly instead of hanging the suite
            return None

    bus = Flood()
    io = PythonCanIO(bus, pending=lambda: True, name="slcan:/dev/flood")
    assert io.poll(lambda *a: 0) == 0
    assert bus.reads == POLL_READS
    assert io.poll(lambda *a: 0) == 0 and bus.reads == 2 * POLL_READS


def test_a_signal_during_the_serial_drain_is_no_bus_error() -> None:
    """slcan's send writes the line, then drains the port (termios.tcdrain, not retried on EINTR): a signal in the
    drain fails python-can's send after the bytes went out. That is a frame sent (counted), not a bus error; a
    write that really failed (the adapter gone: EIO) still is one."""
    import errno as errno_
    import termios

    import can

    from wmr_rt.drive.frame_io import SEND_FAILED, SEND_OK

    class Bus:
        channel_info = "slcan:/dev/test"

        def __init__(self, cause: BaseException) -> None:
            self.cause = cause

        def send(self, msg: Any) -> None:
            raise can.CanOperationError("Could not write to serial device") from self.cause

        def recv(self, timeout: float = 0.0) -> Any:
            return None

    io = PythonCanIO(Bus(termios.error(errno_.EINTR, "Interrupted system call")), name="slcan:/dev/test")
    slot = io.tx_slot(0x0C, 8)
    assert io.send(slot) == SEND_OK and io.interrupted_drains == 1.0 and io.send_errors == 0.0
    io = PythonCanIO(Bus(OSError(errno_.EIO, "Input/output error")), name="slcan:/dev/test")
    slot = io.tx_slot(0x0C, 8)
    assert io.send(slot) == SEND_FAILED and io.send_errors == 1.0
    assert "Input/output error" in io.last_error
