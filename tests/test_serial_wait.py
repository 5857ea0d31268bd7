"""The ASCII family's feedback wait (``[loop] tick_on = "feedback"``, decision D85, on a serial port): SerialLink's
``wait`` blocks in poll(2) on the port and a wake-up pipe, so the tick starts when both axes' ``f`` replies have
arrived; a stop request (``wake``) ends the wait at once; a port that hangs up is dropped from the poll (no spinning).
No sleep times anything here: the threads are synchronised on events, the fallbacks are hundreds of seconds away (a
wait that misses its wake-up hangs the test until its join's guard, it never passes by luck)."""

from __future__ import annotations

import math
import os
import threading
import tty
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import pytest

from hil.scenario import load_scenario
from wmr_rt.config.controller import WheelConfig
from wmr_rt.config.trajectory import make_trajectory
from wmr_rt.drive import odrive_ascii as oa
from wmr_rt.drive.ascii_drive import AsciiDrive, SerialLink
from wmr_rt.drive.frame_io import RX
from wmr_rt.law.controller import Controller
from wmr_rt.loop.control_loop import ControlLoop
from wmr_rt.loop.scheduler import FixedRateScheduler, LoopResult
from wmr_rt.status import Status

GUARD = 120.0  # [s] the longest a join waits: only a broken wake-up gets near it (the fallback is 500 s away)
RIGHT = WheelConfig(node_id=0, direction=1, torque_limit=2.0, gear_ratio=1.0)
LEFT = WheelConfig(node_id=1, direction=-1, torque_limit=2.0, gear_ratio=1.0)


@dataclass
class Port:
    """A raw pty: the robot's SerialLink on its slave side, the test (the board) on its master side."""

    link: SerialLink
    master: int

    def reply(self, body: bytes) -> None:
        os.write(self.master, b"%s*%d\r\n" % (body, oa.checksum(body)))

    def read_lines(self, n: int) -> list[bytes]:
        """The next ``n`` lines the robot wrote (blocking reads of the master side)."""
        got = b""
        while got.count(b"\n") < n:
            got += os.read(self.master, 4096)
        return got.split(b"\n")[:n]


@pytest.fixture
def port() -> Iterator[Port]:
    master, slave = os.openpty()
    tty.setraw(slave)
    link = SerialLink(slave, f"serial:{os.ttyname(slave)}")
    yield Port(link, master)
    link.close()
    os.close(slave)
    os.close(master)


def _loop(link: SerialLink) -> tuple[ControlLoop, AsciiDrive]:
    sc = load_scenario("paper-single")
    ctrl = Controller(sc.robot, sc.controller, make_trajectory(sc.trajectory))
    drive = AsciiDrive(link, RIGHT, LEFT)
    loop = ControlLoop(ctrl, drive)
    init = sc.initial
    loop.activate(init.x, init.y, init.heading)
    return loop, drive


def _scheduler() -> FixedRateScheduler:
    # The first window opens at once (no start delay); its fallback is 500 s away.
    return FixedRateScheduler(1000.0, tick_on="feedback", margin=500.0, start_delay=0.0)


def _seen(link: SerialLink, line: bytes) -> threading.Event:
    """Set when the robot's poll has taken the reply ``line`` (the link's tap, told each line read)."""
    ev = threading.Event()

    def tap(direction: float, data: Any, n: int) -> None:
        if direction == RX and bytes(data[:n]).rstrip(b"\r") == line:
            ev.set()

    link.set_tap(tap)
    return ev


def test_the_tick_starts_when_both_axes_replies_have_arrived(port: Port) -> None:
    loop, drive = _loop(port.link)
    drive.zero()  # the zero commands and the first f requests, as bring-up's end leaves them
    assert port.read_lines(4) == [b"c 0 +000.0000*102", b"c 1 +000.0000*103", b"f 0*118", b"f 1*119"]
    right_reply = b"1.250000 0.500000*%d" % oa.checksum(b"1.250000 0.500000")
    right_seen = _seen(port.link, right_reply)
    sched = _scheduler()
    started = threading.Event()
    used: list[tuple[float, float, float, float]] = []

    def before(t: float, lp: ControlLoop) -> None:
        started.set()

    def after(t: float, lp: ControlLoop) -> None:
        d = lp.drive
        used.append((d.right.received, d.left.received, d.right.angle, d.left.speed))

    out: list[int] = []
    th = threading.Thread(target=lambda: out.append(loop.run(sched, 1, on_tick=after, before_tick=before)))
    th.start()
    try:
        port.reply(b"1.250000 0.500000")  # axis 0's f
        assert right_seen.wait(GUARD)  # the wait polled the right wheel's reply ...
        assert not started.is_set() and loop.ticks == 0  # ... and went on waiting, blocked, for the left's
        port.reply(b"-2.000000 -1.000000")  # axis 1's f
    finally:
        th.join(GUARD)
    assert not th.is_alive()
    assert out == [LoopResult.COMPLETED]
    assert len(used) == 1 and used[0][:2] == (1.0, 1.0)  # one reply of each axis, taken before the tick
    assert used[0][2:] == pytest.approx((1.25 * 2.0 * math.pi, 1.0 * 2.0 * math.pi))  # turns -> rad; left: -1
    s = sched.stats.summary()
    assert s.ticks == 1 and s.fallbacks == 0  # started by the replies, 500 s before its fallback
    assert loop.missed_feedback == 0.0 and loop.status == Status.OK
    assert port.read_lines(4)[2:] == [b"f 0*118", b"f 1*119"]  # the tick's own commands and requests followed


