"""Hardware-in-the-loop over CAN: lockstep vs the offline simulator, bring-up refusals, shutdown on every exit,
a real-time run, and a two-process run over slcan on a pseudo-terminal."""

from __future__ import annotations

import contextlib
import json
import math
import os
import queue
import signal
import subprocess
import sys
import textwrap
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from hil.emulator import DriveEmulator
from hil.emulator_main import spawned
from hil.hil_run import HilResult, robot_config_for, run_lockstep, run_realtime
from hil.scenario import load_scenario
from hil.simulator import SimResult, simulate
from tests.rt_limits import (
    COMPLETED,
    Limits,
    judge,
    judge_report,
    limits,
    project_shm,
    until_completed,
)
from wmr_rt.config.robot import BusConfig
from wmr_rt.drive.bringup import BringupError
from wmr_rt.drive.odrive_can import ODriveError06, Version
from wmr_rt.flightlog.reader.reader import LogError, load
from wmr_rt.loop.control_loop import ControlLoop
from wmr_rt.session import run_robot

ROOT = Path(__file__).resolve().parents[1]


def _tracking_error(sim: SimResult) -> np.ndarray:
    err: np.ndarray = np.hypot(sim.col("x_d") - sim.col("x"), sim.col("y_d") - sim.col("y"))
    return err


@pytest.mark.parametrize("version", list(Version))
def test_lockstep_over_the_virtual_bus_agrees_with_the_offline_simulator(version: Version) -> None:
    sc = load_scenario("paper-multi")
    hil = run_lockstep(sc, duration=20.0, version=version)
    assert hil.result == "completed"
    off = simulate(sc, duration=20.0)
    assert len(hil.sim.data) == len(off.data)
    dx = np.abs(hil.sim.col("x") - off.col("x")).max()
    dy = np.abs(hil.sim.col("y") - off.col("y")).max()
    # Bound: only the f32 frames differ (positions and speeds in turns, torques in N m, each rounded to 2^-24
    # relative); over 20 s their effect on Pa stays below 1e-5 m (measured: about 1e-8 m).
    assert max(dx, dy) < 1e-5
    assert hil.sim.switches == off.switches
    assert all("IDLE, error 0x0" in s for s in hil.axis_states)
    assert hil.frames_to_drives > 2 * 20000


def test_bringup_refuses_a_missing_node() -> None:
    def silence_left(emu: DriveEmulator) -> None:
        emu.left.silent = True

    with pytest.raises(BringupError, match=r"node 1 \(left wheel\): no heartbeat within 1 s"):
        run_lockstep(load_scenario("paper-single"), duration=1.0, setup=silence_left)


def test_bringup_refuses_a_node_in_error() -> None:
    states: list[str] = []

    def stuck(emu: DriveEmulator) -> None:
        emu.right.stuck_error = int(ODriveError06.DRV_FAULT)
        states.append("set")
        stuck.emu = emu  # type: ignore[attr-defined]

    with pytest.raises(
        BringupError, match=r"node 0 \(right wheel\) did not enter CLOSED_LOOP_CONTROL: IDLE, errors DRV_FAULT"
    ):
        run_lockstep(load_scenario("paper-single"), duration=1.0, setup=stuck)
    emu = stuck.emu  # type: ignore[attr-defined]
    assert [a.state.name for a in emu.axes] == ["IDLE", "IDLE"]  # never left enabled


@pytest.mark.parametrize(
    ("robot", "drives", "message"),
    [
        (Version.V0_6, Version.V0_5, "does not answer Get_Version: it runs CAN Simple 0.5 firmware"),
        (Version.V0_5, Version.V0_6, r"answers Get_Version \(firmware 0.6.10\): it runs CAN Simple 0.6"),
    ],
)
def test_bringup_refuses_the_other_profile(robot: Version, drives: Version, message: str) -> None:
    seen: list[DriveEmulator] = []
    with pytest.raises(BringupError, match=message):
        run_lockstep(
            load_scenario("paper-single"), duration=1.0, version=robot, emulator_version=drives, setup=seen.append
        )
    assert [a.armed for a in seen[0].axes] == [False, False]


