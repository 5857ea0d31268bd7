"""The emulated ODrive board on its ASCII protocol, served on a pty, on a scenario's plant (issue 29 item 3).

:class:`PtyBoard` is :class:`~firmware_model.ascii_board.AsciiBoard` with the axes of a
:class:`~hil.emulator.DriveEmulator` (the scenario's hardware profile: its plant and motor models; the axes' CAN side
silent) behind the master side of ``os.openpty()``: the robot opens the slave side as its serial port (by name
with pyserial, as ``wmr-rt run`` does, or by descriptor). :meth:`PtyBoard.serve` hands the robot's bytes to the
board and writes the board's replies back; :meth:`PtyBoard.advance_to` runs the plant and the axes.

:func:`run_ascii_lockstep` is a robot session over it in simulated time (the session's sleep serves the board and
advances the plant, as the CAN lockstep does with its emulator), with the board's faults a harness injects:
``garble_at`` (one reply's bytes corrupted from that time on: a digit becomes ``x``), ``silent_at`` (the board
stops answering) and ``reset_at`` (axis 0's watchdog trips: the axis goes IDLE with WATCHDOG_TIMER_EXPIRED, as a
board that resets or misses its feed). :func:`run_ascii_realtime` is the same session in real time:
:class:`RealtimeBoard` runs the board and its plant on their own clock in a thread (``select`` on the pty's master
side, the plant stepped to the wall clock), with the serial line's time at ``baud`` (every byte 10 bits: a line
reaches the board when its last byte would have, a reply leaves it when its last byte would have), and the robot's
loop on its deadline (or feedback, ``tick_on``) clock. :class:`AsciiLoopRig` is the tick alone over the pty (the
benchmark's).
"""

from __future__ import annotations

import contextlib
import math
import operator
import os
import pickle
import select
import time
import traceback
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, replace
from functools import partial
from pathlib import Path
from typing import Any, cast

from firmware_model.ascii_board import AsciiBoard, closed_loop
from hil.emulator import DriveEmulator
from hil.hil_run import EMULATOR_WATCHDOG, robot_config_for
from hil.scenario import Scenario
from wmr_rt.config.controller import VELOCITY_LOOP_KINDS
from wmr_rt.config.robot import BusConfig, DriveConfig, LoopConfig, RobotConfig
from wmr_rt.config.trajectory import make_trajectory
from wmr_rt.drive.ascii_drive import AsciiDrive, SerialLink
from wmr_rt.drive.bringup import Timeouts
from wmr_rt.drive.odrive_ascii import BITS_PER_BYTE
from wmr_rt.law.controller import Controller
from wmr_rt.loop.control_loop import ControlLoop
from wmr_rt.session import SIMULATED_EPOCH_NS, Harness, RobotSession, RunReport


def _noop(*_a: Any) -> None:
    return None


class PtyBoard:
    """The emulated board on a pty's master side."""

    def __init__(self, sc: Scenario, watchdog_timeout: float = 0.0) -> None:
        self.emulator = DriveEmulator(
            sc, _noop, encoder_period=0.0, heartbeat_period=0.0, torques_period=0.0, watchdog_timeout=watchdog_timeout
        )
        self.board = AsciiBoard(self.emulator.axes)
        self.master, self.slave = os.openpty()
        import tty

        tty.setraw(self.slave)  # no echo, no line discipline: bytes as a UART carries them
        os.set_blocking(self.master, False)
        self.port = os.ttyname(self.slave)
        self.silent = False  # the board stops answering (and reading)
        self.garble: Callable[[bytes], bytes] | None = None  # what the wire does to the board's replies
        self.bytes_in = 0
        self.bytes_out = 0

    def link(self) -> SerialLink:
        """The robot's side by descriptor (the benchmark's, a test's)."""
        return SerialLink(self.slave, f"serial:{self.port}")

    def serve(self) -> int:
        """The robot's bytes to the board, the board's replies back; returns the reply bytes written."""
        if self.silent:
            return 0
        while True:
            try:
                data = os.read(self.master, 4096)
            except BlockingIOError:
                break
            if not data:
                break
            self.bytes_in += len(data)
            self.board.receive(data)
        out = self.board.take()
        if not out:
            return 0
        if self.garble is not None:
            out = self.garble(out)
        os.write(self.master, out)
        self.bytes_out += len(out)
        return len(out)

    def advance_to(self, t: float) -> None:
        self.emulator.advance_to(t)

    def close(self) -> None:
        for fd in (self.master, self.slave):
            with contextlib.suppress(OSError):
                os.close(fd)