def test_a_stop_request_ends_the_serial_wait(port: Port) -> None:
    loop, drive = _loop(port.link)
    drive.zero()
    port.read_lines(4)
    right_seen = _seen(port.link, b"0.000000 0.000000*%d" % oa.checksum(b"0.000000 0.000000"))
    sched = _scheduler()
    out: list[int] = []
    th = threading.Thread(target=lambda: out.append(loop.run(sched)))
    th.start()
    try:
        port.reply(b"0.000000 0.000000")  # one axis only: the wait goes on for the other
        assert right_seen.wait(GUARD)
        sched.request_stop()  # the scheduler's wake: SerialLink.wake
    finally:
        th.join(GUARD)
    assert not th.is_alive()  # the 500 s fallback did not end it: the stop request did
    assert out == [LoopResult.STOPPED] and loop.ticks == 0 and sched.stats.ticks == 0


def test_the_serial_wait_returns_on_bytes_and_on_wake(port: Port) -> None:
    link = port.link
    clock = link.clock
    for trigger in ("bytes", "wake"):
        waiting = threading.Event()
        out: list[bool] = []

        def waiter(waiting: threading.Event = waiting, out: list[bool] = out) -> None:
            waiting.set()
            out.append(link.wait(clock() + 500.0))

        th = threading.Thread(target=waiter)
        th.start()
        assert waiting.wait(GUARD)
        if trigger == "bytes":
            os.write(port.master, b"1*49\r\n")  # before or during its poll: either way the wait ends
        else:
            link.wake()
        th.join(GUARD)
        assert not th.is_alive() and out == [trigger == "bytes"]
        if trigger == "bytes":
            buf = bytearray(64)
            assert link.read(buf) == 6 and bytes(buf[:6]) == b"1*49\r\n"
    assert link.wait(clock() - 1.0) is False  # a time already past: at once
    link.wake()
    link.wake()  # two wake-ups while none waited: the next wait ends, the one after blocks again
    assert link.wait(clock() + 500.0) is False
    assert link.rx_errors == 0.0


@pytest.mark.parametrize("vmin", [0, 1])
def test_a_port_that_hangs_up_is_left_out_of_the_wait(vmin: int) -> None:
    """A hung-up terminal reads as ready for ever and its reads answer nothing: the second ready answer with no byte
    read since is taken as the hang-up (with VMIN = 0, pyserial's ``timeout=0``, an empty port's read answers 0
    too, so a read's 0 alone is no end of file)."""
    import termios

    master, slave = os.openpty()
    tty.setraw(slave)
    attrs = termios.tcgetattr(slave)
    attrs[6][termios.VMIN] = vmin
    attrs[6][termios.VTIME] = 0
    termios.tcsetattr(slave, termios.TCSANOW, attrs)
    link = SerialLink(slave, "serial:pty")
    buf = bytearray(64)
    try:
        assert link.read(buf) == 0 and link.rx_errors == 0.0  # empty: nothing, and no error
        os.write(master, b"1*49\r\n")
        assert link.wait(link.clock() + 500.0) is True and link.read(buf) == 6
        os.close(master)  # the other side gone: the slave reads as ready for ever, with nothing to read
        assert link.wait(link.clock() + 500.0) is True  # ready (the loop then reads) ...
        assert link.read(buf) == 0
        assert link.wait(link.clock() + 500.0) is False  # ... ready again with nothing read: hung up
        assert link.rx_errors == 1.0
        assert link.last_error == "serial:pty: the port hung up (ready with nothing to read: the device is gone)"
        out: list[bool] = []
        th = threading.Thread(target=lambda: out.append(link.wait(link.clock() + 500.0)))
        th.start()
        link.wake()  # the wait blocks on the wake-up pipe alone: a port still watched would answer True at once
        th.join(GUARD)
        assert not th.is_alive() and out == [False] and link.rx_errors == 1.0
    finally:
        link.close()
        os.close(slave)
