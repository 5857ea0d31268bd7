"""Ticks started by the feedback (``[loop] tick_on = "feedback"``, decision D85): the wait wakes on the second wheel's
estimate on every FrameIO, gives up at the fallback when a drive goes silent (the stale-feedback stop follows), ends on
a stop request, and the configuration refuses what it cannot run. No sleep times anything here: the threads are
synchronised on events, the fallbacks are hundreds of seconds away (a wait that misses its wake-up hangs the test
until its join's guard, it never passes by luck), and the rest runs in simulated time."""

from __future__ import annotations

import select
import socket
import threading
from collections.abc import Callable, Iterator
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
import pytest

from hil.faults import FaultSpec
from hil.hil_run import run_lockstep
from hil.profiles import get_profile
from hil.scenario import load_scenario
from hil.slcan_server import SlcanPty
from wmr_rt.config.loader import ConfigError
from wmr_rt.config.robot import check_robot_config
from wmr_rt.config.trajectory import make_trajectory
from wmr_rt.drive.frame_io import RX, FrameIO, PythonCanIO, RawCanIO, slcan_pending
from wmr_rt.drive.odrive_can import ENCODER_ESTIMATES, Cmd, arbitration_id
from wmr_rt.drive.wheels import DriveIO
from wmr_rt.law.controller import Controller
from wmr_rt.loop.control_loop import ControlLoop
from wmr_rt.loop.scheduler import FixedRateScheduler, LoopResult
from wmr_rt.loop.stats import LoopStats
from wmr_rt.status import Status

GUARD = 120.0  # [s] the longest a join waits: only a broken wake-up gets near it (the fallback is 500 s away)
_ENC = int(Cmd.GET_ENCODER_ESTIMATES)
_HB = int(Cmd.HEARTBEAT)


@dataclass
class Bench:
    """The robot's FrameIO and a way to send the drives' frames to it."""

    io: FrameIO
    send: Callable[[int, bytes], None]
    close: Callable[[], None]


def _raw() -> Bench:
    a, b = socket.socketpair(socket.AF_UNIX, socket.SOCK_DGRAM)
    drives, robot = RawCanIO(a), RawCanIO(b)

    def close() -> None:
        robot.close()
        drives.close()

    def send(can_id: int, data: bytes) -> None:
        drives.send_frame(can_id, data)

    return Bench(robot, send, close)


def _virtual() -> Bench:
    import can

    ch = f"wmr-rt-fbsync-{id(object())}"
    robot_bus = can.Bus(interface="virtual", channel=ch)
    drives_bus = can.Bus(interface="virtual", channel=ch)

    def send(can_id: int, data: bytes) -> None:
        drives_bus.send(can.Message(arbitration_id=can_id, data=data, is_extended_id=False))

    def close() -> None:
        robot_bus.shutdown()
        drives_bus.shutdown()

    return Bench(PythonCanIO(robot_bus), send, close)


def _slcan() -> Bench:
    import can

    pty = SlcanPty()
    pty.sink = lambda can_id, data, remote: None
    stop = threading.Event()
    opened = threading.Event()

    def serve() -> None:  # the adapter answers whatever the robot writes, as it comes (select, no polling)
        while not stop.is_set():
            ready, _, _ = select.select([pty.master], [], [], 0.05)
            if ready:
                pty.pump()
                if pty.is_open:
                    opened.set()

    server = threading.Thread(target=serve, daemon=True)
    server.start()
    bus = can.Bus(interface="slcan", channel=pty.path, bitrate=1_000_000)
    # The adapter drops frames until it has handled python-can's open command ('O'): wait for it.
    if not opened.wait(GUARD):
        bus.shutdown()
        stop.set()
        pty.close()
        raise RuntimeError("the slcan adapter on the pty was never opened")

    def close() -> None:
        bus.shutdown()
        stop.set()
        server.join(GUARD)
        pty.close()

    return Bench(PythonCanIO(bus, pending=slcan_pending(bus), name=f"slcan:{pty.path}"), pty.emit, close)


BACKENDS = {"raw": _raw, "virtual": _virtual, "slcan": _slcan}


@pytest.fixture(params=sorted(BACKENDS))
def bench(request: pytest.FixtureRequest) -> Iterator[Bench]:
    b = BACKENDS[request.param]()
    yield b
    b.close()


