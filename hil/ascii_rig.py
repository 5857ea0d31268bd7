"""The emulated ODrive board on its ASCII protocol, served on a pty, on a scenario's plant (issue 29 item 3).

:class:`PtyBoard` is :class:`~firmware_model.ascii_board.AsciiBoard` with the axes of a
:class:`~hil.emulator.DriveEmulator` (the scenario's hardware profile: its plant and motor models; the axes' CAN side
silent) behind the master side of ``os.openpty()``: the robot opens the slave side as its serial port (by name
with pyserial, as ``wmr-rt run`` does, or by descriptor). :meth:`PtyBoard.serve` hands the robot's bytes to the
board and writes the board's replies back; :meth:`PtyBoard.advance_to` runs the plant and the axes.

:func:`run_ascii_lockstep` is a robot session over it in simulated time (the session's sleep serves the board and
advances the plant, as the CAN lockstep does with its emulator), with the board's faults a harness injects:
``garble_at`` (one reply's bytes corrupted from that time on: a digit becomes ``x``) and ``silent_at`` (the board
stops answering). :class:`AsciiLoopRig` is the tick alone over the pty (the benchmark's).
"""

from __future__ import annotations

import contextlib
import math
import operator
import os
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


def ascii_config(sc: Scenario, port: str, duration: float, baud: int = 921_600, stale_periods: int = 5) -> RobotConfig:
    """A scenario's robot on ``[drive] protocol = "ascii"`` over ``port`` at ``baud``."""
    return robot_config_for(
        sc,
        bus=BusConfig(interface="serial", channel=port, baud=baud),
        loop=LoopConfig(duration=duration, command_gap=0.5 * EMULATOR_WATCHDOG),
        drive=DriveConfig(watchdog_timeout=EMULATOR_WATCHDOG, protocol="ascii", stale_periods=stale_periods),
    )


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


def run_ascii_lockstep(
    sc: Scenario,
    duration: float,
    log_path: str | Path | None = None,
    garble_at: float = math.inf,
    silent_at: float = math.inf,
    by_name: bool = True,
    baud: int = 921_600,
    watchdog_timeout: float = EMULATOR_WATCHDOG,
) -> AsciiRun:
    """The session over the pty in simulated time (module docstring). ``by_name``: the session opens the port by
    its name with pyserial (``[bus] channel``), else the harness passes the descriptor's link."""
    board = PtyBoard(sc, watchdog_timeout=watchdog_timeout)
    now = [0.0]
    clock = cast(Callable[[], float], partial(operator.getitem, now, 0))
    board.silent = silent_at <= 0.0  # a board that never answers
    if garble_at < math.inf:
        board.garble = garble_once_after(garble_at, clock)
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

    def on_tick(t: float, loop: ControlLoop) -> None:
        ticks[0] += 1
        if now[0] >= silent_at:
            board.silent = True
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
        on_tick=on_tick,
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
    return AsciiRun(session.report, session, plant, board.bytes_in, board.bytes_out, ticks[0], worst[0], rms, axes)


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
