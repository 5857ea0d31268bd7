"""Hardware-in-the-loop runs: the robot's controller (bring-up, ControlLoop, shutdown) against the emulator on a
CAN bus, in lockstep (simulated time) or in real time.

Both run the robot's own :class:`~wmr_rt.session.RobotSession`; a harness here only passes in the bus, the clock
and the hooks. Lockstep, per control period k: the emulator takes the frames the robot sent, integrates the plant
to t_k with those torques and its axes publish encoder estimates (and heartbeats when due) — all in the session's
sleep on a simulated clock —, then the ControlLoop ticks (reads them, steps, sends the two Set_Input_Torque
frames). This is the offline simulator's order, over real frames on a python-can bus, so the two agree up to the
f32 encoding of the frames.
"""

from __future__ import annotations

import itertools
import math
import operator
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from functools import partial
from pathlib import Path
from typing import Any, Protocol, cast

import numpy as np

from hil.emulator import DriveEmulator, PythonCanPort, RealtimeEmulator
from hil.faults import FaultInjector, FaultSpec, FaultyBus
from hil.inprocess_bus import inprocess_buses
from hil.lockstep_sync import CountingBus, LockstepClient
from hil.profiles import get_profile
from hil.scenario import Scenario, resolve
from hil.simulator import COLUMNS, POSE, SimResult
from wmr_rt.config.robot import BusConfig, DriveConfig, LogConfig, LoopConfig, RobotConfig
from wmr_rt.drive.bringup import Timeouts
from wmr_rt.drive.frame_io import FrameIO, PythonCanIO
from wmr_rt.drive.odrive_can import Version
from wmr_rt.flightlog.producer.step_record import ControllerFields
from wmr_rt.flightlog.recorder import TRUTH_BATCH
from wmr_rt.law.controller import Controller
from wmr_rt.loop.control_loop import ControlLoop
from wmr_rt.loop.rt_setup import RtRequest
from wmr_rt.session import SIMULATED_EPOCH_NS, Harness, RobotSession, RunReport
from wmr_rt.status import Status

_channel_counter = itertools.count()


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
    status: int = Status.NOT_ACTIVE  # the loop's latched status at the end (a wmr_rt.status code)
    emulator_gap: float = math.nan  # real time: the emulator thread's longest gap between its ticks [s]
    report: RunReport | None = None  # the robot session's own report


def virtual_buses(channel: str | None = None) -> tuple[Any, Any]:
    """Two python-can virtual buses on one (fresh) channel: the robot's and the emulator's (the real-time
    harness's default; lockstep's is :func:`hil.inprocess_bus.inprocess_buses`)."""
    import can

    ch = channel or f"wmr-rt-hil-{next(_channel_counter)}"
    return (can.Bus(interface="virtual", channel=ch), can.Bus(interface="virtual", channel=ch))


_NCOL = len(COLUMNS)
# One row of the record (COLUMNS): the controller's fields (the law's reads), then the plant's pose of Pa in its place.
_store_row = ControllerFields(COLUMNS).write
_X, _Y, _PHI = COLUMNS.index("x"), COLUMNS.index("y"), COLUMNS.index("phi")


class _LocalEmulator:
    """The emulator in this process: ``advance_to`` and ``pump`` are direct calls; ``pump`` is None when the port
    takes the robot's frames at their send (:meth:`~hil.emulator.PythonCanPort.direct`: nothing waits to be pumped)."""

    def __init__(self, port: PythonCanPort, emu: DriveEmulator | FaultInjector, direct: bool = False) -> None:
        self.port = port
        self.emu = emu
        self.plant = emu.plant
        # The emulator's own bound methods: no call through this object every period.
        self.advance_to: Callable[[float], None] = emu.advance_to
        self.pump: Callable[[], object] | None = None if direct else port.pump

    def finish(self) -> None:
        self.port.pump()


