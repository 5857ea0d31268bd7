"""Issue 25, items 1-3: motion only within limits from the first packet on, every way the process can end a
controlled stop, and stalls seen wherever in a tick they happen. Each test drives the real thing (frames on a bus,
a real subprocess that gets the signal, the flight log read back) and waits for events, not for time."""

from __future__ import annotations

import math
import os
import time
from pathlib import Path
from typing import Any

import pytest

from hil.rig import LoopbackRig
from hil.scenario import load_scenario
from tests.rt_limits import limits
from wmr_rt import status
from wmr_rt.flightlog.reader.reader import load
from wmr_rt.loop.control_loop import ControlLoop
from wmr_rt.status import Status

ROOT = Path(__file__).resolve().parents[1]


# --- item 3: the gap between consecutive sends, wherever in the tick they fall ----------------------------------


@pytest.mark.parametrize(("stall", "stops"), [(0.040, False), (0.124, True)])
def test_a_stall_after_the_poll_inside_one_tick_is_a_command_gap(stall: float, stops: bool) -> None:
    """The clock jumps by ``stall`` inside tick 100, after its poll (simulated: the bus's poll takes that long).
    The gap between that tick's send and the one before is the stall: above the 50 ms limit the late command is
    not sent, zero torque is, and the stop is ``command_gap`` with the stall's length (before: the gap was read at
    the next tick's start, from the late send, and nothing stopped)."""
    from wmr_rt.loop.scheduler import FixedRateScheduler, LoopResult, SimulatedClock

    rig = LoopbackRig(load_scenario("paper-single"))
    clock = SimulatedClock()
    sched = FixedRateScheduler(rig.h, clock=clock.monotonic, sleep=clock.sleep, max_consecutive_overruns=1000)
    loop = rig.loop
    loop.command_gap = 0.05
    n = [0]
    poll = rig.io.poll
    torques: list[tuple[float, float]] = []

    def stalling_poll(handler: Any) -> int:
        got = poll(handler)
        if n[0] == 100:
            clock.advance(stall)  # the tick stalls after polling, before its step and send
        return got

    rig.io.poll = stalling_poll  # type: ignore[method-assign]
    loop._poll = lambda: stalling_poll(rig.drive.on_frame)  # the tick's delivery (Drive.poller), over it

    def tick(t: float) -> int:
        n[0] += 1
        rig.advance_plant(t)
        rig.publish_feedback()
        st = ControlLoop.tick(loop, t)
        torques.append((rig.right.wheel_torque(), rig.left.wheel_torque()))
        return st

    loop.tick = tick  # type: ignore[method-assign]
    result = loop.run(sched, 200)
    assert all(r != 0.0 and lw != 0.0 for r, lw in torques[10:99])  # it was driving
    if not stops:
        assert result == LoopResult.COMPLETED and loop.status == Status.OK
        assert stall - 1e-9 <= loop.max_command_gap <= stall + rig.h + 1e-9
        return
    assert result == LoopResult.TICK_STATUS and n[0] == 100  # the stalled tick itself
    assert loop.status == Status.COMMAND_GAP == rig.controller.status
    assert stall - 1e-9 <= loop.stop_gap <= stall + rig.h + 1e-9
    assert torques[99] == (0.0, 0.0)  # the stalled tick's frames on the bus: zero torque, not the late command
    assert loop.describe_stop() == (
        f"command_gap: {loop.stop_gap * 1e3:.1f} ms since the last torque command (limit 50.0 ms): the loop stalled"
    )


