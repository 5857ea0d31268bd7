"""The in-process python-can bus (hil/inprocess_bus.py): frames, their lifetime, timeouts, shutdown, filters, and a
lockstep run over it equal to the run over python-can's virtual bus."""

from __future__ import annotations

import copy
import threading
import time
from collections.abc import Iterator

import can
import numpy as np
import pytest

from hil.faults import parse_fault
from hil.hil_run import run_lockstep, virtual_buses
from hil.inprocess_bus import InProcessBus, inprocess_buses
from hil.scenario import load_scenario
from wmr_rt.drive.frame_io import PythonCanIO


@pytest.fixture
def pair() -> Iterator[tuple[InProcessBus, InProcessBus]]:
    a, b = inprocess_buses()
    yield a, b
    a.shutdown()
    b.shutdown()


def _frame(m: can.Message) -> tuple[int, bool, bool, bool, int, bytes]:
    return (m.arbitration_id, m.is_extended_id, m.is_remote_frame, m.is_error_frame, m.dlc, bytes(m.data))


def test_frames_arrive_in_order_with_their_fields(pair: tuple[InProcessBus, InProcessBus]) -> None:
    a, b = pair
    sent = [
        can.Message(arbitration_id=0x009, data=bytes(range(8)), is_extended_id=False),
        can.Message(arbitration_id=0x00E, data=b"\x01\x02\x03\x04", is_extended_id=False),
        can.Message(arbitration_id=0x001, is_remote_frame=True, dlc=8, is_extended_id=False),
        can.Message(arbitration_id=0x12345, data=b"\xff", is_extended_id=True),
        can.Message(arbitration_id=0x017, data=b"", is_extended_id=False),
        can.Message(arbitration_id=0x009, data=bytes(8), is_extended_id=False),
    ]
    t0 = time.time()
    for m in sent:
        a.send(m)
    assert b.pending == len(sent)
    got = [b.recv(0.0) for _ in sent]
    assert all(m is not None for m in got)
    assert [_frame(m) for m in got if m is not None] == [_frame(m) for m in sent]
    for g in got:
        assert g is not None
        assert g.is_rx and g.channel == a.channel and len(g.data) == (0 if g.is_remote_frame else g.dlc)
        assert t0 <= g.timestamp <= time.time()
    assert b.recv(0.0) is None
    assert a.recv(0.0) is None  # the sender does not receive its own frames


def test_the_receiver_keeps_its_data_when_the_sender_reuses_its_message(
    pair: tuple[InProcessBus, InProcessBus],
) -> None:
    a, b = pair
    msg = can.Message(arbitration_id=0x00E, data=bytearray(4), is_extended_id=False)
    for i in range(3):  # PythonCanIO's way: one Message per id, its payload rewritten before each send
        msg.data[:] = bytes([i] * 4)
        a.send(msg)
    first = b.recv(0.0)
    msg.data[:] = b"\xee" * 4
    msg.arbitration_id = 0x7FF
    rest = [b.recv(0.0), b.recv(0.0)]
    assert first is not None and bytes(first.data) == b"\x00" * 4 and first.arbitration_id == 0x00E
    assert [bytes(m.data) for m in rest if m is not None] == [b"\x01" * 4, b"\x02" * 4]
    assert first is not msg and all(m is not msg for m in rest)


def test_a_received_message_stays_intact_for_max_queue_further_frames() -> None:
    a, b = inprocess_buses(blocks=1)  # 256 slots: 128 frames may wait, a received one lasts 128 more
    try:
        assert b.max_queue == 128
        msg = can.Message(arbitration_id=0x009, data=bytearray(8), is_extended_id=False)
        msg.data[:] = b"kept----"
        a.send(msg)
        kept = b.recv(0.0)
        assert kept is not None
        saved = copy.deepcopy(kept)
        for i in range(b.max_queue):
            msg.data[:] = i.to_bytes(8, "little")
            a.send(msg)
            got = b.recv(0.0)
            assert got is not None and int.from_bytes(got.data, "little") == i
            assert bytes(kept.data) == b"kept----", i
        for _ in range(2 * b.max_queue):  # the ring wraps: the slot is reused, the deep copy is the caller's
            a.send(msg)
            assert b.recv(0.0) is not None
        assert bytes(saved.data) == b"kept----" and bytes(kept.data) != b"kept----"
    finally:
        a.shutdown()
        b.shutdown()