def _loop(io: FrameIO) -> tuple[ControlLoop, Any]:
    sc = load_scenario("paper-single")
    ctrl = Controller(sc.robot, sc.controller, make_trajectory(sc.trajectory))
    loop = ControlLoop(ctrl, DriveIO(io, sc.wheels.right, sc.wheels.left))
    init = sc.initial
    loop.activate(init.x, init.y, init.heading)
    return loop, sc


def _estimate(node: int) -> tuple[int, bytes]:
    return arbitration_id(node, Cmd.GET_ENCODER_ESTIMATES), ENCODER_ESTIMATES.pack(0.0, 0.0)


def _scheduler() -> FixedRateScheduler:
    # The first window opens at once (no start delay); its fallback is 500 s away.
    return FixedRateScheduler(1000.0, tick_on="feedback", margin=500.0, start_delay=0.0)


def _seen(io: FrameIO, node: int, cmd: int) -> threading.Event:
    """Set when the robot's poll has delivered a frame ``cmd`` of ``node`` (the frame tap)."""
    ev = threading.Event()

    def tap(direction: float, node_id: int, cmd_id: int, data: Any, dlc: int) -> None:
        if direction == RX and node_id == node and cmd_id == cmd:
            ev.set()

    io.set_tap(tap)
    return ev


def test_the_wait_wakes_on_the_second_wheels_estimate(bench: Bench) -> None:
    loop, sc = _loop(bench.io)
    right, left = sc.wheels.right.node_id, sc.wheels.left.node_id
    sched = _scheduler()
    right_seen = _seen(bench.io, right, _ENC)
    started = threading.Event()
    used: list[tuple[float, float]] = []

    def before(t: float, lp: ControlLoop) -> None:
        started.set()

    def after(t: float, lp: ControlLoop) -> None:
        used.append((lp.drive.right.received, lp.drive.left.received))

    out: list[int] = []
    th = threading.Thread(target=lambda: out.append(loop.run(sched, 1, on_tick=after, before_tick=before)))
    th.start()
    try:
        bench.send(*_estimate(right))
        assert right_seen.wait(GUARD)  # the wait polled the right wheel's estimate ...
        assert not started.is_set() and loop.ticks == 0  # ... and went on waiting for the left's
        bench.send(*_estimate(left))
    finally:
        th.join(GUARD)
    assert not th.is_alive()
    assert out == [LoopResult.COMPLETED] and used == [(1.0, 1.0)]
    s = sched.stats.summary()
    assert s.ticks == 1 and s.fallbacks == 0  # started by the feedback, 500 s before its fallback
    assert loop.missed_feedback == 0.0 and loop.status == Status.OK


def test_a_stop_request_ends_the_wait(bench: Bench) -> None:
    loop, sc = _loop(bench.io)
    sched = _scheduler()
    beat = _seen(bench.io, sc.wheels.right.node_id, _HB)
    out: list[int] = []
    th = threading.Thread(target=lambda: out.append(loop.run(sched)))
    th.start()
    try:
        # A heartbeat (no estimate): once the wait has polled it, the loop is in its wait for the feedback.
        bench.send(arbitration_id(sc.wheels.right.node_id, Cmd.HEARTBEAT), bytes([0, 0, 0, 0, 8, 0, 0, 0]))
        assert beat.wait(GUARD)
        sched.request_stop()
    finally:
        th.join(GUARD)
    assert not th.is_alive()  # the 500 s fallback did not end it: the stop request did
    assert out == [LoopResult.STOPPED] and loop.ticks == 0 and sched.stats.ticks == 0


def test_raw_wait_is_woken_by_wake_at_once() -> None:
    a, b = socket.socketpair(socket.AF_UNIX, socket.SOCK_DGRAM)
    io = RawCanIO(b)
    try:
        clock = io._clock
        waiting = threading.Event()
        out: list[bool] = []

        def waiter() -> None:
            waiting.set()
            out.append(io.wait(clock() + 500.0))

        th = threading.Thread(target=waiter)
        th.start()
        assert waiting.wait(GUARD)
        io.wake()  # before or during its blocking acquire: either way the wait ends
        th.join(GUARD)
        assert not th.is_alive() and out == [False]  # woken, no frame
    finally:
        io.close()
        a.close()


