"""One robot session from bring-up to shutdown: the one place where a run is wired together.

``wmr-rt run``, the demo (lockstep and real time), ``wmr-rt sim --realtime``, the two-process HIL and the fault
campaign all run a :class:`RobotSession`. A harness differs only in what it passes in (:class:`Harness`): the bus,
the clock and its sleep (simulated time in lockstep), and hooks that run before and after each tick (advance an
emulator, inject a fault, record the plant). Nothing replaces a method at run time.

The lifecycle, after ros2_control's:

1. :meth:`RobotSession.configure`: the flight recorder first (its writer process confirmed writing, or the start
   is refused with one line naming the path and the OS error: no frame has reached a drive), then the bus, the
   drives, the controller, the loop, the scheduler. Nothing is sent.
2. :meth:`RobotSession.activate`: real-time set-up, bring-up (every frame logged), the controller activated.
3. :meth:`RobotSession.run`: the fixed-rate loop until its duration (time, not ticks), a signal, or a safe stop.
4. :meth:`RobotSession.deactivate`: zero torque and IDLE to every drive (however the run ended), the run's events,
   the report, the log finished.

:meth:`RobotSession.execute` runs all four with the one cooperative stop path for every signal that would end the
process (:data:`wmr_rt.status.STOP_SIGNALS`: SIGINT, SIGTERM, SIGHUP, SIGQUIT, SIGUSR1, ...) and for a line that
cannot be written to the user (a closed pipe, a full disk: :attr:`ExitCode.OUTPUT`): during the
loop a signal asks the scheduler to stop after its tick; during bring-up it ends bring-up; during shutdown it is
noted and ignored. The report's ``exit_code`` tells how the run ended (:class:`ExitCode`, signals after the shell's
convention 128 + N).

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
from enum import IntEnum
from pathlib import Path
from types import FrameType
from typing import Any

from wmr_rt import status
from wmr_rt.config.loader import ConfigError
from wmr_rt.config.robot import BusConfig, RobotConfig, check_robot_config
from wmr_rt.drive.bringup import BringupError, Bus, Timeouts, bring_up, shut_down
from wmr_rt.drive.frame_io import FrameIO, PythonCanIO, RawCanIO, slcan_pending
from wmr_rt.drive.odrive_can import Version, profile
from wmr_rt.drive.wheels import DriveIO
from wmr_rt.errors import WmrRtError
from wmr_rt.flightlog.recorder import FlightRecorder, RecorderError, run_metadata
from wmr_rt.flightlog.telemetry import TelemetrySource
from wmr_rt.law.controller import Controller
from wmr_rt.loop.control_loop import ControlLoop, Hook
from wmr_rt.loop.rt_setup import RtReport, RtRequest, apply, restore
from wmr_rt.loop.scheduler import FixedRateScheduler, LoopResult
from wmr_rt.loop.stats import LoopSummary
from wmr_rt.path.live_reference import LiveReference
from wmr_rt.path.trajectory import make_trajectory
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

    io: FrameIO | None = None  # the bus (default: the configured one, opened and owned by the session)
    clock: Callable[[], float] = time.monotonic  # [s] the session's clock (a SimulatedClock's in lockstep)
    sleep: Callable[[float], None] = time.sleep  # its sleep (in lockstep: advances the emulator too)
    epoch_ns: int | None = None  # log time of the session's start (default: the wall clock at the start)
    before_tick: Hook | None = None  # before every tick (a fault injector)
    on_tick: Hook | None = None  # after every tick (advance an emulator, record the plant)
    simulated: bool = False  # simulated time: no RT set-up, the recorder is waited for (the loop outruns it)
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


def open_bus(cfg: BusConfig) -> FrameIO:
    """The configured interface as a FrameIO; a failure is a :class:`SessionError` naming the interface and
    channel (nothing was sent)."""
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


class RobotSession:
    """A robot run: configure -> activate -> run -> deactivate (see the module's docstring)."""

    def __init__(
        self,
        cfg: RobotConfig,
        harness: Harness | None = None,
        log: Callable[[str], None] | None = None,
        log_path: str | Path | None = None,
        live: str = "",
    ) -> None:
        """``live``: ``[HOST:]PORT`` to serve the flight log's channels to Foxglove from the writer process
        (:mod:`wmr_rt.flightlog.live`; needs a ``log_path``)."""
        self.cfg = cfg
        self.live = live
        self.harness = harness or Harness()
        self.echo = log or (lambda msg: print(msg, file=sys.stderr, flush=True))
        self.log_path = None if log_path is None else Path(log_path)
        self.recorder: FlightRecorder | None = None
        self.reference: LiveReference | None = None  # a [trajectory] kind = "live" (its receiver thread)
        self.source: TelemetrySource | None = None
        self.io: FrameIO | None = None
        self._own_io = False
        self.rt_report: RtReport | None = None
        self.phase = "new"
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
        if self.phase == "loop":
            self.scheduler.request_stop()
        elif self.phase in ("configured", "bring-up"):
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
        """Build everything; open the flight log (refusing the start if it cannot be written) and the bus."""
        cfg = self.cfg
        h = self.harness
        check_robot_config(cfg)  # however it was made: a file, code, a command line's override
        self.controller = Controller(cfg.robot, cfg.controller, make_trajectory(cfg.trajectory))
        self.reference = self.controller.trajectory if isinstance(self.controller.trajectory, LiveReference) else None
        if self.log_path is not None:
            source = TelemetrySource(self.controller, shared=True, clock=h.clock)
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
                from wmr_rt.flightlog.live import exposure_warning

                warning = exposure_warning(self.recorder.live_address)
                if warning:
                    self.say(warning, "warning")
        elif self.live:
            raise SessionError("the live view serves the flight log's channels: it needs a flight log")
        if self.reference is not None:  # before the bus: a port that cannot be bound refuses the start
            tc: Any = cfg.trajectory
            try:
                port = self.reference.listen(tc.host, tc.port)
            except OSError as exc:
                raise SessionError(f"cannot listen for the live reference on udp {tc.host}:{tc.port}: {exc}") from None
            ref = self.reference
            how = "signed" if ref.key is not None else "unsigned"
            if ref.key is not None and ref.allow_unsigned:
                how = "signed or unsigned"
            if ref.key is not None:
                how += f" (key {tc.key_file}, links {list(tc.links) if tc.links else 'any'})"
            self.say(f"live reference: listening on udp {tc.host}:{port} for {how} {tc.mode} packets (docs/live.md)")
        if h.io is None:
            self.io = open_bus(cfg.bus)
            self._own_io = True
        else:
            self.io = h.io
        io = self.io
        io.set_clock(h.clock, h.simulated)  # frames' receive times on the session's clock (the feedback's age)
        if self.source is not None:
            io.tap = self.source.tap  # every frame of the session, from bring-up's first to shutdown's last
        self.drive = DriveIO(
            io,
            cfg.wheels.right,
            cfg.wheels.left,
            torque_reports=cfg.drive.version is Version.V0_6,
            velocity=cfg.controller.velocity if cfg.controller.kind == "velocity" else None,  # Set_Input_Vel
        )
        self.loop = ControlLoop(
            self.controller, self.drive, stale_ticks=cfg.drive.stale_periods, command_gap=cfg.loop.command_gap
        )
        self.loop.telemetry = self.source
        self.loop.stop_on_recorder_failure = cfg.log.on_failure == "stop"
        d = cfg.drive
        timeouts = h.timeouts or Timeouts(
            heartbeat=d.heartbeat_timeout, version=d.version_timeout, closed_loop=d.closed_loop_timeout
        )
        self.bus = Bus(
            io,
            profile(d.version),
            self.drive,
            clock=h.clock,
            sleep=h.sleep,
            timeouts=timeouts,
            on_line=lambda line: self.say(f"bring-up: {line}", "bring-up"),
        )
        lp = cfg.loop
        self.scheduler = FixedRateScheduler(
            cfg.controller.period,
            spin=lp.spin,
            max_consecutive_overruns=lp.max_consecutive_overruns,
            clock=h.clock,
            sleep=h.sleep,
        )
        self.phase = "configured"

    def activate(self) -> None:
        """Real-time set-up, then bring-up (raises BringupError naming the node), then the controller."""
        lp = self.cfg.loop
        if not self.harness.simulated:
            # RT set-up first: it may take a while (gc, mlockall), and once the drives are armed their watchdogs
            # need the loop's commands promptly. The bus's own threads (the raw socket's receiver) start here and
            # get the policy as well (D42).
            threads = self.io.own_threads() if self.io is not None else []
            if self.reference is not None:
                threads += self.reference.own_threads()
            self.rt_report = apply(
                RtRequest(realtime=lp.realtime, priority=lp.priority, cpu=None if lp.cpu < 0 else lp.cpu), threads
            )
            for w in self.rt_report.warnings:
                self.say(f"warning: {w}", "warning")
        self.phase = "bring-up"
        self.result = "bring-up failed"
        nodes = ", ".join(f"{v.node_id} ({v.name})" for v in self.bus.nodes.values())
        self.say(f"bring-up: waiting for the heartbeats of nodes {nodes} on {self.bus.io.description}", "bring-up")
        bring_up(self.bus)
        self.bringup_log = list(self.bus.log)
        init = self.cfg.initial
        if self.reference is not None:  # the live reference starts at rest where the robot's Pa is
            self.reference.start(init.x, init.y, init.heading, self.cfg.robot.a)
            self.reference.watch(self.controller.odometry)  # a stream starts or resumes where the robot is
        self.loop.activate(init.x, init.y, init.heading)
        self.phase = "active"

    def run(self) -> int:
        """The loop until its duration, a stop request, or a safe stop. Returns the scheduler's result."""
        h = self.harness
        lp = self.cfg.loop
        on_tick = h.on_tick
        recorder = self.recorder
        if h.simulated and recorder is not None:  # simulated time outruns the writer: let it keep up
            inner = on_tick
            count = 0

            def paced(t: float, loop: ControlLoop) -> None:
                nonlocal count
                if inner is not None:
                    inner(t, loop)
                count += 1
                if count >= 64:  # 64 ticks fill at most 1/100 of the rings: checking each tick costs more
                    count = 0
                    recorder.wait_for_space()

            on_tick = paced
        self.result = "running"
        self.phase = "loop"
        until = lp.duration if lp.duration > 0 else float("inf")
        self.loop_start = self.now()
        try:
            code = self.loop.run(self.scheduler, on_tick=on_tick, before_tick=h.before_tick, until=until)
        finally:
            self.phase = "stopping"
            self.final_time = self.loop.last_t
        self.counters = self.loop.counters()  # before shutdown's frames
        if self.reference is not None:
            self.counters.update(self.reference.counters())
        if self.signal and code == LoopResult.STOPPED:
            self.result = f"stopped by {status.signal_name(self.signal)}"
        elif self.output_lost and code == LoopResult.STOPPED:
            self.result = f"stopped: {self.output_lost}"
        else:
            self.result = LoopResult(code).text
        loop = self.loop
        if loop.status not in (Status.OK, Status.NOT_ACTIVE):
            self.stop_reason = self._describe_stop()
            self.result = f"safe stop: {status.name(loop.status)}"
            self.say(f"safe stop at t = {loop.stop_time:.3f} s: {self.stop_reason}", "fault")
        elif code == LoopResult.OVERRUN_LIMIT:  # pragma: no cover - ControlLoop.run latches it above
            self.result = "safe stop: overrun_limit"
        ref = self.reference
        if ref is not None:
            for line in ref.describe_drops():  # each cause of the receiver's drops, with its first sender
                self.say(line, "warning")
        if ref is not None and ref.refused > 0.0:
            # A packet beyond the limits is a stop of the reference, never a "completed" run: said, logged at the
            # time of the first refusal, and the report's status and exit code say so.
            msg = (
                f"live reference: refused {ref.refused:.0f} packet(s) beyond the limits, the first at t ="
                f" {ref.first_refused_t:.3f} s: {ref.describe_refusal()}; the reference was brought to rest"
            )
            self.tell_user(msg)
            self.note_at(msg, "fault", self.loop_start + ref.first_refused_t)
            if loop.status in (Status.OK, Status.NOT_ACTIVE) and not self.signal:
                self.stop_reason = msg
                self.result = f"controlled stop: {status.name(Status.REFERENCE_REFUSED)}"
        if not math.isnan(loop.recorder_failed_at) and recorder is not None:
            self.say(
                f"flight log failed at t = {loop.recorder_failed_at:.3f} s: {recorder.failure_text()}"
                + ("" if loop.stop_on_recorder_failure else "; drove on without a log ([log] on_failure = continue)"),
                "fault",
            )
        self.say("counters: " + ", ".join(f"{k} {v:.0f}" for k, v in self.counters.items()), "counters")
        return code

    def _describe_stop(self) -> str:
        loop = self.loop
        if loop.status == Status.RECORDER_FAILED and self.recorder is not None:
            return f"recorder_failed: {self.recorder.failure_text()}"
        return loop.describe_stop()

    def deactivate(self, quiet: bool = False) -> RunReport:
        """Zero torque and IDLE to every drive, however the run ended; the events; the log finished. ``quiet``:
        the events go to the log only (the caller reports the failure that ended the session in one line)."""
        tell = self.note if quiet else self.say  # say() never raises for a lost output (tell_user)
        self.phase = "shutdown"
        io = self.io
        try:
            if io is not None and hasattr(self, "drive"):
                with contextlib.suppress(Exception):
                    self.drive.zero()
                if self.phase_reached_bus():
                    try:
                        self.shutdown_log = shut_down(self.bus)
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
                io.tap = None
            if self.reference is not None:
                self.reference.close()
            if self.recorder is not None:
                self.recorder.close()  # summary and indexes: signals and faults leave a finished file
        self.phase = "done"
        self.report = self._report()
        return self.report

    def phase_reached_bus(self) -> bool:
        """Whether frames may have gone out (then shutdown must send zero torque and IDLE)."""
        return hasattr(self, "bus")

    def _report(self) -> RunReport:
        ctrl = self.controller if hasattr(self, "controller") else None
        loop = self.loop if hasattr(self, "loop") else None
        odo = (ctrl.odometry.x, ctrl.odometry.y, ctrl.odometry.phi) if ctrl is not None else (0.0, 0.0, 0.0)
        err = math.hypot(ctrl.ref[0] - odo[0], ctrl.ref[1] - odo[1]) if ctrl is not None else 0.0
        code = loop.status if loop is not None else Status.NOT_ACTIVE
        if code == Status.OK and self.reference is not None and self.reference.refused > 0.0:
            code = Status.REFERENCE_REFUSED  # the loop ran on; the reference stopped (see run())
        stats = self.scheduler.stats if hasattr(self, "scheduler") else None
        return RunReport(
            result=self.result,
            status=code,
            exit_code=self.exit_code,
            bringup=list(self.bus.log) if hasattr(self, "bus") else [],
            shutdown=self.shutdown_log,
            loop=stats.summary() if stats is not None and stats.ticks else None,
            final_time=self.final_time,
            odometry=odo,
            tracking_error=err,
            rt_applied=self.rt_report.applied if self.rt_report else [],
            rt_warnings=self.rt_report.warnings if self.rt_report else [],
            stop_reason=self.stop_reason,
            stop_time=(
                self.reference.first_refused_t
                if code == Status.REFERENCE_REFUSED and self.reference is not None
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

    def execute(self) -> RunReport:
        """configure, activate, run and deactivate, with the one stop path for every stop signal. Returns the
        report; re-raises a bring-up failure or an exception after the shutdown (the report is ``self.report``)."""
        with self._signals():
            try:
                self.configure()
                if self.signal:
                    raise _Signalled
                if self.output_lost:
                    raise _OutputLost
                self.activate()
                if self.signal:
                    raise _Signalled
                if self.output_lost:
                    raise _OutputLost
                code = self.run()
                self.exit_code = self._exit_code(code)
            except _Signalled:
                self.result = f"stopped by {status.signal_name(self.signal)} during {self.phase}"
                self.exit_code = 128 + self.signal
            except _OutputLost:
                self.result = f"stopped during {self.phase}: {self.output_lost}"
                self.exit_code = ExitCode.OUTPUT
            except (SessionError, ConfigError) as exc:
                self.result = f"refused: {exc}"
                self.exit_code = ExitCode.REFUSED
                self._deactivate_quietly()
                raise
            except BringupError as exc:
                self.exit_code = ExitCode.BRINGUP
                self.note(f"bring-up failed: {exc}", "fault")
                self._deactivate_quietly()
                raise
            except BaseException as exc:
                self.result = f"{self.result}, then {type(exc).__name__}: {exc}"
                self.exit_code = ExitCode.ERROR
                self.note(f"fault: {self.result}", "fault")
                self._deactivate_quietly()
                raise
            rep = self.deactivate()
            if self.output_lost and self.exit_code == ExitCode.COMPLETED:  # lost while the run ended or shut down
                self.exit_code = rep.exit_code = ExitCode.OUTPUT
            return rep

    def _deactivate_quietly(self) -> None:
        """Shutdown on the way out of an exception; its own failure must not hide the first one."""
        with contextlib.suppress(Exception):
            self.deactivate(quiet=True)

    def _exit_code(self, code: int) -> int:
        if self.signal:
            return 128 + self.signal
        if self.output_lost and code == LoopResult.STOPPED:
            return ExitCode.OUTPUT
        if self.loop.status not in (Status.OK, Status.NOT_ACTIVE):
            return ExitCode.SAFE_STOP
        if self.reference is not None and self.reference.refused > 0.0:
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
            if self.phase == "loop":
                self.scheduler.request_stop()
            elif self.phase in ("configured", "bring-up"):
                raise _Signalled
            # configuring, stopping, shutdown: noted; the session goes on to its end and shutdown as it is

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
    ``HOST:PORT`` to serve the log's channels to Foxglove (:mod:`wmr_rt.flightlog.live`)."""
    session = RobotSession(
        cfg,
        Harness(io=io, on_tick=on_tick),
        log=log,  # type: ignore[arg-type]
        log_path=log_path,
        live=live,
    )
    return session.execute()