#: The robot config's ``[drive] watchdog_timeout`` [s] for the harness's own runs, unless a harness sets its own; the
#: emulated drives are configured to match the robot config they run against (their own default, the vendor's, is
#: off).
EMULATOR_WATCHDOG = 0.1

#: The lockstep in-process pair's receive rings, in blocks of 256 frames: 512 slots, so 256 frames may wait. In
#: lockstep the robot takes its frames after every sleep (a few a period), and a small ring stays in the CPU's
#: cache: its slots are rewritten every 0.2 s of robot time instead of every 1.8 s (16 blocks, the bus's default).
LOCKSTEP_RING_BLOCKS = 2
#: Simulated time outruns the flight recorder's writer: a lockstep run waits for the recorder's rings to have space
#: every this many ticks. 64 ticks fill at most 1/100 of the rings; checking each tick costs more.
PACE_TICKS = 64


class _EmulatorSide(Protocol):
    plant: Any

    @property
    def pump(self) -> Callable[[], object] | None:
        """Called before each advance (None: nothing to pump)."""

    def advance_to(self, t: float) -> None: ...
    def finish(self) -> None: ...


def _config(
    sc: Scenario,
    duration: float,
    version: Version,
    stale_periods: int,
    overruns: int = 10,
    on_recorder_failure: str = "stop",
    watchdog: float = EMULATOR_WATCHDOG,
    command_gap: float | None = None,
    tick_on: str = "deadline",
) -> RobotConfig:
    """The session's configuration against emulated drives whose watchdog is ``watchdog`` [s]; the loop's command
    gap limit is ``command_gap`` [s] (default: half the watchdog); ``tick_on``: ``[loop] tick_on`` (D85)."""
    gap = 0.5 * watchdog if command_gap is None else command_gap
    cfg = robot_config_for(
        sc,
        loop=LoopConfig(duration=duration, max_consecutive_overruns=overruns, command_gap=gap, tick_on=tick_on),
        drive=DriveConfig(watchdog_timeout=watchdog, protocol=version.value, stale_periods=stale_periods),
    )
    return replace(cfg, log=LogConfig(on_failure=on_recorder_failure))


class _Recorder:
    """The harness's side of a run: the record of every tick (as the offline simulator's, with the true plant),
    the truth channel and the injector's events in the flight log."""

    def __init__(
        self,
        n: int,
        plant: Any,
        inj: FaultInjector | None,
        clock: Callable[[], float] | None = None,
        pace: int = 0,
    ) -> None:
        """``pace``: with a flight log, wait for its rings to have space every this many ticks (simulated time:
        :data:`PACE_TICKS`; 0: never, the writer keeps up with real time)."""
        self.data = np.zeros((n, _NCOL))
        # Each tick's row is stored straight into ``data``'s memory (native doubles: what ``data[i] = row`` of the
        # simulator's fill_row stores, without the row in between).
        self._doubles = self.data.data.cast("B").cast("d")
        self.n = n
        self.written = 0
        self.plant = plant
        self.inj = inj
        self.logged_events = 0
        self.session: RobotSession | None = None
        self.clock = clock
        self.t_first = 0.0  # the clock at the first tick (loop time 0); the tick does not move a simulated clock
        self.stamps = np.zeros(n)  # the session time [s] of each tick's row: the truth channel's stamps
        self._stamps: Any = self.stamps.data  # its memoryview: a store through it is cheaper than numpy's setitem
        self._feeding = False  # the session's recorder reads the truth from data and stamps (feed_truth)
        self.pace = pace
        self._unpaced = 0  # ticks since the last wait for the recorder

    def _count(self) -> int:
        return self.written

    def tick(self, t: float, loop: ControlLoop) -> None:
        """The tick's row of the record (the simulator's :func:`~hil.simulator.fill_row`, packed in place), then the
        truth and the injector's new events into the session's flight log (if any)."""
        if t == 0.0 and self.clock is not None:
            self.t_first = self.clock()
        i = self.written
        if i < self.n:
            p = self.plant
            o = i * _NCOL
            row = self._doubles[o : o + _NCOL]
            _store_row(row, t, loop.controller, loop.status)
            row[_X] = p.x
            row[_Y] = p.y
            row[_PHI] = p.phi
            self.written = i + 1
        session = self.session
        if session is not None and session.recorder is not None:
            recorder = session.recorder
            if not self._feeding:  # the recorder exists from the session's configure on: the first tick
                recorder.feed_truth(self.stamps, self.data[:, POSE], self._count)
                self._feeding = True
            if i < self.n:  # session.now(), without its call; the pose is the row's x, y, phi
                self._stamps[i] = session.harness.clock() - session.t0
                if i % TRUTH_BATCH == TRUTH_BATCH - 1:
                    recorder.send_truth()
            inj = self.inj
            if inj is not None and len(inj.events) > self.logged_events:
                for t_loop, what in inj.events[self.logged_events :]:
                    session.recorder.event("fault-injection", what, session.loop_start + t_loop)
                self.logged_events = len(inj.events)
            if self.pace:
                self._unpaced += 1
                if self._unpaced >= self.pace:
                    self._unpaced = 0
                    recorder.wait_for_space()


