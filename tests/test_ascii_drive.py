"""The ODrive ASCII family behind the drive interface (issue 29 items 1 and 3, D88): the bytes of its lines, its
replies' parsing and faults over a socket pair, the line load check, and the paper scenario in closed loop over a
pty served by the emulated board (hil.ascii_rig), with a garbled line and a silent board stopping the robot."""

from __future__ import annotations

import math
import socket
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path
from typing import Any

import pytest

from firmware_model.ascii_board import AsciiBoard
from hil.ascii_rig import ascii_config, run_ascii_lockstep
from hil.hil_run import robot_config_for, run_lockstep
from hil.loopback_io import LoopbackIO
from hil.scenario import load_scenario
from wmr_rt.cli.main import main
from wmr_rt.config.controller import WheelConfig
from wmr_rt.config.loader import ConfigError
from wmr_rt.drive import odrive_ascii as oa
from wmr_rt.drive.ascii_drive import AsciiDrive, SerialLink
from wmr_rt.drive.bringup import BringupError
from wmr_rt.drive.family import ascii_line_load, ascii_worst_tick, check_drive, make_drive
from wmr_rt.drive.interface import Drive
from wmr_rt.drive.wheels import DriveIO
from wmr_rt.flightlog.reader.reader import load
from wmr_rt.session import ExitCode
from wmr_rt.status import Status

RIGHT = WheelConfig(node_id=0, direction=1, torque_limit=2.0, gear_ratio=1.0)
LEFT = WheelConfig(node_id=1, direction=-1, torque_limit=2.0, gear_ratio=1.0)


@pytest.fixture
def pair() -> Iterator[tuple[AsciiDrive, socket.socket]]:
    """An AsciiDrive on one end of a socket pair; the test is the board on the other."""
    robot, board = socket.socketpair()
    board.setblocking(False)
    drive = AsciiDrive(SerialLink(robot.fileno(), "serial:test"), RIGHT, LEFT)
    try:
        yield drive, board
    finally:
        drive.io.close()
        robot.close()
        board.close()


def _sent(board: socket.socket) -> bytes:
    try:
        return board.recv(4096)
    except BlockingIOError:
        return b""


def test_both_families_are_drives_and_the_config_chooses() -> None:
    sc = load_scenario("paper-single")
    can = make_drive(LoopbackIO(), robot_config_for(sc))
    assert isinstance(can, DriveIO) and isinstance(can, Drive) and can.family == "cansimple"
    robot, board = socket.socketpair()
    try:
        link = SerialLink(robot.fileno(), "serial:x")
        drive = make_drive(link, ascii_config(sc, "/dev/ttyUSB0", 1.0))
        assert isinstance(drive, AsciiDrive) and drive.family == "ascii" and drive.io is link
    finally:
        robot.close()
        board.close()


def test_the_command_lines_are_fixed_width_with_their_checksum(pair: tuple[AsciiDrive, socket.socket]) -> None:
    drive, board = pair
    drive.encode(1.5, 0.123456)  # left: direction -1 -> -0.1235 at the motor (rounded to 1e-4)
    assert drive.send() == 0
    body_r, body_l = b"c 0 +001.5000", b"c 1 -000.1235"
    want = b"%s*%03d\n%s*%03d\n" % (body_r, oa.checksum(body_r), body_l, oa.checksum(body_l))
    want += b"f 0*118\nf 1*119\n"  # the requests, checksummed: 'f'^' '^'0' = 118
    assert _sent(board) == want
    assert (drive.right.applied, drive.left.motor_torque, drive.left.applied) == (1.5, -0.1235, 0.1235)
    drive.encode(9.0, math.nan)  # beyond the limit: clamped; NaN: 0 N m
    drive.send()  # the requests are still unanswered: commands only
    assert _sent(board) == b"c 0 +002.0000*%03d\nc 1 +000.0000*%03d\n" % (
        oa.checksum(b"c 0 +002.0000"),
        oa.checksum(b"c 1 +000.0000"),
    )
    assert drive.right.saturated and drive.left.nonfinite_commands == 1.0 and drive.unanswered == 1.0
    # The board's parser reads the fixed-width numbers as the values (the emulated board's float())
    assert float(b"+002.0000") == 2.0 and float(b"-000.1235") == -0.1235


