"""Hardware-in-the-loop runs: the robot's controller (bring-up, ControlLoop, shutdown) against the emulator on a
CAN bus, in lockstep (simulated time) or in real time.

Lockstep, per control period k: the emulator integrates the plant to t_k with the torques it was sent and its
axes publish encoder estimates (and heartbeats when due); the ControlLoop ticks (reads them, steps, sends the two
Set_Input_Torque frames); the emulator takes those frames. This is the offline simulator's order, over real frames
on a python-can bus, so the two agree up to the f32 encoding of the frames.
"""

from __future__ import annotations

import itertools
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from hil.emulator import DriveEmulator, PythonCanPort, RealtimeEmulator
from hil.faults import FaultInjector, FaultSpec, FaultyBus
from hil.lockstep_sync import CountingBus, LockstepClient
from hil.scenario import Scenario, resolve
from hil.simulator import COLUMNS, SimResult, fill_row
from wmr_rt import status
from wmr_rt.bringup import Bus, Timeouts, bring_up, shut_down
from wmr_rt.control_loop import ControlLoop
from wmr_rt.controller import Controller
from wmr_rt.drive import DriveIO
from wmr_rt.flight_recorder import FlightRecorder, run_metadata
from wmr_rt.frame_io import PythonCanIO
from wmr_rt.odrive_can import Version, profile
from wmr_rt.robot_config import BusConfig, DriveConfig, LoopConfig, RobotConfig
from wmr_rt.scheduler import RESULT_NAMES, TICK_STATUS, FixedRateScheduler, SimulatedClock
from wmr_rt.telemetry import TelemetrySource
from wmr_rt.trajectory import make_trajectory

_channel_counter = itertools.count()
_END = -1


@dataclass
class HilResult:
    """A HIL run: the record (as the offline simulator's), frame counts, the bring-up and shutdown logs."""

    sim: SimResult
    result: str
    bringup_log: list[str]
    shutdown_log: list[str]
    frames_to_drives: int
    frames_from_drives: int
    axis_states: list[str] = field(default_factory=list)
    loop_summary: Any = None
    t0: float = 0.0  # lockstep: the emulator's time [s] at the first tick (bring-up ran before it)
    stop_reason: str = ""  # the loop's own description of its safe stop ("" when it ran to the end)
    stop_time: float = math.nan  # loop time [s] of the safe stop
    counters: dict[str, float] = field(default_factory=dict)  # the loop's fault counters at the end
    injector: FaultInjector | None = None  # the faults injected, their events and the drives' torques
    status: int = status.NOT_ACTIVE  # the loop's latched status at the end (a wmr_rt.status code)
    emulator_gap: float = math.nan  # real time: the emulator thread's longest gap between its ticks [s]


def virtual_buses(channel: str | None = None) -> tuple[Any, Any]:
    """Two python-can virtual buses on one (fresh) channel: the robot's and the emulator's."""
    import can

    ch = channel or f"wmr-rt-hil-{next(_channel_counter)}"
    return (can.Bus(interface="virtual", channel=ch), can.Bus(interface="virtual", channel=ch))


def _record_buffer(n: int) -> tuple[np.ndarray, list[float]]:
    return np.zeros((n, len(COLUMNS))), [0.0] * len(COLUMNS)


class _LocalEmulator:
    """The emulator in this process: ``advance_to`` and ``pump`` are direct calls."""

    def __init__(self, port: PythonCanPort, emu: DriveEmulator | FaultInjector) -> None:
        self.port = port
        self.emu = emu
        self.plant = emu.plant

    def advance_to(self, t: float) -> None:
        self.emu.advance_to(t)

    def pump(self) -> None:
        self.port.pump()

    def finish(self) -> None:
        self.port.pump()


class _EmulatorSide(Protocol):
    plant: Any

    def advance_to(self, t: float) -> None: ...
    def pump(self) -> None: ...
    def finish(self) -> None: ...