def _hil_result(
    session: RobotSession, rec: _Recorder, sc: Scenario, wall: float, t0: float = 0.0, **kw: Any
) -> HilResult:
    rep = session.report
    loop = session.loop
    assert rep is not None and loop is not None
    return HilResult(
        sim=_sim_result(sc, rec.data[: rec.written], loop.controller, wall),
        result="completed" if rep.result == "completed" else rep.result,
        bringup_log=rep.bringup,
        shutdown_log=rep.shutdown,
        loop_summary=rep.loop,
        t0=t0,
        stop_reason=rep.stop_reason,
        stop_time=rep.stop_time,
        counters=rep.counters,
        status=rep.status,
        report=rep,
        **kw,
    )


def _run_lockstep_session(
    sc: Scenario,
    duration: float | None,
    version: Version,
    io: FrameIO,
    side: _EmulatorSide,
    on_tick: Callable[[float, ControlLoop], None] | None,
    log_path: str | Path | None,
    inj: FaultInjector | None,
    stale_periods: int,
    channel: str,
    on_recorder_failure: str = "stop",
    log: Callable[[str], None] | None = None,
    live: str = "",
    stamp: Callable[[Callable[[], float]], None] | None = None,
    tick_on: str = "deadline",
    emulator_now: Callable[[], float] | None = None,
) -> tuple[RobotSession, _Recorder, float, float]:
    """The robot session in simulated time against ``side``: the emulator advances in the session's sleep (the
    robot's frames delivered, then the plant integrated to the new time and the axes' frames published), so the
    scheduler's wait for each deadline is the plant's period. The order is the offline simulator's. ``stamp``: given
    the simulated clock, makes the emulator's bus stamp its frames with it (the robot's frames' receive times).

    ``tick_on = "feedback"`` (D85; ``io`` a :class:`_LockstepFeedbackIO`, ``emulator_now`` the emulator's time): the
    emulator advances in whole periods of its own grid, up to the first grid instant at or after the robot's clock
    (the plant is stepped a period at a time, D76: an advance to an instant inside a period would send that period's
    cyclic frames at the wrong instant), the robot's bus holds each frame until the robot's clock reaches its stamp,
    and the feedback wait moves the robot's clock to the next frame's stamp (the emulator one period further when it
    has none): the tick starts at the feedback's arrival in simulated time. The robot's commands reach the emulator
    at its time, the grid instant at or after their send."""
    h = sc.controller.period
    T = sc.sim.duration if duration is None else duration
    # The simulated clock: one cell, read by a C-level callable (the scheduler and the loop read the clock five
    # times a tick; SimulatedClock's Python method is a frame each time), advanced by the sleep as
    # SimulatedClock.sleep advances it.
    now = [0.0]
    clock = cast(Callable[[], float], partial(operator.getitem, now, 0))
    if stamp is not None:
        # Feedback-started ticks: the emulator runs ahead of the robot's clock, and its frames carry its own time.
        stamp(emulator_now if tick_on == "feedback" and emulator_now is not None else clock)
    pump = side.pump
    advance_to = side.advance_to

    def sim_sleep(dt: float) -> None:
        if pump is not None:
            pump()
        t = now[0]
        if dt > 0.0:
            t += dt
            now[0] = t
        advance_to(t)

    if tick_on == "feedback":
        assert isinstance(io, _LockstepFeedbackIO) and emulator_now is not None

        def ahead() -> None:  # the emulator one period further on its own grid
            if pump is not None:
                pump()
            advance_to(emulator_now() + h)

        def sim_sleep(dt: float) -> None:
            t = now[0]
            if dt > 0.0:
                t += dt
                now[0] = t
            while emulator_now() < t - 1e-9 * h:
                ahead()
            if pump is not None:
                pump()

        io.simulate(now, ahead, emulator_now)

    rec = _Recorder(round(T / h) + 1, side.plant, inj, clock, pace=PACE_TICKS)

    def before(t: float, loop: ControlLoop) -> None:  # with a fault injector only
        assert inj is not None
        if t == 0.0:
            inj.arm(now[0])
        inj.on_robot_tick(t, loop.drive)

    # After each tick: the record (and with a flight log the truth channel and the injector's events), then the
    # caller's hook; without one, the record's own method is the hook (no closure in between).
    rec_tick = rec.tick
    after: Callable[[float, ControlLoop], None] = rec_tick
    if on_tick is not None:

        def after(t: float, loop: ControlLoop) -> None:
            rec_tick(t, loop)
            on_tick(t, loop)

    harness = Harness(
        io=io,
        clock=clock,
        sleep=sim_sleep,
        epoch_ns=SIMULATED_EPOCH_NS,
        before_tick=None if inj is None else before,
        on_tick=after,
        simulated=True,
        timeouts=Timeouts(),
        channel=channel,
        metadata_files=_scenario_files(sc),
    )
    cfg = _config(sc, T, version, stale_periods, on_recorder_failure=on_recorder_failure, tick_on=tick_on)
    session = RobotSession(cfg, harness, log=log or (lambda m: None), log_path=log_path, live=live)
    rec.session = session
    wall0 = time.perf_counter()
    try:
        session.execute()
    finally:
        side.finish()
    return session, rec, time.perf_counter() - wall0, rec.t_first