def test_velocity_lines_carry_a_zero_feed_forward() -> None:
    robot, board = socket.socketpair()
    vel = load_scenario("paper-velocity").controller.velocity
    drive = AsciiDrive(SerialLink(robot.fileno(), "serial:v"), RIGHT, LEFT, velocity=vel)
    try:
        drive.encode_velocity(2.0 * math.pi, 0.0)  # 1 turn/s at the right motor
        drive.send()
        body = b"v 0 +001.0000 +000.0000"
        assert board.recv(4096).startswith(b"%s*%03d\n" % (body, oa.checksum(body)))
        assert drive.right.motor_vel == 1.0 and drive.right.applied_vel == pytest.approx(2.0 * math.pi)
    finally:
        robot.close()
        board.close()


def test_hybrid_v_lines_carry_the_feed_forward_mapped_and_clamped_as_cansimple() -> None:
    """``kind = "hybrid"``: the ``v`` line's second number is the wheel torque feed-forward at the motor
    (``direction * tau / gear_ratio``), bounded by the torque limit (clamped: ``saturated``; non-finite: 0,
    counted), fixed-width with the checksum of both numbers; the same figures as CAN Simple's Set_Input_Vel."""
    robot, board = socket.socketpair()
    vel = load_scenario("paper-hybrid").controller.velocity
    drive = AsciiDrive(SerialLink(robot.fileno(), "serial:h"), RIGHT, LEFT, velocity=vel)
    can = DriveIO(LoopbackIO(), RIGHT, LEFT, velocity=vel)
    try:
        # right 1 turn/s with 0.25 N m; left (direction -1) -0.5 turn/s... at the motor +0.5, 3 N m -> -2 (clamped)
        for d in (drive, can):
            d.encode_velocity(2.0 * math.pi, -math.pi, 0.25, 3.0)
        assert drive.send() == 0
        assert board.recv(4096) == b"v 0 +001.0000 +000.2500*096\nv 1 +000.5000 -002.0000*102\nf 0*118\nf 1*119\n"
        for a, c in ((drive.right, can.right), (drive.left, can.left)):
            assert (a.motor_vel, a.motor_ff, a.applied_ff, a.saturated) == (
                c.motor_vel,
                c.motor_ff,
                c.applied_ff,
                c.saturated,
            )
        assert (drive.right.saturated, drive.left.saturated, drive.left.applied_ff) == (False, True, 2.0)
        drive.encode_velocity(0.0, 0.0, math.nan, -0.123456)  # NaN: 0 N m, counted; left: +0.1235 (1e-4)
        drive.send()
        assert board.recv(4096).startswith(b"v 0 +000.0000 +000.0000*102\nv 1 +000.0000 +000.1235*098\n")
        assert (drive.right.nonfinite_commands, drive.left.motor_ff, drive.left.applied_ff) == (1.0, 0.1235, -0.1235)
    finally:
        robot.close()
        board.close()


def test_the_drives_torques_are_estimated_as_cansimple_0_5_estimates_them() -> None:
    """The board reports no torque in velocity mode: ``estimate_drive_torques`` is DriveIO's PI model (D88), the
    feed-forward plus ``vel_gain`` times the speed error plus the integrator, clamped to the torque limit."""
    robot, board = socket.socketpair()
    vel = load_scenario("paper-hybrid").controller.velocity
    drive = AsciiDrive(SerialLink(robot.fileno(), "serial:e"), RIGHT, LEFT, velocity=vel)
    can = DriveIO(LoopbackIO(), RIGHT, LEFT, velocity=vel)  # 0.6 profile, no torque_reports: the estimate
    try:
        for d in (drive, can):
            d.encode_velocity(2.0 * math.pi, 0.0, 0.25, 0.0)  # right: 1 turn/s, 0.25 N m
            d.right.speed = 0.99 * 2.0 * math.pi  # 0.01 turn/s behind
            d.estimate_drive_torques(0.001)
            d.estimate_drive_torques(0.001)
        want = 0.25 + vel.vel_gain * 0.01 + vel.vel_integrator_gain * 0.001 * 0.01  # one integrator step in
        assert drive.right.torque_target == pytest.approx(want) and drive.left.torque_target == 0.0
        assert (drive.right.torque_target, drive.right.est_integrator) == (
            can.right.torque_target,
            can.right.est_integrator,
        )
        drive.right.speed = 0.0  # 1 turn/s behind: vel_gain alone is beyond the 2 N m limit, the integrator holds
        held = drive.right.est_integrator
        drive.estimate_drive_torques(0.001)
        assert (drive.right.torque_target, drive.right.est_integrator) == (2.0, held)
    finally:
        robot.close()
        board.close()


def _reply(body: bytes) -> bytes:
    return b"%s*%d\r\n" % (body, oa.checksum(body))


