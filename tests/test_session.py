"""The robot session's exit paths and its flight log: a log that cannot be written, a writer that fails mid-run,
signals during bring-up, the loop and shutdown, and damage detected on read."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from hil.emulator import DriveEmulator
from hil.hil_run import run_lockstep
from hil.scenario import load_scenario
from wmr_rt.cli.main import main
from wmr_rt.flightlog.reader.reader import load
from wmr_rt.session import ExitCode, SessionError

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize(
    ("path", "why"),
    [
        ("/dev/full", r"\[Errno 28\] No space left on device"),
        ("/etc/hostname/logs/run.mcap", r"\[Errno 20\] Not a directory"),  # its folder cannot be made
    ],
)
def test_a_log_that_cannot_be_written_refuses_the_start_before_any_frame(path: str, why: str) -> None:
    seen: list[DriveEmulator] = []
    with pytest.raises(SessionError, match=rf"cannot write the flight log {path}: {why}"):
        run_lockstep(load_scenario("line"), duration=1.0, log_path=path, setup=seen.append)
    assert [a.frames_in for a in seen[0].axes] == [0, 0]  # no frame reached a drive
    assert [a.armed for a in seen[0].axes] == [False, False]


def test_run_refuses_an_unwritable_log_in_one_line() -> None:
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "wmr_rt.cli",
            "run",
            "--config",
            str(ROOT / "configs" / "robot.toml"),
            "--log",
            "/dev/full",
        ],
        capture_output=True,
        text=True,
        check=False,
    )
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr == "wmr-rt: cannot write the flight log /dev/full: [Errno 28] No space left on device\n"


FSIZE_SCRIPT = textwrap.dedent(
    """
    import json, os, resource, sys
    from pathlib import Path
    from hil.hil_run import run_lockstep
    from hil.scenario import load_scenario

    def limit_the_writer(t, emu, loop):  # at the first tick: a file-size limit on the writer process only
        if t == 0.0:
            for stat in Path("/proc").glob("[0-9]*/stat"):
                try:
                    pid, ppid = int(stat.parent.name), int(stat.read_text().rsplit(")", 1)[1].split()[1])
                    cmdline = (stat.parent / "cmdline").read_bytes()
                except (OSError, ValueError):
                    continue
                if ppid == os.getpid() and b"wmr_rt.flightlog.writer" in cmdline:
                    size = int(sys.argv[3])
                    resource.prlimit(pid, resource.RLIMIT_FSIZE, (size, size))

    res = run_lockstep(load_scenario("paper-multi"), duration=8.0, log_path=sys.argv[1],
                       on_recorder_failure=sys.argv[2], on_tick=limit_the_writer)
    print(json.dumps({"result": res.result, "status": res.status, "reason": res.stop_reason, "stop": res.stop_time,
                      "failure": res.report.recorder_failure, "ticks": res.counters["ticks"],
                      "axes": res.axis_states}))
    """
)


@pytest.mark.parametrize("reaction", ["stop", "continue"])
def test_a_recorder_failure_mid_run_gets_the_configured_reaction(tmp_path: Path, reaction: str) -> None:
    """A file-size limit fills the log's 'disk' a few seconds in: by default a safe stop recorder_failed that names
    the path and the OS error, the drives zeroed and IDLE; with on_failure = continue the run goes on and says so.
    Either way the file reads back up to the failure."""
    script = tmp_path / "fsize.py"
    script.write_text(FSIZE_SCRIPT)
    log_path = tmp_path / "run.mcap"
    proc = subprocess.run(
        [sys.executable, str(script), str(log_path), reaction, str(2_000_000)],
        capture_output=True,
        text=True,
        cwd=ROOT,
        check=False,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    assert f"{log_path}: [Errno 27] File too large" in out["failure"], out
    assert all("IDLE" in a for a in out["axes"]), out
    if reaction == "stop":
        assert out["result"] == "safe stop: recorder_failed", out
        assert out["reason"] == f"recorder_failed: {out['failure']}"
        assert 0.0 < out["stop"] < 8.0
    else:
        assert out["result"] == "completed", out
        assert out["ticks"] == 8001
    log = load(log_path)  # unfinished, read as far as it got
    assert not log.finished and log.telemetry["t"].size > 100
    assert log.telemetry["t"][-1] < 8.0


# --- signals: one stop path during bring-up, the loop and shutdown ---------------------------------------------

SIGNAL_SCRIPT = textwrap.dedent(
    """
    import json, sys, threading, time
    from hil.emulator import DriveEmulator, PythonCanPort, RealtimeEmulator
    from hil.hil_run import robot_config_for, virtual_buses
    from hil.scenario import load_scenario
    from wmr_rt.drive.bringup import Timeouts
    from wmr_rt.drive.frame_io import PythonCanIO
    from wmr_rt.config.robot import DriveConfig, LoopConfig
    from wmr_rt.session import Harness, RobotSession, ExitCode

    log_path, phase = sys.argv[1], sys.argv[2]
    sc = load_scenario("paper-single")
    robot_bus, emu_bus = virtual_buses()
    port = PythonCanPort(emu_bus)
    emu = DriveEmulator(sc, port.emit, watchdog_timeout=5.0)
    port.emulator = emu
    if phase == "bring-up":
        emu.left.silent = True  # bring-up waits for its heartbeat: the signal comes meanwhile
    rt = RealtimeEmulator(emu, port.pump)
    rt.start()
    drive = DriveConfig(watchdog_timeout=5.0, stale_periods=2000, heartbeat_timeout=30.0, closed_loop_timeout=30.0)
    loop = LoopConfig(duration=0.0, max_consecutive_overruns=2000, command_gap=2.0)
    cfg = robot_config_for(sc, loop=loop, drive=drive)
    timeouts = Timeouts(heartbeat=30.0, closed_loop=30.0, shutdown=3.0 if phase == "shutdown" else 0.3)

    def echo(msg):
        print(msg, flush=True)

    session = RobotSession(cfg, Harness(io=PythonCanIO(robot_bus), timeouts=timeouts), log=echo, log_path=log_path)
    if phase == "shutdown":  # the left drive falls silent once shutdown starts: it waits its 3 s for IDLE

        def silence():
            while session.phase not in ("shutdown", "done"):
                time.sleep(0.001)
            emu.left.silent = True

        threading.Thread(target=silence, daemon=True).start()
    try:
        rep = session.execute()
    except Exception as exc:
        rep = session.report
    rt.stop()
    print("REPORT " + json.dumps({"result": rep.result, "exit": rep.exit_code, "signal": rep.signal,
                                  "axes": [a.state.name for a in emu.axes],
                                  "torques": [a.input_torque for a in emu.axes]}), flush=True)
    """
)


def _wait_for_the_loop(log_path: Path) -> None:
    """Until the log holds the loop's telemetry (it grows past its header, ~20 kB, at its first chunk): the loop
    runs then, however late the machine scheduled it."""
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and not (log_path.exists() and log_path.stat().st_size > 50_000):
        time.sleep(0.05)


def _signalled_run(tmp_path: Path, phase: str, signum: int) -> tuple[dict[str, object], Path, str]:
    script = tmp_path / "run.py"
    script.write_text(SIGNAL_SCRIPT)
    log_path = tmp_path / "run.mcap"
    proc = subprocess.Popen(
        [sys.executable, str(script), str(log_path), phase],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=ROOT,
    )
    assert proc.stdout is not None
    wait_for = {"bring-up": "bring-up: waiting", "loop": "CLOSED_LOOP_CONTROL", "shutdown": "counters: "}[phase]
    lines: list[str] = []
    for line in proc.stdout:
        lines.append(line)
        if wait_for in line and (phase != "loop" or sum("CLOSED_LOOP_CONTROL" in x for x in lines) == 2):
            break
        if phase == "shutdown" and "CLOSED_LOOP_CONTROL" in line and sum("CLOSED_LOOP" in x for x in lines) == 2:
            _wait_for_the_loop(log_path)
            proc.send_signal(signal.SIGTERM)  # ends the loop: shutdown starts, and waits for IDLE
    if phase == "loop":
        _wait_for_the_loop(log_path)
    else:
        time.sleep(0.3)
    proc.send_signal(signum)
    out, err = proc.communicate(timeout=60)
    report = next(json.loads(x[len("REPORT ") :]) for x in (lines + out.splitlines()) if x.startswith("REPORT "))
    return report, log_path, err


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM])
@pytest.mark.parametrize("phase", ["bring-up", "loop"])
def test_a_signal_stops_the_session_and_the_log_is_finished(tmp_path: Path, phase: str, signum: int) -> None:
    report, log_path, err = _signalled_run(tmp_path, phase, signum)
    name = signal.Signals(signum).name
    assert report["signal"] == signum and report["exit"] == 128 + signum, (report, err)
    if phase == "bring-up":
        assert report["result"] == f"stopped by {name} during bring-up", report
    else:
        assert report["result"] == f"stopped by {name}", report
    assert report["axes"] == ["IDLE", "IDLE"] and report["torques"] == [0.0, 0.0], report
    log = load(log_path)
    assert log.finished
    texts = [text for _, _, text in log.events]
    assert f"end: {report['result']}" in texts
    sent = [f for f in log.frames if f.tx]
    assert sent and sent[-1].can_id & 0x1F in (0x07, 0x0E)  # shutdown's frames are the log's last


def test_a_signal_during_shutdown_does_not_cut_it_short(tmp_path: Path) -> None:
    report, log_path, err = _signalled_run(tmp_path, "shutdown", signal.SIGINT)
    assert report["signal"] == signal.SIGTERM, (report, err)  # the first signal ended the loop; the second is noted
    assert report["result"] == "stopped by SIGTERM", report
    log = load(log_path)
    assert log.finished
    assert any(text.startswith("shutdown: ") for _, _, text in log.events)


# --- damage detected on read --------------------------------------------------------------------------------


def test_a_flipped_bit_in_one_chunk_is_reported_and_skipped(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """A finished log of many chunks, one bit flipped inside one chunk's compressed data: that chunk is reported
    with the time range it covered and skipped; every other chunk is read; the exit status says damaged."""
    from mcap.reader import make_reader

    path = tmp_path / "run.mcap"
    from hil.simulator import simulate

    simulate(load_scenario("paper-multi"), duration=12.0, log_path=path)
    clean = load(path)
    with path.open("rb") as fh:
        summary = make_reader(fh).get_summary()
    assert summary is not None
    chunks = sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)
    assert len(chunks) >= 3
    victim = chunks[len(chunks) // 2]
    raw = bytearray(path.read_bytes())
    # Inside the chunk's records, well past its header (opcode, length, times, sizes, crc, compression string).
    raw[victim.chunk_start_offset + 200 + victim.chunk_length // 2] ^= 0x10
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(raw))
    log = load(bad)
    assert len(log.damaged) == 1
    start, end, _why = log.damaged[0]
    assert start == pytest.approx(victim.message_start_time * 1e-9) and end == pytest.approx(
        victim.message_end_time * 1e-9
    )
    lost = clean.telemetry["t"].size - log.telemetry["t"].size
    assert 0 < lost < clean.telemetry["t"].size // 2  # the other chunks were read
    assert main(["log", "info", str(bad)]) == 3
    err = capsys.readouterr().err
    assert "damaged: " in err and "was skipped" in err
    assert main(["log", "info", str(path)]) == 0


def test_nothing_named_is_left_in_dev_shm(tmp_path: Path) -> None:
    from tests.rt_limits import project_shm

    before = project_shm()  # the names the run's processes could make, not the machine's other processes'
    run_lockstep(load_scenario("line"), duration=0.5, log_path=tmp_path / "a.mcap")
    assert project_shm() <= before
    assert ExitCode.SAFE_STOP.value == 3


def test_sigterm_to_the_real_time_demo_finishes_its_log(tmp_path: Path) -> None:
    """The demo runs the robot's session too: SIGTERM mid-run ends it cooperatively (exit 143), the log finished."""
    log_path = tmp_path / "demo.mcap"
    proc = subprocess.Popen(
        [sys.executable, "-m", "wmr_rt.cli", "demo", "--realtime", "--duration", "30", "--log", str(log_path)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=ROOT,
    )
    _wait_for_the_loop(log_path)
    proc.send_signal(signal.SIGTERM)
    out, err = proc.communicate(timeout=60)
    log = load(log_path)
    assert log.finished
    if proc.returncode == ExitCode.SAFE_STOP:  # a stall stopped it before the signal: judged on what the demo printed
        from tests.rt_limits import judge_printed, limits

        judge_printed(limits("tracking"), out, err)  # the demo profile's 250 ms is the tracking floor
        return
    assert proc.returncode == 128 + signal.SIGTERM, (out, err)
    assert any(text == "end: stopped by SIGTERM" for _, _, text in log.events)


LOCKSTEP_SIGNAL_SCRIPT = textwrap.dedent(
    """
    import json, sys
    from hil.hil_run import run_lockstep
    from hil.scenario import load_scenario

    def started(t, emu, loop):  # the event the test waits for: the loop has run 1 s of simulated time
        if loop.ticks == 1000:
            print(f"LOOP {t!r}", flush=True)

    res = run_lockstep(load_scenario("paper-multi"), duration=600.0, log_path=sys.argv[1], on_tick=started)
    print("REPORT " + json.dumps({"result": res.result, "exit": res.report.exit_code,
                                  "axes": res.axis_states}), flush=True)
    """
)


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM])
def test_a_signal_stops_a_lockstep_session_too(tmp_path: Path, signum: int) -> None:
    """The HIL in simulated time runs the same session: a signal mid-run ends it the same way (shutdown, log)."""
    script = tmp_path / "lockstep.py"
    script.write_text(LOCKSTEP_SIGNAL_SCRIPT)
    log_path = tmp_path / "lockstep.mcap"
    proc = subprocess.Popen(
        [sys.executable, str(script), str(log_path)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=ROOT,
    )
    assert proc.stdout is not None
    line = proc.stdout.readline().split()  # mid-run: after 1000 ticks (the line), long before its 600 s
    assert line[0] == "LOOP" and float(line[1]) == pytest.approx(0.999), line
    proc.send_signal(signum)
    out, err = proc.communicate(timeout=120)
    report = json.loads(next(x for x in out.splitlines() if x.startswith("REPORT "))[len("REPORT ") :])
    name = signal.Signals(signum).name
    assert report["result"] == f"stopped by {name}" and report["exit"] == 128 + signum, (report, err)
    assert all("IDLE" in a for a in report["axes"]), report
    log = load(log_path)
    assert log.finished
    assert f"end: stopped by {name}" in [text for _, _, text in log.events]
    sent = [f for f in log.frames if f.tx]
    assert sent[-1].can_id & 0x1F in (0x07, 0x0E)  # shutdown's frames are the log's last
    assert float(line[1]) <= log.telemetry["t"][-1] < 600.0
