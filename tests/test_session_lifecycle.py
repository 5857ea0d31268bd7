"""The session's shape: its phases in their declared order, the ``with`` block that stops the drives however it ends,
the drive I/O built from the configuration, the trajectories' session hooks, and FrameIO as a context manager."""

from __future__ import annotations

import socket
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import can
import pytest

from hil.emulator import DriveEmulator, PythonCanPort, RealtimeEmulator
from hil.hil_run import PACE_TICKS, _Recorder, robot_config_for, virtual_buses
from hil.loopback_io import LoopbackIO
from hil.rig import LoopbackRig
from hil.scenario import load_scenario
from wmr_rt.config.controller import CircleConfig, LiveTrajectoryConfig
from wmr_rt.config.robot import DriveConfig, LoopConfig, RobotConfig
from wmr_rt.config.trajectory import make_trajectory
from wmr_rt.drive.bringup import Timeouts
from wmr_rt.drive.frame_io import PythonCanIO
from wmr_rt.drive.odrive_can import Version
from wmr_rt.drive.wheels import DriveIO
from wmr_rt.path.live_reference import LiveReference
from wmr_rt.session import TRANSITIONS, ExitCode, Harness, Phase, RobotSession, SessionError


class _Rig:
    """A robot session against emulated drives on their own thread (virtual buses), lenient enough for a loaded
    machine: no timeout of bring-up or the loop is reached by a slow scheduler."""

    def __init__(self, cfg: RobotConfig | None = None) -> None:
        sc = load_scenario("paper-single")
        self.robot_bus, emu_bus = virtual_buses()
        self.emu_bus = emu_bus
        port = PythonCanPort(emu_bus)
        self.emu = DriveEmulator(sc, port.emit, watchdog_timeout=5.0)
        port.emulator = self.emu
        self.rt = RealtimeEmulator(self.emu, port.pump)
        drive = DriveConfig(watchdog_timeout=5.0, stale_periods=2000, heartbeat_timeout=30.0, closed_loop_timeout=30.0)
        loop = LoopConfig(duration=0.02, max_consecutive_overruns=100000, command_gap=4.0)
        self.cfg = cfg or robot_config_for(sc, loop=loop, drive=drive)
        self.io = PythonCanIO(self.robot_bus)
        timeouts = Timeouts(heartbeat=30.0, closed_loop=30.0, shutdown=3.0)
        self.lines: list[str] = []
        self.session = RobotSession(
            self.cfg, Harness(io=self.io, timeouts=timeouts, signals=False), log=self.lines.append
        )


@pytest.fixture
def rig() -> Iterator[_Rig]:
    r = _Rig()
    r.rt.start()
    try:
        yield r
    finally:
        r.rt.stop()
        r.io.close()
        r.robot_bus.shutdown()
        r.emu_bus.shutdown()


def _reachable(start: Phase) -> set[Phase]:
    seen = {start}
    todo = [start]
    while todo:
        for nxt in TRANSITIONS[todo.pop()]:
            if nxt not in seen:
                seen.add(nxt)
                todo.append(nxt)
    return seen


def test_the_declared_transitions_reach_done_from_every_phase_and_never_go_back() -> None:
    """Every phase is reached from NEW and reaches DONE; no phase returns to an earlier one; the loop always ends in
    STOPPING; the values are the words the messages use."""
    order = list(Phase)
    assert _reachable(Phase.NEW) == set(Phase)
    for p in Phase:
        assert Phase.DONE in _reachable(p), p
        assert all(order.index(q) > order.index(p) for q in TRANSITIONS[p]), p
    assert TRANSITIONS[Phase.DONE] == frozenset()
    assert TRANSITIONS[Phase.LOOP] == frozenset({Phase.STOPPING})
    assert str(Phase.BRINGUP) == "bring-up" and f"{Phase.BRINGUP}" == "bring-up"


