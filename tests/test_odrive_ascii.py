"""ODrive's ASCII protocol: the robot's lines (wmr_rt.drive.odrive_ascii) against the emulated board
(firmware_model.ascii_board), with the replies of fw-v0.5.6's ascii_protocol.cpp as literals (issue 29)."""

from __future__ import annotations

import pytest

from firmware_model.ascii_board import AsciiBoard
from firmware_model.odrive_axis import AxisConfig, ODriveAxis
from wmr_rt.drive import odrive_ascii as oa
from wmr_rt.drive.odrive_can import AxisState, ControlMode


def board(watchdog_timeout: float = 0.0) -> AsciiBoard:
    """Two axes with their CAN side silent (no heartbeat, no cyclic encoder frames), as on an ASCII-driven board."""
    cfgs = [
        AxisConfig(node_id=i, heartbeat_period=0.0, encoder_period=0.0, watchdog_timeout=watchdog_timeout)
        for i in (0, 1)
    ]
    return AsciiBoard([ODriveAxis(c, lambda *a: None) for c in cfgs])


def say(b: AsciiBoard, data: bytes) -> bytes:
    b.receive(data)
    return b.take()


def test_command_lines_are_the_documented_bytes() -> None:
    assert oa.torque_command(1, -1.5) == b"c 1 -1.5000\n"
    assert oa.velocity_command(0, 2.25, 0.5) == b"v 0 2.2500 0.5000\n"
    assert oa.watchdog_feed(1) == b"u 1\n"
    assert oa.read_property("vbus_voltage") == b"r vbus_voltage\n"
    assert oa.write_property("axis0.requested_state", 8) == b"w axis0.requested_state 8\n"
    # "f 0": 0x66 ^ 0x20 ^ 0x30 = 0x76 = 118
    assert oa.checksum(b"f 0") == 118
    assert oa.feedback_request(0, with_checksum=True) == b"f 0*118\n"


def test_torque_and_feedback_round_trip() -> None:
    b = board()
    assert say(b, b"w axis0.requested_state 8\n") == b""
    assert b.axes[0].state == AxisState.CLOSED_LOOP_CONTROL
    assert say(b, b"r axis0.current_state\n") == b"8\r\n"
    assert say(b, oa.torque_command(0, 1.25)) == b""
    assert b.axes[0].input_torque == 1.25 and b.axes[0].control_mode == ControlMode.TORQUE_CONTROL
    b.axes[0].set_feedback(1.5, -0.25)
    reply = say(b, oa.feedback_request(0))
    assert reply == b"1.500000 -0.250000\r\n"
    out = [0.0, 0.0]
    assert oa.parse_feedback(reply, out) == oa.FEEDBACK_OK and out == [1.5, -0.25]
    assert say(b, oa.velocity_command(1, 3.0, 0.75)) == b""
    assert b.axes[1].control_mode == ControlMode.VELOCITY_CONTROL
    assert (b.axes[1].input_vel, b.axes[1].input_torque) == (3.0, 0.75)


def test_checksums_both_ways_and_a_wrong_one_is_ignored() -> None:
    b = board()
    reply = say(b, oa.feedback_request(0, with_checksum=True))
    # "0.000000 0.000000": its XOR is 0x20 (the digits and dots pair off; one space) = 32
    assert reply == b"0.000000 0.000000*32\r\n"
    body, had, ok = oa.split_reply(reply)
    assert body == b"0.000000 0.000000" and had and ok
    assert say(b, b"f 0*1\n") == b"" and b.bad_checksums == 1
    assert oa.parse_feedback(b"0.000000 0.000000*33\r\n", [0.0, 0.0]) == oa.FEEDBACK_BAD_CHECKSUM


def test_the_firmwares_replies_to_bad_lines() -> None:
    b = board()
    assert say(b, b"c 2 1.0\n") == b"invalid motor 2\r\n"
    assert say(b, b"c 0\n") == b"invalid command format\r\n"
    assert say(b, b"x 0\n") == b"unknown command\r\n"
    assert say(b, b"r axis0.nothing\n") == b"invalid property\r\n"
    assert say(b, b"w axis0.current_state 1\n") == b"not implemented\r\n"
    # "\r\n" ends a line at "\r" and an empty one at "\n": the empty line is a command the firmware does not know
    assert say(b, b"f 1\r\n") == b"0.000000 0.000000\r\nunknown command\r\n"
    assert say(b, b"f 1!") == b"0.000000 0.000000\r\n"  # "!" ends a line too
    assert say(b, b"c 0 2.0 ; a comment\n") == b"" and b.axes[0].input_torque == 2.0
    out = [7.0, 7.0]
    assert oa.parse_feedback(b"invalid motor 3\r\n", out) == oa.FEEDBACK_ERROR_REPLY and out == [7.0, 7.0]
    assert oa.parse_feedback(b"1.0 nan\r\n", out) == oa.FEEDBACK_BAD_FORMAT


