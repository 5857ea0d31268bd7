"""The fault campaign's engine: every injected fault, in lockstep and in real time, and what the controller did
about it (its command line: ``python -m tools.fault_campaign``, :mod:`tools.fault_campaign`).

For each case the table gives: whether the fault was detected and how long that took (from the injection), the
time to zero torque at the drives after the detection (in control periods; "sent" when no drive is left to
apply it), the peak tracking error |h~| of the true robot from the injection on, the controller's final state,
and whether the run's MCAP flight log is complete and readable. Goals: every fault detected; zero torque within
3 periods of detecting stale feedback; no crash, no traceback, no lost or unreadable log.

Detection means the controller saw it: a safe stop with its reason (stale feedback, a node's error, the bus's
own error text), or one of the loop's fault counters moving (:meth:`wmr_rt.loop.control_loop.ControlLoop.counters`),
or, for a payload change, the active model's identification cost J (55) doubling; a detector that fires in the
same mode's fault-free baseline run after the same injection time counts as a false alarm, not a detection.
The lockstep runs go to the campaign engine (:mod:`hil.campaign.engine`: a process pool of ``--workers``, one per
CPU by default, or a Dask cluster); the real-time runs run after them, one at a time in this process.
Real-time runs use ``stale_periods = 50`` (this VM stalls for tens of milliseconds) and skip the faults whose only
trace is timing irregularity (latency, reordering): against the real-time loop's own jitter they are invisible to
a controller without timestamps.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import signal
import threading
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from hil.campaign.engine import Executor, SerialExecutor
from hil.emulator_main import spawned
from hil.faults import FaultSpec
from hil.hil_run import HilResult, robot_config_for, run_lockstep, run_realtime
from hil.scenario import Scenario, load_scenario
from wmr_rt.config.robot import BusConfig, DriveConfig, LoopConfig
from wmr_rt.drive.bringup import Timeouts
from wmr_rt.flightlog.reader.reader import LogError, load
from wmr_rt.loop.control_loop import ControlLoop
from wmr_rt.session import run_robot

LOCKSTEP_STALE = 5
# Real time: stale after 250 periods, as the real-time tests use: at 50 this VM's stalls (tens of ms, both
# threads of one process) stopped a fault-free run now and then (seen once in 35 runs).
REALTIME_STALE = 250
SLCAN_STALE = 250  # the emulator process over slcan (feedback every 5 ms) too
CLOCK_SKEW = 0.005  # [s] between the robot's and the emulator's loop time in real time (their t0s differ)
REALTIME_WATCHDOG = 0.5  # [s] the drives' watchdog in real time (0.1 s trips on this VM's 100+ ms stalls)
START = 10.0  # [s] loop time of the injections (past the initial transient: |h~| < 0.3 mm there)
QUICK_START = 2.0  # [s] the same in the quick campaign (CI)
PERIODS_GOAL = 3  # zero torque within this many periods of detecting stale feedback
CIA402 = ("lockstep",)  # the CiA 402 family's cases run in lockstep (hil.cia402_rig)


@dataclass(frozen=True)
class Case:
    """One row of the campaign."""

    name: str
    fault: FaultSpec | None
    detect: str  # "stop", or one of DETECTORS, or "" (the baseline)
    expect_stop: bool
    modes: tuple[str, ...] = ("lockstep", "realtime")
    duration: float = 13.0
    process_kill: bool = False  # the emulator process is SIGKILLed (real time, slcan on a pty)
    # The drive family: "cansimple" (the ODrive emulator, hil.faults' injector), "cia402" (two emulated CiA 402
    # nodes, hil.cia402_rig, lockstep only): its fault is "silent" (node ``node`` stops its heartbeat),
    # "node_error" (the node faults: EMCY 0x2310) or "loss" to the drives (the node stops answering SYNC), and
    # its safe stop is the quick stop: "zero" is from when no axis is left in OPERATION ENABLED; or "ascii" (the
    # ODrive ASCII board over a pty, hil.ascii_rig), whose fault is ``serial_fault`` at ``start``.
    family: str = "cansimple"
    # The ASCII board's fault: "garble" (a reply's digit becomes x), "silent" (the board answers nothing), "reset"
    # (axis 0's watchdog trips: IDLE).
    serial_fault: str = ""
    start: float = math.nan  # the serial fault's loop time [s]


#: The ASCII cases' families of stop: the status each is judged by (the safe stop must name it).
SERIAL_STATUS = {"garble": "node_error", "silent": "stale_feedback", "reset": "node_error"}


def cases(quick: bool = False) -> list[Case]:
    """The campaign's cases (``quick``, for CI: injections at 2 s, runs of 3 s, the payload step at 8 s)."""
    s = QUICK_START if quick else START
    payload_at, payload_len = (8.0, 6.0) if quick else (30.0, 40.0)
    payload = FaultSpec("payload", start=payload_at)
    out = [
        Case("baseline", None, "", False),
        Case("loss 5 %", FaultSpec("loss", start=s, rate=0.05), "deficit", False),
        Case("loss burst 500 ms", FaultSpec("loss", start=s, duration=0.5), "stop", True),
        # Longer than the drives' watchdog (0.1 s lockstep, 0.5 s real time): they disarm, their heartbeat says so.
        Case("commands lost 700 ms", FaultSpec("loss", start=s, duration=0.7, direction="to_drives"), "stop", True),
        Case(
            "latency 2+2 ms",
            FaultSpec("latency", start=s, delay=0.002, jitter=0.002),
            "missed_feedback",
            False,
            modes=("lockstep",),
        ),
        Case("reorder 10 %", FaultSpec("reorder", start=s, rate=0.1), "missed_feedback", False, modes=("lockstep",)),
        Case("duplicate 10 %", FaultSpec("duplicate", start=s, rate=0.1), "surplus", False),
        Case("wrong DLC 5 %", FaultSpec("corrupt", start=s, rate=0.05, mode="dlc"), "bad_dlc", False),
        Case("NaN 5 %", FaultSpec("corrupt", start=s, rate=0.05, mode="nan"), "nonfinite", False),
        Case("Inf 5 %", FaultSpec("corrupt", start=s, rate=0.05, mode="inf"), "nonfinite", False),
        Case("out of range 5 %", FaultSpec("corrupt", start=s, rate=0.05, mode="range"), "out_of_range", False),
        Case("NaN every frame", FaultSpec("corrupt", start=s, mode="nan"), "stop", True),
        Case("node 1 silent", FaultSpec("silent", start=s, node=1), "stop", True),
        Case("node 0 error", FaultSpec("node_error", start=s, node=0), "stop", True),
        Case("bus-off", FaultSpec("bus_off", start=s), "stop", True),
        Case("emulator dies", FaultSpec("emulator_death", start=s), "stop", True),
        Case("emulator killed", None, "stop", True, modes=("realtime",), process_kill=True),
        Case("payload +50 %", payload, "cost_rise", False, duration=payload_at + payload_len),
        # The drives derate to 0.05 N m, under what tracking asks (~0.1 N m at 10 s, ~2 N m at 2 s); their
        # Get_Torques setpoints show the clamp.
        Case("drive clamps 0.05 N m", FaultSpec("saturation", start=s, limit=0.05), "drive_clamped", False),
        # CiA 402 drives (two single-axis nodes 1 and 2, [drive] protocol = "cia402"): each a safe stop.
        Case("CiA 402 heartbeat lost", FaultSpec("silent", start=s, node=1), "stop", True, CIA402, family="cia402"),
        Case("CiA 402 EMCY", FaultSpec("node_error", start=s, node=1), "stop", True, CIA402, family="cia402"),
        Case(
            "CiA 402 SYNC lost",
            FaultSpec("loss", start=s, node=1, direction="to_drives"),
            "stop",
            True,
            CIA402,
            family="cia402",
        ),
        # The ODrive ASCII family (issue 29): each a safe stop, the zero command then IDLE, its status named.
        Case("ascii garbled line", None, "stop", True, family="ascii", serial_fault="garble", start=s),
        Case("ascii board silent", None, "stop", True, family="ascii", serial_fault="silent", start=s),
        Case("ascii board resets", None, "stop", True, family="ascii", serial_fault="reset", start=s),
    ]
    if quick:
        out = [replace(c, duration=s + 1.0) if not c.name.startswith("payload") else c for c in out]
    return out