def test_a_stall_inside_a_real_time_tick_stops_the_robot_before_the_watchdog(tmp_path: Path) -> None:
    """In real time, one tick stalls inside its poll (its frame handler sleeps 1.5x the command-gap limit, under
    the drives' watchdog): that tick's send finds the gap, sends zero torque and stops with ``command_gap`` and the
    gap's length, in the report and the flight log; the drives never tripped their watchdog and end IDLE."""
    from hil.hil_run import run_realtime

    lim = limits("tracking")
    h = 0.001
    stall = 1.5 * lim.tolerance
    stalled = [math.nan]
    armed = [False]

    def on_tick(t: float, loop: ControlLoop) -> None:
        if t >= 0.5 and not armed[0]:
            armed[0] = True
            inner = loop.on_frame

            def slow(node_id: int, cmd_id: int, data: Any, dlc: int) -> int:
                if stalled[0] != stalled[0]:
                    stalled[0] = loop.last_t
                    time.sleep(stall)  # inside the next tick, after it started and checked its gap
                return inner(node_id, cmd_id, data, dlc)

            loop._poll = lambda: loop.io.poll(slow)  # type: ignore[attr-defined] # the tick's delivery, slowed

    log_path = tmp_path / "gap.mcap"
    for _attempt in range(3):  # a stall of the machine's own before the injected one says nothing: run again
        stalled[0] = math.nan
        armed[0] = False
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
        if stalled[0] == stalled[0]:
            break
    note = f"{res.result}: {res.stop_reason}; {lim.describe()}"
    assert stalled[0] == stalled[0], note
    assert res.status == Status.COMMAND_GAP, note
    rep = res.report
    assert rep is not None
    gap_ms = float(rep.stop_reason.split(": ")[1].split(" ms")[0])
    assert stall * 1e3 <= gap_ms < (stall + lim.tolerance) * 1e3, note
    assert all("IDLE" in s and "error 0x0" in s for s in res.axis_states), (res.axis_states, note)
    events = [text for _, _, text in load(log_path).events]
    assert any(e.startswith("safe stop at t = ") and f"command_gap: {gap_ms:.1f} ms" in e for e in events), events


# --- item 1: a live reference moves the robot only within the limits, from the first packet on -------------------


def _pose_scenario(**kw: object) -> Any:
    from dataclasses import replace

    from wmr_rt.config.controller import InitialPose, LiveTrajectoryConfig

    sc = load_scenario("paper-multi")
    traj = LiveTrajectoryConfig(kind="live", mode="pose", port=0, allow_unsigned=True, **kw)  # type: ignore[arg-type]
    return replace(sc, trajectory=traj, initial=InitialPose(x=0.0, y=0.0, phi=0.0))


def test_a_first_pose_packet_far_from_the_robot_is_refused_and_the_robot_stays_at_rest(tmp_path: Path) -> None:
    """Lockstep over CAN, pose mode: the very first packet puts the reference 1,000 m away, then the stream stops.
    It is refused (before: accepted unchecked, the robot drove off at twice max_speed, status 0, "completed"): the
    robot never moves, the run is a controlled stop with status reference_refused and exit status 3, an event at
    the refusal names it, and the drives end IDLE."""
    from hil.hil_run import run_lockstep
    from wmr_rt.path.live_reference import pack

    sc = _pose_scenario(timeout=0.2, max_speed=0.5, max_accel=0.5, max_jump=0.05)

    def on_tick(t: float, emu: object, loop: Any) -> None:
        if round(t * 1000) == 100:
            loop.controller.trajectory.offer(pack(1, 1, (1000.0, 0.0, 0.0, 0.0, 0.0, 0.0)))

    log_path = tmp_path / "far.mcap"
    res = run_lockstep(sc, duration=2.0, on_tick=on_tick, log_path=log_path)
    rep = res.report
    assert rep is not None
    assert res.result == "controlled stop: reference_refused", res.result
    assert rep.status == Status.REFERENCE_REFUSED and rep.exit_code == 3, rep
    assert rep.stop_time == pytest.approx(0.1, abs=0.002)
    c = res.counters
    assert c["reference_packets"] == 1 and c["reference_bad_packets"] == 1 and c["reference_refused_stops"] == 1
    x, y, v = res.sim.col("x"), res.sim.col("y"), res.sim.col("v")
    assert abs(v).max() < 1e-3 and abs(x).max() < 1e-3 and abs(y).max() < 1e-3  # it never drove
    assert all("IDLE" in s for s in res.axis_states), res.axis_states
    log = load(log_path)
    refusals = [(t, text) for t, _, text in log.events if text.startswith("live reference: refused 1 packet")]
    assert len(refusals) == 1 and "1000.000 m" in refusals[0][1] and "max_jump 0.05" in refusals[0][1], refusals
    assert any(text == "end: controlled stop: reference_refused" for _, _, text in log.events)