def test_feedback_replies_are_matched_in_order_and_parsed(pair: tuple[AsciiDrive, socket.socket]) -> None:
    drive, board = pair
    drive.zero()
    _sent(board)
    poll = drive.poller()
    board.send(_reply(b"1.500000 -0.250000")[:9])  # a part line: nothing yet
    assert poll() == 0 and drive.right.received == 0.0
    board.send(_reply(b"1.500000 -0.250000")[9:] + _reply(b"-12.000001 3.000000"))
    assert poll() == 2
    r, lw = drive.right, drive.left
    assert (r.angle, r.speed) == (2 * math.pi * 1.5, 2 * math.pi * -0.25)
    assert lw.angle == pytest.approx(-2 * math.pi * -12.000001, rel=1e-15) and lw.speed == -2 * math.pi * 3.0
    assert r.age == 0.0 and not r.fault and drive.garbled == 0.0
    # every STATE_EVERY-th request is the axes' state; half-way, their error word
    for _ in range(23):  # requests 2..24: feedback
        drive.send()
        _sent(board)
        board.send(_reply(b"0.000000 0.000000") * 2)
        poll()
    drive.send()  # request 25: the error words
    assert _sent(board).endswith(
        b"r axis0.error*%03d\nr axis1.error*%03d\n" % (oa.checksum(b"r axis0.error"), oa.checksum(b"r axis1.error"))
    )
    r.axis_state = lw.axis_state = 8  # CLOSED_LOOP_CONTROL, as bring-up confirmed it
    board.send(_reply(b"0") + _reply(b"32"))  # the left axis reports an error word
    poll()
    assert not r.fault and lw.fault and lw.axis_error


@pytest.mark.parametrize(
    "line",
    [
        _reply(b"1.5x0000 0.000000"),  # a garbled digit
        b"1.500000 0.000000*99\r\n",  # a wrong checksum
        b"1.500000 0.000000\r\n",  # none
        _reply(b"invalid motor 3"),  # an error reply
        _reply(b"1.500000"),  # one number
    ],
)
def test_a_garbled_reply_faults_both_wheels(pair: tuple[AsciiDrive, socket.socket], line: bytes) -> None:
    drive, board = pair
    drive.zero()
    board.send(line)
    drive.poll()
    assert drive.garbled == 1.0 and drive.right.fault and drive.left.fault
    shown = line.rstrip(b"\n")
    assert drive.io.last_error == f"serial:test: garbled reply {shown!r}: the reply order is lost"
    assert drive.right.received == 0.0


def test_a_reply_nothing_asked_for_is_garbled(pair: tuple[AsciiDrive, socket.socket]) -> None:
    drive, board = pair
    board.send(_reply(b"0.000000 0.000000"))
    drive.poll()
    assert drive.garbled == 1.0 and drive.right.fault


def test_line_load_at_1_khz_per_baud_rate() -> None:
    """The stated figures (README): per tick 54 bytes out (two 18-byte c lines and two 8-byte f requests; every
    25th tick a state or error read instead: 53.12 on average, rounded up) and at most 66 in (two 33-byte replies
    at their longest, with checksums); the longest tick out is 88 bytes (the state reads, 26 each)."""
    slow = ascii_line_load(1000.0, 115_200)
    fast = ascii_line_load(1000.0, 921_600)
    assert (slow.tx_bytes, slow.rx_bytes) == (54, 66) and ascii_worst_tick() == 88
    assert slow.rx_load == pytest.approx(66 * 1000 / 11_520) and not slow.fits(0.8)
    assert slow.max_rate == pytest.approx(11_520 / 66)  # 174.5 Hz at 100 %
    assert fast.rx_load == pytest.approx(66_000 / 92_160) and fast.fits(0.8)  # 71.6 %
    assert fast.max_rate == pytest.approx(92_160 / 66)  # 1396 Hz at 100 %
    cfg = ascii_config(load_scenario("paper-multi"), "/dev/ttyUSB0", 1.0, baud=115_200)
    with pytest.raises(
        ConfigError,
        match=r"\[bus\] baud: 115200 bit/s carries the ASCII loop's 54 bytes out and 66"
        r" in per tick at 573% of the link at \[controller\] period 0.001 s \(1000 Hz\); at most 80%:"
        r" 140 Hz at this baud rate",
    ):
        check_drive(cfg)
    check_drive(replace(cfg, bus=replace(cfg.bus, baud=921_600)))