@dataclass(frozen=True)
class RealtimeLimits:
    """The real-time runs' limits (the tests derive theirs from the machine's measured stalls: tests/rt_limits.py)."""

    stale_periods: int = REALTIME_STALE
    watchdog: float = REALTIME_WATCHDOG  # [s] the emulated drives'
    overruns: int = 50  # consecutive overruns that stop the loop
    waits: float = 1.0  # [s] bring-up's waits for heartbeats, Get_Version, closed loop


@dataclass
class Row:
    """What one case did."""

    case: str
    mode: str
    detected: bool = False
    t_detect: float = math.nan  # [s] after the injection
    zero_periods: float = math.nan  # periods from detection to zero torque at the drives
    zero_note: str = ""
    peak_error: float = math.nan  # [m] true |h~| from the injection on
    final: str = ""
    log_ok: bool = False
    log_note: str = ""
    crashed: str = ""
    stop_reason: str = ""
    counters: dict[str, float] = field(default_factory=dict)
    monitor: _Monitor | None = None  # the detectors' values over the run
    false_alarm: bool = False  # the detector fired in the baseline run too
    # How the loop ended and the stalls the run measured (real time: to tell a stall's stop from the fault's).
    status: int = 0
    loop_gap: float = math.nan  # [s] the controller loop's longest gap between ticks
    emulator_gap: float = math.nan  # [s] the emulator's
    step_median: float = math.nan  # [s] the controller's median step duration
    # What the run measured, judged against the baseline afterwards (judge()): the stop's loop time, when the
    # case's detector first fired after the injection, and the drives' zero torque from the injection on.
    stop_time: float = math.nan
    t_fired: float = math.nan
    zero_at: float = math.nan
    emulator_dead: bool = False
    judged: bool = False  # judge() has turned the raw figures into detected / t_detect / zero torque

    def goals_met(self, case: Case) -> bool:
        """Detected (when a fault was injected), no crash, a readable log, and the zero-torque goal."""
        ok = not self.crashed and self.log_ok
        if case.detect:
            ok = ok and self.detected
        if self.zero_note == "never":
            ok = False
        if case.expect_stop and case.detect == "stop" and "stale" in self.stop_reason:
            ok = ok and (self.zero_note == "sent" or self.zero_periods <= PERIODS_GOAL)
        if not case.expect_stop:
            ok = ok and self.final.startswith("completed")
        return ok