def test_a_full_receive_queue_refuses_the_send() -> None:
    a, b = inprocess_buses(blocks=1)
    c = InProcessBus(a.channel, blocks=2)  # a third bus with room: it still gets the frame
    try:
        msg = can.Message(arbitration_id=0x009, data=bytes(8), is_extended_id=False)
        for _ in range(b.max_queue):
            a.send(msg)
        with pytest.raises(can.CanOperationError, match="receive queue full"):
            a.send(msg)
        assert b.pending == b.max_queue and c.pending == b.max_queue + 1
        assert b.recv(0.0) is not None
        a.send(msg)  # room again
        assert b.pending == b.max_queue
    finally:
        for bus in (a, b, c):
            bus.shutdown()


def test_every_other_bus_on_the_channel_receives(pair: tuple[InProcessBus, InProcessBus]) -> None:
    a, b = pair
    c = InProcessBus(a.channel)
    other = InProcessBus("another-channel")
    try:
        c.send(can.Message(arbitration_id=0x001, data=b"c", is_extended_id=False))
        for bus in (a, b):
            m = bus.recv(0.0)
            assert m is not None and bytes(m.data) == b"c"
        assert c.recv(0.0) is None and other.recv(0.0) is None
    finally:
        c.shutdown()
        other.shutdown()


def _until_blocked(bus: InProcessBus, th: threading.Thread) -> None:
    """Wait (bounded) for the event "``th`` is blocked in ``bus.recv``": the receive ring's ``waiting`` flag, which the
    receiver sets under the ring's condition before it waits."""
    deadline = time.monotonic() + 60.0
    while not bus._rx.waiting:
        assert th.is_alive(), "the receiving thread ended before it blocked"
        assert time.monotonic() < deadline, "the receive never blocked"
        time.sleep(0.001)


def test_recv_timeouts(pair: tuple[InProcessBus, InProcessBus]) -> None:
    a, b = pair
    t0 = time.monotonic()
    assert b.recv(0.0) is None
    assert b.recv(0.05) is None
    assert time.monotonic() - t0 >= 0.05 - 1e-3  # it waited its timeout (a lower bound: load only lengthens it)

    for timeout in (5.0, None):  # woken by the send from the other thread; None: no timeout, waits for it
        got: list[can.Message | None] = []
        th = threading.Thread(target=lambda t=timeout, out=got: out.append(b.recv(t)))
        th.start()
        _until_blocked(b, th)  # blocked in recv: the send below is what wakes it
        a.send(can.Message(arbitration_id=0x009, data=b"late", is_extended_id=False))
        th.join(60.0)
        assert not th.is_alive()
        (m,) = got
        assert m is not None and bytes(m.data) == b"late"


def test_shutdown(pair: tuple[InProcessBus, InProcessBus]) -> None:
    a, b = pair
    msg = can.Message(arbitration_id=0x009, data=b"x", is_extended_id=False)
    errors: list[BaseException] = []

    def blocked() -> None:
        try:
            b.recv(10.0)
        except can.CanOperationError as exc:
            errors.append(exc)

    th = threading.Thread(target=blocked)
    th.start()
    _until_blocked(b, th)
    b.shutdown()
    th.join(60.0)
    assert not th.is_alive()
    assert len(errors) == 1  # the blocked receive woke up and raised
    with pytest.raises(can.CanOperationError):
        b.send(msg)
    with pytest.raises(can.CanOperationError):
        b.recv(0.0)
    a.send(msg)  # nobody left on the channel: the frame goes nowhere, as on python-can's virtual bus
    b.shutdown()  # twice is fine
    a.shutdown()
    with pytest.raises(can.CanOperationError):
        a.send_data(0x009, b"x")


def test_filters_are_applied_in_software(pair: tuple[InProcessBus, InProcessBus]) -> None:
    a, b = pair
    b.set_filters([{"can_id": 0x009, "can_mask": 0x1F, "extended": False}])  # Get_Encoder_Estimates, any node
    for can_id in (0x001, 0x009, 0x029, 0x00E):
        a.send(can.Message(arbitration_id=can_id, data=b"", is_extended_id=False))
    got = []
    while b.pending:  # recv(0) answers None for a frame the filters drop (python-can's BusABC.recv)
        got.append(b.recv(0.0))
    assert [m.arbitration_id for m in got if m is not None] == [0x009, 0x029]
    for can_id in (0x001, 0x009):
        a.send_data(can_id, b"\x01")
    seen: list[tuple[int, bytes, bool]] = []
    assert b.drain_frames(lambda i, d, r: seen.append((i, d, r))) == 1
    assert seen == [(0x009, b"\x01", False)]