def test_a_pose_stream_near_the_robot_is_followed_and_its_end_brings_the_robot_to_rest() -> None:
    """The same run with a stream that starts at the robot's P_a (within max_jump) and stops after 1 s: followed
    (status 0, "completed"); after the stream stops the robot comes to rest near where the reference was."""
    from hil.hil_run import run_lockstep
    from wmr_rt.path.live_reference import pack

    sc = _pose_scenario(timeout=0.2, max_speed=0.5, max_accel=0.5, max_jump=0.05)
    seq = [0]

    def on_tick(t: float, emu: object, loop: Any) -> None:
        k = round(t * 1000)
        if k % 20 == 0 and t < 1.0:  # 50 Hz: x_d = 0.1 t, moving at 0.1 m/s along x
            seq[0] += 1
            loop.controller.trajectory.offer(pack(1, seq[0], (0.1 * t, 0.0, 0.1, 0.0, 0.0, 0.0)))

    res = run_lockstep(sc, duration=3.0, on_tick=on_tick)
    assert res.result == "completed" and res.report is not None and res.report.status == Status.OK, res.result
    c = res.counters
    assert c["reference_packets"] == seq[0] == 50 and c["reference_bad_packets"] == 0
    assert c["reference_stale_stops"] == 1
    t, x, v = res.sim.col("t"), res.sim.col("x"), res.sim.col("v")
    assert v[(t > 0.5) & (t < 1.0)].mean() > 0.05  # it drove
    assert abs(v[t > 2.5]).max() < 0.01 and 0.08 < x[-1] < 0.15  # at rest, near where the reference was


def test_a_stream_resuming_far_from_the_robot_is_refused_though_near_the_reference() -> None:
    """The robot's own P_a counts when a stream starts or resumes: a reference at rest at (0, 0), a robot pushed to
    (0.3, 0) (its odometry), a first packet at the reference: refused, a controlled stop, counted; one at the
    robot's P_a would have been beyond the reference's max_jump, so nothing moves until the two agree."""
    from types import SimpleNamespace

    from wmr_rt.path.live_reference import AT_REST, POSE, STOPPING, LiveReference, Refusal, pack

    ref = LiveReference("pose", max_jump=0.05, timeout=0.2)
    ref.start(0.0, 0.0, 0.0, 0.1)
    robot = SimpleNamespace(x=0.3, y=0.0)
    ref.watch(robot)
    out = [0.0] * 6
    ref.offer(pack(POSE, 1, (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)))
    ref.eval_into(0.0, out)
    assert ref.state in (STOPPING, AT_REST) and ref.refused == 1 and ref.refused_stops == 1
    assert ref.first_refused_why == Refusal.ROBOT and ref.first_refused_value == pytest.approx(0.3)
    assert out == [0.0] * 6
    robot.x = 0.01  # the robot back at the reference: a stream resumes
    ref.offer(pack(POSE, 2, (0.0, 0.0, 0.1, 0.0, 0.0, 0.0)))
    ref.eval_into(0.001, out)
    assert ref.refused == 1 and out[2] == 0.1


# --- item 2: every way the process can end is a controlled stop ----------------------------------------------------

CONTROLLER_SIGNALS = [
    "SIGHUP",
    "SIGQUIT",
    "SIGUSR1",
    "SIGUSR2",
    "SIGALRM",
    "SIGVTALRM",
    "SIGPROF",
    "SIGXCPU",
    "SIGXFSZ",
    "SIGABRT",
    "SIGRTMIN",
]


def _children(pid: int) -> list[tuple[int, str]]:
    """(pid, command line) of ``pid``'s child processes, from /proc."""
    found = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
            cmdline = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode()
        except OSError:
            continue
        if int(stat.rsplit(")", 1)[1].split()[1]) == pid:
            found.append((int(entry.name), cmdline))
    return found


def _writer_of(pid: int) -> int:
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        for child, cmdline in _children(pid):
            if "wmr_rt.flightlog.writer" in cmdline:
                return child
        time.sleep(0.01)
    raise AssertionError(f"no flight-log writer under process {pid}")


def _last_commands(log_path: Path) -> dict[int, list[tuple[int, bytes]]]:
    """Each node's commands (cmd id, payload) sent after its last Set_Input_Torque that was not zero."""
    import struct

    log = load(log_path)
    assert log.finished, f"{log_path}: not finished"
    out: dict[int, list[tuple[int, bytes]]] = {0: [], 1: []}
    for f in log.frames:
        if not f.tx or (f.can_id >> 5) not in out:
            continue
        node, cmd = f.can_id >> 5, f.can_id & 0x1F
        if cmd == 0x0E and struct.unpack_from("<f", f.data)[0] != 0.0:
            out[node] = []
        else:
            out[node].append((cmd, bytes(f.data)))
    return out