def run_lockstep(
    sc: Scenario,
    duration: float | None = None,
    version: Version = Version.V0_6,
    buses: tuple[Any, Any] | None = None,
    emulator_version: Version | None = None,
    setup: Callable[[DriveEmulator], None] | None = None,
    on_tick: Callable[[float, DriveEmulator, ControlLoop], None] | None = None,
    log_path: str | Path | None = None,
    faults: Sequence[FaultSpec] | None = None,
    stale_periods: int = 5,
) -> HilResult:
    """The scenario in lockstep over a python-can bus (the built-in virtual bus unless ``buses`` are given),
    with ``faults`` injected (:mod:`hil.faults`; loop time 0 is the first tick; default: the scenario's)."""
    faults = sc.faults if faults is None else faults
    bus_robot, bus_emu = buses or virtual_buses()
    port, emu, inj = _emulator(sc, bus_emu, emulator_version or version, 0.1, faults)
    if setup is not None:
        setup(emu)  # fault injection before bring-up (a silent node, a stuck error)
    hook = None if on_tick is None else (lambda t, loop: on_tick(t, emu, loop))
    if inj is not None and any(f.kind == "bus_off" for f in faults):
        bus_robot = inj.robot_bus = FaultyBus(bus_robot)
    try:
        side = _LocalEmulator(port, inj or emu)
        res = _lockstep(sc, duration, version, bus_robot, side, hook, log_path, inj, stale_periods)
    finally:
        bus_emu.shutdown()
    res.frames_to_drives = sum(a.frames_in for a in emu.axes)
    res.frames_from_drives = port.frames_out
    res.axis_states = [f"node {a.node_id}: {a.state.name}, error {a.error:#x}" for a in emu.axes]
    return res


def run_lockstep_remote(
    sc: Scenario,
    control_bus: Any,
    sync_bus: Any,
    duration: float | None = None,
    version: Version = Version.V0_6,
    log_path: str | Path | None = None,
) -> HilResult:
    """The scenario in lockstep against an emulator in another process (``hil.emulator_main --lockstep``):
    ODrive frames on ``control_bus``, the clock on ``sync_bus`` (see :mod:`hil.lockstep_sync`). The true plant
    is the emulator's to record; this side's record has NaN there."""
    counted = CountingBus(control_bus)
    side = LockstepClient(sync_bus, counted)
    try:
        res = _lockstep(sc, duration, version, counted, side, None, log_path, None, 5)
    finally:
        sync_bus.shutdown()
    res.frames_to_drives = side.frames_in
    res.frames_from_drives = side.frames_out
    return res


def _lockstep(
    sc: Scenario,
    duration: float | None,
    version: Version,
    bus_robot: Any,
    side: _EmulatorSide,
    on_tick: Callable[[float, ControlLoop], None] | None,
    log_path: str | Path | None,
    inj: FaultInjector | None,
    stale_periods: int,
) -> HilResult:
    h = sc.controller.period
    T = sc.sim.duration if duration is None else duration
    n = round(T / h) + 1
    io, drive, ctrl, loop = _robot(sc, bus_robot, stale_periods, version)
    clock = SimulatedClock()

    def sim_sleep(dt: float) -> None:  # bring-up waits in simulated time: the emulator runs meanwhile
        clock.sleep(dt)
        side.advance_to(clock.now)
        side.pump()

    bus = Bus(io, profile(version), drive, clock=clock.monotonic, sleep=sim_sleep, timeouts=Timeouts())
    recorder = _recorder(log_path, sc, loop, "virtual")
    data, row = _record_buffer(n)
    result = "not started"
    shutdown_log: list[str] = []
    bringup_log: list[str] = []
    written = 0
    wall = 0.0
    plant = side.plant
    t_first = [0.0]
    stop: dict[str, Any] = {}
    try:
        bringup_log = list(bring_up(bus))
        init = sc.initial
        loop.activate(init.x, init.y, init.heading)
        sched = FixedRateScheduler(h, clock=clock.monotonic, sleep=clock.sleep)
        idx = iter(range(n))

        def tick(t: float) -> int:
            nonlocal written
            if t == 0.0:
                t_first[0] = clock.now
                if inj is not None:
                    inj.arm(t_first[0])
            if inj is not None:
                inj.on_robot_tick(t, drive)
            side.advance_to(t_first[0] + t)
            st = ControlLoop.tick(loop, t)
            side.pump()
            if on_tick is not None:
                on_tick(t, loop)
            if recorder is not None:
                recorder.truth(t, plant.x, plant.y, plant.phi)
                recorder.wait_for_space()  # lockstep outruns real time: let the writer keep up
            i = next(idx, -1)
            if i < 0:
                return _END
            fill_row(row, t, plant, ctrl, st)
            data[i] = row
            written = i + 1
            return st if written < n else _END

        loop.tick = tick  # type: ignore[method-assign]
        wall0 = time.perf_counter()
        code = loop.run(sched)
        wall = time.perf_counter() - wall0
        result = _result(code, sched)
        stop = _stop_fields(loop)  # before shutdown's frames touch the counters
    finally:
        # Each step runs whatever the one before it raised (an emulator that stopped answering, say): the log is
        # finished and the bus closed in every case.
        try:
            drive.zero()
            side.pump()
            shutdown_log = shut_down(bus)
            side.finish()
        finally:
            try:
                if recorder is not None:
                    counters = stop.get("counters", {})
                    _log_events(recorder, bringup_log, result, shutdown_log, loop, inj, written * h, counters)
            finally:
                io.close()
                bus_robot.shutdown()
    return HilResult(
        sim=_sim_result(sc, data[:written], ctrl, wall),
        result=result,
        bringup_log=bringup_log,
        shutdown_log=shutdown_log,
        frames_to_drives=0,
        frames_from_drives=0,
        t0=t_first[0] if written else 0.0,
        **stop,
        injector=inj,
    )