def garble_once_after(t_from: float, clock: Callable[[], float]) -> Callable[[bytes], bytes]:
    """A wire that turns the first digit of the first reply at or after ``t_from`` [s] into ``x``."""
    done = [False]

    def garble(out: bytes) -> bytes:
        if done[0] or clock() < t_from:
            return out
        done[0] = True
        i = next((k for k, c in enumerate(out) if 48 <= c <= 57), 0)
        return out[:i] + b"x" + out[i + 1 :]

    return garble


def ascii_config(
    sc: Scenario,
    port: str,
    duration: float,
    baud: int = 921_600,
    stale_periods: int = 5,
    watchdog_timeout: float = EMULATOR_WATCHDOG,
    tick_on: str = "deadline",
    max_consecutive_overruns: int = 10,
) -> RobotConfig:
    """A scenario's robot on ``[drive] protocol = "ascii"`` over ``port`` at ``baud`` (``tick_on``: the loop's
    ``[loop] tick_on``, D85)."""
    return robot_config_for(
        sc,
        bus=BusConfig(interface="serial", channel=port, baud=baud),
        loop=LoopConfig(
            duration=duration,
            command_gap=0.5 * watchdog_timeout,
            tick_on=tick_on,
            max_consecutive_overruns=max_consecutive_overruns,
        ),
        drive=DriveConfig(watchdog_timeout=watchdog_timeout, protocol="ascii", stale_periods=stale_periods),
    )


def reset_axis(board: PtyBoard, axis: int = 0) -> None:
    """The board's fault ``reset_at``: the axis's watchdog trips (IDLE, WATCHDOG_TIMER_EXPIRED), as a board that
    resets or misses its watchdog feed does."""
    ax = board.emulator.axes[axis]
    ax._disarm(ax.profile.WATCHDOG_TIMER_EXPIRED)


class ZeroTorque:
    """When both axes last began applying zero torque (board time [s]; NaN while one applies some): the time the
    safe stop's zero command (or a watchdog's disarm) took effect at the motors."""

    def __init__(self, board: PtyBoard) -> None:
        self.axes = board.emulator.axes
        self.since = math.nan

    def check(self, t: float) -> None:
        if all(a.torque == 0.0 for a in self.axes):
            if math.isnan(self.since):
                self.since = t
        else:
            self.since = math.nan


@dataclass
class AsciiRun:
    """What a lockstep run over the pty gave."""

    report: RunReport
    session: RobotSession
    plant: Any  # the true plant at the end
    bytes_to_board: int
    bytes_from_board: int
    ticks: int
    max_error: float  # [m] the largest |h_d - h| of the true plant after 5 s
    rms_error: float  # [m] its RMS after 5 s (NaN: a run shorter than that)
    axes: list[tuple[str, float]]  # each board axis's state and torque input at the end
    zero_at: float = math.nan  # loop time [s] both axes began applying zero torque for good (NaN: never)
    board_gap: float = math.nan  # real time: the board thread's longest time between two iterations [s]


