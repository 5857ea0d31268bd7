"""One classical CAN bus as on a wire, in simulated time: frame lengths with their real stuff bits, arbitration
(lowest id first), transmission time from the bit rate; and the drives' own oscillators (issue 24, item 4).

Everything here is pure and deterministic: the same submissions give the same deliveries, bit for bit, whatever
machine runs it; the drives' clocks are drawn from a seeded :class:`random.Random`.

**Frame length.** :func:`frame_bits` builds the frame's bit sequence (ISO 11898-1, CAN 2.0A/B: SOF, the
identifier, RTR, IDE, r0 (standard) or SRR, IDE, the 18-bit extension, RTR, r1, r0 (extended), the DLC, the data,
the CRC-15 with polynomial 0x4599 computed over SOF..data), counts the stuff bits the transmitter inserts over
SOF..CRC (after five equal bits the complement is inserted, and a stuff bit counts toward the next run), and adds
the fixed-form tail: CRC delimiter, ACK slot, ACK delimiter, 7 bits of EOF and the 3 bits of intermission (13 bits).
Without stuffing a standard frame of s bytes is 8s + 34 + 13 bits (8 bytes: 111); the worst case with stuffing is
8s + g + 13 + floor((g + 8s - 1) / 4) with g = 34 (standard) or 54 (extended): 135 bits for 8 bytes standard
(R. I. Davis, A. Burns, R. J. Bril, J. J. Lukkien, "Controller Area Network (CAN) schedulability analysis: Refuted,
revisited and revised", Real-Time Systems 35(3), 2007, eq. (1); the intermission's 3 bits are in its 13).

**The bus.** :class:`CanWire` holds the frames submitted (each ready to send from a time), and :meth:`CanWire.deliver`
resolves the bus up to a time: whenever the bus is idle at T (or at the earliest ready time when nothing is ready),
the frame of the lowest identifier among those ready at T starts (equal ids: the one submitted first), and
occupies the wire for ``frame_bits / bitrate`` seconds; a frame reaches its sink when its transmission completes.
Error frames, retransmissions and the bit-time tolerance of the receivers are not modelled.

**The drives' clocks.** :class:`DriveClock` maps global (simulated) time to a drive's own oscillator time and back:
a phase (the global time of the drive's local 0) and a drift in ppm. ODrive v3.6 clocks its STM32F405 from an
8 MHz crystal (its schematic's HSE); the crystal's figure is an assumption here, not a measurement: a common
+-20 ppm initial tolerance plus about +-30 ppm over temperature and ageing, so :data:`DEFAULT_MAX_DRIFT_PPM` = 50.
"""

from __future__ import annotations

import math
import random
import struct
from array import array
from collections import deque
from collections.abc import Callable
from typing import Any

CRC15_POLY = 0x4599
#: CRC delimiter, ACK slot, ACK delimiter, EOF (7), intermission (3).
TAIL_BITS = 13
#: The drift the drives' crystals are assumed to have at most [ppm] (see the module's docstring).
DEFAULT_MAX_DRIFT_PPM = 50.0


def _crc_table() -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte << 7
        for _ in range(8):
            crc = ((crc << 1) ^ CRC15_POLY) if crc & 0x4000 else (crc << 1)
            crc &= 0x7FFF
        table.append(crc)
    return tuple(table)


_CRC_TABLE = _crc_table()


def crc15(bits: int, n: int) -> int:
    """The CAN CRC-15 of the ``n``-bit sequence ``bits`` (most significant bit first): the bits beyond a whole number
    of bytes one at a time, then a byte at a time by table."""
    crc = 0
    lead = n & 7
    i = n - 1
    while i >= n - lead:
        nxt = ((bits >> i) & 1) ^ (crc >> 14)
        crc = (crc << 1) & 0x7FFF
        if nxt:
            crc ^= CRC15_POLY
        i -= 1
    shift = n - lead - 8
    table = _CRC_TABLE
    while shift >= 0:
        crc = ((crc << 8) & 0x7FFF) ^ table[((crc >> 7) ^ (bits >> shift)) & 0xFF]
        shift -= 8
    return crc