def _stop_fields(loop: ControlLoop) -> dict[str, Any]:
    stopped = loop.status not in (status.OK, status.NOT_ACTIVE)
    return {
        "stop_reason": loop.describe_stop() if stopped else "",
        "stop_time": loop.stop_time if stopped else math.nan,
        "counters": loop.counters(),
        "status": loop.status,
    }


def _log_events(
    recorder: FlightRecorder,
    bringup_log: list[str],
    result: str,
    shutdown_log: list[str],
    loop: ControlLoop,
    inj: FaultInjector | None,
    t_end: float,
    counters: dict[str, float],
) -> None:
    """The run's events into the flight log (after the loop: nothing of this is on the hot path), then close."""
    try:
        for line in bringup_log:
            recorder.event("bring-up", line, 0.0)
        if inj is not None:
            for t, what in inj.events:
                recorder.event("fault-injection", what, t)
        if loop.status not in (status.OK, status.NOT_ACTIVE):
            recorder.event("fault", f"safe stop at t = {loop.stop_time:.3f} s: {loop.describe_stop()}", loop.stop_time)
        recorder.event("counters", ", ".join(f"{k} {v:.0f}" for k, v in counters.items()), t_end)
        recorder.event("end", result, t_end)
        for line in shutdown_log:
            recorder.event("shutdown", line, t_end)
    finally:
        recorder.close()


def run_realtime(
    sc: Scenario,
    duration: float,
    version: Version = Version.V0_6,
    buses: tuple[Any, Any] | None = None,
    stale_periods: int = 5,
    watchdog_timeout: float = 0.1,
    faults: Sequence[FaultSpec] | None = None,
    log_path: str | Path | None = None,
    on_tick: Callable[[float, ControlLoop], None] | None = None,
    linger: float = 0.05,
    max_consecutive_overruns: int = 50,
    timeouts: Timeouts | None = None,
) -> HilResult:
    """The scenario in real time: the emulator on its own thread and clock, the robot on its scheduler, with
    ``faults`` injected (loop time 0 is the robot's first tick) and an optional flight log. The emulator runs
    on for ``linger`` seconds after the shutdown (to see what the drives do on their own, e.g. a watchdog).
    ``timeouts``: bring-up's waits (default :class:`~wmr_rt.bringup.Timeouts`)."""
    faults = sc.faults if faults is None else faults
    bus_robot, bus_emu = buses or virtual_buses()
    h = sc.controller.period
    n = round(duration / h) + 1
    port, emu, inj = _emulator(sc, bus_emu, version, watchdog_timeout, faults)
    if inj is not None and any(f.kind == "bus_off" for f in faults):
        bus_robot = inj.robot_bus = FaultyBus(bus_robot)
    rt_emu = RealtimeEmulator(inj or emu, port.pump)  # type: ignore[arg-type]
    io, drive, ctrl, loop = _robot(sc, bus_robot, stale_periods, version)
    bus = Bus(io, profile(version), drive, timeouts=timeouts or Timeouts())
    recorder = _recorder(log_path, sc, loop, "virtual")
    data, row = _record_buffer(n)
    written = 0
    result = "not started"
    rt_emu.start()
    sched = FixedRateScheduler(h, max_consecutive_overruns=max_consecutive_overruns)
    bringup_log: list[str] = []
    shutdown_log: list[str] = []
    stop: dict[str, Any] = {}
    try:
        bringup_log = list(bring_up(bus))
        init = sc.initial
        loop.activate(init.x, init.y, init.heading)
        idx = iter(range(n))

        def tick(t: float) -> int:
            nonlocal written
            if inj is not None:
                if t == 0.0:
                    inj.arm(emu.now)
                inj.on_robot_tick(t, drive)
            st = ControlLoop.tick(loop, t)
            if on_tick is not None:
                on_tick(t, loop)
            if recorder is not None:
                p = emu.plant
                recorder.truth(t, p.x, p.y, p.phi)
            i = next(idx, -1)
            if i < 0:
                return _END
            fill_row(row, t, emu.plant, ctrl, st)  # the plant as the emulator thread last left it
            data[i] = row
            written = i + 1
            return st

        loop.tick = tick  # type: ignore[method-assign]
        code = loop.run(sched)
        result = _result(code, sched)
        stop = _stop_fields(loop)
    finally:
        try:
            drive.zero()
            shutdown_log = shut_down(bus)
            time.sleep(linger)
            rt_emu.stop()  # re-raises what the emulator thread died of, after this finally has run
        finally:
            states = [f"node {a.node_id}: {a.state.name}, error {a.error:#x}" for a in emu.axes]
            try:
                if recorder is not None:
                    counters = stop.get("counters", {})
                    _log_events(recorder, bringup_log, result, shutdown_log, loop, inj, written * h, counters)
            finally:
                io.close()
                bus_robot.shutdown()
                bus_emu.shutdown()
    return HilResult(
        sim=_sim_result(sc, data[:written], ctrl),
        result=result,
        bringup_log=bringup_log,
        shutdown_log=shutdown_log,
        frames_to_drives=sum(a.frames_in for a in emu.axes),
        frames_from_drives=port.frames_out,
        axis_states=states,
        loop_summary=sched.stats.summary(),
        **stop,
        injector=inj,
        emulator_gap=rt_emu.max_gap,
    )