def test_exception_in_the_loop_still_shuts_down() -> None:
    seen: list[DriveEmulator] = []

    def boom(t: float, emu: DriveEmulator, loop: ControlLoop) -> None:
        if t > 0.5:
            raise RuntimeError("injected failure in the loop")

    with pytest.raises(RuntimeError, match="injected failure"):
        run_lockstep(load_scenario("paper-single"), duration=2.0, setup=seen.append, on_tick=boom)
    emu = seen[0]
    assert [a.state.name for a in emu.axes] == ["IDLE", "IDLE"]
    assert [a.input_torque for a in emu.axes] == [0.0, 0.0]


def test_normal_end_leaves_every_axis_idle() -> None:
    seen: list[DriveEmulator] = []
    res = run_lockstep(load_scenario("line"), duration=1.0, setup=seen.append)
    assert res.result == "completed"
    assert [a.state.name for a in seen[0].axes] == ["IDLE", "IDLE"]
    assert [a.input_torque for a in seen[0].axes] == [0.0, 0.0]


def judge_hil(lim: Limits, res: HilResult) -> str:
    """How a real-time HIL run ended (:func:`tests.rt_limits.judge`)."""
    ls = res.loop_summary
    return judge(
        lim,
        code=res.status,
        reason=res.stop_reason,
        period=ls.period,
        loop_gap=ls.gap_max,
        peer_gap=res.emulator_gap,
        step_median=ls.duration_median,
    )


def test_a_stalled_loop_stops_on_its_command_gap_before_the_drives_watchdog(tmp_path: Path) -> None:
    """In real time, one tick stalls (it sleeps 1.5x the command-gap limit, under the drives' watchdog): the next
    tick finds the gap since its last torque command, sends zero torque and stops with ``command_gap`` and the
    gap's length, in the report and in the flight log; the drives were still armed (no watchdog trip) and end
    IDLE."""
    from wmr_rt.status import Status

    lim = limits("tracking")
    h = 0.001
    stall = 1.5 * lim.tolerance  # the command-gap limit is the tolerance; the watchdog twice it
    stalled = [math.nan]

    def on_tick(t: float, loop: ControlLoop) -> None:
        if t >= 0.5 and stalled[0] != stalled[0]:
            stalled[0] = t
            time.sleep(stall)

    log_path = tmp_path / "gap.mcap"
    for _attempt in range(3):  # a stall of the machine's own before the injected one says nothing: run again
        stalled[0] = math.nan
        res = run_realtime(
            load_scenario("line"),
            duration=3.0,
            stale_periods=lim.periods(h),
            watchdog_timeout=lim.watchdog,
            max_consecutive_overruns=lim.periods(h),
            timeouts=lim.timeouts(),
            on_tick=on_tick,
            command_gap=lim.tolerance,
            log_path=log_path,
        )
        if stalled[0] == stalled[0]:  # the injected stall happened: this run is the one to judge
            break
    note = f"{res.result}: {res.stop_reason}; {lim.describe()}"
    assert res.status == Status.COMMAND_GAP, note
    assert res.stop_time > stalled[0], note  # the tick after the stall
    rep = res.report
    assert rep is not None
    gap_ms = float(rep.stop_reason.split(": ")[1].split(" ms")[0])
    assert stall * 1e3 <= gap_ms < (stall + lim.tolerance) * 1e3, note
    assert rep.stop_reason.endswith(f"(limit {lim.tolerance * 1e3:.1f} ms): the loop stalled"), note
    assert all("IDLE" in s and "error 0x0" in s for s in res.axis_states), (res.axis_states, note)
    events = [text for _, _, text in load(log_path).events]
    assert any(e.startswith("safe stop at t = ") and f"command_gap: {gap_ms:.1f} ms" in e for e in events), events