class _LockstepFeedbackIO(PythonCanIO):
    """The robot's bus in a lockstep run with ``tick_on = "feedback"`` (:func:`_run_lockstep_session`): session
    stamps, frames held until the robot's clock reaches them, and a :meth:`wait` in simulated time."""

    def __init__(self, bus: Any) -> None:
        super().__init__(bus, stamps="session")
        self.hold_future = True
        self._now: list[float] = [0.0]
        self._ahead: Callable[[], None] = lambda: None
        self._emulator_now: Callable[[], float] = lambda: math.inf

    def simulate(self, now: list[float], ahead: Callable[[], None], emulator_now: Callable[[], float]) -> None:
        """The simulated clock's cell, the emulator's advance by one period and its time."""
        self._now = now
        self._ahead = ahead
        self._emulator_now = emulator_now

    def wait(self, until: float) -> bool:
        """Simulated time passes to the next frame's stamp (the emulator a period further if it has sent none
        yet), or to ``until`` when none comes by then."""
        now = self._now
        held = self._held
        while held is None:
            held = self._recv(0.0)
            if held is None:
                if self._emulator_now() >= until:
                    now[0] = max(now[0], until)
                    return False
                self._ahead()
        self._held = held
        ts = held.timestamp
        if ts > until:
            now[0] = max(now[0], until)
            return False
        now[0] = max(now[0], ts)
        return True


