"""``wmr-rt run --config ROBOT.toml``: drive the robot over its configured bus.

Open the bus, bring both drives to closed loop, run the ControlLoop under the fixed-rate scheduler, and — however
the loop ends: its duration, Ctrl-C, SIGTERM, an exception, a safe stop — send zero torque and IDLE to every
drive before returning.
"""

from __future__ import annotations

import contextlib
import signal
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from types import FrameType
from typing import Any

from wmr_rt import status
from wmr_rt.bringup import BringupError, Bus, Timeouts, bring_up, shut_down
from wmr_rt.config_loader import ConfigError
from wmr_rt.control_loop import ControlLoop
from wmr_rt.controller import Controller
from wmr_rt.drive import DriveIO
from wmr_rt.flight_recorder import FlightRecorder, run_metadata
from wmr_rt.frame_io import FrameIO, PythonCanIO, RawCanIO, slcan_pending
from wmr_rt.loop_stats import LoopSummary
from wmr_rt.odrive_can import Version, profile
from wmr_rt.robot_config import BusConfig, RobotConfig
from wmr_rt.rt_setup import RtRequest, apply, restore
from wmr_rt.scheduler import RESULT_NAMES, FixedRateScheduler
from wmr_rt.telemetry import TelemetrySource
from wmr_rt.trajectory import make_trajectory


@dataclass
class RunReport:
    """What happened."""

    result: str
    status: int
    bringup: list[str]
    shutdown: list[str]
    loop: LoopSummary | None
    final_time: float
    odometry: tuple[float, float, float]
    tracking_error: float  # |h_d - h| at the end, from odometry [m]
    rt_applied: list[str]
    rt_warnings: list[str]
    stop_reason: str = ""  # the loop's description of its safe stop ("" if none)
    stop_time: float = float("nan")  # loop time [s] of the safe stop
    loop_start: float = float("nan")  # time.monotonic() at the first tick
    counters: dict[str, float] = field(default_factory=dict)  # the loop's fault counters when it ended


def open_bus(cfg: BusConfig) -> FrameIO:
    """The configured interface as a FrameIO; a failure names the interface and channel."""
    if cfg.interface == "raw":
        try:
            return RawCanIO.open(cfg.channel)
        except OSError as exc:
            raise BringupError(f"bus raw:{cfg.channel}: {exc}") from exc
    import can

    kwargs: dict[str, Any] = {"interface": cfg.interface, "channel": cfg.channel}
    if cfg.interface == "slcan":
        kwargs.update(bitrate=cfg.bitrate, sleep_after_open=cfg.sleep_after_open)
    elif cfg.interface == "socketcan":
        pass  # the bitrate is the interface's (ip link set can0 type can bitrate ...)
    try:
        bus = can.Bus(**kwargs)
    except (can.CanError, OSError, ValueError) as exc:
        raise BringupError(f"bus {cfg.interface}:{cfg.channel}: {exc}") from exc
    pending = slcan_pending(bus) if cfg.interface == "slcan" else None
    return PythonCanIO(bus, own=True, pending=pending, name=f"{cfg.interface}:{cfg.channel}")