def test_the_lifecycle_goes_through_its_phases_and_refuses_another_order(rig: _Rig) -> None:
    s = rig.session
    with pytest.raises(RuntimeError, match="activate\\(\\) needs a configured session, not one in phase new"):
        s.activate()
    with pytest.raises(RuntimeError, match="run\\(\\) needs an active session, not one in phase new"):
        s.run()
    assert s.phase is Phase.NEW and (s.bus, s.drive, s.loop) == (None, None, None)
    phases: list[Phase] = []
    with s:
        s.configure()
        phases.append(s.phase)
        assert s.bus is not None and s.drive is not None and s.loop is not None and s.scheduler is not None
        assert rig.emu.axes[0].frames_in == 0  # configured: nothing sent
        s.activate()
        phases.append(s.phase)
        with pytest.raises(RuntimeError, match="phase active"):
            s.activate()
        s.run()
        phases.append(s.phase)
    phases.append(s.phase)
    assert phases == [Phase.CONFIGURED, Phase.ACTIVE, Phase.STOPPING, Phase.DONE]
    rep = s.report
    assert rep is not None and rep.loop is not None and rep.loop.ticks > 0
    assert [a.state.name for a in rig.emu.axes] == ["IDLE", "IDLE"]
    assert rep.shutdown == ["node 0 (right wheel): IDLE", "node 1 (left wheel): IDLE"]
    with pytest.raises(RuntimeError, match="cannot go from done to shutdown"):
        s.deactivate()


def test_leaving_the_with_block_on_an_exception_stops_the_drives(rig: _Rig) -> None:
    """An exception with the drives in closed loop: the block's exit sends zero torque and IDLE, notes the fault,
    and the exception goes on up."""
    s = rig.session
    with pytest.raises(ZeroDivisionError), s:
        s.configure()
        s.activate()
        assert [a.state.name for a in rig.emu.axes] == ["CLOSED_LOOP_CONTROL", "CLOSED_LOOP_CONTROL"]
        _ = 1 / 0
    assert s.phase is Phase.DONE
    assert [a.state.name for a in rig.emu.axes] == ["IDLE", "IDLE"]
    assert [a.input_torque for a in rig.emu.axes] == [0.0, 0.0]
    rep = s.report
    assert rep is not None and rep.exit_code == ExitCode.ERROR
    assert rep.result == "bring-up failed, then ZeroDivisionError: division by zero"
    assert rep.shutdown == ["node 0 (right wheel): IDLE", "node 1 (left wheel): IDLE"]
    assert not any(line.startswith("end: ") for line in rig.lines)  # quiet: the caller reports the exception


def test_a_refused_start_leaves_the_with_block_without_a_frame(tmp_path: Path) -> None:
    """A live reference whose port is taken: the start is refused at configure (before the bus), nothing sent."""
    taken = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    taken.bind(("127.0.0.1", 0))
    port = taken.getsockname()[1]
    try:
        r = _Rig()
        traj = LiveTrajectoryConfig(kind="live", port=port, allow_unsigned=True)
        r.session = RobotSession(replace(r.cfg, trajectory=traj), Harness(io=r.io, signals=False), log=r.lines.append)
        s = r.session
        with pytest.raises(SessionError, match=f"cannot listen for the live reference on udp 127.0.0.1:{port}: "), s:
            s.configure()
        assert s.phase is Phase.DONE and s.bus is None
        assert s.report is not None and s.report.exit_code == ExitCode.REFUSED and s.report.shutdown == []
        assert [a.frames_in for a in r.emu.axes] == [0, 0]
    finally:
        taken.close()
        r.io.close()
        r.robot_bus.shutdown()
        r.emu_bus.shutdown()


@pytest.mark.parametrize(
    ("protocol", "kind", "torque_reports", "version"),
    [
        ("0.6", "adaptive", True, Version.V0_6),
        ("0.5", "adaptive", False, Version.V0_5),
        ("0.5", "velocity", False, Version.V0_5),
    ],
)
def test_the_drive_io_is_built_from_the_config(
    protocol: str, kind: str, torque_reports: bool, version: Version
) -> None:
    sc = load_scenario("paper-single")
    cfg = robot_config_for(sc, drive=DriveConfig(watchdog_timeout=0.1, protocol=protocol))
    cfg = replace(cfg, controller=replace(cfg.controller, kind=kind))
    io = LoopbackIO()
    drive = DriveIO.from_config(io, cfg)
    assert drive.io is io
    assert drive.torque_reports is torque_reports
    assert drive.protocol.version is version
    assert drive.velocity_mode is (kind == "velocity")
    assert drive.velocity is (cfg.controller.velocity if kind == "velocity" else None)
    assert (drive.right.node_id, drive.left.node_id) == (cfg.wheels.right.node_id, cfg.wheels.left.node_id)
    cmd = 0x0D if kind == "velocity" else 0x0E  # Set_Input_Vel, Set_Input_Torque
    assert drive.right.slot.cmd_id == cmd and drive.left.slot.cmd_id == cmd