def run_lockstep(
    sc: Scenario,
    duration: float | None = None,
    version: Version | None = None,
    buses: tuple[Any, Any] | None = None,
    emulator_version: Version | None = None,
    setup: Callable[[DriveEmulator], None] | None = None,
    on_tick: Callable[[float, DriveEmulator, ControlLoop], None] | None = None,
    log_path: str | Path | None = None,
    faults: Sequence[FaultSpec] | None = None,
    stale_periods: int = 5,
    on_recorder_failure: str = "stop",
    log: Callable[[str], None] | None = None,
    live: str = "",
    tick_on: str = "deadline",
) -> HilResult:
    """The scenario in lockstep over a python-can bus (an in-process pair, :mod:`hil.inprocess_bus`, unless
    ``buses`` are given: python-can's ``virtual`` ones, socketcan, ...), with ``faults`` injected (:mod:`hil.faults`;
    loop time 0 is the first tick; default: the scenario's). ``on_recorder_failure``: the robot config's
    ``[log] on_failure``; ``log``: the session's lines as they happen (bring-up, the stop, shutdown). ``version``:
    the robot's CAN Simple version (default: the scenario's hardware profile's firmware, 0.6 on ``ideal``).
    ``tick_on``: the robot's ``[loop] tick_on`` (D85; ``"feedback"`` needs the in-process pair's stamps, see
    :func:`_run_lockstep_session`)."""
    faults = sc.faults if faults is None else faults
    version = get_profile(sc.profile).firmware if version is None else version
    bus_robot, bus_emu = buses or inprocess_buses(blocks=LOCKSTEP_RING_BLOCKS)
    try:  # every path from here shuts both buses down (an unclosed python-can bus warns when it is collected)
        # The drives' watchdog as the session's robot config states it (_config's default, EMULATOR_WATCHDOG).
        port, emu, inj = _emulator(sc, bus_emu, emulator_version or version, EMULATOR_WATCHDOG, faults)
        # On the in-process pair: the robot's frames reach the emulator at their send (the same order), nothing to
        # pump.
        direct = port.direct()
        if setup is not None:
            setup(emu)  # fault injection before bring-up (a silent node, a stuck error)
        hook = None if on_tick is None else (lambda t, loop: on_tick(t, emu, loop))
        if inj is not None and any(f.kind == "bus_off" for f in faults):
            bus_robot = inj.robot_bus = FaultyBus(bus_robot)
    except BaseException:
        bus_robot.shutdown()
        bus_emu.shutdown()
        raise
    try:
        try:
            side = _LocalEmulator(port, inj or emu, direct)
        except BaseException:
            bus_robot.shutdown()
            raise
        # The in-process pair stamps the emulator's frames with the simulated clock (or the time the emulator gives,
        # a wire's arrival time): the robot reads them as session times. Other buses stamp on the wall clock,
        # which means nothing here: the robot takes the poll's time (FrameIO.set_clock).
        stamp_with = getattr(bus_emu, "stamp_with", None)
        if tick_on == "feedback":
            if stamp_with is None:
                bus_robot.shutdown()
                raise ValueError(
                    'tick_on = "feedback" in lockstep needs buses that stamp frames with the simulated time (the '
                    "in-process pair, hil.inprocess_bus)"
                )
            io: PythonCanIO = _LockstepFeedbackIO(bus_robot)
        else:
            io = PythonCanIO(bus_robot, stamps="poll" if stamp_with is None else "session")
        try:
            session, rec, wall, t0 = _run_lockstep_session(
                sc,
                duration,
                version,
                io,
                side,
                hook,
                log_path,
                inj,
                stale_periods,
                "virtual",
                on_recorder_failure,
                log,
                live,
                stamp_with,
                tick_on,
                lambda: emu.now,
            )
        finally:
            io.close()
            bus_robot.shutdown()
    finally:
        bus_emu.shutdown()
    return _hil_result(
        session,
        rec,
        sc,
        wall,
        t0,
        frames_to_drives=sum(a.frames_in for a in emu.axes),
        frames_from_drives=port.frames_out,
        axis_states=[f"node {a.node_id}: {a.state.name}, error {a.error:#x}" for a in emu.axes],
        injector=inj,
    )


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
    io = PythonCanIO(counted)
    try:
        session, rec, wall, t0 = _run_lockstep_session(
            sc, duration, version, io, side, None, log_path, None, 5, "socketcan"
        )
    finally:
        io.close()
        counted.shutdown()
        sync_bus.shutdown()
    return _hil_result(session, rec, sc, wall, t0, frames_to_drives=side.frames_in, frames_from_drives=side.frames_out)