def test_drain_frames_hands_over_kept_copies_and_skips_extended_and_error_frames(
    pair: tuple[InProcessBus, InProcessBus],
) -> None:
    a, b = pair
    a.send_data(0x00E, b"\x00\x00\x80\x3f")
    a.send(can.Message(arbitration_id=0x1FFFFFFF, data=b"e", is_extended_id=True))
    a.send(can.Message(arbitration_id=0x001, is_error_frame=True, is_extended_id=False))
    a.send(can.Message(arbitration_id=0x001, is_remote_frame=True, dlc=8, is_extended_id=False))
    seen: list[tuple[int, bytes, bool]] = []
    assert b.drain_frames(lambda i, d, r: seen.append((i, d, r))) == 2
    assert seen == [(0x00E, b"\x00\x00\x80\x3f", False), (0x001, b"", True)]
    assert all(type(d) is bytes for _, d, _ in seen) and b.pending == 0
    with pytest.raises(ValueError):
        a.send_data(0x800, b"")
    with pytest.raises(ValueError):
        a.send_data(0x001, bytes(9))


def test_deliver_to_hands_each_frame_over_at_its_send_as_drain_frames_would(
    pair: tuple[InProcessBus, InProcessBus],
) -> None:
    a, b = pair
    frames = [
        (0x00E, b"\x00\x00\x80\x3f", False, False, False),
        (0x1FFFFFFF, b"e", True, False, False),  # 29-bit: dropped
        (0x001, b"", False, False, True),  # error frame: dropped
        (0x001, b"", False, True, False),  # remote frame: handed over
    ]

    def send_all(bus: InProcessBus) -> None:
        for can_id, data, ext, rtr, err in frames:
            bus.send(
                can.Message(
                    arbitration_id=can_id,
                    data=data,
                    is_extended_id=ext,
                    is_remote_frame=rtr,
                    is_error_frame=err,
                    dlc=8 if rtr else len(data),
                )
            )
        bus.send_data(0x009, bytes(range(8)))

    drained: list[tuple[int, bytes, bool]] = []
    send_all(a)
    b.drain_frames(lambda i, d, r: drained.append((i, d, r)))
    seen: list[tuple[int, bytes, bool]] = []
    b.deliver_to(lambda i, d, r: seen.append((i, d, r)))
    msg = can.Message(arbitration_id=0x02E, data=bytes(4), is_extended_id=False)
    a.send(msg)
    assert seen == [(0x02E, bytes(4), False)]  # at the send, before any receive
    msg.data[:] = b"\x01\x02\x03\x04"  # the sender reuses its Message: the handed-over copy stays
    assert seen[0][1] == bytes(4) and type(seen[0][1]) is bytes
    seen.clear()
    send_all(a)
    assert seen == drained and len(seen) == 3
    assert b.pending == 0 and b.recv(0.0) is None  # nothing went through the ring
    b.deliver_to(None)
    a.send(msg)
    assert b.pending == 1 and len(seen) == 3
    filtered = InProcessBus(a.channel, can_filters=[{"can_id": 0x009, "can_mask": 0x7FF}])
    try:
        with pytest.raises(ValueError, match="filters"):
            filtered.deliver_to(seen.append)
    finally:
        filtered.shutdown()


def test_deliver_to_without_copies_hands_over_the_senders_buffer_and_counts(
    pair: tuple[InProcessBus, InProcessBus],
) -> None:
    a, b = pair
    seen: list[tuple[int, bytes, bool, bool]] = []
    msg = can.Message(arbitration_id=0x02E, data=bytearray(b"\x01\x02\x03\x04"), is_extended_id=False)

    def handler(can_id: int, data: bytes | bytearray, is_remote: bool) -> None:
        seen.append((can_id, bytes(data), is_remote, data is msg.data))

    b.deliver_to(handler, copy=False)
    a.send(msg)
    a.send(can.Message(arbitration_id=0x1FFFFFFF, data=b"e", is_extended_id=True))  # 29-bit: dropped, not counted
    a.send_data(0x009, b"\x05\x06")
    assert seen == [(0x02E, b"\x01\x02\x03\x04", False, True), (0x009, b"\x05\x06", False, False)]
    assert b.frames_delivered == 2 and b.pending == 0
    b.deliver_to(None)
    a.send(msg)
    assert b.pending == 1 and b.frames_delivered == 2