def _assert_stopped_under_control(log_path: Path, emulator_summary: Path) -> None:
    """The log ends, for each node, with zero torque and then IDLE; the emulated drives are IDLE without error."""
    import json
    import struct

    for node, cmds in _last_commands(log_path).items():
        torques = [struct.unpack_from("<f", d)[0] for c, d in cmds if c == 0x0E]
        states = [struct.unpack_from("<I", d)[0] for c, d in cmds if c == 0x07]
        assert torques and set(torques) == {0.0}, (node, cmds)
        assert states and states[-1] == 1, (node, cmds)  # IDLE last
        last_zero = max(i for i, (c, _) in enumerate(cmds) if c == 0x0E)
        last_idle = max(i for i, (c, _) in enumerate(cmds) if c == 0x07)
        assert last_zero < last_idle, (node, cmds)
    emulator = json.loads(emulator_summary.read_text())
    assert [(a["state"], a["error"]) for a in emulator["axes"]] == [("IDLE", 0), ("IDLE", 0)], emulator


def _start_run(tmp_path: Path, channel: str, stdout: Any = None, stderr: Any = None, duration: str = "0") -> Any:
    """``wmr-rt run`` (until stopped, by default), in a session of its own (a hang-up reaches its process group)."""
    import subprocess
    import sys

    from tests.test_install import _robot_toml

    cfg = tmp_path / "robot.toml"
    cfg.write_text(_robot_toml(channel))
    cmd = [sys.executable, "-m", "wmr_rt.cli", "run", "--config", str(cfg), "--duration", duration]
    cmd += ["--log", str(tmp_path / "run.mcap")]
    return subprocess.Popen(
        cmd,
        cwd=tmp_path,
        stdout=subprocess.PIPE if stdout is None else stdout,
        stderr=subprocess.PIPE if stderr is None else stderr,
        text=True,
        start_new_session=True,
    )


def _emulator(tmp_path: Path, stderr: Any = None) -> Any:
    import subprocess

    from hil.emulator_main import spawned

    lim = limits("functional")
    summary = tmp_path / "emulator.json"
    args = ("--scenario", "paper-multi", "--slcan-pty", "--watchdog", str(lim.watchdog), "--summary", str(summary))
    return spawned(*args, ready="SLCAN_PTY ", stderr=subprocess.PIPE if stderr is None else stderr), summary


def _wait_for(stream: Any, needle: str, count: int = 1) -> list[str]:
    """Lines of ``stream`` up to the ``count``-th holding ``needle`` (an event, not a time)."""
    lines: list[str] = []
    for line in stream:
        lines.append(line)
        if sum(needle in x for x in lines) >= count:
            return lines
    raise AssertionError("".join(lines))


def _wait_for_the_loop(log_path: Path, proc: Any) -> None:
    """Until the log holds the loop's telemetry (past its first chunk): the loop runs, however late it started."""
    while proc.poll() is None and not (log_path.exists() and log_path.stat().st_size > 50_000):
        time.sleep(0.05)


def _signalled_run(run_dir: Path, signum: int) -> tuple[Any, str, str, Path]:
    """One ``wmr-rt run`` against the emulator process, sent ``signum`` once its loop runs: the process, its
    stdout and stderr, and the emulator's summary file. ``run_dir/emulator.err`` holds the emulator's stderr."""
    with open(run_dir / "emulator.err", "w") as emulator_err:
        spawn, summary = _emulator(run_dir, stderr=emulator_err)
        with spawn as (_, line):
            proc = _start_run(run_dir, line.split()[1])
            _wait_for(proc.stderr, "CLOSED_LOOP_CONTROL", 2)
            _wait_for_the_loop(run_dir / "run.mcap", proc)
            os.killpg(proc.pid, signum)
            out, err = proc.communicate(timeout=120)
    return proc, out, err, summary