def run_realtime(
    sc: Scenario,
    duration: float,
    version: Version | None = None,
    buses: tuple[Any, Any] | None = None,
    stale_periods: int = 5,
    watchdog_timeout: float = EMULATOR_WATCHDOG,
    faults: Sequence[FaultSpec] | None = None,
    log_path: str | Path | None = None,
    on_tick: Callable[[float, ControlLoop], None] | None = None,
    linger: float = 0.05,
    max_consecutive_overruns: int = 50,
    timeouts: Timeouts | None = None,
    rt: RtRequest | None = None,
    spin: float = 0.0,
    command_gap: float | None = None,
    log: Callable[[str], None] | None = None,
    live: str = "",
    tick_on: str = "deadline",
) -> HilResult:
    """The scenario in real time: the emulator on its own thread and clock, the robot session on the system's
    clock, with ``faults`` injected (loop time 0 is the robot's first tick) and an optional flight log. The
    emulator runs on for ``linger`` seconds after the shutdown (to see what the drives do on their own, e.g. a
    watchdog). ``timeouts``: bring-up's waits (default :class:`~wmr_rt.drive.bringup.Timeouts`); ``rt``: the loop's
    real-time set-up (SCHED_FIFO, affinity, mlockall), ``spin``: its busy-wait before each deadline [s];
    ``command_gap``: the loop's limit on the time between two torque commands [s] (default: half the watchdog);
    ``version``: the robot's CAN Simple version (default: the hardware profile's firmware, 0.6 on ``ideal``);
    ``tick_on``: the robot's ``[loop] tick_on`` (D85)."""
    faults = sc.faults if faults is None else faults
    version = get_profile(sc.profile).firmware if version is None else version
    cfg = _config(
        sc,
        duration,
        version,
        stale_periods,
        max_consecutive_overruns,
        watchdog=watchdog_timeout,
        command_gap=command_gap,
        tick_on=tick_on,
    )
    bus_robot, bus_emu = buses or virtual_buses()
    try:  # every path until the session's own try shuts both buses down (an unclosed one warns when collected)
        # The emulated drives configured as the robot config states its drives (their watchdog).
        port, emu, inj = _emulator(sc, bus_emu, version, cfg.drive.watchdog_timeout, faults)
        if inj is not None and any(f.kind == "bus_off" for f in faults):
            bus_robot = inj.robot_bus = FaultyBus(bus_robot)
        rt_emu = RealtimeEmulator(inj or emu, port.pump)  # type: ignore[arg-type]
        rec = _Recorder(round(duration / sc.controller.period) + 1, emu.plant, inj)
    except BaseException:
        bus_robot.shutdown()
        bus_emu.shutdown()
        raise

    def before(t: float, loop: ControlLoop) -> None:
        if inj is not None:
            if t == 0.0:
                inj.arm(emu.now)
            inj.on_robot_tick(t, loop.drive)

    def after(t: float, loop: ControlLoop) -> None:
        rec.tick(t, loop)  # the plant as the emulator thread last left it
        if on_tick is not None:
            on_tick(t, loop)

    io = PythonCanIO(bus_robot)
    harness = Harness(
        io=io,
        before_tick=before,
        on_tick=after,
        timeouts=timeouts or Timeouts(),
        channel="virtual",
        metadata_files=_scenario_files(sc),
    )
    if rt is not None or spin:
        req = rt or RtRequest()
        loop = replace(cfg.loop, realtime=req.realtime, priority=req.priority, spin=spin)
        cfg = replace(cfg, loop=replace(loop, cpu=-1 if req.cpu is None else req.cpu))
    wall0 = time.perf_counter()
    try:
        session = RobotSession(cfg, harness, log=log or (lambda m: None), log_path=log_path, live=live)
        rec.session = session
        rt_emu.start()
        wall0 = time.perf_counter()
        try:
            session.execute()
        finally:
            time.sleep(linger)
            rt_emu.stop()  # re-raises what the emulator thread died of, after the session's shutdown
    finally:
        io.close()
        bus_robot.shutdown()
        bus_emu.shutdown()
    return _hil_result(
        session,
        rec,
        sc,
        time.perf_counter() - wall0,
        frames_to_drives=sum(a.frames_in for a in emu.axes),
        frames_from_drives=port.frames_out,
        axis_states=[f"node {a.node_id}: {a.state.name}, error {a.error:#x}" for a in emu.axes],
        injector=inj,
        emulator_gap=rt_emu.max_gap,
    )