def run_ascii_lockstep(
    sc: Scenario,
    duration: float,
    log_path: str | Path | None = None,
    garble_at: float = math.inf,
    silent_at: float = math.inf,
    by_name: bool = True,
    baud: int = 921_600,
    watchdog_timeout: float = EMULATOR_WATCHDOG,
    reset_at: float = math.inf,
    on_tick: Callable[[float, ControlLoop], None] | None = None,
    loop_times: bool = False,
) -> AsciiRun:
    """The session over the pty in simulated time (module docstring). ``by_name``: the session opens the port by
    its name with pyserial (``[bus] channel``), else the harness passes the descriptor's link. ``garble_at`` and
    ``silent_at`` are on the session's clock (bring-up's time before the loop's), or with ``loop_times`` loop times
    as ``reset_at`` (the robot's first tick is 0: the fault campaign's)."""
    board = PtyBoard(sc, watchdog_timeout=watchdog_timeout)
    zero = ZeroTorque(board)
    reset = [reset_at]
    now = [0.0]
    clock = cast(Callable[[], float], partial(operator.getitem, now, 0))
    loop0 = [math.inf if loop_times else 0.0]  # the session clock at loop time 0 (loop_times: the first tick's)

    def fault_clock() -> float:
        return now[0] - loop0[0]

    board.silent = silent_at <= 0.0  # a board that never answers
    if garble_at < math.inf:
        board.garble = garble_once_after(garble_at, fault_clock if loop_times else clock)
    plant = board.emulator.plant
    worst = [0.0]
    sq = [0.0, 0.0]
    ticks = [0]

    def sim_sleep(dt: float) -> None:
        board.serve()
        t = now[0]
        if dt > 0.0:
            t += dt
            now[0] = t
        board.advance_to(t)
        zero.check(t)

    def after(t: float, loop: ControlLoop) -> None:
        ticks[0] += 1
        if loop0[0] == math.inf:
            loop0[0] = now[0] - t
        if fault_clock() >= silent_at:
            board.silent = True
        if t >= reset[0]:
            reset_axis(board)
            reset[0] = math.inf
        if on_tick is not None:
            on_tick(t, loop)
        if t >= 5.0:  # after the initial transient: the true plant against the reference (the HIL tests' metric)
            ref = loop.controller.ref
            err = math.hypot(ref[0] - plant.x, ref[1] - plant.y)
            sq[0] += err * err
            sq[1] += 1.0
            worst[0] = max(worst[0], err)

    cfg = ascii_config(sc, board.port, duration, baud)
    cfg = replace(cfg, drive=replace(cfg.drive, watchdog_timeout=max(watchdog_timeout, cfg.drive.watchdog_timeout)))
    harness = Harness(
        io=None if by_name else board.link(),
        clock=clock,
        sleep=sim_sleep,
        epoch_ns=SIMULATED_EPOCH_NS,
        on_tick=after,
        simulated=True,
        timeouts=Timeouts(),
        channel=f"serial:{board.port}",
    )
    session = RobotSession(cfg, harness, log=lambda m: None, log_path=log_path)
    try:
        session.execute()
    finally:
        if not by_name and session.io is not None:
            session.io.close()
        board.close()
    assert session.report is not None
    rms = math.sqrt(sq[0] / sq[1]) if sq[1] else math.nan
    axes = [(a.state.name, a.input_torque) for a in board.emulator.axes]
    rep = session.report
    zero_at = zero.since - (rep.loop_start if rep.loop_start == rep.loop_start else 0.0)
    return AsciiRun(rep, session, plant, board.bytes_in, board.bytes_out, ticks[0], worst[0], rms, axes, zero_at)