def _run_note(proc: Any, out: str, err: str, run_dir: Path) -> str:
    """What a failed run said: its exit status, stdout (the stop and its reason, the loop's summary), the end of
    its stderr, the emulator's stderr and summary, and the limits in force."""
    emulator = run_dir / "emulator.json"
    return (
        f"exit status {proc.returncode}\n--- stdout:\n{out}\n--- stderr (end):\n{err[-3000:]}\n"
        f"--- emulator stderr:\n{(run_dir / 'emulator.err').read_text()[-3000:]}\n--- emulator summary: "
        f"{emulator.read_text() if emulator.exists() else 'none (the emulator did not end normally)'}\n"
        f"{limits('functional').describe()}"
    )


def _judge_early_stop(out: str, summary: Path) -> str:
    """:func:`tests.rt_limits.judge` of a run that safe-stopped before its signal: :data:`~tests.rt_limits.STALL_STOP`
    when a stall measured in the run (the loop's longest gap between ticks, the emulator's) explains the stop;
    otherwise (a bus error, a stop no stall explains) an AssertionError naming it."""
    import json
    import re

    from tests.rt_limits import judge

    def number(pattern: str) -> float:
        found = re.search(pattern, out)
        assert found is not None, (pattern, out)
        return float(found.group(1))

    stop = re.search(r"run: safe stop: (\w+)", out)
    assert stop is not None, out
    code = int(status.Status[stop.group(1).upper()])
    peer_gap = json.loads(summary.read_text())["max_gap"] if summary.exists() else 0.0
    return judge(
        limits("functional"),
        code=code,
        reason=stop.group(0),
        period=0.001,
        loop_gap=number(r"longest gap between ticks ([0-9.]+) ms") * 1e-3,
        peer_gap=peer_gap,
        step_median=number(r"step duration \[us\]\s+median\s+([0-9.]+)") * 1e-6,
    )


@pytest.mark.parametrize("name", CONTROLLER_SIGNALS)
def test_every_signal_that_would_end_the_controller_is_a_controlled_stop(tmp_path: Path, name: str) -> None:
    """``wmr-rt run`` against the emulator process over an slcan pty; mid-run its process group gets the signal
    (before: SIGHUP, SIGQUIT, SIGUSR1... killed it with the last torque on the drives and no IDLE). Exit status
    128 + N, the log finished and ending with zero torque and then IDLE for each node, the drives IDLE.

    A run that safe-stopped on its own before the signal did not test it: it runs again (at most
    :data:`~tests.rt_limits.STALL_RETRIES` times, and it says so) only when a stall measured in that run explains
    its stop (:func:`_judge_early_stop`); any other stop, a bus error above all, fails at once with what the
    controller and the emulator said."""
    import signal

    from tests.rt_limits import STALL_RETRIES, outcomes

    signum = int(getattr(signal, name))
    for attempt in range(1 + STALL_RETRIES):
        run_dir = tmp_path / f"run{attempt}"
        run_dir.mkdir()
        proc, out, err, summary = _signalled_run(run_dir, signum)
        note = _run_note(proc, out, err, run_dir)
        if proc.returncode != 3 or "run: safe stop: " not in out:
            break
        try:
            _judge_early_stop(out, summary)
        except AssertionError as exc:
            raise AssertionError(f"the run stopped on its own before {name}: {exc}\n{note}") from None
        print(f"{name}: run {attempt + 1} stopped before the signal, by a measured machine stall: {outcomes()[-1]}")
    else:
        raise AssertionError(f"{name}: {1 + STALL_RETRIES} runs stopped by a measured stall before it\n{note}")
    assert proc.returncode == 128 + signum, note
    assert f"run: stopped by {status.signal_name(signum)}" in out, note
    assert "Traceback" not in err, note
    _assert_stopped_under_control(run_dir / "run.mcap", summary)


def test_a_sigpipe_by_kill_changes_nothing_and_the_run_stops_when_asked(tmp_path: Path) -> None:
    """SIGPIPE stays ignored (a write to a closed pipe fails with EPIPE where it happens): one sent mid-run neither
    kills nor stops the controller; it drives on (its log grows by another chunk) until SIGTERM stops it (143)."""
    import signal

    spawn, summary = _emulator(tmp_path)
    log_path = tmp_path / "run.mcap"
    with spawn as (_, line):
        proc = _start_run(tmp_path, line.split()[1])
        _wait_for(proc.stderr, "CLOSED_LOOP_CONTROL", 2)
        _wait_for_the_loop(log_path, proc)
        os.killpg(proc.pid, signal.SIGPIPE)
        size = log_path.stat().st_size
        while proc.poll() is None and log_path.stat().st_size <= size + 20_000:  # the next chunk: it runs on
            time.sleep(0.05)
        assert proc.poll() is None
        os.killpg(proc.pid, signal.SIGTERM)
        out, err = proc.communicate(timeout=120)
    assert proc.returncode == 143 and "run: stopped by SIGTERM" in out, (proc.returncode, out, err[-2000:])
    _assert_stopped_under_control(log_path, summary)