def test_realtime_hil_tracks_the_figure_eight() -> None:
    """10 s of the figure-eight in real time. What must hold whatever the scheduler does: the drives end IDLE,
    every tick's two commands reached them; tracking as below over a run that completed, and the initial error
    coming down over a run that a measured stall stopped (tests/rt_limits.py)."""
    lim = limits("tracking")
    h = 0.001

    def attempt() -> HilResult:
        res = run_realtime(
            load_scenario("paper-multi"),
            duration=10.0,
            stale_periods=lim.periods(h),
            watchdog_timeout=lim.watchdog,
            max_consecutive_overruns=lim.periods(h),
            timeouts=lim.timeouts(),
        )
        note = f"{res.result}; {lim.describe()}"
        assert all("IDLE" in s for s in res.axis_states), (res.axis_states, note)  # every run, stopped or not
        assert res.frames_to_drives >= 2 * len(res.sim.col("t")), note  # both commands of every tick arrived
        return res

    # A run a measured stall stopped is run again (at most STALL_RETRIES times): the one judged here completed.
    res = until_completed(attempt, lambda r: judge_hil(lim, r), "the 10 s figure-eight")
    note = f"{res.result}; {lim.describe()}"
    t = res.sim.col("t")
    err = _tracking_error(res.sim)
    assert t[-1] >= 10.0 - res.loop_summary.gap_max - 1e-9, note  # a stall may skip the last deadlines
    # The record's true pose is the emulator thread's latest, up to a period (or a stall) away from t, and a stall
    # lets the held torque act for its length: the checks use the RMS after the transient and the median of the
    # controller's own (odometry) error over the last second.
    rms = float(np.sqrt(np.mean(err[t > 5.0] ** 2)))
    assert rms < 0.03, (rms, note)
    s = res.sim
    odo = np.hypot(s.col("x_d") - s.col("x_odo"), s.col("y_d") - s.col("y_odo"))
    assert float(np.median(odo[t > t[-1] - 1.0])) < 0.01, (odo[t > t[-1] - 1.0], note)


SIGTERM_SCRIPT = textwrap.dedent(
    """
    import json, sys
    from hil.emulator import DriveEmulator, PythonCanPort, RealtimeEmulator
    from hil.hil_run import robot_config_for, virtual_buses
    from hil.scenario import load_scenario
    from wmr_rt.drive.frame_io import PythonCanIO
    from wmr_rt.config.robot import DriveConfig, LoopConfig
    from wmr_rt.session import run_robot

    log_path, stale, overruns = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
    watchdog, waits = float(sys.argv[4]), float(sys.argv[5])
    sc = load_scenario("paper-multi")
    robot_bus, emu_bus = virtual_buses()
    port = PythonCanPort(emu_bus)
    emu = DriveEmulator(sc, port.emit, watchdog_timeout=watchdog)
    port.emulator = emu
    rt = RealtimeEmulator(emu, port.pump)
    rt.start()
    drive = DriveConfig(watchdog_timeout=watchdog, stale_periods=stale, heartbeat_timeout=waits,
                        version_timeout=waits, closed_loop_timeout=waits)
    loop = LoopConfig(duration=0.0, max_consecutive_overruns=overruns, command_gap=0.5 * watchdog)
    cfg = robot_config_for(sc, loop=loop, drive=drive)
    at_tick = int(sys.argv[6])
    reported = []

    def on_tick(t, loop):  # the event the test waits for: the loop has run at_tick ticks, the last at loop time t
        if loop.ticks >= at_tick and not reported:
            reported.append(t)
            print(f"LOOP AT TICK {loop.ticks} t={t!r}", flush=True)

    print("READY", flush=True)
    rep = run_robot(cfg, io=PythonCanIO(robot_bus), log=lambda m: print(m, flush=True), log_path=log_path,
                    on_tick=on_tick)
    rt.stop()
    ls = rep.loop
    print(json.dumps({"result": rep.result, "status": rep.status, "stop_reason": rep.stop_reason,
                      "axes": [a.state.name for a in emu.axes], "torques": [a.input_torque for a in emu.axes],
                      "loop_gap": ls.gap_max if ls else 0.0, "step_median": ls.duration_median if ls else 0.0,
                      "emulator_gap": rt.max_gap}), flush=True)
    """
)


class _Child:
    """The child process of :data:`SIGTERM_SCRIPT`, its stdout read line by line on a thread: the test waits for a
    line (an event the child prints) with a bounded wait, never for a length of time."""

    def __init__(self, proc: subprocess.Popen[str]) -> None:
        self.proc = proc
        self.lines: queue.Queue[str | None] = queue.Queue()
        self.out: list[str] = []
        self.err: list[str] = []
        assert proc.stdout is not None and proc.stderr is not None
        self._readers = [
            threading.Thread(target=self._read, args=(proc.stdout,), daemon=True),
            threading.Thread(target=lambda: self.err.append(proc.stderr.read()), daemon=True),  # type: ignore[union-attr]
        ]
        for r in self._readers:
            r.start()

    def _read(self, stream: Any) -> None:
        for line in stream:
            self.lines.put(line)
        self.lines.put(None)

    def wait_for(self, text: str, timeout: float = 120.0) -> str | None:
        """The first line holding ``text``; None if the child closed its stdout (ended) before printing one."""
        deadline = time.monotonic() + timeout
        while True:
            try:
                line = self.lines.get(timeout=max(0.0, deadline - time.monotonic()))
            except queue.Empty:
                pytest.fail(f"the child printed no line with {text!r} in {timeout} s: {''.join(self.out)[-2000:]}")
            if line is None:
                self.lines.put(None)  # for finish()
                return None
            self.out.append(line)
            if text in line:
                return line

    def finish(self, timeout: float = 60.0) -> tuple[str, str]:
        """Wait for the child to end; everything it printed (stdout, stderr)."""
        self.proc.wait(timeout=timeout)
        for r in self._readers:
            r.join(timeout=timeout)
        while (line := self.lines.get_nowait() if not self.lines.empty() else None) is not None:
            self.out.append(line)
        return "".join(self.out), "".join(self.err)