class RealtimeBoard:
    """The emulated board on its own clock in a second process (module docstring): forked by :meth:`start`, so
    that the robot's interpreter (its GIL, its collector) is not the board's, as on a robot. The board reads the
    robot's bytes as they come (``select`` on the pty's master side and on its control pipe), hands each line to
    the board when its last byte would have crossed a UART at ``baud`` (after the lines before it), steps the
    plant to the wall clock, and writes each reply back when its last byte would have crossed the line back.
    Faults (loop times, armed when the robot's first tick tells the board its time, :meth:`loop_started`):
    ``garble_at`` (one reply's digit becomes ``x``), ``silent_at`` (the board reads and drops what comes and
    answers nothing: a hung board, whose UART still takes the robot's bytes), ``reset_at`` (:func:`reset_axis`).
    :meth:`stop` returns what the board saw (:class:`BoardRecord`). Board time is ``time.monotonic() - t0``."""

    def __init__(
        self,
        board: PtyBoard,
        baud: int,
        garble_at: float = math.inf,
        silent_at: float = math.inf,
        reset_at: float = math.inf,
    ) -> None:
        self.board = board
        self.byte_time = BITS_PER_BYTE / baud  # [s] a byte on the wire, 8N1
        self.faults = (garble_at, silent_at, reset_at)
        self.t0 = 0.0
        self.pid = 0
        self._ctl_w = -1
        self._res_r = -1

    def now(self) -> float:
        return time.monotonic() - self.t0

    def start(self) -> None:
        """Fork the board's process (before the session starts its threads and its flight log's writer)."""
        ctl_r, ctl_w = os.pipe()
        res_r, res_w = os.pipe()
        self.t0 = time.monotonic()
        pid = os.fork()
        if pid == 0:  # the board
            code = 0
            try:
                os.close(ctl_w)
                os.close(res_r)
                os.close(self.board.slave)  # the robot's side is the robot's (its close is the board's hang-up)
                rec = _BoardLoop(self, ctl_r).run()
                data = pickle.dumps(rec)
                with os.fdopen(res_w, "wb") as out:
                    out.write(data)
            except BaseException:  # the parent reads no record and says so
                traceback.print_exc()
                code = 1
            finally:
                os._exit(code)
        os.close(ctl_r)
        os.close(res_w)
        self.pid = pid
        self._ctl_w = ctl_w
        self._res_r = res_r

    def loop_started(self, offset: float) -> None:
        """The robot's loop time 0 is board time ``offset``: the faults' times are armed from it."""
        os.write(self._ctl_w, b"o%r\n" % offset)

    def stop(self) -> BoardRecord:
        """Stop the board's process and return what it recorded (RuntimeError if it failed)."""
        with contextlib.suppress(OSError):
            os.write(self._ctl_w, b"s\n")
        chunks = []
        with os.fdopen(self._res_r, "rb") as res:
            while True:
                chunk = res.read(1 << 20)
                if not chunk:
                    break
                chunks.append(chunk)
        os.close(self._ctl_w)
        _, status = os.waitpid(self.pid, 0)
        if status != 0 or not chunks:
            raise RuntimeError(f"the board's process failed (wait status {status})")
        rec: BoardRecord = pickle.loads(b"".join(chunks))
        return rec


@dataclass
class BoardRecord:
    """What the real-time board saw, in board time [s]."""

    bytes_in: int
    bytes_out: int
    zero_since: float  # both axes applying zero torque since (NaN: one applies some at the end)
    max_gap: float  # the longest time between two of its iterations
    axes: list[tuple[str, float]]  # each axis's state and torque input at the end
    plant: Any  # (k, 3): board time, x, y of Pa after each plant period
    replies: Any  # (m,): when each write of replies that held an f reply was on the wire (its last byte)