def test_an_over_long_line_is_dropped_with_its_end() -> None:
    b = board()
    assert say(b, b"c 0 " + b"1" * 300) == b""
    assert b.overflows == 1
    assert say(b, b"111\nf 0\n") == b"0.000000 0.000000\r\n"  # the long line's end ignored, the next one served


def test_properties_read_as_fibre_formats_them() -> None:
    b = board()
    assert say(b, b"w axis1.config.watchdog_timeout 0.2\n") == b""
    assert say(b, b"r axis1.config.watchdog_timeout\n") == b"0.200000\r\n"
    assert say(b, b"r axis1.config.enable_watchdog\n") == b"0\r\n"  # a timeout alone does not enable it
    assert say(b, b"w axis1.config.enable_watchdog 1\n") == b""
    assert say(b, b"r axis1.config.enable_watchdog\n") == b"1\r\n" and b.axes[1].cfg.watchdog_timeout == 0.2
    assert say(b, b"r vbus_voltage\n") == b"24.000000\r\n"
    b.axes[0].set_feedback(1234.5678, 0.0)
    assert say(b, b"r axis0.encoder.pos_estimate\n") == b"1234.5678\r\n"  # "1234.567800" cut to 9 characters
    assert say(b, b"r fw_version_minor\n") == b"5\r\n"


def test_the_watchdog_is_fed_by_u_and_by_commands_and_trips_without() -> None:
    b = board(watchdog_timeout=0.1)
    ax = b.axes[0]
    say(b, b"w axis0.requested_state 8\n")
    for t, line in ((0.05, b"u 0\n"), (0.12, oa.torque_command(0, 0.5)), (0.2, b"f 0\n")):
        ax.advance(t)
        say(b, line)
        assert ax.state == AxisState.CLOSED_LOOP_CONTROL, t
    ax.advance(0.2 + 0.09)  # "f" does not feed it: 0.17 s since the torque command
    assert ax.state == AxisState.IDLE and ax.error


def test_line_load_at_1_khz_and_the_rates_each_baud_carries() -> None:
    # Per tick and axis "c 9 -99.9999\n" (13 B) and "f 9\n" (4 B) out, the longest "f" reply (29 B) in: 34 B / 58 B.
    slow = oa.line_load(1000.0, 115_200)
    assert (slow.tx_bytes, slow.rx_bytes) == (34, 58)
    assert slow.rx_load == pytest.approx(58_000 / 11_520) and not slow.fits()
    assert slow.max_rate == pytest.approx(11_520 / 58)  # 198.6 Hz at 100 %
    fast = oa.line_load(1000.0, 921_600)
    assert fast.rx_load == pytest.approx(58_000 / 92_160) and fast.fits()  # 63 %
    vel = oa.line_load(500.0, 921_600, mode="velocity")
    assert vel.tx_bytes == 2 * (len(b"v 9 -99.9999 -99.9999\n") + 4)
    with pytest.raises(ValueError, match="rate"):
        oa.line_load(0.0, 115_200)


def test_line_splitter_rejoins_any_chunking_and_drops_an_over_long_reply() -> None:
    stream = b"1.500000 -0.250000\r\n0.000000 0.000000\r\n"
    for cut in range(1, len(stream)):
        sp = oa.LineSplitter()
        lines: list[bytes] = []
        sp.feed(stream[:cut], lines)
        sp.feed(stream[cut:], lines)
        assert lines == [b"1.500000 -0.250000\r\n", b"0.000000 0.000000\r\n"], cut
    sp = oa.LineSplitter(size=16)
    lines = []
    sp.feed(b"x" * 20, lines)
    sp.feed(b"yy\r\nok\r\n", lines)
    assert lines == [b"ok\r\n"] and sp.dropped == 1


def test_the_velocity_gains_are_properties() -> None:
    """fw-v0.5.6's axisN.controller.config.vel_gain / vel_integrator_gain, read and written as floats (what the
    ASCII family's bring-up writes in velocity mode)."""
    b = board()
    assert say(b, b"w axis1.controller.config.vel_gain 38.5\n") == b""
    assert say(b, b"w axis1.controller.config.vel_integrator_gain 1193.28\n") == b""
    assert (b.axes[1].vel_gain, b.axes[1].vel_integrator_gain) == (38.5, 1193.28)
    assert say(b, b"r axis1.controller.config.vel_gain\n") == b"38.500000\r\n"
    assert say(b, b"r axis1.controller.config.vel_integrator_gain\n") == b"1193.2800\r\n"  # cut to 9 characters