def test_a_hang_up_during_bring_up_reaching_the_writer_too_leaves_a_finished_log(tmp_path: Path) -> None:
    """SIGHUP to the flight log's writer and then to the controller while bring-up waits (before: the writer died
    and left an empty log, the controller died with no IDLE): exit 129, the writer finished the log, and it holds
    bring-up's frames and the shutdown's zero torque and IDLE for each node."""
    import signal

    spawn, summary = _emulator(tmp_path)
    with spawn as (_, line):
        proc = _start_run(tmp_path, line.split()[1])
        _wait_for(proc.stderr, "bring-up: waiting")
        os.kill(_writer_of(proc.pid), signal.SIGHUP)
        os.killpg(proc.pid, signal.SIGHUP)
        out, err = proc.communicate(timeout=120)
    assert proc.returncode == 129, (proc.returncode, out, err[-2000:])
    assert "Traceback" not in err, err
    log = load(tmp_path / "run.mcap")
    assert log.finished and any(t.startswith("end: stopped by SIGHUP") for _, _, t in log.events), log.events
    cmds = _last_commands(tmp_path / "run.mcap")
    assert all(cmds[n] and cmds[n][-1] == (0x07, b"\x01\x00\x00\x00") for n in (0, 1)), cmds
    emulator_axes = __import__("json").loads(summary.read_text())["axes"]
    assert [a["state"] for a in emulator_axes] == ["IDLE", "IDLE"], emulator_axes


def test_a_closed_stderr_pipe_is_a_controlled_stop_with_its_own_exit_status(tmp_path: Path) -> None:
    """``wmr-rt run 2>&1 | head -1``: the reader of the session's lines goes away after the first (before: exit 0,
    "completed"). The next line cannot be written: the run stops under control, exit status 5, no traceback; the
    log ends with zero torque and IDLE for each node."""
    import subprocess

    spawn, summary = _emulator(tmp_path)
    with spawn as (_, line):
        proc = _start_run(tmp_path, line.split()[1], stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
        assert proc.stdout is not None
        first = proc.stdout.readline()
        proc.stdout.close()  # as `head -1` does
        proc.wait(timeout=120)
    assert first.startswith("bring-up: waiting"), first
    assert proc.returncode == 5, proc.returncode
    log = load(tmp_path / "run.mcap")
    assert any(t.startswith("stop: cannot write the output: [Errno 32]") for _, _, t in log.events), log.events
    cmds = _last_commands(tmp_path / "run.mcap")
    assert all(cmds[n] and cmds[n][-1] == (0x07, b"\x01\x00\x00\x00") for n in (0, 1)), cmds
    axes = __import__("json").loads(summary.read_text())["axes"]
    assert [a["state"] for a in axes] == ["IDLE", "IDLE"], axes


def test_a_full_stdout_is_exit_status_5_in_one_line(tmp_path: Path) -> None:
    """``wmr-rt run --duration 1 > /dev/full`` (before: an OSError traceback): the run completes, its summary
    cannot be written; the robot is at rest already, and the exit status is 5 (never 0, "completed") with one line
    on stderr naming the error."""
    spawn, summary = _emulator(tmp_path)
    with spawn as (_, line), open("/dev/full", "w") as full:
        proc = _start_run(tmp_path, line.split()[1], stdout=full, duration="1")
        _, err = proc.communicate(timeout=120)
    assert "Traceback" not in err, err
    assert err.strip().splitlines()[-1] == (
        "wmr-rt: cannot write the output: [Errno 28] No space left on device; the run ended: completed"
    ), err[-2000:]
    assert proc.returncode == 5, err[-2000:]
    _assert_stopped_under_control(tmp_path / "run.mcap", summary)
