"""hil.wire: CAN frame lengths with their real stuff bits, arbitration and timing on one bus, the drives' clocks."""

from __future__ import annotations

import itertools
import random

import pytest

from hil.wire import (
    CanWire,
    DriveClock,
    crc15,
    crc15_bitwise,
    data_frame_bits,
    destuff,
    drive_clocks,
    frame_bits,
    frame_bits_reference,
    robot_pattern_load,
    stuffed_sequence,
    unstuffed_sequence,
    worst_case_bits,
)


def _bits(x: int, n: int) -> list[int]:
    return [(x >> i) & 1 for i in range(n - 1, -1, -1)]


def test_crc15_check_value() -> None:
    # CRC-15/CAN of the ASCII "123456789": 0x059E (the check value of the CRC catalogue's CRC-15/CAN entry).
    msg = int.from_bytes(b"123456789", "big")
    assert crc15(msg, 72) == 0x059E
    assert crc15_bitwise(_bits(msg, 72)) == 0x059E


def test_frame_lengths_known_values() -> None:
    # Unstuffed: 8s + 34 + 13 bits for a standard frame (Davis et al. 2007): 111 for 8 bytes, 47 for none.
    _, n = unstuffed_sequence(0x123, bytes(8))
    assert n + 13 == 111
    assert unstuffed_sequence(0x123, b"")[1] + 13 == 47
    assert unstuffed_sequence(0x123, bytes(8), extended=True)[1] + 13 == 64 + 54 + 13
    # Worst cases (Davis et al. 2007, eq. 1): 135 bits for 8 bytes standard, 160 extended.
    assert worst_case_bits(8) == 135
    assert worst_case_bits(8, extended=True) == 160
    assert worst_case_bits(0) == 55
    # Hand-computed: id 0, DLC 8, all-zero payload. SOF, the 11 id bits, RTR, IDE, r0 are 15 zeros: 3 stuff bits
    # (the third, a 1, follows the 15th zero); the DLC's leading 1 continues that 1's run; its 000 and the 64 zero
    # data bits are 67 zeros: 13 stuff bits. 16 before the CRC, whose own stuff bits come on top.
    b, n = unstuffed_sequence(0, bytes(8))
    crc = b & 0x7FFF
    crc_bits = _bits(crc, 15)
    # the CRC starts after 67 zeros with 2 already counted: count its own stuff bits by hand
    level, count, extra = 0, 2, 0
    for bit in crc_bits:
        if bit == level:
            count += 1
        else:
            level, count = bit, 1
        if count == 5:
            extra += 1
            level, count = 1 - level, 1
    assert frame_bits(0, bytes(8)) == 98 + 16 + extra + 13
    # A payload of alternating bits and an id without 5 equal bits in a row stuffs far less.
    assert frame_bits(0x555, b"\x55" * 8) < frame_bits(0, bytes(8))
    # A remote frame carries its DLC and no data.
    assert frame_bits(0x009, b"", remote=True, dlc=8) == frame_bits(0x009 | 0, b"", remote=True, dlc=8)
    assert unstuffed_sequence(0x009, b"", remote=True, dlc=8)[1] == 34


def test_every_frame_within_the_bounds_and_stuffing_roundtrips() -> None:
    rng = random.Random(7)
    for _ in range(3000):
        extended = rng.random() < 0.3
        can_id = rng.getrandbits(29 if extended else 11)
        k = rng.randrange(9)
        data = bytes(rng.choice((0, 255, 15, 240)) for _ in range(k)) if rng.random() < 0.3 else rng.randbytes(k)
        bits, n = unstuffed_sequence(can_id, data, extended)
        seq = _bits(bits, n)
        # the CRC field is the bitwise CRC of SOF..data, computed independently
        assert crc15_bitwise(seq[:-15]) == bits & 0x7FFF
        stuffed = stuffed_sequence(bits, n)
        assert destuff(stuffed) == seq  # a receiver gets the bits back
        # no six equal bits anywhere in the stuffed sequence
        run = 1
        for a, b in itertools.pairwise(stuffed):
            run = run + 1 if a == b else 1
            assert run <= 5
        total = frame_bits(can_id, data, extended)
        assert total == len(stuffed) + 13
        assert n + 13 <= total <= worst_case_bits(k, extended)