# Detectors the harness watches after every tick (the controller's own observables; "stop" is its safe stop).
DETECTORS = (
    "deficit",
    "surplus",
    "missed_feedback",
    "bad_dlc",
    "nonfinite",
    "out_of_range",
    "drive_clamped",
    "cost_rise",
)
# Real time: frames in flight and the VM's stalls move the frame balance by up to ~70 (3 baseline runs); a loss
# of 5 % (100 frames/s) or duplicates of 10 % (200 frames/s) pass 150 within about 1.5 s.
REALTIME_THRESHOLDS = {"deficit": 150.0, "surplus": 150.0}
# The active model's identification cost J (55) doubles: its prediction no longer fits the plant. (Its theta_hat
# barely moves within a minute: the figure-eight excites mass little; the bank switches to the heaviest model.)
COST_RISE = 2.0


class _Monitor:
    """Called after every tick (in the harness, not the controller): records each detector's value, so that
    when it first fired after any injection time can be asked afterwards (of a case's run and of the baseline)."""

    def __init__(self, detectors: tuple[str, ...], realtime: bool) -> None:
        self.detectors = detectors
        self.realtime = realtime
        self.times: list[float] = []
        self.values: dict[str, list[float]] = {d: [] for d in detectors}

    @staticmethod
    def _value(detect: str, loop: ControlLoop) -> float:
        d = loop.drive
        frames = d.right.received + d.left.received
        if detect == "deficit":
            return 2.0 * loop.ticks - frames
        if detect == "surplus":
            return frames - 2.0 * loop.ticks
        if detect == "cost_rise":
            bank = loop.controller.bank
            return float(bank.models[bank.active].J)
        return float(loop.counters()[detect])

    def __call__(self, t: float, loop: ControlLoop) -> None:
        self.times.append(t)
        for detect in self.detectors:
            self.values[detect].append(self._value(detect, loop))

    def first_fired(self, detect: str, start: float) -> float:
        """Loop time at which ``detect`` first fired after ``start``, against its value at the last tick before
        ``start`` (NaN: never)."""
        if detect not in self.values:
            return math.nan
        t = np.asarray(self.times)
        v = np.asarray(self.values[detect])
        before = np.flatnonzero(t < start - 1e-9)
        if before.size == 0 or before[-1] + 1 >= t.size:
            return math.nan
        base = v[before[-1]]
        after = slice(before[-1] + 1, None)
        if detect == "cost_rise":
            fired = v[after] > base * COST_RISE
        else:
            threshold = REALTIME_THRESHOLDS.get(detect, 0.0) if self.realtime else 0.0
            fired = v[after] - base > threshold
        hits = np.flatnonzero(fired)
        return float(t[after][hits[0]]) if hits.size else math.nan