def _start_run(tmp_path: Path, lim: Limits, at_tick: int, new_session: bool = False) -> tuple[_Child, Path]:
    """The deployed program (run_robot, no duration) in a child process against an in-process real-time emulator,
    with ``lim``'s limits; returns once bring-up has put both drives in closed loop. The child prints ``LOOP AT
    TICK n t=T`` once its loop has run ``at_tick`` ticks (``on_tick``)."""
    script = tmp_path / "run.py"
    script.write_text(SIGTERM_SCRIPT)
    log = tmp_path / "run.mcap"
    n = str(lim.periods(0.001))
    proc = subprocess.Popen(
        [sys.executable, str(script), str(log), n, n, str(lim.watchdog), str(lim.heartbeat), str(at_tick)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=ROOT,
        start_new_session=new_session,
    )
    child = _Child(proc)
    while (line := child.wait_for("CLOSED_LOOP_CONTROL")) is not None and "left wheel" not in line:
        pass
    return child, log


def _loop_time(line: str | None) -> float:
    """The loop time T of a ``LOOP AT TICK n t=T`` line; NaN for None (the loop ended before it)."""
    return math.nan if line is None else float(line.split("t=")[1])


def _judge_child(lim: Limits, summary: dict[str, Any]) -> str:
    return judge(
        lim,
        code=summary["status"],
        reason=summary["stop_reason"],
        period=0.001,
        loop_gap=summary["loop_gap"],
        peer_gap=summary["emulator_gap"],
        step_median=summary["step_median"],
    )


def test_sigterm_ends_the_run_with_the_shutdown_sequence(tmp_path: Path) -> None:
    """SIGTERM once the loop has run 500 ticks (the child prints that line): the loop ends, zero torque and IDLE go
    out, the log is finished with them and holds every tick up to the signal. The limits (stale feedback, overruns:
    at least 1 s) leave a stall no way to stop the run before the signal; should one still do it, the stop must be
    one a measured stall explains, and the shutdown must be as complete."""
    lim = limits("functional")
    child, log_path = _start_run(tmp_path, lim, at_tick=500)
    at = _loop_time(child.wait_for("LOOP AT TICK"))  # the loop is running: NaN if it ended before tick 500
    child.proc.send_signal(signal.SIGTERM)
    out, err = child.finish(timeout=60)
    summary = json.loads(out.strip().splitlines()[-1])
    note = f"{summary}; {lim.describe()}; event at t={at}"
    assert child.proc.returncode == 0, err
    ended = _judge_child(lim, summary)
    assert summary["axes"] == ["IDLE", "IDLE"] and summary["torques"] == [0.0, 0.0], note
    # The flight log was finished properly, with the end of the run and the shutdown in it.
    log = load(log_path)
    assert log.finished
    texts = [text for _, _, text in log.events]
    assert f"end: {summary['result']}" in texts, note
    assert any(tx.startswith("shutdown: node 1 (left wheel): IDLE") for tx in texts), texts
    if ended == COMPLETED:
        assert summary["result"] == "stopped by SIGTERM", note
        assert at >= 0.499 and log.telemetry["t"][-1] >= at, note  # tick 500 at 0.5 s of loop time, and logged


def test_sigkill_of_the_controller_still_leaves_a_readable_log(tmp_path: Path) -> None:
    lim = limits("functional")
    child, log_path = _start_run(tmp_path, lim, at_tick=2000)
    at = _loop_time(child.wait_for("LOOP AT TICK"))  # the loop has run 2000 ticks (2 s); NaN if it ended before
    child.proc.kill()
    out, _ = child.finish(timeout=30)
    if child.proc.returncode == 0:  # it ended before the kill: only a stall-explained stop may do that
        _judge_child(lim, json.loads(out.strip().splitlines()[-1]))
        assert load(log_path).finished
        return
    # The writer process outlives the controller, sees its parent gone, and finishes the file; had it been
    # killed too, chunks closed every second would bound the loss (tests/test_flight_log.py reads cut files).
    deadline = time.monotonic() + 20.0
    finished = False
    while time.monotonic() < deadline and not finished:
        time.sleep(0.2)
        try:
            finished = load(log_path).finished
        except LogError:
            finished = False
    log = load(log_path)
    assert log.finished
    logged = float(log.telemetry["t"][-1])
    # Every row the controller published before the kill is in the shared ring, and the writer drains it: the log
    # runs at least to the tick that printed the event (published before its on_tick), at 2 s of loop time or later.
    assert at >= 1.999 and logged >= at, (logged, at, lim.describe())


def test_two_processes_over_slcan_on_a_pty(tmp_path: Path) -> None:
    """``wmr-rt run``'s code over slcan against the emulator process, 10 s in real time. Always: the adapter was
    opened as a CANable is, the drives end IDLE, the commands of the ticks that ran reached them; over a completed
    run, centimetre tracking; a stop only as a measured stall explains it (tests/rt_limits.py)."""
    lim = limits("tracking")
    summary_file = tmp_path / "emulator.json"
    args = ("--scenario", "paper-multi", "--slcan-pty", "--watchdog", str(lim.watchdog), "--summary", str(summary_file))

    def attempt() -> tuple[Any, dict[str, Any], str]:
        """One run and what holds on every run, stopped by a stall or not; how it ended."""
        with spawned(*args, ready="SLCAN_PTY ") as (_, line):
            cfg = robot_config_for(
                load_scenario("paper-multi"),
                bus=BusConfig(interface="slcan", channel=line.split()[1], bitrate=1_000_000, sleep_after_open=0.0),
                loop=lim.loop_config(10.0),
                drive=lim.drive_config(),
            )
            rep = run_robot(cfg, log=lambda m: None)
        summary = json.loads(summary_file.read_text())
        assert rep.loop is not None
        note = f"{rep.result}; {lim.describe()}"
        ended = judge_report(lim, rep, summary["max_gap"])
        assert [a["state"] for a in summary["axes"]] == ["IDLE", "IDLE"], note
        assert summary["commands"][:3] == ["C", "S8", "O"]
        ticks = rep.counters["ticks"]
        assert all(a["frames_in"] >= ticks for a in summary["axes"]), (summary["axes"], ticks, note)
        return rep, summary, ended

    # A run a measured stall stopped is run again (at most STALL_RETRIES times): the one judged here completed.
    rep, summary, _ = until_completed(attempt, lambda r: r[2], "the slcan-pty run")
    note = f"{rep.result}; {lim.describe()}"
    # Feedback every 5 ms over slcan (see hil.emulator_main) and this machine's stalls: centimetre tracking, from
    # 1.1 m.
    assert rep.tracking_error < 0.03, (rep.tracking_error, note)
    # The true robot is on the figure-eight (it coasts a little after the zero-torque shutdown: no friction).
    tx, ty, _ = summary["true_pose"]
    s = np.linspace(0.0, 2 * np.pi / 0.04, 20000)
    curve_x, curve_y = 2.5 + 7.5 * np.sin(0.08 * s), 5.5 + 7.5 * np.sin(0.04 * s)
    assert np.hypot(curve_x - tx, curve_y - ty).min() < 0.3


def test_sigkill_of_the_whole_group_leaves_a_finished_log_and_nothing_in_dev_shm(tmp_path: Path) -> None:
    """SIGKILL of the controller's whole process group: the writer runs in its own session, so it outlives the
    group, sees its parent gone and finishes the file with everything the controller lived to hand it; the shared
    rings are an anonymous memfd, so nothing is left in /dev/shm."""
    shm_before = project_shm()  # the project's names only: the machine's other processes come and go there
    lim = limits("functional")
    child, log_path = _start_run(tmp_path, lim, at_tick=2000, new_session=True)
    at = _loop_time(child.wait_for("LOOP AT TICK"))  # the loop has run 2000 ticks (2 s); NaN if it ended before
    os.killpg(child.proc.pid, signal.SIGKILL)  # the controller's group
    out, _ = child.finish(timeout=30)
    if child.proc.returncode == 0:  # it ended before the kill: only a stall-explained stop may do that
        _judge_child(lim, json.loads(out.strip().splitlines()[-1]))
    log = _wait_finished(log_path)
    if child.proc.returncode != 0:
        logged = float(log.telemetry["t"][-1])
        assert at >= 1.999 and logged >= at, (logged, at, lim.describe())  # every tick up to the event
    assert project_shm() <= shm_before


def _wait_finished(path: Path, seconds: float = 20.0) -> Any:
    """The log once its writer has finished it (the writer outlives a killed controller by its polling lag)."""
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        try:
            log = load(path)
            if log.finished:
                return log
        except LogError:
            pass
        time.sleep(0.2)
    log = load(path)
    assert log.finished, log.problem
    return log


@contextlib.contextmanager
def _in_process(
    sc: object, setup: object = None, watchdog: float = 0.5
) -> Iterator[tuple[object, DriveEmulator, object]]:
    """The robot's bus, the emulator and its real-time thread; on leaving, the thread stopped and both virtual
    buses shut down, on every path (a bus left to the garbage collector logs "VirtualBus was not properly shut
    down" into whichever test runs when the collector does: under load, any of them)."""
    from hil.emulator import PythonCanPort, RealtimeEmulator
    from hil.hil_run import virtual_buses

    robot_bus, emu_bus = virtual_buses()
    rt = None
    try:
        port = PythonCanPort(emu_bus)
        emu = DriveEmulator(sc, port.emit, watchdog_timeout=watchdog)  # type: ignore[arg-type]
        port.emulator = emu
        if setup is not None:
            setup(emu)  # type: ignore[operator]
        rt = RealtimeEmulator(emu, port.pump)
        rt.start()
        yield robot_bus, emu, rt
    finally:
        if rt is not None:
            with contextlib.suppress(Exception):
                rt.stop()  # stopped already by the test (stop twice is a no-op) or left running by a failure
        robot_bus.shutdown()
        emu_bus.shutdown()


def test_run_robot_failure_paths_shut_down_and_finish_the_log(tmp_path: Path) -> None:
    """A node missing at bring-up, then an exception in the loop at its 200th tick: both shut the drives down and
    finish the log. The limits (at least 1 s of stale feedback and of overruns, a 2 s watchdog) leave no stall a way
    to end the loop before its 200th tick; bring-up waits 2 s or more, so only the silent node can miss it."""
    from wmr_rt.drive.frame_io import PythonCanIO

    lim = limits("functional")
    assert lim.periods(0.001) > 200
    sc = load_scenario("paper-single")
    cfg = robot_config_for(sc, loop=lim.loop_config(5.0), drive=lim.drive_config())

    def silent_left(emu: DriveEmulator) -> None:
        emu.left.silent = True

    with _in_process(sc, silent_left, lim.watchdog) as (bus, emu, rt):
        with pytest.raises(BringupError, match="node 1"):
            run_robot(cfg, io=PythonCanIO(bus), log=lambda m: None, log_path=tmp_path / "bringup.mcap")
        rt.stop()  # type: ignore[attr-defined]
    assert [a.armed for a in emu.axes] == [False, False]
    log = load(tmp_path / "bringup.mcap")
    assert log.finished and any(k == "fault" and "node 1" in text for _, k, text in log.events)

    def failing(t: float, loop: ControlLoop) -> None:
        if loop.ticks >= 200:
            raise RuntimeError("injected failure in the loop")

    with _in_process(sc, None, lim.watchdog) as (bus, emu, rt):
        with pytest.raises(RuntimeError, match="injected failure"):
            run_robot(cfg, io=PythonCanIO(bus), log=lambda m: None, log_path=tmp_path / "loop.mcap", on_tick=failing)
        time.sleep(0.1)
        rt.stop()  # type: ignore[attr-defined]
    assert [a.state.name for a in emu.axes] == ["IDLE", "IDLE"]
    assert [a.input_torque for a in emu.axes] == [0.0, 0.0]
    log = load(tmp_path / "loop.mcap")
    assert log.finished
    assert any(k == "fault" and "RuntimeError" in text for _, k, text in log.events)
