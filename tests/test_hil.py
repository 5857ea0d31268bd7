"""Hardware-in-the-loop over CAN: lockstep vs the offline simulator, bring-up refusals, shutdown on every exit,
a real-time run, and a two-process run over slcan on a pseudo-terminal."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from hil.emulator import DriveEmulator
from hil.emulator_main import spawned
from hil.hil_run import robot_config_for, run_lockstep, run_realtime
from hil.scenario import load_scenario
from hil.simulator import SimResult, simulate
from tools.flight_log import LogError, load
from wmr_rt.bringup import BringupError
from wmr_rt.control_loop import ControlLoop
from wmr_rt.odrive_can import ODriveError06, Version
from wmr_rt.robot_config import BusConfig, DriveConfig, LoopConfig
from wmr_rt.run import run_robot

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


def test_realtime_hil_tracks_the_figure_eight() -> None:
    # This VM stalls for tens of milliseconds now and then (cyclictest's max here is ~100 ms): the freshness
    # limit and the drives' watchdog are set wide enough that a stall is not mistaken for a dead bus.
    res = run_realtime(load_scenario("paper-multi"), duration=10.0, stale_periods=250, watchdog_timeout=0.5)
    assert res.result == "completed", res.result
    t = res.sim.col("t")
    assert t[-1] > 9.9
    # The record's true pose is the emulator thread's latest, up to a period (or a stall) away from t, and a stall
    # of the VM lets the held torque act for tens of milliseconds: the checks use the RMS after the transient and
    # the median of the controller's own (odometry) error over the last second.
    err = _tracking_error(res.sim)
    rms = float(np.sqrt(np.mean(err[t > 5.0] ** 2)))
    assert rms < 0.03, rms
    s = res.sim
    odo = np.hypot(s.col("x_d") - s.col("x_odo"), s.col("y_d") - s.col("y_odo"))
    assert float(np.median(odo[t > t[-1] - 1.0])) < 0.01, odo[t > t[-1] - 1.0]
    assert all("IDLE" in s for s in res.axis_states)


SIGTERM_SCRIPT = textwrap.dedent(
    """
    import json, sys
    from hil.emulator import DriveEmulator, PythonCanPort, RealtimeEmulator
    from hil.hil_run import robot_config_for, virtual_buses
    from hil.scenario import load_scenario
    from wmr_rt.frame_io import PythonCanIO
    from wmr_rt.robot_config import DriveConfig, LoopConfig
    from wmr_rt.run import run_robot

    sc = load_scenario("paper-multi")
    robot_bus, emu_bus = virtual_buses()
    port = PythonCanPort(emu_bus)
    emu = DriveEmulator(sc, port.emit, watchdog_timeout=0.5)
    port.emulator = emu
    rt = RealtimeEmulator(emu, port.pump)
    rt.start()
    cfg = robot_config_for(sc, loop=LoopConfig(duration=0.0), drive=DriveConfig(stale_periods=250))
    print("READY", flush=True)
    rep = run_robot(cfg, io=PythonCanIO(robot_bus), log=lambda m: print(m, flush=True), log_path=sys.argv[1])
    rt.stop()
    print(json.dumps({"result": rep.result, "axes": [a.state.name for a in emu.axes],
                      "torques": [a.input_torque for a in emu.axes]}), flush=True)
    """
)


def _start_run(tmp_path: Path, new_session: bool = False) -> tuple[subprocess.Popen[str], Path]:
    script = tmp_path / "run.py"
    script.write_text(SIGTERM_SCRIPT)
    log = tmp_path / "run.mcap"
    proc = subprocess.Popen(
        [sys.executable, str(script), str(log)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=ROOT,
        start_new_session=new_session,
    )
    assert proc.stdout is not None
    for line in proc.stdout:
        if "CLOSED_LOOP_CONTROL" in line and "left wheel" in line:
            break
    return proc, log


def test_sigterm_ends_the_run_with_the_shutdown_sequence(tmp_path: Path) -> None:
    proc, log_path = _start_run(tmp_path)
    time.sleep(1.0)  # the loop is running
    proc.send_signal(signal.SIGTERM)
    out, err = proc.communicate(timeout=30)
    summary = json.loads(out.strip().splitlines()[-1])
    assert proc.returncode == 0, err
    assert summary["result"] == "stopped"
    assert summary["axes"] == ["IDLE", "IDLE"] and summary["torques"] == [0.0, 0.0]
    # The flight log was finished properly, with the end of the run and the shutdown in it.
    log = load(log_path)
    assert log.finished
    texts = [text for _, _, text in log.events]
    assert "end: stopped" in texts
    assert any(tx.startswith("shutdown: node 1 (left wheel): IDLE") for tx in texts)
    assert log.telemetry["t"][-1] > 0.5


def test_sigkill_of_the_controller_still_leaves_a_readable_log(tmp_path: Path) -> None:
    proc, log_path = _start_run(tmp_path)
    t_start = time.monotonic()
    time.sleep(3.0)
    proc.kill()
    ran = time.monotonic() - t_start
    proc.communicate(timeout=30)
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
    assert logged > ran - 1.0, (logged, ran)


def test_two_processes_over_slcan_on_a_pty(tmp_path: Path) -> None:
    summary_file = tmp_path / "emulator.json"
    args = ("--scenario", "paper-multi", "--slcan-pty", "--watchdog", "0.5", "--summary", str(summary_file))
    with spawned(*args, ready="SLCAN_PTY ") as (_, line):
        cfg = robot_config_for(
            load_scenario("paper-multi"),
            bus=BusConfig(interface="slcan", channel=line.split()[1], bitrate=1_000_000, sleep_after_open=0.0),
            loop=LoopConfig(duration=10.0),
            drive=DriveConfig(stale_periods=250),
        )
        rep = run_robot(cfg, log=lambda m: None)
    assert rep.result == "completed", rep.result
    # Feedback every 5 ms over slcan (see hil.emulator_main) and this VM's stalls: centimetre tracking, from 1.1 m.
    assert rep.tracking_error < 0.03, rep.tracking_error
    summary = json.loads(summary_file.read_text())
    assert [a["state"] for a in summary["axes"]] == ["IDLE", "IDLE"]
    assert summary["commands"][:3] == ["C", "S8", "O"]
    # The true robot is on the figure-eight (it coasts a little after the zero-torque shutdown: no friction).
    tx, ty, _ = summary["true_pose"]
    s = np.linspace(0.0, 2 * np.pi / 0.04, 20000)
    curve_x, curve_y = 2.5 + 7.5 * np.sin(0.08 * s), 5.5 + 7.5 * np.sin(0.04 * s)
    assert np.hypot(curve_x - tx, curve_y - ty).min() < 0.3


def test_sigkill_of_controller_and_writer_loses_about_a_second_at_most(tmp_path: Path) -> None:
    proc, log_path = _start_run(tmp_path, new_session=True)
    t_start = time.monotonic()
    time.sleep(4.0)
    os.killpg(proc.pid, signal.SIGKILL)  # the controller and its writer process together
    ran = time.monotonic() - t_start
    proc.communicate(timeout=30)
    log = load(log_path)
    assert not log.finished
    logged = float(log.telemetry["t"][-1])
    # Chunks close every second: the loss is the chunk in progress plus the writer's polling lag.
    assert ran - logged < 2.0, (ran, logged)  # measured 0.43-0.98 s; the bound leaves room for VM stalls


def _in_process(sc: object, setup: object = None) -> tuple[object, DriveEmulator, object]:
    from hil.emulator import PythonCanPort, RealtimeEmulator
    from hil.hil_run import virtual_buses

    robot_bus, emu_bus = virtual_buses()
    port = PythonCanPort(emu_bus)
    emu = DriveEmulator(sc, port.emit, watchdog_timeout=0.5)  # type: ignore[arg-type]
    port.emulator = emu
    if setup is not None:
        setup(emu)  # type: ignore[operator]
    rt = RealtimeEmulator(emu, port.pump)
    rt.start()
    return robot_bus, emu, rt


def test_run_robot_failure_paths_shut_down_and_finish_the_log(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from wmr_rt.frame_io import PythonCanIO

    sc = load_scenario("paper-single")
    cfg = robot_config_for(
        sc, loop=LoopConfig(duration=5.0), drive=DriveConfig(stale_periods=250, heartbeat_timeout=0.3)
    )

    def silent_left(emu: DriveEmulator) -> None:
        emu.left.silent = True

    bus, emu, rt = _in_process(sc, silent_left)
    with pytest.raises(BringupError, match="node 1"):
        run_robot(cfg, io=PythonCanIO(bus), log=lambda m: None, log_path=tmp_path / "bringup.mcap")
    rt.stop()  # type: ignore[attr-defined]
    assert [a.armed for a in emu.axes] == [False, False]
    log = load(tmp_path / "bringup.mcap")
    assert log.finished and any(k == "fault" and "node 1" in text for _, k, text in log.events)

    calls = [0]
    original = ControlLoop.tick

    def failing_tick(self: ControlLoop, t: float) -> int:
        calls[0] += 1
        if calls[0] > 200:
            raise RuntimeError("injected failure in the loop")
        return original(self, t)

    monkeypatch.setattr(ControlLoop, "tick", failing_tick)
    bus, emu, rt = _in_process(sc)
    with pytest.raises(RuntimeError, match="injected failure"):
        run_robot(cfg, io=PythonCanIO(bus), log=lambda m: None, log_path=tmp_path / "loop.mcap")
    time.sleep(0.1)
    rt.stop()  # type: ignore[attr-defined]
    assert [a.state.name for a in emu.axes] == ["IDLE", "IDLE"]
    assert [a.input_torque for a in emu.axes] == [0.0, 0.0]
    log = load(tmp_path / "loop.mcap")
    assert log.finished
    assert any(k == "fault" and "RuntimeError" in text for _, k, text in log.events)