def test_data_frame_bits_equals_the_reference() -> None:
    # The fast path (16-bit composed tables, an odd last byte, the CRC's 15 bits in one lookup) against the whole
    # sequence's count: random ids and payloads of every length, with runs of equal bits across the word borders.
    rng = random.Random(2024)
    runs = (0x00, 0xFF, 0x0F, 0xF0, 0x1F, 0xF8, 0x7C, 0x3E, 0x83, 0xC1)
    for _ in range(20000):
        can_id = rng.getrandbits(11)
        k = rng.randrange(9)
        data = bytes(rng.choice(runs) for _ in range(k)) if rng.random() < 0.5 else rng.randbytes(k)
        assert data_frame_bits(can_id, data) == frame_bits_reference(can_id, data), (can_id, data)
    for can_id in (0, 0x7FF, 0x00C, 0x02C):
        for k in range(9):
            for byte in (0, 255):
                data = bytes([byte]) * k
                assert data_frame_bits(can_id, data) == frame_bits_reference(can_id, data)
                assert data_frame_bits(can_id, bytearray(data)) == frame_bits_reference(can_id, data)
                assert data_frame_bits(can_id, memoryview(data)) == frame_bits_reference(can_id, data)


def test_destuff_refuses_six_equal_bits() -> None:
    with pytest.raises(ValueError, match="stuff error"):
        destuff([0] * 6)


def test_frame_bits_refuses_bad_frames() -> None:
    with pytest.raises(ValueError, match="11-bit"):
        frame_bits(0x800, b"")
    with pytest.raises(ValueError, match=r"0\.\.8 bytes"):
        frame_bits(0x1, bytes(9))


class _Sinks:
    def __init__(self) -> None:
        self.got: list[tuple[str, int, bytes, float | bool]] = []

    def drives(self, can_id: int, data: bytes, remote: bool) -> None:
        self.got.append(("drives", can_id, data, remote))

    def robot(self, can_id: int, data: bytes, t: float) -> None:
        self.got.append(("robot", can_id, data, t))


def test_lower_id_first_and_back_to_back_timing() -> None:
    w = CanWire(1e6)
    s = _Sinks()
    a = b"\x01\x02\x03\x04\x05\x06\x07\x08"
    buf = bytearray(a)
    w.submit(0.0, 0x029, buf, to_robot=True)
    buf[0] = 0xFF  # the wire kept a copy
    w.submit(0.0, 0x009, b"\x00\x00\x80\x3f", to_robot=False)
    w.submit(0.0, 0x00E, b"", to_robot=False, remote=True, dlc=8)
    t1 = frame_bits(0x009, b"\x00\x00\x80\x3f") * 1e-6
    t2 = frame_bits(0x00E, b"", remote=True, dlc=8) * 1e-6
    t3 = frame_bits(0x029, a) * 1e-6
    w.deliver(t1 - 1e-9, s.drives, s.robot)
    assert s.got == []  # the first is still on the wire
    w.deliver(1.0, s.drives, s.robot)
    assert [g[:2] for g in s.got] == [("drives", 0x009), ("drives", 0x00E), ("robot", 0x029)]
    assert s.got[1][3] is True  # is_remote
    assert s.got[2][2] == a
    assert s.got[2][3] == pytest.approx(t1 + t2 + t3, abs=1e-15)  # back to back: the sum of the frame times
    assert w.frames == 3
    assert w.busy_time == pytest.approx(t1 + t2 + t3)
    assert w.max_queueing_delay == pytest.approx(t1 + t2)


def test_a_frame_waits_for_the_one_on_the_wire() -> None:
    w = CanWire(500e3)
    s = _Sinks()
    w.submit(0.0, 0x7FF, bytes(8), to_robot=True)
    t_long = frame_bits(0x7FF, bytes(8)) / 500e3
    w.deliver(10e-6, s.drives, s.robot)  # it is on the wire
    w.submit(20e-6, 0x001, b"", to_robot=True)  # a lower id, but the bus is busy: it waits
    w.deliver(1.0, s.drives, s.robot)
    assert [g[1] for g in s.got] == [0x7FF, 0x001]
    assert s.got[0][3] == pytest.approx(t_long)
    assert s.got[1][3] == pytest.approx(t_long + frame_bits(0x001, b"") / 500e3)
    assert w.max_queueing_delay == pytest.approx(t_long - 20e-6)