def crc15_bitwise(seq: list[int]) -> int:
    """The CRC-15 of a list of bits, one bit at a time as ISO 11898-1 states it (the reference for :func:`crc15`)."""
    crc = 0
    for b in seq:
        nxt = b ^ (crc >> 14)
        crc = (crc << 1) & 0x7FFF
        if nxt:
            crc ^= CRC15_POLY
    return crc


def _stuff_table() -> tuple[tuple[int, int], ...]:
    """For each stuffing state and input byte: (the state after it, the stuff bits inserted in it). A state is
    ``2 * (count - 1) + level`` for the last transmitted level (0/1) and how many equal bits end the stream (1..5,
    stuff bits included); state 10 is the empty stream (before SOF)."""
    return tuple(_stuff_run(state, byte, 8) for state in range(11) for byte in range(256))


def _stuff_run(state: int, bits: int, n: int) -> tuple[int, int]:
    """The ``n`` bits of ``bits`` (most significant first) sent from stuffing ``state`` (as :func:`_stuff_table`
    numbers them): the state after them and the stuff bits inserted among them (ISO 11898-1: after five equal bits,
    one of the other level, which counts towards the next run)."""
    level, count = (-1, 0) if state == 10 else (state & 1, (state >> 1) + 1)
    stuffed = 0
    for k in range(n - 1, -1, -1):
        b = (bits >> k) & 1
        if b == level:
            count += 1
        else:
            level, count = b, 1
        if count == 5:
            stuffed += 1
            level, count = 1 - level, 1
    return (10 if level < 0 else 2 * (count - 1) + level), stuffed


_STUFF = _stuff_table()


def stuff_count(bits: int, n: int) -> int:
    """How many stuff bits a transmitter inserts in the ``n``-bit sequence ``bits`` (most significant bit first):
    the leading bits beyond whole bytes one at a time, then a byte at a time through a state table."""
    lead = n & 7
    state, stuffed = _stuff_run(10, bits >> (n - lead), lead)
    shift = n - lead - 8
    table = _STUFF
    while shift >= 0:
        state, k = table[(state << 8) | ((bits >> shift) & 0xFF)]
        stuffed += k
        shift -= 8
    return stuffed


def _check(can_id: int, data: bytes | bytearray | memoryview, extended: bool, dlc: int | None) -> int:
    if not 0 <= can_id <= (0x1FFFFFFF if extended else 0x7FF):
        raise ValueError(f"{'29' if extended else '11'}-bit id expected, got {can_id:#x}")
    n = len(data) if dlc is None else dlc
    if not 0 <= n <= 15 or len(data) > 8:
        raise ValueError(f"a classical CAN frame has 0..8 bytes (DLC 0..15), got {len(data)} bytes, DLC {n}")
    return n


def unstuffed_sequence(
    can_id: int,
    data: bytes | bytearray | memoryview,
    extended: bool = False,
    remote: bool = False,
    dlc: int | None = None,
) -> tuple[int, int]:
    """The frame's bits from SOF to the last CRC bit before stuffing, as (an int, most significant bit first; its
    length). ``dlc``: the DLC field (default: the payload's length; a remote frame carries no data whatever it
    says)."""
    n = _check(can_id, data, extended, dlc)
    payload = b"" if remote else bytes(data)
    rtr = 1 if remote else 0
    if extended:  # SOF, base id 11, SRR (1), IDE (1), extension 18, RTR, r1, r0
        base, ext = can_id >> 18, can_id & 0x3FFFF
        head = (((((base << 1 | 1) << 1 | 1) << 18 | ext) << 1 | rtr) << 2) << 4 | n
        nhead = 1 + 11 + 1 + 1 + 18 + 1 + 2 + 4
    else:  # SOF, id 11, RTR, IDE (0), r0
        head = ((can_id << 1 | rtr) << 2) << 4 | n
        nhead = 1 + 11 + 1 + 2 + 4
    k = len(payload)
    bits = (head << (8 * k)) | int.from_bytes(payload, "big") if k else head
    nbits = nhead + 8 * k
    return (bits << 15) | crc15(bits, nbits), nbits + 15