@pytest.mark.parametrize("profile", ["ideal", "hoverboard", "geared"])
def test_lockstep_ticks_start_at_the_later_wheels_arrival(profile: str) -> None:
    sc = load_scenario("paper-multi" if profile == "ideal" else get_profile(profile).scenario)
    ages: dict[str, np.ndarray] = {}
    for mode in ("deadline", "feedback"):
        rows: list[tuple[float, float]] = []

        def hook(t: float, emu: Any, lp: ControlLoop, rows: list[tuple[float, float]] = rows) -> None:
            rows.append((lp.feedback_age_right, lp.feedback_age_left))

        res = run_lockstep(sc, duration=0.5, tick_on=mode, on_tick=hook)
        assert res.result == "completed" and res.loop_summary is not None
        assert res.loop_summary.fallbacks == 0
        ages[mode] = np.array(rows)[50:]  # after the grid has moved onto the drives' phase
        s = res.loop_summary
        # The loop's stats carry the telemetry's ages (percentiles within a histogram bin, 1/128).
        med = np.median(np.array(rows), axis=0) * 1e-6
        assert s.age_right_median == pytest.approx(med[0], rel=0.01, abs=2e-6)
        assert s.age_left_median == pytest.approx(med[1], rel=0.01, abs=2e-6)
    later = np.minimum(ages["feedback"][:, 0], ages["feedback"][:, 1])
    assert np.all(np.abs(later) < 1.0)  # [us]: the tick starts at the later estimate's arrival (simulated time)
    assert np.all(ages["feedback"].max(axis=1) <= ages["deadline"].max(axis=1) + 1e-6)
    if profile != "ideal":  # the drives' own phases: the deadline's tick reads estimates hundreds of us old
        assert np.median(ages["deadline"].min(axis=1)) > 50.0


def test_a_silent_drive_falls_back_at_the_deadline_then_stops_stale() -> None:
    sc = load_scenario("paper-multi")
    silent = FaultSpec(kind="silent", start=0.2, node=sc.wheels.left.node_id)
    held: list[LoopStats | None] = []
    res = run_lockstep(
        sc, duration=1.0, tick_on="feedback", faults=[silent], on_tick=lambda t, emu, lp: held.append(lp.stats)
    )
    assert res.status == Status.STALE_FEEDBACK
    assert "node 1 (left wheel)" in res.stop_reason
    s = res.loop_summary
    assert s is not None
    # Every tick after the silence started at its fallback, until the stale limit (5 periods) stopped the loop.
    assert s.fallbacks == 6
    stats = held[-1]
    assert stats is not None
    lat, _dur, _missed = stats.recorded()
    assert lat.size == 206  # ticks 0 .. 0.2 s on the feedback, then six at the fallback
    assert lat[-6:] == pytest.approx([0.25e-3] * 6, abs=1e-9)  # deadline + margin, in simulated time
    assert np.all(lat[:-6] < 0.25e-3)


def test_config_refuses_a_bad_tick_on_and_margin() -> None:
    from hil.hil_run import robot_config_for

    cfg = robot_config_for(load_scenario("paper-single"))
    with pytest.raises(ConfigError, match=r'\[loop\] tick_on: must be "deadline" or "feedback", got .every.'):
        check_robot_config(replace(cfg, loop=replace(cfg.loop, tick_on="every")))
    with pytest.raises(ConfigError, match=r"\[loop\] feedback_margin"):
        check_robot_config(replace(cfg, loop=replace(cfg.loop, feedback_margin=0.6)))
    check_robot_config(replace(cfg, loop=replace(cfg.loop, tick_on="feedback", feedback_margin=0.5)))


def test_scheduler_refuses_what_it_cannot_run() -> None:
    with pytest.raises(ValueError, match="tick_on must be"):
        FixedRateScheduler(0.001, tick_on="feedbak")
    with pytest.raises(ValueError, match=r"margin must be in \[0, period / 2\]"):
        FixedRateScheduler(0.001, tick_on="feedback", margin=0.0006)
    with pytest.raises(ValueError, match="needs a wait"):
        FixedRateScheduler(0.001, tick_on="feedback").run(lambda t: 0, 1)
    with pytest.raises(ValueError, match="takes no wait"):
        FixedRateScheduler(0.001).run(lambda t: 0, 1, wait=lambda a, b: a)