class _BoardLoop:
    """The board process's loop (:class:`RealtimeBoard`)."""

    def __init__(self, rtb: RealtimeBoard, ctl: int) -> None:
        self.rtb = rtb
        self.b = rtb.board
        self.ctl = ctl
        self.offset = math.nan
        self.silent_at = self.reset_at = math.inf
        self.inbound: deque[tuple[float, bytes]] = deque()  # (arrival of the last byte, line)
        self.outbound: deque[tuple[float, bytes]] = deque()  # (departure of the last byte, bytes)
        self.in_free = 0.0  # the inbound wire is busy until
        self.out_free = 0.0
        self.part = b""
        self.plant: list[tuple[float, float, float]] = []
        self.replies: list[float] = []

    def _loop_time(self) -> float:
        return self.rtb.now() - self.offset

    def _control(self, t: float) -> bool:
        """The parent's messages; False: stop."""
        data = os.read(self.ctl, 4096)
        if not data:
            return False
        for line in data.split(b"\n"):
            if line.startswith(b"o"):
                self.offset = float(line[1:])
                garble_at, silent_at, reset_at = self.rtb.faults
                self.silent_at = silent_at + self.offset
                self.reset_at = reset_at + self.offset
                if garble_at < math.inf:
                    self.b.garble = garble_once_after(garble_at, self._loop_time)
            elif line.startswith(b"s"):
                return False
        return True

    def run(self) -> BoardRecord:
        b = self.b
        rtb = self.rtb
        master = b.master
        h = b.emulator.h
        plant = b.emulator.plant
        zero = ZeroTorque(b)
        watch = [master, self.ctl]
        last = rtb.now()
        max_gap = 0.0
        next_sample = 0.0
        while True:
            t = rtb.now()
            due = t + h  # the plant's next period at the latest
            if self.inbound:
                due = min(due, self.inbound[0][0])
            if self.outbound:
                due = min(due, self.outbound[0][0])
            ready, _, _ = select.select(watch, [], [], max(0.0, due - t))
            t = rtb.now()
            max_gap = max(max_gap, t - last)
            last = t
            if self.ctl in ready and not self._control(t):
                break
            if master in ready:
                try:
                    data = os.read(master, 4096)
                except OSError:  # the robot's side closed (EIO on a pty)
                    data = b""
                if not data:
                    watch = [self.ctl]
                else:
                    b.bytes_in += len(data)
                    self._receive(data, t)
            if t >= self.silent_at:
                b.silent = True
            if t >= self.reset_at:
                reset_axis(b)
                self.reset_at = math.inf
            b.advance_to(t)
            if t >= next_sample:
                self.plant.append((t, plant.x, plant.y))
                next_sample = t + 0.5 * h
            inbound = self.inbound
            while inbound and inbound[0][0] <= t:
                b.board.receive(inbound.popleft()[1])
            out = b.board.take()
            if out and not b.silent:
                if b.garble is not None:
                    out = b.garble(out)
                self.out_free = max(t, self.out_free) + len(out) * rtb.byte_time
                self.outbound.append((self.out_free, out))
            outbound = self.outbound
            while outbound and outbound[0][0] <= t:
                done, data = outbound.popleft()
                with contextlib.suppress(OSError):
                    os.write(master, data)
                b.bytes_out += len(data)
                if data.count(b" ") >= 1 and b"." in data:  # an f reply ("POS VEL*CS"): feedback's departure
                    self.replies.append(done)
            zero.check(t)
        import numpy as np

        axes = [(a.state.name, a.input_torque) for a in b.emulator.axes]
        return BoardRecord(
            b.bytes_in, b.bytes_out, zero.since, max_gap, axes, np.array(self.plant), np.array(self.replies)
        )

    def _receive(self, data: bytes, t: float) -> None:
        """The robot's bytes read at board time ``t``: each complete line queued for when its last byte arrives."""
        if self.b.silent:
            return
        buf = self.part + data
        lines = buf.split(b"\n")
        self.part = lines.pop()
        for line in lines:
            self.in_free = max(t, self.in_free) + (len(line) + 1) * self.rtb.byte_time
            self.inbound.append((self.in_free, line + b"\n"))


@dataclass
class AsciiRealtimeRun(AsciiRun):
    """A real-time run: the lockstep run's figures (the tracking from the board's plant against the reference at
    each tick) and the feedback's true age at each tick's start: the time since the last f reply was on the wire."""

    feedback_age: Any = None  # (ticks,) [s]; NaN before the first reply