def frame_bits(
    can_id: int,
    data: bytes | bytearray | memoryview,
    extended: bool = False,
    remote: bool = False,
    dlc: int | None = None,
) -> int:
    """The bits a CAN 2.0 data or remote frame takes on the wire: SOF..CRC with the stuff bits actually inserted for
    these bits, then CRC delimiter, ACK slot and delimiter, EOF and the intermission (see the module's docstring).
    ``dlc``: a remote frame's DLC (default 0; a data frame's is its payload's length). A standard data frame takes
    :func:`data_frame_bits` (the same number, 16 bits at a time); the rest :func:`frame_bits_reference`."""
    if not (extended or remote or dlc is not None) and 0 <= can_id <= 0x7FF and len(data) <= 8:
        return data_frame_bits(can_id, data)
    return frame_bits_reference(can_id, data, extended, remote, dlc)


def frame_bits_reference(
    can_id: int,
    data: bytes | bytearray | memoryview,
    extended: bool = False,
    remote: bool = False,
    dlc: int | None = None,
) -> int:
    """:func:`frame_bits` from the whole unstuffed sequence as one integer (the reference the fast path is tested
    against)."""
    bits, n = unstuffed_sequence(can_id, data, extended, remote, dlc)
    return n + stuff_count(bits, n) + TAIL_BITS


#: Per (11-bit id, DLC) of a data frame: the CRC register, the stuffing state and the stuff bits after its 19 header
#: bits (SOF, id, RTR, IDE, r0, DLC), made on first use.
_HEADERS: dict[int, tuple[int, int, int]] = {}


def _header_state(can_id: int, n: int) -> tuple[int, int, int]:
    bits = ((can_id << 1) << 2) << 4 | n  # SOF 0, id, RTR 0, IDE 0, r0 0, DLC
    crc = 0
    level, count, stuffed = -1, 0, 0
    for i in range(18, -1, -1):
        b = (bits >> i) & 1
        nxt = b ^ (crc >> 14)
        crc = (crc << 1) & 0x7FFF
        if nxt:
            crc ^= CRC15_POLY
        if b == level:
            count += 1
        else:
            level, count = b, 1
        if count == 5:
            stuffed += 1
            level, count = 1 - level, 1
    return crc, 2 * (count - 1) + level, stuffed


def _crc_table16() -> array[int]:
    """The CRC-15 register after 16 message bits ``w`` from a zero register, for every ``w``: two steps of the byte
    table composed. With a register ``crc``, the next 16 bits ``w`` give ``table16[(crc << 1) ^ w]`` (the register's
    15 bits line up with the first 15 of the 16 shifted in; the CRC is linear)."""
    table = _CRC_TABLE
    out = array("H", bytes(2 * 65536))
    i = 0
    for hi in range(256):
        c = table[hi]
        base = (c << 8) & 0x7FFF
        top = c >> 7
        for lo in range(256):
            out[i] = base ^ table[top ^ lo]
            i += 1
    return out


def _packed_stuff_rows() -> list[bytes]:
    """:data:`_STUFF` as one 256-byte row per state 0..10, each entry ``16 * stuffed + next state`` (a byte: at most
    2 stuff bits in 8 bits, states < 11)."""
    return [bytes(16 * k + st for st, k in _STUFF[state << 8 : (state + 1) << 8]) for state in range(11)]