def test_a_closed_form_trajectory_has_nothing_to_open_start_or_report() -> None:
    traj = make_trajectory(CircleConfig(kind="circle", x_c=0.0, y_c=0.0, radius=1.0, omega=0.5))
    assert traj.open() == ""
    traj.start(0.0, 0.0, 0.0, 0.1, object())
    assert traj.own_threads() == [] and traj.counters() == {} and traj.warnings() == []
    assert traj.refusal() is None
    traj.close()


def test_the_live_reference_opens_starts_and_reports_through_its_hooks() -> None:
    ref = LiveReference("pose", max_jump=0.05, host="127.0.0.1", port=0)
    try:
        line = ref.open()
        assert line.startswith("live reference: listening on udp 127.0.0.1:")
        assert line.endswith(" for unsigned pose packets (docs/live.md)")
        assert int(line.split(":")[2].split()[0]) > 0  # the port bound
        assert [name for name, _ in ref.own_threads()] == ["wmr-rt-live-reference"]

        class Odo:
            x, y = 1.0, 2.0

        ref.start(1.0, 2.0, 0.5, 0.1, Odo())
        out = [0.0] * 6
        ref.eval_into(0.0, out)
        assert out == [1.0, 2.0, 0.0, 0.0, 0.0, 0.0]  # at rest at P_a
        assert ref.refusal() is None
        ref.refused = 2.0
        ref.first_refused_t = 1.25
        t, msg = ref.refusal() or (0.0, "")
        assert t == 1.25
        assert msg.startswith("live reference: refused 2 packet(s) beyond the limits, the first at t = 1.250 s: ")
    finally:
        ref.close()


class _PacedRecorder:
    """The parts of a FlightRecorder the harness's tick uses; counts the waits for space."""

    def __init__(self) -> None:
        self.waits: list[int] = []
        self.ticks = 0

    def feed_truth(self, *args: Any) -> None:
        pass

    def send_truth(self) -> None:
        pass

    def wait_for_space(self) -> None:
        self.waits.append(self.ticks)


@pytest.mark.parametrize(("pace", "waits"), [(PACE_TICKS, [64, 128, 192]), (0, [])])
def test_the_harness_paces_the_flight_recorder_every_pace_ticks(pace: int, waits: list[int]) -> None:
    """Simulated time outruns the writer: the lockstep harness's tick waits for its rings every PACE_TICKS ticks
    (the real-time harness never does)."""
    assert PACE_TICKS == 64
    rig = LoopbackRig(load_scenario("line"))
    recorder = _PacedRecorder()
    session = SimpleNamespace(recorder=recorder, harness=SimpleNamespace(clock=lambda: 0.0), t0=0.0, loop_start=0.0)
    rec = _Recorder(250, rig.plant, None, pace=pace)
    rec.session = session  # type: ignore[assignment]
    for i in range(200):
        recorder.ticks = i + 1
        rec.tick(i * 1e-3, rig.loop)
    assert recorder.waits == waits
    assert rec.written == 200


def test_a_frame_io_closes_its_bus_when_its_with_block_ends() -> None:
    bus = can.Bus(interface="virtual", channel="wmr-rt-with")
    with PythonCanIO(bus, own=True) as io:
        assert io.bus is bus and not bus._is_shutdown
    assert bus._is_shutdown
    other = can.Bus(interface="virtual", channel="wmr-rt-with")
    with pytest.raises(KeyError), PythonCanIO(other, own=True):
        raise KeyError("x")
    assert other._is_shutdown
    borrowed = can.Bus(interface="virtual", channel="wmr-rt-with")
    try:
        with PythonCanIO(borrowed):  # not its own: left open
            pass
        assert not borrowed._is_shutdown
    finally:
        borrowed.shutdown()