def run_robot(
    cfg: RobotConfig,
    io: FrameIO | None = None,
    log: Any = None,
    log_path: str | Path | None = None,
    on_tick: Callable[[float, ControlLoop], None] | None = None,
) -> RunReport:
    """Run the robot; ``io`` overrides the configured bus (tests, the demo); ``log_path`` is the MCAP flight log;
    ``on_tick(t, loop)`` is called after every control tick (a harness's hook, e.g. to inject an event)."""
    echo = log or (lambda msg: print(msg, file=sys.stderr))
    recorder: FlightRecorder | None = None

    def out(msg: str, kind: str = "info") -> None:
        echo(msg)
        if recorder is not None:
            recorder.event(kind, msg)

    own_io = io is None
    io = open_bus(cfg.bus) if io is None else io
    lp = cfg.loop
    if not lp.spin < cfg.controller.period:
        if own_io:
            io.close()
        raise ConfigError(f"{cfg.source}: [loop] spin: must be shorter than the control period, got {lp.spin}")
    drive = DriveIO(io, cfg.wheels.right, cfg.wheels.left, torque_reports=cfg.drive.version is Version.V0_6)
    ctrl = Controller(cfg.robot, cfg.controller, make_trajectory(cfg.trajectory))
    loop = ControlLoop(ctrl, drive, stale_ticks=cfg.drive.stale_periods)
    d = cfg.drive
    bus = Bus(
        io,
        profile(d.version),
        drive,
        timeouts=Timeouts(heartbeat=d.heartbeat_timeout, version=d.version_timeout, closed_loop=d.closed_loop_timeout),
    )
    sched = FixedRateScheduler(
        cfg.controller.period, spin=lp.spin, max_consecutive_overruns=lp.max_consecutive_overruns
    )
    max_ticks = round(lp.duration / cfg.controller.period) if lp.duration > 0 else float("inf")
    in_loop = [False]

    def on_sigterm(signum: int, frame: FrameType | None) -> None:
        if in_loop[0]:
            sched.request_stop()
        else:
            raise SystemExit(128 + signum)

    result = "starting"
    stop_reason = ""
    counters: dict[str, float] = {}
    loop_start = float("nan")
    rt_report = None
    shutdown_log: list[str] = []
    t_end = 0.0
    previous_term = signal.getsignal(signal.SIGTERM)
    try:
        if log_path is not None:
            # The writer is a separate process (rings in shared memory): as a thread it cost the 1 kHz loop its
            # GIL (wake lateness p99 2151 us against 785 us without, 449 us with the process: bench_recorder).
            source = TelemetrySource(ctrl, shared=True)
            loop.telemetry = source
            files: list[str | Path] = [cfg.source] if Path(cfg.source).is_file() else []
            recorder = FlightRecorder(
                log_path,
                source,
                channel=f"{cfg.bus.interface}:{cfg.bus.channel}",
                metadata=run_metadata(files),
                process=True,
            )
        signal.signal(signal.SIGTERM, on_sigterm)
        # RT set-up first: it may take a while (gc, mlockall), and once the drives are armed their watchdogs
        # need the loop's commands promptly.
        rt_report = apply(RtRequest(realtime=lp.realtime, priority=lp.priority, cpu=None if lp.cpu < 0 else lp.cpu))
        for w in rt_report.warnings:
            out(f"warning: {w}")
        result = "bring-up failed"
        for line in bring_up(bus):
            out(f"bring-up: {line}", "bring-up")
        result = "running"
        init = cfg.initial
        loop.activate(init.x, init.y, init.heading)
        in_loop[0] = True
        t0 = loop_start = time.monotonic()
        try:
            code = loop.run(sched, max_ticks, on_tick)
        finally:
            in_loop[0] = False
            t_end = time.monotonic() - t0
        result = RESULT_NAMES[code]
        counters = loop.counters()  # before shutdown's frames
        if loop.status not in (status.OK, status.NOT_ACTIVE):
            result = f"safe stop: {status.name(loop.status)}"
            stop_reason = loop.describe_stop()
            out(f"safe stop at t = {loop.stop_time:.3f} s: {stop_reason}", "fault")
        out("counters: " + ", ".join(f"{k} {v:.0f}" for k, v in counters.items()), "counters")
    except KeyboardInterrupt:
        result = "interrupted"
        loop.stop(status.SAFE_STOP)
    except BringupError as exc:
        out(f"bring-up failed: {exc}", "fault")
        raise
    except BaseException as exc:
        result = f"{result}, then {type(exc).__name__}: {exc}"
        out(f"fault: {result}", "fault")
        raise
    finally:
        # A second Ctrl-C or SIGTERM must not cut the shutdown short: both are ignored until it is done, and
        # each step runs whatever the previous one did.
        previous_int = signal.signal(signal.SIGINT, signal.SIG_IGN)
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
        try:
            with contextlib.suppress(Exception):
                drive.zero()
            try:
                shutdown_log = shut_down(bus)
            except Exception as exc:
                shutdown_log = [f"shutdown failed: {exc}"]
            with contextlib.suppress(Exception):
                out(f"end: {result}", "end")
                for line in shutdown_log:
                    out(f"shutdown: {line}", "shutdown")
            if rt_report is not None:
                with contextlib.suppress(Exception):
                    restore(rt_report)
            if own_io:
                with contextlib.suppress(Exception):
                    io.close()
        finally:
            try:
                if recorder is not None:
                    recorder.close()  # summary and indexes: SIGINT, SIGTERM and faults leave a finished file
            finally:
                signal.signal(signal.SIGTERM, previous_term)
                signal.signal(signal.SIGINT, previous_int)
    odo = ctrl.odometry
    ref = ctrl.ref
    err = ((ref[0] - odo.x) ** 2 + (ref[1] - odo.y) ** 2) ** 0.5
    return RunReport(
        result=result,
        status=loop.status,
        bringup=list(bus.log),
        shutdown=shutdown_log,
        loop=sched.stats.summary() if sched.stats.ticks else None,
        final_time=t_end,
        odometry=(odo.x, odo.y, odo.phi),
        tracking_error=err,
        rt_applied=rt_report.applied if rt_report else [],
        rt_warnings=rt_report.warnings if rt_report else [],
        stop_reason=stop_reason,
        stop_time=loop.stop_time if stop_reason else float("nan"),
        loop_start=loop_start,
        counters=counters,
    )