def _stuff_table16() -> bytes:
    """For each stuffing state 0..9 (never 10, the empty stream, after the header) and 16 bits ``w``, at ``(state
    << 16) | w``: ``16 * stuffed + next state`` (at most 4 stuff bits in 16). Two byte-table steps composed: the row
    of the state after the high byte, its stuff counts raised by the high byte's (``bytes.translate``)."""
    rows = _packed_stuff_rows()
    add = [bytes((v + 16 * k) & 0xFF for v in range(256)) for k in range(3)]
    parts = []
    for state in range(10):
        for e in rows[state]:
            parts.append(rows[e & 15].translate(add[e >> 4]))
    return b"".join(parts)


def _tail_table() -> bytes:
    """For each stuffing state 0..9 and the CRC's 15 bits ``c``, at ``(state << 15) | c``: the stuff bits inserted
    in them (the high 8 through the byte table, the low 7 counted here once per state)."""
    rows = _packed_stuff_rows()
    tails = []  # per state: the stuff bits in each 7-bit tail
    for state in range(11):
        tails.append(bytes(_stuff_run(state, low, 7)[1] for low in range(128)))
    add = [bytes((v + k) & 0xFF for v in range(256)) for k in range(3)]
    return b"".join(tails[e & 15].translate(add[e >> 4]) for state in range(10) for e in rows[state])


# The fast path's tables (built at import, ~30 ms; 1.1 MB): 16 bits per lookup for the CRC and the stuffing, the
# CRC field's 15 bits in one.
_CRC16 = _crc_table16()
_STUFF16 = _stuff_table16()
_TAIL15 = _tail_table()
_STUFF8 = b"".join(_packed_stuff_rows())  # ``(state << 8) | byte``: 16 * stuffed + next state
_WORDS = [struct.Struct(f">{k}H").unpack_from for k in range(5)]  # a payload's whole 16-bit words, big-endian


def data_frame_bits(can_id: int, data: bytes | bytearray | memoryview) -> int:
    """:func:`frame_bits` of a standard (11-bit) data frame: the header's CRC and stuffing state cached per id and
    length, then the payload 16 bits at a time through the composed CRC and stuffing tables (an odd last byte
    through the byte tables), then the CRC's 15 bits through the tail table. Tested against
    :func:`frame_bits_reference` on random frames."""
    n = len(data)
    key = (can_id << 4) | n
    head = _HEADERS.get(key)
    if head is None:
        head = _HEADERS[key] = _header_state(can_id, n)
    crc, state, stuffed = head
    crc16 = _CRC16
    stuff16 = _STUFF16
    for w in _WORDS[n >> 1](data) if n > 1 else ():
        crc = crc16[(crc << 1) ^ w]
        e = stuff16[(state << 16) | w]
        stuffed += e >> 4
        state = e & 15
    if n & 1:
        byte = data[n - 1]
        crc = ((crc << 8) & 0x7FFF) ^ _CRC_TABLE[((crc >> 7) ^ byte) & 0xFF]
        e = _STUFF8[(state << 8) | byte]
        stuffed += e >> 4
        state = e & 15
    return 19 + 8 * n + 15 + stuffed + _TAIL15[(state << 15) | crc] + TAIL_BITS


def stuffed_sequence(bits: int, n: int) -> list[int]:
    """The ``n`` bits of ``bits`` (most significant first) as a transmitter sends them, stuff bits inserted (the
    tests' independent path: :func:`destuff` gives the bits back)."""
    out: list[int] = []
    level, count = -1, 0
    for i in range(n - 1, -1, -1):
        b = (bits >> i) & 1
        out.append(b)
        if b == level:
            count += 1
        else:
            level, count = b, 1
        if count == 5:
            out.append(1 - b)
            level, count = 1 - b, 1
    return out


