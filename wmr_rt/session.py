"""One robot session from bring-up to shutdown: the one place where a run is wired together.

``wmr-rt run``, the demo (lockstep and real time), ``wmr-rt sim --realtime``, the two-process HIL and the fault
campaign all run a :class:`RobotSession`. A harness differs only in what it passes in (:class:`Harness`): the bus,
the clock and its sleep (simulated time in lockstep), and hooks that run before and after each tick (advance an
emulator, inject a fault, record the plant; in simulated time, wait for the flight recorder's writer, which the
loop outruns). Nothing replaces a method at run time.

The lifecycle, after ros2_control's, in the phases of :class:`Phase` (their order: :data:`TRANSITIONS`):

1. :meth:`RobotSession.configure`: the flight recorder first (its writer process confirmed writing, or the start
   is refused with one line naming the path and the OS error: no frame has reached a drive), the reference's inputs
   (:meth:`Trajectory.open <wmr_rt.path.trajectory.Trajectory.open>`: the live reference's socket), then the bus,
   the drives (:func:`~wmr_rt.drive.family.make_drive`: ``[drive] protocol``'s family, a
   :class:`~wmr_rt.drive.interface.Drive`), the loop, the scheduler. Nothing is sent.
2. :meth:`RobotSession.activate`: real-time set-up, bring-up (every frame logged), the reference started
   (:meth:`Trajectory.start <wmr_rt.path.trajectory.Trajectory.start>`), the controller activated.
3. :meth:`RobotSession.run`: the fixed-rate loop until its duration (time, not ticks), a signal, or a safe stop.
4. :meth:`RobotSession.deactivate`: zero torque and IDLE to every drive (however the run ended), the run's events,
   the report, the log finished.

A session is a context manager, as python-can's bus is: leaving its ``with`` block however it ends runs the
deactivation. :meth:`RobotSession.execute` is that block around all four, with the one cooperative stop path for
every signal that would end the process (:data:`wmr_rt.status.STOP_SIGNALS`: SIGINT, SIGTERM, SIGHUP, SIGQUIT,
SIGUSR1, ...) and for a line that cannot be written to the user (a closed pipe, a full disk: :attr:`ExitCode.OUTPUT`):
during the loop a signal asks the scheduler to stop after its tick; during bring-up it ends bring-up; during
shutdown it is noted and ignored. The report's ``exit_code`` tells how the run ended (:class:`ExitCode`, signals
after the shell's convention 128 + N).

Every record of the log (frames, telemetry, events, truth) is stamped on the session's clock: the system's real
time for a real-time run (``epoch_ns`` = the wall clock at the session's start), a start epoch plus robot time in
lockstep. The loop's own time (from the first tick) stays in the telemetry.
"""

from __future__ import annotations

import contextlib
import math
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from enum import IntEnum, StrEnum
from pathlib import Path
from types import FrameType, TracebackType
from typing import Any, Self

from wmr_rt import status
from wmr_rt.config.loader import ConfigError
from wmr_rt.config.robot import BusConfig, RobotConfig, check_robot_config
from wmr_rt.config.trajectory import make_trajectory
from wmr_rt.drive.ascii_drive import SerialLink
from wmr_rt.drive.bringup import BringupError, Timeouts
from wmr_rt.drive.family import check_drive, make_drive
from wmr_rt.drive.frame_io import FrameIO, PythonCanIO, RawCanIO, slcan_pending
from wmr_rt.drive.interface import Bringup, Drive, Transport
from wmr_rt.errors import WmrRtError
from wmr_rt.flightlog.producer.telemetry import TelemetrySource
from wmr_rt.flightlog.recorder import FlightRecorder, RecorderError, run_metadata
from wmr_rt.law.controller import Controller
from wmr_rt.loop.control_loop import ControlLoop, Hook
from wmr_rt.loop.rt_setup import RtReport, RtRequest, apply, restore
from wmr_rt.loop.scheduler import FixedRateScheduler, LoopResult
from wmr_rt.loop.stats import LoopSummary
from wmr_rt.path.trajectory import Trajectory
from wmr_rt.status import Status