def _peak_error(res: HilResult, start: float) -> float:
    sim = res.sim
    t = sim.col("t")
    keep = t >= start - 1e-9
    if not keep.any():
        return math.nan
    err = np.hypot(sim.col("x_d") - sim.col("x"), sim.col("y_d") - sim.col("y"))
    return float(np.nanmax(err[keep]))


def _check_log(path: Path, expect_fault: bool) -> tuple[bool, str]:
    try:
        log = load(path)
    except LogError as exc:
        return False, f"unreadable: {exc}"
    if not log.finished:
        return False, f"unfinished: {log.problem}"
    kinds = {kind for _, kind, _ in log.events}
    if expect_fault and "fault" not in kinds:
        return False, f"no fault event (events: {sorted(kinds)})"
    if "counters" not in kinds or len(log.telemetry.get("t", ())) == 0:
        return False, "no counters event or no telemetry"
    return True, f"{len(log.frames)} frames, {len(log.telemetry['t'])} steps"


def run_case(
    case: Case,
    mode: str,
    out_dir: Path,
    sc: Scenario,
    start_default: float = START,
    baseline: _Monitor | None = None,
    rt: RealtimeLimits = RealtimeLimits(),
) -> Row:
    """Run one case in one timing mode; never raises (a crash is a row). A detector that fires in the same mode's
    ``baseline`` run after the case's injection time is a false alarm there and detects nothing."""
    return judge(case, execute_case(case, mode, out_dir, sc, start_default, rt), sc, start_default, baseline)