def test_send_data_frames_arrive_with_their_fields_through_every_slot_and_a_full_ring_refuses() -> None:
    a, b = inprocess_buses(blocks=1)
    try:
        b.send(can.Message(arbitration_id=0x1234567, data=bytes(8), is_extended_id=True))  # slot 0: flags set
        m = a.recv(0.0)
        assert m is not None and m.is_extended_id
        for i in range(4 * 256):  # around the ring four times: each slot's first use, then its reuse
            # Every slot keeps its length for two passes, then changes it (the general path), then keeps it again;
            # slot 0's first reuse (i = 255, 8 bytes) is the 29-bit frame's slot: its flags must not survive.
            payload = bytes([i & 0xFF] * (1 + (i // 512 + i) % 8))
            b.send_data(0x009 + (i % 3), payload)
            m = a.recv(0.0)
            assert m is not None
            assert _frame(m) == (0x009 + (i % 3), False, False, False, len(payload), payload), i
            assert m.is_rx and not m.is_fd and not m.bitrate_switch and not m.error_state_indicator
        assert b.data_frames_sent == 4 * 256
        for _ in range(a.max_queue):
            b.send_data(0x009, bytes(8))
        with pytest.raises(can.CanOperationError, match="receive queue full"):
            b.send_data(0x009, bytes(8))
        assert a.pending == a.max_queue and b.data_frames_sent == 4 * 256 + a.max_queue  # the refused one: not counted
    finally:
        a.shutdown()
        b.shutdown()


def test_python_can_io_over_the_pair(pair: tuple[InProcessBus, InProcessBus]) -> None:
    a, b = pair
    tx, rx = PythonCanIO(a), PythonCanIO(b)
    slot = tx.tx_slot(0x02E, 4)  # node 1 Set_Input_Torque
    got: list[tuple[int, int, bytes, int]] = []

    def handler(node: int, cmd: int, data: object, dlc: int) -> int:
        got.append((node, cmd, bytes(data), dlc))  # type: ignore[call-overload]
        return 0

    for i in range(3):
        slot.data[:] = bytes([i] * 4)
        assert tx.send(slot) == 0
    assert tx.send_frame(0x021, remote=True) == 0  # RTR: counted as ignored by the receiving side
    assert rx.poll(handler) == 3
    assert got == [(1, 0x0E, bytes([i] * 4), 4) for i in range(3)]
    assert rx.ignored == 1.0


def _same_run(a: object, b: object) -> None:
    ra, rb = a.sim, b.sim  # type: ignore[attr-defined]
    assert ra.data.shape == rb.data.shape
    assert np.array_equal(ra.data, rb.data, equal_nan=True)
    assert ra.switches == rb.switches and ra.theta_hat_final == rb.theta_hat_final
    for field in ("result", "bringup_log", "shutdown_log", "frames_to_drives", "frames_from_drives", "axis_states"):
        assert getattr(a, field) == getattr(b, field), field
    assert a.t0 == b.t0 and a.counters == b.counters  # type: ignore[attr-defined]


def test_lockstep_over_the_in_process_bus_equals_the_run_over_the_virtual_bus() -> None:
    sc = load_scenario("paper-multi")
    ours = run_lockstep(sc, duration=1.0)  # the default: an in-process pair
    theirs = run_lockstep(sc, duration=1.0, buses=virtual_buses())
    assert ours.result == "completed" and ours.sim.data.shape[0] == 1001
    _same_run(ours, theirs)


def test_lockstep_with_faults_over_the_in_process_bus_equals_the_run_over_the_virtual_bus() -> None:
    # The fault injector sits between the emulator and the port: frames lost, delayed and duplicated alike.
    sc = load_scenario("paper-single")
    faults = [parse_fault("loss:rate=0.05"), parse_fault("latency:delay=0.003,direction=both,start=0.2,duration=0.4")]
    ours = run_lockstep(sc, duration=1.0, faults=faults)
    theirs = run_lockstep(sc, duration=1.0, faults=faults, buses=virtual_buses())
    _same_run(ours, theirs)
    assert ours.injector is not None and theirs.injector is not None
    assert ours.injector.events == theirs.injector.events