def test_idle_bus_starts_at_ready_time_and_causality() -> None:
    w = CanWire(1e6)
    s = _Sinks()
    w.submit(5e-3, 0x10, b"\x01", to_robot=True)
    w.deliver(4e-3, s.drives, s.robot)
    assert s.got == [] and w.queued == 1
    # submitted later but ready earlier than the other: it goes first (nothing had started)
    w.submit(4.5e-3, 0x20, b"\x02", to_robot=True)
    w.deliver(1.0, s.drives, s.robot)
    assert [g[1] for g in s.got] == [0x20, 0x10]
    assert s.got[0][3] == pytest.approx(4.5e-3 + frame_bits(0x20, b"\x02") * 1e-6)
    assert s.got[1][3] == pytest.approx(5e-3 + frame_bits(0x10, b"\x01") * 1e-6)
    # a frame ready before the resolved time is ready at it
    w.submit(0.5, 0x30, b"", to_robot=True)
    assert w.late_submissions == 1
    w.deliver(2.0, s.drives, s.robot)
    assert s.got[-1][3] == pytest.approx(1.0 + frame_bits(0x30, b"") * 1e-6)
    with pytest.raises(ValueError, match="must not go back"):
        w.deliver(1.5, s.drives, s.robot)


def _run_pattern(bitrate: float, seconds: float) -> tuple[CanWire, int]:
    """The robot's 1 kHz pattern: per ms 2 Set_Input_Torque (nodes 0, 1) and 2 Get_Encoder_Estimates, 2
    Heartbeats every 100 ms, on the drives' own clocks, payloads changing every period."""
    w = CanWire(bitrate)
    s = _Sinks()
    clocks = drive_clocks(3, 2, 50.0)
    rng = random.Random(1)
    k = 0
    n = round(seconds / 1e-3)
    while k < n:
        t = k * 1e-3
        for node in (0, 1):
            w.submit(t + 50e-6, (node << 5) | 0x0E, rng.randbytes(4), to_robot=False)
            c = clocks[node]
            w.submit(c.global_(k * 1e-3), (node << 5) | 0x09, rng.randbytes(8), to_robot=True)
            if k % 100 == 0:
                w.submit(c.global_(k * 1e-3), (node << 5) | 0x01, bytes([0, 0, 0, 0, 8, 0, 0, 0]), to_robot=True)
        w.deliver(t + 1e-3, s.drives, s.robot)
        k += 1
    return w, len(s.got)


def test_robot_pattern_load_matches_the_analytic_figure() -> None:
    for bitrate in (1e6, 500e3):
        w, delivered = _run_pattern(bitrate, 1.0)
        analytic = robot_pattern_load(bitrate)  # without stuff bits
        load = w.load(1.0)
        # stuff bits add some percent on top of the unstuffed figure; never beyond the worst case
        worst = (2 * worst_case_bits(4) + 2 * worst_case_bits(8)) / 1e-3 / bitrate + 2 * worst_case_bits(
            8
        ) / 0.1 / bitrate
        assert analytic <= load <= worst
        assert load == pytest.approx(analytic, rel=0.12)
        assert delivered >= w.frames - 4
    assert robot_pattern_load(1e6) == pytest.approx((2 * 79 + 2 * 111) * 1e3 / 1e6 + 2 * 111 * 10 / 1e6)


def test_the_wire_is_deterministic() -> None:
    a, _ = _run_pattern(1e6, 0.2)
    b, _ = _run_pattern(1e6, 0.2)
    assert (a.busy_time, a.max_queueing_delay, a.bits, a.frames) == (
        b.busy_time,
        b.max_queueing_delay,
        b.bits,
        b.frames,
    )


def test_drive_clocks() -> None:
    c = DriveClock(0.0004, 30.0)
    assert c.local(0.0004) == 0.0
    for t in (0.0, 0.5, 123.456):
        assert c.global_(c.local(t)) == pytest.approx(t, abs=1e-12)
    assert c.global_(1.0) - c.global_(0.0) == pytest.approx(1.0 / (1 + 30e-6))
    clocks = drive_clocks(42, 5, 50.0)
    assert [repr(x) for x in clocks] == [repr(x) for x in drive_clocks(42, 5, 50.0)]
    assert [repr(x) for x in clocks] != [repr(x) for x in drive_clocks(43, 5, 50.0)]
    assert all(0.0 <= x.phase < 1e-3 and abs(x.drift_ppm) <= 50.0 for x in clocks)
    assert all(x.drift_ppm == 0.0 for x in drive_clocks(1, 3, 0.0))
    with pytest.raises(ValueError):
        drive_clocks(1, -1, 50.0)