def execute_case(
    case: Case,
    mode: str,
    out_dir: Path,
    sc: Scenario,
    start_default: float = START,
    rt: RealtimeLimits = RealtimeLimits(),
) -> Row:
    """The run of one case in one mode and what it measured, not yet judged against the baseline (:func:`judge`):
    the part that runs on a campaign engine's worker. Never raises (a crash is a row)."""
    row = Row(case.name, mode)
    log_path = out_dir / f"{mode}-{case.name.replace(' ', '_').replace('%', 'pct').replace('+', '')}.mcap"
    log_path.unlink(missing_ok=True)
    try:
        if case.process_kill:
            return _run_process_kill(case, row, log_path, sc, start_default, rt)
        if case.family == "cia402":
            return _run_cia402(case, row, log_path, sc)
        if case.family == "ascii":
            return _run_serial(case, row, mode, log_path, sc, rt)
        f = case.fault
        start = f.start if f is not None else start_default
        realtime = mode == "realtime"
        watched = DETECTORS if case.fault is None else tuple(d for d in (case.detect,) if d in DETECTORS)
        mon = _Monitor(watched, realtime)
        row.monitor = mon
        faults = [] if f is None else [f]
        if realtime:
            res = run_realtime(
                sc,
                case.duration,
                faults=faults,
                stale_periods=rt.stale_periods,
                watchdog_timeout=rt.watchdog,
                log_path=log_path,
                on_tick=mon,
                linger=rt.watchdog + 0.1,
                max_consecutive_overruns=rt.overruns,
                timeouts=Timeouts(heartbeat=rt.waits, version=rt.waits, closed_loop=rt.waits),
            )
            ls = res.loop_summary
            row.loop_gap, row.step_median, row.emulator_gap = ls.gap_max, ls.duration_median, res.emulator_gap
        else:
            res = run_lockstep(
                sc,
                duration=case.duration,
                faults=faults,
                stale_periods=LOCKSTEP_STALE,
                log_path=log_path,
                on_tick=lambda t, emu, loop: mon(t, loop),
            )
        row.final = res.result + " | " + ", ".join(s.split(": ", 1)[1] for s in res.axis_states)
        row.stop_reason = res.stop_reason
        row.counters = res.counters
        row.status = res.status
        row.stop_time = res.stop_time
        row.t_fired = res.stop_time if case.detect == "stop" else mon.first_fired(case.detect, start)
        if res.injector is not None:
            # Zero from the first period both drives applied zero torque to the end (>= the injection): negative
            # when a drive disarmed itself before the controller noticed. NaN: no drive left to apply it (the
            # emulator died), or the drives never stopped (a failure).
            row.zero_at = res.injector.zero_torque_time(start)
            row.emulator_dead = res.injector.dead
        row.peak_error = _peak_error(res, start)
        row.log_ok, row.log_note = _check_log(log_path, case.expect_stop)
    except Exception as exc:  # a crash is a result here: it is what the campaign looks for
        row.crashed = f"{type(exc).__name__}: {exc}"
        row.log_ok, row.log_note = _check_log(log_path, case.expect_stop) if log_path.exists() else (False, "none")
        traceback.print_exc()
    return row


def _run_cia402(case: Case, row: Row, log_path: Path, sc: Scenario) -> Row:
    """A CiA 402 case in lockstep (:func:`hil.cia402_rig.run_cia402_lockstep`, two single-axis nodes): its fault
    (:class:`Case`), the stop, when no axis was left in OPERATION ENABLED (the quick stop's effect: ``zero_at``),
    the peak |h~| from the injection on, the log."""
    from hil.cia402_rig import run_cia402_lockstep

    f = case.fault
    assert f is not None
    inf = math.inf
    at = {"silent": (f.start, inf, inf), "node_error": (inf, f.start, inf), "loss": (inf, inf, f.start)}[f.kind]
    mon = _Monitor((), False)
    row.monitor = mon
    peak = [0.0]

    def hook(t: float, loop: ControlLoop, drives: Any) -> None:
        mon(t, loop)
        if t >= f.start - 1e-9:
            ref = loop.controller.ref
            plant = drives.emulator.plant
            peak[0] = max(peak[0], math.hypot(ref[0] - plant.x, ref[1] - plant.y))

    run = run_cia402_lockstep(
        sc,
        case.duration,
        dual=False,
        log_path=log_path,
        silent_at=at[0],
        emcy_at=at[1],
        sync_lost_at=at[2],
        fault_node=f.node,
        on_tick_hook=hook,
    )
    rep = run.report
    row.final = rep.result + " | " + ", ".join(s.split(": ", 1)[1] for s in run.states)
    row.stop_reason = rep.stop_reason
    row.counters = rep.counters
    row.status = rep.status
    row.stop_time = rep.stop_time
    row.t_fired = rep.stop_time
    # the session's clock to loop time; NaN (an axis still enabled at the end) stays NaN: "never"
    row.zero_at = max(run.drives.off_since - rep.loop_start, f.start)
    row.peak_error = peak[0]
    row.log_ok, row.log_note = _check_log(log_path, case.expect_stop)
    return row