class ExitCode(IntEnum):
    """How a session ended, as a process exit status (a signal: 128 + its number, as a shell reports it, which is
    no member)."""

    COMPLETED = 0
    ERROR = 1  # an exception in the session (a defect, or an emulator that died under a harness)
    REFUSED = 2  # bad input: the configuration, an output that cannot be written, a bus that cannot be opened
    SAFE_STOP = 3  # the loop latched a safe stop, or the live reference refused a packet (its cause in the report)
    BRINGUP = 4  # bring-up refused a drive (missing, in error, on the other protocol version)
    OUTPUT = 5  # the output was lost (stdout or stderr a closed pipe, a full disk): stopped under control


#: Log time of session time 0 in simulated time (lockstep, offline): a fixed epoch, 2025-01-01T00:00:00Z, so
#: that the logs of the same simulated run carry the same times. In real time: the wall clock at the start.
SIMULATED_EPOCH_NS = 1_735_689_600_000_000_000


class SessionError(WmrRtError, RuntimeError):
    """The session refused to start (before any frame was sent); the message is one line naming the problem."""


class _Signalled(BaseException):
    """Raised from the signal handler outside the loop (bring-up): unwinds to the session's shutdown."""


class _OutputLost(BaseException):
    """Raised when a line for the user cannot be written outside the loop (bring-up): unwinds to the shutdown."""


@dataclass
class Harness:
    """What a harness passes in. A robot passes nothing: the configured bus, the system's clock."""

    io: Transport | None = None  # the bus or port (default: the configured one, opened and owned by the session)
    clock: Callable[[], float] = time.monotonic  # [s] the session's clock (a SimulatedClock's in lockstep)
    sleep: Callable[[float], None] = time.sleep  # its sleep (in lockstep: advances the emulator too)
    epoch_ns: int | None = None  # log time of the session's start (default: the wall clock at the start)
    before_tick: Hook | None = None  # before every tick (a fault injector)
    on_tick: Hook | None = None  # after every tick (advance an emulator, record the plant)
    simulated: bool = False  # simulated time: no RT set-up, frames' wall-clock stamps ignored
    timeouts: Timeouts | None = None  # bring-up's waits (default: the config's [drive] timeouts)
    channel: str | None = None  # the log's name of the bus (default: interface:channel of the config)
    metadata_files: list[str | Path] = field(default_factory=list)  # recorded into the log (default: the config)
    signals: bool = True  # handle every stop signal (STOP_SIGNALS) (only where this is the main thread)


@dataclass
class RunReport:
    """What happened."""

    result: str
    status: int
    exit_code: int
    bringup: list[str]
    shutdown: list[str]
    loop: LoopSummary | None
    final_time: float  # [s] of loop time run
    odometry: tuple[float, float, float]
    tracking_error: float  # |h_d - h| at the end, from odometry [m]
    rt_applied: list[str]
    rt_warnings: list[str]
    stop_reason: str = ""  # the loop's description of its safe stop ("" if none)
    stop_time: float = float("nan")  # loop time [s] of the safe stop
    loop_start: float = float("nan")  # the session clock at the first tick
    counters: dict[str, float] = field(default_factory=dict)  # the loop's fault counters when it ended
    signal: int = 0  # the signal that stopped the run (0: none)
    recorder_failure: str = ""  # what went wrong with the flight log ("" if nothing)
    log_path: str = ""