def _recorder(log_path: str | Path | None, sc: Scenario, loop: ControlLoop, channel: str) -> FlightRecorder | None:
    if log_path is None:
        return None
    source = TelemetrySource(loop.controller)
    loop.telemetry = source
    files: list[str | Path] = [sc.source] if Path(sc.source).is_file() else [resolve(sc.name)]
    return FlightRecorder(log_path, source, channel=channel, metadata=run_metadata(files))


def _emulator(
    sc: Scenario, bus: Any, version: Version, watchdog: float, faults: Sequence[FaultSpec] = ()
) -> tuple[PythonCanPort, DriveEmulator, FaultInjector | None]:
    """The emulated drives and plant on ``bus``; with ``faults``, behind a :class:`~hil.faults.FaultInjector`."""
    port = PythonCanPort(bus)
    if not faults:
        emu = DriveEmulator(sc, port.emit, version=version, watchdog_timeout=watchdog)
        port.emulator = emu
        return port, emu, None
    inj = FaultInjector(faults, port.emit)
    emu = DriveEmulator(sc, inj.to_robot, version=version, watchdog_timeout=watchdog)
    inj.attach(emu)
    port.emulator = inj  # type: ignore[assignment]
    return port, emu, inj


def _robot(
    sc: Scenario, bus: Any, stale_periods: int, version: Version
) -> tuple[PythonCanIO, DriveIO, Controller, ControlLoop]:
    """The robot's side on ``bus``: frame I/O, drives, controller, control loop."""
    io = PythonCanIO(bus)
    drive = DriveIO(io, sc.wheels.right, sc.wheels.left, torque_reports=version is Version.V0_6)
    ctrl = Controller(sc.robot, sc.controller, make_trajectory(sc.trajectory))
    return io, drive, ctrl, ControlLoop(ctrl, drive, stale_ticks=stale_periods)


def _result(code: int, sched: FixedRateScheduler) -> str:
    if code == TICK_STATUS:
        return "completed" if sched.last_status == _END else f"stopped: {status.name(sched.last_status)}"
    return RESULT_NAMES[code]


def _sim_result(sc: Scenario, data: np.ndarray, ctrl: Controller, wall: float = 0.0) -> SimResult:
    bank = ctrl.bank
    a = bank.active
    return SimResult(
        scenario=sc,
        data=data,
        switches=bank.switches,
        theta_hat_final=(bank.th1[a], bank.th2[a], bank.th3[a]),
        final_status=ctrl.status,
        wall_time=wall,
    )


def robot_config_for(
    sc: Scenario,
    bus: BusConfig | None = None,
    loop: LoopConfig | None = None,
    drive: DriveConfig | None = None,
) -> RobotConfig:
    """The robot configuration a scenario implies (its robot, controller, trajectory, start pose and wheels)."""
    return RobotConfig(
        source=sc.source,
        robot=sc.robot,
        controller=sc.controller,
        trajectory=sc.trajectory,
        initial=sc.initial,
        wheels=sc.wheels,
        drive=drive or DriveConfig(),
        bus=bus or BusConfig(interface="virtual", channel="wmr-rt"),
        loop=loop or LoopConfig(duration=sc.sim.duration),
    )