def judge(case: Case, row: Row, sc: Scenario, start_default: float = START, baseline: _Monitor | None = None) -> Row:
    """Turn a run's raw figures (:func:`execute_case`) into the row's verdict: detected or not and when, against
    the same mode's ``baseline`` (a detector that fires there too after the case's injection time is a false alarm
    and detects nothing), and the zero torque at the drives. Runs in the campaign's own process."""
    if row.crashed or row.judged or case.process_kill:
        return row
    row.judged = True
    f = case.fault
    start = f.start if f is not None else case.start if case.serial_fault else start_default
    realtime = row.mode == "realtime"
    t_det = row.t_fired
    if case.detect != "stop" and baseline is not None and not math.isnan(baseline.first_fired(case.detect, start)):
        row.false_alarm = True
        t_det = math.nan  # the baseline fires it too: not a detection
    row.detected = not math.isnan(t_det)
    row.t_detect = t_det - start
    # It stopped before the fault: that detected nothing. (Real time: the robot's and the emulator's loop times
    # come from two threads, a few periods apart.)
    if row.detected and row.t_detect < -(CLOCK_SKEW if realtime else 1e-9):
        row.detected = False
        row.final = f"stopped before the injection ({row.stop_reason}) | " + row.final
    if row.detected and case.serial_fault and not row.stop_reason.startswith(SERIAL_STATUS[case.serial_fault]):
        row.detected = False  # stopped, but not for its fault's reason
    if row.detected and not math.isnan(row.stop_time) and (f is not None or case.serial_fault):
        h = sc.controller.period
        if math.isnan(row.zero_at):
            row.zero_note = "sent" if row.emulator_dead else "never"
        else:
            row.zero_periods = round((row.zero_at - row.stop_time) / h)
            if row.zero_periods > PERIODS_GOAL and "bus_error" in row.stop_reason:
                row.zero_note = "drive watchdog"
            if row.zero_periods > PERIODS_GOAL and case.serial_fault == "silent":
                row.zero_note = "sent"  # no board takes it: the board's own watchdog zeroes the torque
    return row


def _run_serial(case: Case, row: Row, mode: str, log_path: Path, sc: Scenario, rt: RealtimeLimits) -> Row:
    """An ASCII-family case (:func:`hil.ascii_rig.run_ascii_lockstep` or ``run_ascii_realtime``): its fault at
    ``case.start`` (loop time); what the board's axes applied (both at zero torque from ``zero_at`` on, their
    final state) and the safe stop's reason."""
    from hil.ascii_rig import AsciiRun, run_ascii_lockstep, run_ascii_realtime

    at = {k: case.start if case.serial_fault == k else math.inf for k in ("garble", "silent", "reset")}
    run: AsciiRun
    if mode == "realtime":
        rt_run = run_ascii_realtime(
            sc,
            case.duration,
            log_path=log_path,
            garble_at=at["garble"],
            silent_at=at["silent"],
            reset_at=at["reset"],
            stale_periods=rt.stale_periods,
            watchdog_timeout=rt.watchdog,
            max_consecutive_overruns=rt.overruns,
            timeouts=Timeouts(heartbeat=rt.waits, version=rt.waits, closed_loop=rt.waits),
            linger=rt.watchdog + 0.1,
        )
        loop = rt_run.report.loop
        row.loop_gap = loop.gap_max if loop is not None else math.nan
        row.emulator_gap = rt_run.board_gap
        run = rt_run
    else:
        run = run_ascii_lockstep(
            sc,
            case.duration,
            log_path=log_path,
            garble_at=at["garble"],
            silent_at=at["silent"],
            reset_at=at["reset"],
            loop_times=True,
        )
    rep = run.report
    row.final = rep.result + " | " + ", ".join(f"{state}, torque {tq:g}" for state, tq in run.axes)
    row.stop_reason = rep.stop_reason
    row.counters = rep.counters
    row.status = rep.status
    row.stop_time = rep.stop_time
    row.t_fired = rep.stop_time
    row.zero_at = run.zero_at
    row.log_ok, row.log_note = _check_log(log_path, case.expect_stop)
    if row.log_ok and not all(state == "IDLE" for state, _ in run.axes):
        row.final += " (an axis not IDLE)"
        row.log_note += "; an axis not IDLE at the end"
    return row