def open_bus(cfg: BusConfig) -> Transport:
    """The configured interface as a FrameIO (a SerialLink for ``serial``, the ASCII family's port); a failure is a
    :class:`SessionError` naming the interface and
    channel (nothing was sent)."""
    if cfg.interface == "serial":
        try:
            return SerialLink.open(cfg.channel, cfg.baud)
        except (OSError, ValueError) as exc:  # pyserial's SerialException is an OSError
            raise SessionError(f"cannot open the serial port {cfg.channel} at {cfg.baud} bit/s: {exc}") from None
    if cfg.interface == "raw":
        try:
            return RawCanIO.open(cfg.channel)
        except OSError as exc:
            raise SessionError(f"cannot open the bus raw:{cfg.channel}: {exc}") from None
    import can

    kwargs: dict[str, Any] = {"interface": cfg.interface, "channel": cfg.channel}
    if cfg.interface == "slcan":
        kwargs.update(bitrate=cfg.bitrate, sleep_after_open=cfg.sleep_after_open)
    try:
        bus = can.Bus(**kwargs)
    except (can.CanError, OSError, ValueError) as exc:
        raise SessionError(f"cannot open the bus {cfg.interface}:{cfg.channel}: {exc}") from None
    pending = slcan_pending(bus) if cfg.interface == "slcan" else None
    return PythonCanIO(bus, own=True, pending=pending, name=f"{cfg.interface}:{cfg.channel}")


class Phase(StrEnum):
    """Where a session is in its lifecycle (the module's docstring); a value is the word its messages use."""

    NEW = "new"  # built; configure() runs in this phase
    CONFIGURED = "configured"  # everything built, the log and the bus open; nothing sent
    BRINGUP = "bring-up"  # RT set-up done, bring-up's frames on the bus
    ACTIVE = "active"  # the drives in closed loop, the controller activated
    LOOP = "loop"  # the fixed-rate loop
    STOPPING = "stopping"  # the loop ended: the run's events and counters
    SHUTDOWN = "shutdown"  # zero torque and IDLE to every drive, the log finished
    DONE = "done"  # the report made


#: The phases each phase may go to. Shutdown is reachable from every phase before the loop (a refused start, a
#: failed bring-up, a signal) and after it; the loop always ends in STOPPING first.
TRANSITIONS: dict[Phase, frozenset[Phase]] = {
    Phase.NEW: frozenset({Phase.CONFIGURED, Phase.SHUTDOWN}),
    Phase.CONFIGURED: frozenset({Phase.BRINGUP, Phase.SHUTDOWN}),
    Phase.BRINGUP: frozenset({Phase.ACTIVE, Phase.SHUTDOWN}),
    Phase.ACTIVE: frozenset({Phase.LOOP, Phase.SHUTDOWN}),
    Phase.LOOP: frozenset({Phase.STOPPING}),
    Phase.STOPPING: frozenset({Phase.SHUTDOWN}),
    Phase.SHUTDOWN: frozenset({Phase.DONE}),
    Phase.DONE: frozenset(),
}