def run_ascii_realtime(
    sc: Scenario,
    duration: float,
    log_path: str | Path | None = None,
    garble_at: float = math.inf,
    silent_at: float = math.inf,
    reset_at: float = math.inf,
    baud: int = 921_600,
    watchdog_timeout: float = 0.5,
    stale_periods: int = 250,
    tick_on: str = "deadline",
    max_consecutive_overruns: int = 50,
    timeouts: Timeouts | None = None,
    on_tick: Callable[[float, ControlLoop], None] | None = None,
    linger: float = 0.0,
) -> AsciiRealtimeRun:
    """The session over the pty in real time (module docstring): the board in its own process
    (:class:`RealtimeBoard`), the robot's loop on the system's clock (``tick_on``: its ``[loop] tick_on``), the
    port opened by name with pyserial as ``wmr-rt run`` does. The faults' times are loop times (the robot's first
    tick is 0); ``stale_periods`` and the board's ``watchdog_timeout`` are loose by default (a shared machine
    stalls for tens of ms). ``linger`` [s]: the board runs on after the shutdown (to see what its watchdog does)."""
    import numpy as np

    board = PtyBoard(sc, watchdog_timeout=watchdog_timeout)
    rtb = RealtimeBoard(board, baud, garble_at=garble_at, silent_at=silent_at, reset_at=reset_at)
    ticks: list[tuple[float, float, float, float]] = []  # loop time, board time at the tick's start, ref x, ref y
    started = [math.nan]  # board time of the tick about to run
    offset = [math.nan]

    def before(t: float, loop: ControlLoop) -> None:
        started[0] = rtb.now()
        if offset[0] != offset[0]:  # the first tick: the board's faults are armed from it
            offset[0] = started[0] - t
            rtb.loop_started(offset[0])

    def after(t: float, loop: ControlLoop) -> None:
        ref = loop.controller.ref
        ticks.append((t, started[0], ref[0], ref[1]))
        if on_tick is not None:
            on_tick(t, loop)

    cfg = ascii_config(
        sc,
        board.port,
        duration,
        baud,
        stale_periods=stale_periods,
        watchdog_timeout=watchdog_timeout,
        tick_on=tick_on,
        max_consecutive_overruns=max_consecutive_overruns,
    )
    harness = Harness(
        before_tick=before,
        on_tick=after,
        timeouts=timeouts or Timeouts(heartbeat=2.0, version=2.0, closed_loop=2.0),
        channel=f"serial:{board.port}",
        signals=False,
    )
    rtb.start()
    os.close(board.master)  # the board's process holds it
    try:
        session = RobotSession(cfg, harness, log=lambda m: None, log_path=log_path)
        session.execute()
    finally:
        if linger > 0.0:
            time.sleep(linger)
        rec = rtb.stop()
        with contextlib.suppress(OSError):
            os.close(board.slave)
    assert session.report is not None
    rep = session.report
    tk = np.array(ticks).reshape(-1, 4)
    pl = rec.plant.reshape(-1, 3)
    max_err = rms = math.nan
    if len(tk) and len(pl):
        x = np.interp(tk[:, 1], pl[:, 0], pl[:, 1])  # the plant when each tick started (the lockstep's: after it)
        y = np.interp(tk[:, 1], pl[:, 0], pl[:, 2])
        late = tk[:, 0] >= 5.0
        err = np.hypot(tk[:, 2] - x, tk[:, 3] - y)[late]
        if err.size:
            max_err, rms = float(err.max()), float(np.sqrt(np.mean(err * err)))
    replies = np.sort(rec.replies)
    k = np.searchsorted(replies, tk[:, 1], side="right") - 1
    age = np.where(k >= 0, tk[:, 1] - replies[np.maximum(k, 0)] if replies.size else np.nan, np.nan)
    zero_at = rec.zero_since - offset[0] if offset[0] == offset[0] else math.nan
    return AsciiRealtimeRun(
        rep,
        session,
        None,
        rec.bytes_in,
        rec.bytes_out,
        len(tk),
        max_err,
        rms,
        rec.axes,
        zero_at,
        rec.max_gap,
        feedback_age=age,
    )


class AsciiLoopRig:
    """The tick alone over the pty: the board brought to closed loop by hand, the loop activated; :meth:`serve`
    before each tick answers the last tick's requests and runs the plant to ``t``."""

    def __init__(self, sc: Scenario) -> None:
        self.scenario = sc
        self.h = sc.controller.period
        self.board = PtyBoard(sc)
        self.link = self.board.link()
        self.controller = Controller(sc.robot, sc.controller, make_trajectory(sc.trajectory))
        vel = sc.controller.velocity if sc.controller.kind in VELOCITY_LOOP_KINDS else None
        self.drive = AsciiDrive(self.link, sc.wheels.right, sc.wheels.left, velocity=vel)
        self.loop = ControlLoop(self.controller, self.drive)
        for axis in self.board.emulator.axes:
            if vel is not None:  # what bring-up writes before the mode (controller.config.vel_gain, ...)
                axis.vel_gain = vel.vel_gain
                axis.vel_integrator_gain = vel.vel_integrator_gain
            closed_loop(axis)
        init = sc.initial
        self.drive.zero()  # the first requests
        self.board.serve()
        self.drive.poll()
        self.drive.right.axis_state = self.drive.left.axis_state = 8
        self.loop.activate(init.x, init.y, init.heading)

    def serve(self, t: float) -> None:
        self.board.serve()
        self.board.advance_to(t)

    def close(self) -> None:
        self.link.close()
        self.board.close()