def _run_process_kill(case: Case, row: Row, log_path: Path, sc: Scenario, start: float, rt: RealtimeLimits) -> Row:
    """``wmr-rt run``'s code over slcan against the emulator process, which is SIGKILLed at loop time ``start``."""
    killed_at = [math.nan]
    stopped_at = [math.nan]
    timers: list[threading.Timer] = []
    summary = log_path.with_suffix(".emulator.json")
    summary.unlink(missing_ok=True)
    args = ("--scenario", sc.name, "--slcan-pty", "--watchdog", str(rt.watchdog), "--summary", str(summary))
    try:
        with spawned(*args, ready="SLCAN_PTY ", new_session=True) as (emu, line):
            cfg = robot_config_for(
                sc,
                bus=BusConfig(interface="slcan", channel=line.split()[1], bitrate=1_000_000, sleep_after_open=0.0),
                loop=LoopConfig(
                    duration=case.duration, max_consecutive_overruns=rt.overruns, command_gap=0.5 * rt.watchdog
                ),
                # slcan carries feedback every 5 ms (hil.emulator_main) and this VM stalls: as in tests/test_hil.py.
                drive=DriveConfig(
                    watchdog_timeout=rt.watchdog,
                    stale_periods=rt.stale_periods,
                    heartbeat_timeout=rt.waits,
                    version_timeout=rt.waits,
                    closed_loop_timeout=rt.waits,
                ),
            )
            closed = [0]

            def kill() -> None:
                killed_at[0] = time.monotonic()
                os.killpg(emu.pid, signal.SIGKILL)

            def on_log(msg: str) -> None:
                if msg.startswith("safe stop at"):
                    stopped_at[0] = time.monotonic()  # logged as the loop ends: after the stop, on the wall clock
                if "CLOSED_LOOP_CONTROL" in msg:
                    closed[0] += 1
                    if closed[0] == 2:  # bring-up done: the loop starts now
                        timers.append(threading.Timer(start, kill))
                        timers[0].start()

            rep = run_robot(cfg, log=on_log, log_path=log_path)
    finally:
        for timer in timers:
            timer.cancel()  # a run that ended early must not kill a later process with a reused pid
    row.final = rep.result
    row.stop_reason = rep.stop_reason
    row.counters = rep.counters
    row.status = rep.status
    if rep.loop is not None:
        row.loop_gap, row.step_median = rep.loop.gap_max, rep.loop.duration_median
    with contextlib.suppress(OSError, ValueError, KeyError):  # no summary: the process was killed
        row.emulator_gap = float(json.loads(summary.read_text())["max_gap"])
    # A stop counts only if it came after the kill, both read on the wall clock (NaN: the kill never happened).
    # t_detect: from the kill to the stop's log line, an upper bound (it includes the loop's exit).
    row.detected = bool(rep.stop_reason) and stopped_at[0] >= killed_at[0]
    row.t_detect = stopped_at[0] - killed_at[0] if row.detected else math.nan
    if rep.stop_reason and not row.detected:
        row.final = f"stopped before the injection ({rep.stop_reason}) | {row.final}"
    row.zero_note = "sent"  # the drives died with the process
    row.log_ok, row.log_note = _check_log(log_path, True)
    return row


def _execute_item(item: tuple[Case, str, Path, Scenario, float, RealtimeLimits]) -> Row:
    """One run on a campaign engine's worker (a module-level function: it pickles by name)."""
    return execute_case(*item)