class RobotSession:
    """A robot run: configure -> activate -> run -> deactivate (see the module's docstring).

    A context manager, as python-can's bus is: ``with RobotSession(cfg) as s: s.configure(); s.activate();
    s.run()``; leaving the block however it ends (an exception, a signal's stop) runs :meth:`deactivate`: zero
    torque and IDLE to every drive that may have heard a frame, the log finished. :meth:`execute` is that block
    with the stop signals handled."""

    def __init__(
        self,
        cfg: RobotConfig,
        harness: Harness | None = None,
        log: Callable[[str], None] | None = None,
        log_path: str | Path | None = None,
        live: str = "",
    ) -> None:
        """``live``: ``[HOST:]PORT`` to serve the flight log's channels to Foxglove from the writer process
        (:mod:`wmr_rt.flightlog.writer.live`; needs a ``log_path``)."""
        self.cfg = cfg
        self.live = live
        self.harness = harness or Harness()
        self.echo = log or (lambda msg: print(msg, file=sys.stderr, flush=True))
        self.log_path = None if log_path is None else Path(log_path)
        self.phase = Phase.NEW
        # Built by configure(), in this order; None until then (a start refused part-way leaves the rest None).
        self.trajectory: Trajectory | None = None  # the reference (the live one's receiver: its open hook)
        self.controller: Controller | None = None
        self.recorder: FlightRecorder | None = None
        self.source: TelemetrySource | None = None
        self.io: Transport | None = None
        self._own_io = False
        self.drive: Drive | None = None
        self.loop: ControlLoop | None = None
        self.bus: Bringup | None = None  # bring-up's and shutdown's traffic: once it exists, frames may go out
        self.scheduler: FixedRateScheduler | None = None
        self.rt_report: RtReport | None = None
        # How the run went.
        self.result = "not started"
        self.signal = 0
        self.bringup_log: list[str] = []
        self.shutdown_log: list[str] = []
        self.counters: dict[str, float] = {}
        self.loop_start = float("nan")
        self.final_time = 0.0
        self.stop_reason = ""
        self.exit_code: int = ExitCode.ERROR
        self.output_lost = ""  # why a line for the user could not be written ("" while it can)
        self.report: RunReport | None = None
        h = self.harness
        self.t0 = h.clock()  # session time 0
        self.epoch_ns = time.time_ns() if h.epoch_ns is None else h.epoch_ns

    def _enter(self, phase: Phase) -> None:
        """Go to ``phase`` (:data:`TRANSITIONS`); any other order is a defect of the caller."""
        if phase not in TRANSITIONS[self.phase]:
            raise RuntimeError(f"the session cannot go from {self.phase} to {phase}")
        self.phase = phase

    # --- the lifecycle --------------------------------------------------------------------------------------

    def now(self) -> float:
        """Session time [s]."""
        return self.harness.clock() - self.t0

    def say(self, msg: str, kind: str = "info") -> None:
        """A line for the user and an event in the log (not for the control step)."""
        self.tell_user(msg)
        self.note(msg, kind)

    def tell_user(self, msg: str) -> None:
        """A line for the user. A line that cannot be written (a closed pipe, a full disk) is a stop: the loop's
        next tick ends it, bring-up unwinds to the shutdown; nothing more is written there."""
        if self.output_lost:
            return
        try:
            self.echo(msg)
        except OSError as exc:
            self._lose_output(exc)

    def _lose_output(self, exc: OSError) -> None:
        why = f"[Errno {exc.errno}] {exc.strerror}" if exc.strerror else str(exc)
        self.output_lost = f"cannot write the output: {why}"
        self.note(f"stop: {self.output_lost}", "fault")
        if self.phase in (Phase.ACTIVE, Phase.LOOP) and self.scheduler is not None:
            self.scheduler.request_stop()
        elif self.phase in (Phase.CONFIGURED, Phase.BRINGUP):
            raise _OutputLost

    def note(self, msg: str, kind: str) -> None:
        """An event in the log only (what the caller reports itself, e.g. the error it exits with)."""
        if self.recorder is not None:
            self.recorder.event(kind, msg, self.now())

    def note_at(self, msg: str, kind: str, t: float) -> None:
        """An event in the log at session time ``t`` [s]."""
        if self.recorder is not None:
            self.recorder.event(kind, msg, t)

    def configure(self) -> None:
        """Build everything; open the flight log (refusing the start if it cannot be written), the reference's
        inputs (its :meth:`~wmr_rt.path.trajectory.Trajectory.open` hook) and the bus. Nothing is sent."""
        cfg = self.cfg
        h = self.harness
        check_robot_config(cfg)  # however it was made: a file, code, a command line's override
        check_drive(cfg)  # what only the drive layer can check (an ASCII link's line load)
        self.trajectory = trajectory = make_trajectory(cfg.trajectory)
        self.controller = controller = Controller(cfg.robot, cfg.controller, trajectory)
        if self.log_path is not None:
            self._open_log(controller)
        elif self.live:
            raise SessionError("the live view serves the flight log's channels: it needs a flight log")
        try:  # before the bus: a port that cannot be bound refuses the start
            line = trajectory.open()
        except OSError as exc:
            raise SessionError(str(exc)) from None
        if line:
            self.say(line)
        if h.io is None:
            self.io = io = open_bus(cfg.bus)
            self._own_io = True
        else:
            self.io = io = h.io
        io.set_clock(h.clock, h.simulated)  # frames' receive times on the session's clock (the feedback's age)
        if self.source is not None:
            # every frame (CAN) or serial line of the session, from bring-up's first to shutdown's last
            io.set_tap(self.source.serial_tap if isinstance(io, SerialLink) else self.source.tap)
        self.drive = drive = make_drive(io, cfg)  # [drive] protocol's family
        self.loop = ControlLoop(
            controller,
            drive,
            stale_ticks=cfg.drive.stale_periods,
            command_gap=cfg.loop.command_gap,
            telemetry=self.source,
            stop_on_recorder_failure=cfg.log.on_failure == "stop",
        )
        d = cfg.drive
        timeouts = h.timeouts or Timeouts(
            heartbeat=d.heartbeat_timeout, version=d.version_timeout, closed_loop=d.closed_loop_timeout
        )
        self.bus = drive.bringup(
            h.clock, h.sleep, timeouts, on_line=lambda line: self.say(f"bring-up: {line}", "bring-up")
        )
        lp = cfg.loop
        self.scheduler = FixedRateScheduler(
            cfg.controller.period,
            spin=lp.spin,
            max_consecutive_overruns=lp.max_consecutive_overruns,
            clock=h.clock,
            sleep=h.sleep,
            tick_on=lp.tick_on,
            margin=lp.feedback_margin * cfg.controller.period,
        )
        self._enter(Phase.CONFIGURED)

    def _open_log(self, controller: Controller) -> None:
        """The flight recorder, its writer process confirmed writing (else the start is refused, naming the path
        and the OS error); with ``live``, its Foxglove server."""
        cfg = self.cfg
        h = self.harness
        assert self.log_path is not None
        source = TelemetrySource(controller, shared=True, clock=h.clock)
        source.set_clock(h.clock, self.t0)
        files = h.metadata_files or ([cfg.source] if Path(cfg.source).is_file() else [])
        try:
            self.recorder = FlightRecorder(
                self.log_path,
                source,
                channel=h.channel or f"{cfg.bus.interface}:{cfg.bus.channel}",
                metadata=lambda: run_metadata(files),  # computed while the writer starts
                epoch_ns=self.epoch_ns,
                live=self.live,
                avoid_cpu=cfg.loop.cpu,  # the CPU the loop pins itself to later (activate), if any
            )
        except RecorderError as exc:
            raise SessionError(str(exc)) from None
        self.source = source
        if self.recorder.live_address:
            self.tell_user(f"live view: ws://{self.recorder.live_address} (Foxglove: Open connection)")
            from wmr_rt.flightlog.writer.live import exposure_warning

            warning = exposure_warning(self.recorder.live_address)
            if warning:
                self.say(warning, "warning")

    def activate(self) -> None:
        """Real-time set-up, then bring-up (raises BringupError naming the node), then the reference's
        :meth:`~wmr_rt.path.trajectory.Trajectory.start` hook and the controller."""
        if self.phase is not Phase.CONFIGURED:
            raise RuntimeError(f"activate() needs a configured session, not one in phase {self.phase}")
        assert self.bus is not None and self.loop is not None and self.controller is not None
        assert self.trajectory is not None
        lp = self.cfg.loop
        if not self.harness.simulated:
            # RT set-up first: it may take a while (gc, mlockall), and once the drives are armed their watchdogs
            # need the loop's commands promptly. The bus's own threads (the raw socket's receiver) start here and
            # get the policy as well (D42).
            threads = self.io.own_threads() if self.io is not None else []
            threads += self.trajectory.own_threads()
            self.rt_report = apply(
                RtRequest(realtime=lp.realtime, priority=lp.priority, cpu=None if lp.cpu < 0 else lp.cpu), threads
            )
            for w in self.rt_report.warnings:
                self.say(f"warning: {w}", "warning")
        self._enter(Phase.BRINGUP)
        self.result = "bring-up failed"
        self.say(f"bring-up: {self.bus.waiting()}", "bring-up")
        self.bus.bring_up()
        self.bringup_log = list(self.bus.log)
        init = self.cfg.initial
        # A live reference starts at rest where the robot's Pa is, and a stream starts or resumes where it is.
        self.trajectory.start(init.x, init.y, init.heading, self.cfg.robot.a, self.controller.odometry)
        self.loop.activate(init.x, init.y, init.heading)
        self._enter(Phase.ACTIVE)

    def run(self) -> int:
        """The loop until its duration, a stop request, or a safe stop; then the run's events and counters. Sets
        :attr:`exit_code`; returns the scheduler's result."""
        if self.phase is not Phase.ACTIVE:
            raise RuntimeError(f"run() needs an active session, not one in phase {self.phase}")
        assert self.loop is not None and self.scheduler is not None
        h = self.harness
        lp = self.cfg.loop
        self.result = "running"
        self._enter(Phase.LOOP)
        until = lp.duration if lp.duration > 0 else float("inf")
        self.loop_start = self.now()
        try:
            code = self.loop.run(self.scheduler, on_tick=h.on_tick, before_tick=h.before_tick, until=until)
        finally:
            self._enter(Phase.STOPPING)
            self.final_time = self.loop.last_t
        self._conclude(code)
        self.exit_code = self._exit_code(code)
        return code

    def _conclude(self, code: int) -> None:
        """After the loop: the counters, the result, and the events of how it ended (a safe stop, the reference's
        refusal or drops, the flight log's failure)."""
        loop = self.loop
        trajectory = self.trajectory
        assert loop is not None and trajectory is not None
        self.counters = loop.counters()  # before shutdown's frames
        self.counters.update(trajectory.counters())
        if self.signal and code == LoopResult.STOPPED:
            self.result = f"stopped by {status.signal_name(self.signal)}"
        elif self.output_lost and code == LoopResult.STOPPED:
            self.result = f"stopped: {self.output_lost}"
        else:
            self.result = LoopResult(code).text
        if loop.status not in (Status.OK, Status.NOT_ACTIVE):
            self.stop_reason = self._describe_stop()
            self.result = f"safe stop: {status.name(loop.status)}"
            self.say(f"safe stop at t = {loop.stop_time:.3f} s: {self.stop_reason}", "fault")
        elif code == LoopResult.OVERRUN_LIMIT:  # pragma: no cover - ControlLoop.run latches it above
            self.result = "safe stop: overrun_limit"
        for line in trajectory.warnings():  # a live reference: each cause of its drops, with its first sender
            self.say(line, "warning")
        refusal = trajectory.refusal()
        if refusal is not None:
            # Input beyond the limits is a stop of the reference, never a "completed" run: said, logged at the
            # time of the first refusal, and the report's status and exit code say so.
            t_refused, msg = refusal
            self.tell_user(msg)
            self.note_at(msg, "fault", self.loop_start + t_refused)
            if loop.status in (Status.OK, Status.NOT_ACTIVE) and not self.signal:
                self.stop_reason = msg
                self.result = f"controlled stop: {status.name(Status.REFERENCE_REFUSED)}"
        recorder = self.recorder
        if not math.isnan(loop.recorder_failed_at) and recorder is not None:
            self.say(
                f"flight log failed at t = {loop.recorder_failed_at:.3f} s: {recorder.failure_text()}"
                + ("" if loop.stop_on_recorder_failure else "; drove on without a log ([log] on_failure = continue)"),
                "fault",
            )
        self.say("counters: " + ", ".join(f"{k} {v:.0f}" for k, v in self.counters.items()), "counters")

    def _describe_stop(self) -> str:
        loop = self.loop
        assert loop is not None
        if loop.status == Status.RECORDER_FAILED and self.recorder is not None:
            return f"recorder_failed: {self.recorder.failure_text()}"
        return loop.describe_stop()

    def deactivate(self, quiet: bool = False) -> RunReport:
        """Zero torque and IDLE to every drive, however the run ended; the events; the log finished. ``quiet``:
        the events go to the log only (the caller reports the failure that ended the session in one line)."""
        tell = self.note if quiet else self.say  # say() never raises for a lost output (tell_user)
        self._enter(Phase.SHUTDOWN)
        io = self.io
        try:
            if io is not None and self.drive is not None:
                with contextlib.suppress(Exception):
                    self.drive.zero()
                if self.bus is not None:  # frames may have gone out: zero torque and IDLE
                    try:
                        self.shutdown_log = self.bus.shut_down()
                    except Exception as exc:
                        self.shutdown_log = [f"shutdown failed: {exc}"]
            with contextlib.suppress(Exception):
                tell(f"end: {self.result}", "end")
                for line in self.shutdown_log:
                    tell(f"shutdown: {line}", "shutdown")
            if self.rt_report is not None:
                with contextlib.suppress(Exception):
                    restore(self.rt_report)
            if self._own_io and io is not None:
                with contextlib.suppress(Exception):
                    io.close()
        finally:
            if io is not None:
                io.set_tap(None)
            if self.trajectory is not None:
                self.trajectory.close()
            if self.recorder is not None:
                self.recorder.close()  # summary and indexes: signals and faults leave a finished file
        self._enter(Phase.DONE)
        self.report = self._report()
        return self.report

    def phase_reached_bus(self) -> bool:
        """Whether frames may have gone out (then shutdown must send zero torque and IDLE)."""
        return self.bus is not None

    def _report(self) -> RunReport:
        ctrl = self.controller
        loop = self.loop
        odo = (ctrl.odometry.x, ctrl.odometry.y, ctrl.odometry.phi) if ctrl is not None else (0.0, 0.0, 0.0)
        err = math.hypot(ctrl.ref[0] - odo[0], ctrl.ref[1] - odo[1]) if ctrl is not None else 0.0
        code = loop.status if loop is not None else Status.NOT_ACTIVE
        refusal = self.trajectory.refusal() if self.trajectory is not None else None
        if code == Status.OK and refusal is not None:
            code = Status.REFERENCE_REFUSED  # the loop ran on; the reference stopped (see run())
        stats = self.scheduler.stats if self.scheduler is not None else None
        return RunReport(
            result=self.result,
            status=code,
            exit_code=self.exit_code,
            bringup=list(self.bus.log) if self.bus is not None else [],
            shutdown=self.shutdown_log,
            loop=stats.summary() if stats is not None and stats.ticks else None,
            final_time=self.final_time,
            odometry=odo,
            tracking_error=err,
            rt_applied=self.rt_report.applied if self.rt_report else [],
            rt_warnings=self.rt_report.warnings if self.rt_report else [],
            stop_reason=self.stop_reason,
            stop_time=(
                refusal[0]
                if code == Status.REFERENCE_REFUSED and refusal is not None
                else loop.stop_time
                if loop is not None and self.stop_reason
                else float("nan")
            ),
            loop_start=self.loop_start,
            counters=self.counters,
            signal=self.signal,
            recorder_failure=self.recorder.failure if self.recorder is not None else "",
            log_path=str(self.log_path) if self.log_path is not None else "",
        )

    # --- the whole session ----------------------------------------------------------------------------------

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> bool:
        """The shutdown, however the block ended (:meth:`deactivate`, unless the block did it): a signal's or a
        lost output's stop ends here (suppressed, the report says how); a refused start, a failed bring-up or any
        other exception is noted in the log and goes on up after the shutdown (the report is ``self.report``)."""
        if self.phase is Phase.DONE:
            return False
        if exc is None or isinstance(exc, (_Signalled, _OutputLost)):
            if isinstance(exc, _Signalled):
                self.result = f"stopped by {status.signal_name(self.signal)} during {self.phase}"
                self.exit_code = 128 + self.signal
            elif isinstance(exc, _OutputLost):
                self.result = f"stopped during {self.phase}: {self.output_lost}"
                self.exit_code = ExitCode.OUTPUT
            rep = self.deactivate()
            if self.output_lost and self.exit_code == ExitCode.COMPLETED:  # lost while the run ended or shut down
                self.exit_code = rep.exit_code = ExitCode.OUTPUT
            return exc is not None
        if isinstance(exc, (SessionError, ConfigError)):
            self.result = f"refused: {exc}"
            self.exit_code = ExitCode.REFUSED
        elif isinstance(exc, BringupError):
            self.exit_code = ExitCode.BRINGUP
            self.note(f"bring-up failed: {exc}", "fault")
        else:
            self.result = f"{self.result}, then {type(exc).__name__}: {exc}"
            self.exit_code = ExitCode.ERROR
            self.note(f"fault: {self.result}", "fault")
        with contextlib.suppress(Exception):  # its own failure must not hide the first one
            self.deactivate(quiet=True)
        return False

    def execute(self) -> RunReport:
        """configure, activate, run and deactivate, with the one stop path for every stop signal. Returns the
        report; re-raises a bring-up failure or an exception after the shutdown (the report is ``self.report``)."""
        with self._signals(), self:
            self.configure()
            self._stop_if_asked()
            self.activate()
            self._stop_if_asked()
            self.run()
        assert self.report is not None
        return self.report

    def _stop_if_asked(self) -> None:
        """A signal or a lost output between two phases: unwind to the shutdown."""
        if self.signal:
            raise _Signalled
        if self.output_lost:
            raise _OutputLost

    def _exit_code(self, code: int) -> int:
        if self.signal:
            return 128 + self.signal
        if self.output_lost and code == LoopResult.STOPPED:
            return ExitCode.OUTPUT
        assert self.loop is not None
        if self.loop.status not in (Status.OK, Status.NOT_ACTIVE):
            return ExitCode.SAFE_STOP
        if self.trajectory is not None and self.trajectory.refusal() is not None:
            return ExitCode.SAFE_STOP  # a refused live-reference packet: a controlled stop, not a completed run
        return ExitCode.COMPLETED

    @contextlib.contextmanager
    def _signals(self) -> Iterator[None]:
        """Every signal that would end the process (:data:`wmr_rt.status.STOP_SIGNALS`: SIGINT, SIGTERM, SIGHUP,
        SIGQUIT, SIGUSR1, ...): stop the loop after its tick; end bring-up; noted and ignored during shutdown.
        SIGPIPE stays ignored: a write to a closed pipe fails with EPIPE where it happens (:meth:`tell_user`)."""
        if not self.harness.signals or threading.current_thread() is not threading.main_thread():
            yield
            return

        def handler(signum: int, frame: FrameType | None) -> None:
            if self.signal == 0:
                self.signal = signum
            if self.phase in (Phase.ACTIVE, Phase.LOOP) and self.scheduler is not None:
                # In ACTIVE (brought up, the loop not yet started) the request waits for the loop's first tick:
                # the scheduler honours a stop asked before its run, so the run ends at once instead of forever.
                self.scheduler.request_stop()
            elif self.phase in (Phase.CONFIGURED, Phase.BRINGUP):
                raise _Signalled
            # new (configuring), stopping, shutdown: noted; the session goes on to its end and shutdown

        previous: dict[int, Any] = {}
        for s in status.STOP_SIGNALS:
            with contextlib.suppress(OSError, ValueError):  # one the platform reserves (e.g. for its threads)
                previous[s] = signal.signal(s, handler)
        try:
            yield
        finally:
            for s, h in previous.items():
                signal.signal(s, h)


def run_robot(
    cfg: RobotConfig,
    io: FrameIO | None = None,
    log: object = None,
    log_path: str | Path | None = None,
    on_tick: Hook | None = None,
    live: str = "",
) -> RunReport:
    """``wmr-rt run``: a session with nothing passed in (the configured bus, the system clock, the flight log).
    ``io`` overrides the configured bus (tests); ``log_path`` is the MCAP flight log;
    ``on_tick(t, loop)`` is called after every control tick (a harness's hook, e.g. to inject an event); ``live``:
    ``HOST:PORT`` to serve the log's channels to Foxglove (:mod:`wmr_rt.flightlog.writer.live`)."""
    session = RobotSession(
        cfg,
        Harness(io=io, on_tick=on_tick),
        log=log,  # type: ignore[arg-type]
        log_path=log_path,
        live=live,
    )
    return session.execute()