def destuff(seq: list[int]) -> list[int]:
    """A receiver's view of a stuffed sequence: after five equal bits the next one is a stuff bit and is dropped
    (ValueError if it is not the complement: a stuff error)."""
    out: list[int] = []
    level, count = -1, 0
    skip = False
    for b in seq:
        if skip:
            if b == level:
                raise ValueError("stuff error: six equal bits")
            level, count, skip = b, 1, False
            continue
        out.append(b)
        if b == level:
            count += 1
        else:
            level, count = b, 1
        if count == 5:
            skip = True
    return out


def worst_case_bits(dlc: int, extended: bool = False) -> int:
    """Davis et al. (2007) eq. (1): the longest a frame of ``dlc`` bytes can be, stuff bits and intermission
    included."""
    g = 54 if extended else 34
    return 8 * dlc + g + TAIL_BITS + (g + 8 * dlc - 1) // 4


class CanWire:
    """One classical CAN bus at ``bitrate`` [bit/s], resolved in simulated time (see the module's docstring).

    **Senders.** Each node transmits its own frames in the order it queued them (the robot's SocketCAN queue is a
    FIFO, and a node's controller has one frame in arbitration at a time); arbitration picks the lowest identifier
    among the nodes' first frames. So the robot's Set_Controller_Mode, queued before its Set_Axis_State, reaches the
    drive first although its identifier is higher. A frame's sender is the robot (``to_robot`` false) or, for a
    drive's frame, its node id (the identifier's upper six bits), unless ``sender`` says otherwise.

    Causality: :meth:`deliver` may only be called with non-decreasing times, and it only starts transmissions whose
    start time is at or before its ``t``; a transmission it starts is final. A frame submitted with a ready time
    before the last resolved time (the last ``deliver``'s ``t``) is treated as ready at that time; so is a frame
    ready exactly then, if a transmission started at that instant already: it arbitrates at the next idle instant.
    """

    def __init__(self, bitrate: float) -> None:
        if not bitrate > 0.0:
            raise ValueError(f"bitrate must be > 0 bit/s, got {bitrate}")
        self.bitrate = float(bitrate)
        self._bit_time = 1.0 / self.bitrate
        # Each sender's frames not yet on the wire, in its own order: (t_ready, can_id, data, to_robot, remote,
        # duration, bits) tuples (no object per frame beyond the tuple). The same deques in a list, for the
        # arbitration's scans (no dict view per scan).
        self._queues: dict[int, deque[tuple[Any, ...]]] = {}
        self._senders: list[deque[tuple[Any, ...]]] = []
        self._waiting = 0  # frames in the queues
        self._on_wire: tuple[Any, ...] | None = None
        self._wire_end = 0.0
        self._idle_from = 0.0  # the bus is idle from here on (the end of the last transmission)
        #: the next time something happens on the bus (:meth:`next_event`), kept up to date by :meth:`submit`,
        #: :meth:`send` and :meth:`deliver`: a caller compares with it before calling :meth:`deliver`
        self.next_due = math.inf
        #: the ready time of the frames :meth:`send` queues (whoever sends sets it first)
        self.t_send = 0.0
        self.resolved = 0.0  # the last deliver()'s t
        self.frames = 0  # frames delivered
        self.bits = 0  # their bits on the wire
        self.busy_time = 0.0  # [s] time the wire carried a frame (started transmissions)
        self.max_queueing_delay = 0.0  # [s] the longest a frame waited from ready to the start of its transmission
        self.late_submissions = 0  # frames submitted with a ready time before the resolved time

    def submit(
        self,
        t_ready: float,
        can_id: int,
        data: bytes | bytearray | memoryview,
        to_robot: bool,
        remote: bool = False,
        dlc: int | None = None,
        extended: bool = False,
        sender: int | None = None,
    ) -> None:
        """A frame ready to send from ``t_ready`` [s] (a copy of ``data`` is kept); ``to_robot``: from a drive to the
        robot, else from the robot to the drives. ``remote``: an RTR frame of ``dlc`` (default 0). ``sender``: the
        transmitting node's queue (default: see the class docstring)."""
        if t_ready < self.resolved:
            t_ready = self.resolved
            self.late_submissions += 1
        if remote or extended or dlc is not None:
            payload = b"" if remote else bytes(data)
            bits = frame_bits(can_id, payload, extended, remote, dlc)
        else:  # the common case: a standard data frame (frame_bits' own fast path, without the call between)
            payload = bytes(data)
            bits = data_frame_bits(can_id, payload)
        if sender is None:
            sender = (can_id >> 5) & 0x3F if to_robot else -1
        self._enqueue(sender, (t_ready, can_id, payload, to_robot, remote, bits * self._bit_time, bits))

    def send(self, can_id: int, data: bytes | bytearray | memoryview) -> None:
        """A drive's standard data frame to the robot, ready at :attr:`t_send`: ``submit(t_send, can_id, data,
        True)``, without the general case's arguments (the drives' cyclic frames: an axis's ``emit``)."""
        t_ready = self.t_send
        if t_ready < self.resolved:
            t_ready = self.resolved
            self.late_submissions += 1
        payload = bytes(data)
        bits = data_frame_bits(can_id, payload)
        self._enqueue((can_id >> 5) & 0x3F, (t_ready, can_id, payload, True, False, bits * self._bit_time, bits))

    def _enqueue(self, sender: int, frame: tuple[Any, ...]) -> None:
        """``frame`` at the end of ``sender``'s queue; :attr:`next_due` moves to its start if that is earlier: with
        a frame on the wire, its end stays next; else the next start is max(earliest ready, idle), and the new
        frame's max(ready, idle) may be below the others'."""
        q = self._queues.get(sender)
        if q is None:
            q = self._queues[sender] = deque()
            self._senders.append(q)
        q.append(frame)
        self._waiting += 1
        if self._on_wire is None:
            start = frame[0]
            start = max(start, self._idle_from)
            self.next_due = min(self.next_due, start)

    @property
    def queued(self) -> int:
        """Frames submitted and not yet delivered (on the wire included)."""
        return self._waiting + (self._on_wire is not None)

    def _earliest(self) -> float:
        """The earliest ready time among the senders' first frames (inf: none)."""
        t = math.inf
        for q in self._senders:
            if q and q[0][0] < t:
                t = q[0][0]
        return t

    def next_event(self) -> float:
        """The next time something happens on the bus: the end of the frame on the wire, or the start of the next
        transmission (inf when nothing is queued). The same as :attr:`next_due`, computed from the queues."""
        if self._on_wire is not None:
            return self._wire_end
        if not self._waiting:
            return math.inf
        t = self._earliest()
        return t if t > self._idle_from else self._idle_from

    def deliver(
        self,
        t: float,
        to_drives: Callable[[int, bytes, bool], None],
        to_robot: Callable[[int, bytes, float], None],
    ) -> None:
        """Resolve the bus up to ``t`` [s] and hand every frame whose transmission completed by ``t`` to its sink, in
        completion order: ``to_drives(can_id, data, is_remote)``, ``to_robot(can_id, data, arrival_time)``. Before
        :attr:`next_due` it only moves :attr:`resolved` to ``t``."""
        if t < self.resolved:
            raise ValueError(f"deliver({t!r}) after deliver({self.resolved!r}): time must not go back")
        self.resolved = t
        senders = self._senders
        f = self._on_wire
        while True:
            if f is not None:
                end = self._wire_end
                if end > t:
                    self.next_due = end
                    return
                self._on_wire = None
                self._idle_from = end
                self.frames += 1
                self.bits += f[6]
                if f[3]:
                    to_robot(f[1], f[2], end)
                else:
                    to_drives(f[1], f[2], f[4])
            if not self._waiting:
                self.next_due = math.inf
                return
            # The first frame to start: the earliest ready among the senders' first frames, not before the bus is
            # idle; then arbitration among the first frames ready at that start (lowest id).
            start = math.inf
            for q in senders:
                if q:
                    ready = q[0][0]
                    start = min(start, ready)
            idle = self._idle_from
            start = max(start, idle)
            if start > t:
                self.next_due = start
                return
            best: deque[tuple[Any, ...]] | None = None
            best_id = 1 << 30
            for q in senders:
                if q:
                    head = q[0]
                    if head[0] <= start and head[1] < best_id:
                        best, best_id = q, head[1]
            assert best is not None
            f = best.popleft()
            self._waiting -= 1
            wait = start - f[0]
            self.max_queueing_delay = max(self.max_queueing_delay, wait)
            self.busy_time += f[5]
            self._on_wire = f
            self._wire_end = start + f[5]

    def load(self, elapsed: float) -> float:
        """The bus load over ``elapsed`` seconds: :attr:`busy_time` / ``elapsed``."""
        return self.busy_time / elapsed if elapsed > 0.0 else 0.0