def _scenario_files(sc: Scenario) -> list[str | Path]:
    return [sc.source] if Path(sc.source).is_file() else [resolve(sc.name)]


def _emulator(
    sc: Scenario, bus: Any, version: Version, watchdog: float, faults: Sequence[FaultSpec] = ()
) -> tuple[PythonCanPort, DriveEmulator, FaultInjector | None]:
    """The emulated drives and plant on ``bus``; with ``faults``, behind a :class:`~hil.faults.FaultInjector`."""
    port = PythonCanPort(bus)
    # A profile's wire stamps each frame with its arrival (the in-process bus's send_data takes a timestamp), with
    # faults too: time-aligned odometry (D91) corrects by those stamps, after a payload step or a floor change as
    # before it.
    emit_at = getattr(bus, "send_data", None)
    if not faults:
        emu = DriveEmulator(sc, port.emit, version=version, watchdog_timeout=watchdog, emit_at=emit_at)
        port.emulator = emu
        return port, emu, None
    inj = FaultInjector(faults, port.emit, emit_at=emit_at)
    emu = DriveEmulator(
        sc,
        inj.to_robot,
        version=version,
        watchdog_timeout=watchdog,
        emit_at=inj.to_robot_at if emit_at is not None else None,
    )
    inj.attach(emu)
    port.emulator = inj  # type: ignore[assignment]
    return port, emu, inj


def _sim_result(sc: Scenario, data: np.ndarray, ctrl: Controller, wall: float = 0.0) -> SimResult:
    bank = ctrl.bank
    th = bank.models[bank.active].theta_hat
    return SimResult(
        scenario=sc,
        data=data,
        switches=bank.switches,
        theta_hat_final=(th[0], th[1], th[2]),
        final_status=ctrl.status,
        wall_time=wall,
    )


def robot_config_for(
    sc: Scenario,
    bus: BusConfig | None = None,
    loop: LoopConfig | None = None,
    drive: DriveConfig | None = None,
) -> RobotConfig:
    """The robot configuration a scenario implies (its robot, controller, trajectory, start pose and wheels);
    ``drive`` defaults to the emulated drives' (their watchdog :data:`EMULATOR_WATCHDOG`)."""
    return RobotConfig(
        source=sc.source,
        robot=sc.robot,
        controller=sc.controller,
        trajectory=sc.trajectory,
        initial=sc.initial,
        wheels=sc.wheels,
        drive=drive or DriveConfig(watchdog_timeout=EMULATOR_WATCHDOG),
        bus=bus or BusConfig(interface="virtual", channel="wmr-rt"),
        loop=loop or LoopConfig(duration=sc.sim.duration),
    )