def test_the_paper_scenario_tracks_over_the_pty(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """10 s of the paper's figure-eight (N = 10 models) in lockstep over the emulated board on a pty, the port
    opened by name with pyserial as ``wmr-rt run`` does: the session's bring-up and shutdown lines, millimetre
    tracking of the true plant, and every serial line in the flight log."""
    log_path = tmp_path / "ascii.mcap"
    run = run_ascii_lockstep(load_scenario("paper-multi"), 10.0, log_path=log_path)
    rep = run.report
    assert rep.result == "completed" and rep.exit_code == ExitCode.COMPLETED, rep.stop_reason
    assert rep.bringup[0].startswith("board on serial:/dev/pts/") and rep.bringup[0].endswith("firmware 0.5.6")
    assert rep.bringup[1:3] == [
        "axis 0 (right wheel): CLOSED_LOOP_CONTROL, torque mode, no errors",
        "axis 1 (left wheel): CLOSED_LOOP_CONTROL, torque mode, no errors",
    ]
    assert rep.shutdown == ["axis 0 (right wheel): IDLE", "axis 1 (left wheel): IDLE"]
    assert run.rms_error < 0.005 and run.max_error < 0.01, (run.rms_error, run.max_error)
    c = rep.counters
    # each tick's two replies, but the state and error ticks' (2 of every 50): 96 % feedback
    assert c["feedback_frames"] >= 0.95 * 2 * c["ticks"] and c["ticks"] == 10_001
    assert c["bad_dlc"] == c["out_of_range"] == c["send_errors"] == 0.0
    log = load(log_path)
    assert log.frames == []  # the lines have a channel of their own (/serial/lines), not CAN frames' ids 0x800+
    tx = [s.data for s in log.serial if s.tx]
    rx = [s.data for s in log.serial if not s.tx]
    assert len(tx) > 4 * c["ticks"] and len(rx) >= c["feedback_frames"]  # 2 commands, 2 requests, 2 replies a tick
    # every byte each way, line by line with its newline: what the board read and what it wrote, exactly
    assert sum(len(d) + 1 for d in tx) == run.bytes_to_board
    assert sum(len(d) + 1 for d in rx) == run.bytes_from_board
    assert all(d.endswith(b"\r") for d in rx) and not any(b"\n" in d for d in tx + rx)
    assert main(["log", "frames", str(log_path), "--limit", "4"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert [line.split(" ", 2)[2] for line in out] == [
        "TX serial 'r fw_version_major*66'",
        "RX serial '0*48\\r'",
        "TX serial 'r fw_version_minor*78'",
        "RX serial '5*53\\r'",
    ]
    assert out[0].startswith("(1735689600.000000) serial:/dev/pts/")


def test_velocity_mode_writes_the_gains_and_tracks_over_the_pty() -> None:
    """``[controller] kind = "velocity"``: bring-up writes [controller.velocity]'s gains (the emulated board's
    controller.config.vel_gain / vel_integrator_gain), the loop sends ``v`` lines; 0.6 mm RMS measured."""
    sc = load_scenario("paper-velocity")
    vel = sc.controller.velocity
    # 74 bytes out per tick at 1 kHz is 80.3 % of 921600 bit/s, over the configuration's 80 %: the next rate
    with pytest.raises(ConfigError, match=r"921600 bit/s carries the ASCII loop's 74 bytes out"):
        check_drive(ascii_config(sc, "/dev/ttyUSB0", 1.0))
    run = run_ascii_lockstep(sc, 8.0, baud=2_000_000)
    rep = run.report
    assert rep.result == "completed", rep.stop_reason
    gains = f"velocity mode (vel_gain {vel.vel_gain:g}, vel_integrator_gain {vel.vel_integrator_gain:g}), no errors"
    assert rep.bringup[1:3] == [
        f"axis 0 (right wheel): CLOSED_LOOP_CONTROL, {gains}",
        f"axis 1 (left wheel): CLOSED_LOOP_CONTROL, {gains}",
    ]
    assert run.rms_error < 0.005, run.rms_error


def test_the_hybrid_kind_is_accepted_and_tracks_over_the_pty(monkeypatch: pytest.MonkeyPatch) -> None:
    """``[controller] kind = "hybrid"`` on the ASCII family: the configuration accepts it, its line load counts the
    ``v`` lines (74 bytes out at 1 kHz, as "velocity"), the board's axes take the bank's feed-forward from the
    lines, and the true plant tracks within 1 mm RMS of CAN Simple's run (measured 0.62 mm over ASCII, the
    family's floor as in velocity mode, against 0.008 mm over CAN Simple 0.6)."""
    sc = load_scenario("paper-hybrid")
    cfg = ascii_config(sc, "/dev/ttyUSB0", 1.0)
    assert cfg.controller.kind == "hybrid" and cfg.drive.family == "ascii"
    with pytest.raises(ConfigError, match=r"921600 bit/s carries the ASCII loop's 74 bytes out"):
        check_drive(cfg)
    check_drive(replace(cfg, bus=replace(cfg.bus, baud=2_000_000)))
    robot, other = socket.socketpair()
    try:
        drive = make_drive(SerialLink(robot.fileno(), "serial:x"), cfg)
        assert isinstance(drive, AsciiDrive) and drive.velocity_mode
    finally:
        robot.close()
        other.close()
    seen: list[tuple[float, float]] = []  # each v line's feed-forward and what the board's axis took
    handler = AsciiBoard._COMMANDS["v"]

    def spy(board: AsciiBoard, cmd: str, use_checksum: bool) -> None:
        handler(board, cmd, use_checksum)
        tokens = cmd.split()
        seen.append((float(tokens[3]), board.axes[int(tokens[1])].input_torque))

    monkeypatch.setitem(AsciiBoard._COMMANDS, "v", spy)
    run = run_ascii_lockstep(sc, 8.0, baud=2_000_000)
    assert run.report.result == "completed", run.report.stop_reason
    assert len(seen) > 15_000 and all(sent == took for sent, took in seen)
    assert max(abs(sent) for sent, _ in seen) > 1.0  # the bank's feed-forward, not 0
    sq = [0.0, 0.0]

    def on_tick(t: float, emulator: Any, loop: Any) -> None:  # the rig's metric: the true plant after 5 s
        if t >= 5.0:
            ref, plant = loop.controller.ref, emulator.plant
            e = math.hypot(ref[0] - plant.x, ref[1] - plant.y)
            sq[0] += e * e
            sq[1] += 1.0

    run_lockstep(sc, duration=8.0, on_tick=on_tick)
    can_rms = math.sqrt(sq[0] / sq[1])
    assert can_rms < 1e-4 and run.rms_error < can_rms + 0.001, (run.rms_error, can_rms)


@pytest.mark.parametrize("name", ["geared-multi", "hoverboard-multi"])
def test_the_hardware_profiles_track_over_the_pty(name: str) -> None:
    """The profiles' plant and motor models (hil.profiles) behind the board: the 8 s multi-model run completes with
    millimetre tracking (measured 1.0 mm RMS geared, 2.4 mm hoverboard)."""
    run = run_ascii_lockstep(load_scenario(name), 8.0)
    assert run.report.result == "completed", run.report.stop_reason
    assert run.rms_error < 0.005, run.rms_error


def test_a_garbled_line_stops_the_robot_safely() -> None:
    run = run_ascii_lockstep(load_scenario("paper-multi"), 4.0, garble_at=2.0)
    rep = run.report
    assert rep.status == Status.NODE_ERROR and rep.exit_code == ExitCode.SAFE_STOP
    # garble_at is on the session's clock (bring-up's time before the loop's): the reply of the tick at 2.0 s
    assert 2.0 <= rep.loop_start + rep.stop_time <= 2.0 + 0.0021
    assert "; link: serial:/dev/pts/" in rep.stop_reason and "garbled reply b'" in rep.stop_reason
    assert rep.shutdown == ["axis 0 (right wheel): IDLE", "axis 1 (left wheel): IDLE"]
    assert run.axes == [("IDLE", 0.0), ("IDLE", 0.0)]  # the board's axes: disarmed, zero torque


def test_a_silent_board_stops_the_robot_on_stale_feedback() -> None:
    run = run_ascii_lockstep(load_scenario("paper-multi"), 4.0, silent_at=2.0)
    rep = run.report
    assert rep.status == Status.STALE_FEEDBACK
    # stale_periods 5 (the loop's 6th tick without a reply), the last reply a tick old
    assert 2.0 < rep.loop_start + rep.stop_time <= 2.0 + 7 * 0.001
    assert rep.stop_reason.startswith("stale_feedback: node 0 (right wheel): no encoder estimate for 6 periods")
    assert rep.shutdown == [
        "axis 0 (right wheel): IDLE requested, not confirmed",
        "axis 1 (left wheel): IDLE requested, not confirmed",
    ]


def test_a_board_that_never_answers_refuses_bring_up() -> None:
    with pytest.raises(
        BringupError,
        match=r"^the ODrive on serial:/dev/pts/\d+ does not answer \(no reply to 'r fw_version_major' within 1 s\): is"
        r" it powered, on this port, at this baud rate\?$",
    ):
        run_ascii_lockstep(load_scenario("paper-multi"), 1.0, silent_at=-1.0, by_name=False)