class DriveClock:
    """A drive's own oscillator: its local time is ``(t - phase) * (1 + drift_ppm * 1e-6)`` at global time ``t``. So
    its local 0 is at global ``phase`` [s], and a drive ahead by ``drift_ppm`` > 0 counts a local period in
    ``period / (1 + drift_ppm * 1e-6)`` of global time (its cyclic frames come a little more often)."""

    def __init__(self, phase: float, drift_ppm: float) -> None:
        self.phase = float(phase)
        self.drift_ppm = float(drift_ppm)
        self.rate = 1.0 + self.drift_ppm * 1e-6  # local seconds per global second

    def local(self, t: float) -> float:
        """The drive's local time at global time ``t`` [s]."""
        return (t - self.phase) * self.rate

    def global_(self, t_local: float) -> float:
        """The global time [s] at which the drive's clock reads ``t_local`` (the inverse of :meth:`local`)."""
        return self.phase + t_local / self.rate

    def __repr__(self) -> str:
        return f"DriveClock(phase={self.phase!r}, drift_ppm={self.drift_ppm!r})"


def drive_clocks(
    seed: int, n: int, max_drift_ppm: float = DEFAULT_MAX_DRIFT_PPM, period: float = 0.001
) -> list[DriveClock]:
    """``n`` drives' clocks drawn from ``random.Random(seed)``: phases uniform in [0, ``period``) [s], drifts uniform
    in +-``max_drift_ppm``; the same seed gives the same clocks (on any machine and Python version: Random's
    Mersenne Twister and its ``random()`` are fixed)."""
    if n < 0 or not max_drift_ppm >= 0.0 or not period > 0.0:
        raise ValueError(
            f"drive_clocks needs n >= 0, max_drift_ppm >= 0, period > 0; got {n}, {max_drift_ppm}, {period}"
        )
    rng = random.Random(seed)
    out = []
    for _ in range(n):
        phase = rng.random() * period
        drift = (2.0 * rng.random() - 1.0) * max_drift_ppm
        out.append(DriveClock(phase, drift))
    return out


def robot_pattern_load(bitrate: float, period: float = 0.001, heartbeat_period: float = 0.1) -> float:
    """The analytic bus load of the robot's cyclic pattern at ``bitrate`` [bit/s], stuff bits left out (a lower
    bound: a frame's actual stuff bits come on top, at most :func:`worst_case_bits`): per ``period`` [s] two
    Set_Input_Torque frames (4 bytes) and two Get_Encoder_Estimates (8 bytes); two Heartbeats (8 bytes, 0.6) per
    ``heartbeat_period`` [s]."""
    per_period = 2 * (8 * 4 + 34 + TAIL_BITS) + 2 * (8 * 8 + 34 + TAIL_BITS)
    per_hb = 2 * (8 * 8 + 34 + TAIL_BITS)
    return (per_period / period + per_hb / heartbeat_period) / bitrate