def run_campaign(
    modes: tuple[str, ...],
    quick: bool,
    out_dir: Path,
    progress: Callable[[str], None] | None = None,
    executor: Executor | None = None,
) -> list[tuple[Case, Row]]:
    """Every case in every mode it supports, each mode's baseline first; the baseline's fired detectors are false
    alarms and detect nothing in that mode's other cases (judged once every run is back).

    The lockstep runs go to ``executor`` (:mod:`hil.campaign.engine`; default: serially in this process): each
    writes its own flight log into ``out_dir`` (on a Dask cluster, a folder every worker writes to). The real-time
    runs always run serially in this process, after the lockstep ones: their timing needs the machine to itself."""
    out_dir.mkdir(parents=True, exist_ok=True)
    sc = load_scenario("paper-multi")
    start = QUICK_START if quick else START
    all_cases = cases(quick)
    baseline = next(c for c in all_cases if c.fault is None and not c.process_kill)
    order = [(baseline, mode) for mode in modes]
    order += [(c, m) for c in all_cases if c is not baseline for m in modes if m in c.modes]
    raw: dict[int, Row] = {}
    rt = RealtimeLimits()
    for mode, ex in (("lockstep", executor or SerialExecutor()), ("realtime", SerialExecutor())):
        picked = [i for i, (_, m) in enumerate(order) if m == mode]
        items = [(order[i][0], mode, out_dir, sc, start, rt) for i in picked]

        def done(k: int, row: Row, picked: list[int] = picked) -> None:
            raw[picked[k]] = row
            if progress is not None:
                progress(f"{row.mode:9} {row.case}")

        ex.map(_execute_item, items, done)
    monitors = {mode: raw[i].monitor for i, (c, mode) in enumerate(order) if c is baseline}
    return [
        (case, judge(case, raw[i], sc, start, None if case is baseline else monitors[mode]))
        for i, (case, mode) in enumerate(order)
    ]


def _fmt(x: float, scale: float = 1.0, spec: str = ".1f") -> str:
    return "-" if math.isnan(x) else format(x * scale, spec)


def format_table(rows: list[tuple[Case, Row]]) -> str:
    """The campaign table."""
    head = (
        f"{'fault':22} {'mode':9} {'detected':8} {'t_detect':>9} {'zero tau':>9} {'peak |h~|':>10}  "
        f"{'log':4} {'goals':5}  final state / how it was detected"
    )
    lines = [head, "-" * len(head)]
    for case, r in rows:
        det = "yes" if r.detected else ("-" if not case.detect else "NO")
        zero = r.zero_note if r.zero_note == "sent" else _fmt(r.zero_periods, 1.0, ".0f")
        if r.zero_note == "drive watchdog":
            zero = f"{zero} wdog"
        how = r.stop_reason or (
            f"{case.detect} {r.counters.get(case.detect, 0):.0f}" if case.detect in r.counters else case.detect
        )
        if r.crashed:
            how = f"CRASH {r.crashed}"
        elif r.false_alarm:
            how = f"{case.detect} fires in the baseline too"
        lines.append(
            f"{case.name:22} {r.mode:9} {det:8} {_fmt(r.t_detect, 1e3, '.1f') + ' ms':>9} "
            f"{zero:>9} {_fmt(r.peak_error, 1.0, '.2e') + ' m':>10}  "
            f"{'ok' if r.log_ok else 'BAD':4} {'met' if r.goals_met(case) else 'NO':5}  {r.final} / {how}"
        )
    return "\n".join(lines)


def legend(rows: list[tuple[Case, Row]], quick: bool, seconds: float, out_dir: Path) -> str:
    """What follows the table: the false alarms, the run's settings and the columns' meaning, the goals' verdict."""
    alarms = [f"{c.name} ({r.mode})" for c, r in rows if r.false_alarm]
    failed = [f"{c.name} ({r.mode})" for c, r in rows if not r.goals_met(c)]
    start = QUICK_START if quick else START
    return (
        f"false alarms (the case's detector fires in the same mode's baseline too): {', '.join(alarms) or 'none'}\n"
        f"\n{len(rows)} runs in {seconds:.0f} s; logs in {out_dir}/; stale after {LOCKSTEP_STALE} "
        f"periods (lockstep), {REALTIME_STALE} (real time); injections at t = {start:g} s (payload later); "
        "\nt_detect: from the injection; zero tau: control periods from the detection to zero torque at both "
        "drives ('sent': no drive left to apply it; 'wdog': the drives' own watchdog, the bus being down; "
        "negative: the drives' own command watchdog had zeroed the torque before the controller stopped).\n"
        + ("goals met in every run" if not failed else f"goals NOT met: {', '.join(failed)}")
    )
