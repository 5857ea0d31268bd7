"""ODrive's ASCII protocol (USB CDC or UART): the lines the robot sends and the replies it reads (issue 29).

The protocol as ODrive firmware 0.5.6 implements it (``Firmware/communication/ascii_protocol.cpp``, fw-v0.5.6):

- a command is one line, ended by ``\\r``, ``\\n`` or ``!``; an empty line is a command too (it gets ``unknown
  command``), so the robot ends its lines with ``\\n`` alone; ``;`` starts a comment; a line over 256 bytes is dropped
  with the one after it;
- an optional GCode checksum: ``command*CS`` with CS the XOR of the bytes before ``*`` in decimal; a line whose
  checksum is wrong is ignored (no reply); a command that carried one gets its reply with one (``reply*CS\\r\\n``);
- the commands a drive loop uses: ``c AXIS TORQUE`` (torque control, [N m]; sets control_mode = TORQUE_CONTROL),
  ``v AXIS VEL [TORQUE_FF]`` (velocity control [turn/s], torque feed-forward [N m]), ``f AXIS`` (reply
  ``POS VEL`` in turns and turns/s, printf ``%f``: six decimals), ``u AXIS`` (feed the watchdog; ``c``, ``v``, ``p``,
  ``q``, ``t`` feed it too), ``r PROPERTY`` / ``w PROPERTY VALUE`` (the property tree from its root, e.g.
  ``axis0.requested_state``; ``r``'s reply is at most 9 characters), ``sc`` (clear errors), ``ss``/``se``/``sr``;
- replies end with ``\\r\\n``; errors are text: ``invalid command format``, ``invalid motor N``, ``invalid property``,
  ``unknown command``.

Line load, the figure that sets the loop rate a serial link allows (checked at configuration time by
:func:`line_load`): 8N1 framing is 10 bits a byte; per tick and axis the loop sends a command and a feedback request
and reads one feedback reply.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

#: Bits on the wire per byte: 8N1 (start, 8 data, stop).
BITS_PER_BYTE = 10
#: The firmware's longest line (MAX_LINE_LENGTH); longer ones are dropped.
MAX_LINE = 256
#: Decimals of a torque or velocity command: 1e-4 N m, 1e-4 turn/s (the f32 the firmware parses has more).
DECIMALS = 4
#: The reply to ``f``: two printf ``%f`` numbers, at most this long with its ``\r\n`` (|pos| < 1e6 turns).
MAX_FEEDBACK_REPLY = len(b"-999999.999999 -9999.999999\r\n")

# Parse results of :func:`parse_feedback` (a status, as the hot path returns them; never raised).
FEEDBACK_OK = 0
FEEDBACK_ERROR_REPLY = 1  # the drive answered with an error text (``invalid motor 3`` ...)
FEEDBACK_BAD_FORMAT = 2  # not two numbers
FEEDBACK_BAD_CHECKSUM = 3  # a reply with a checksum that does not match


def checksum(body: bytes | bytearray) -> int:
    """The GCode checksum of ``body``: the XOR of its bytes (ascii_protocol.cpp ``respond`` and ``process_line``)."""
    cs = 0
    for byte in body:
        cs ^= byte
    return cs


def command(body: bytes, with_checksum: bool = False) -> bytes:
    """One command line: ``body`` then ``*CS`` if ``with_checksum``, ended by ``\\n``."""
    if with_checksum:
        return b"%s*%d\n" % (body, checksum(body))
    return body + b"\n"


def torque_command(axis: int, torque: float, with_checksum: bool = False) -> bytes:
    """``c AXIS TORQUE``: torque control at ``torque`` [N m] on the motor (feeds the watchdog)."""
    return command(b"c %d %.*f" % (axis, DECIMALS, torque), with_checksum)


def velocity_command(axis: int, vel: float, torque_ff: float = 0.0, with_checksum: bool = False) -> bytes:
    """``v AXIS VEL TORQUE_FF``: velocity control at ``vel`` [turn/s] with a torque feed-forward [N m]."""
    return command(b"v %d %.*f %.*f" % (axis, DECIMALS, vel, DECIMALS, torque_ff), with_checksum)


def feedback_request(axis: int, with_checksum: bool = False) -> bytes:
    """``f AXIS``: asks for ``POS VEL`` [turn, turn/s]."""
    return command(b"f %d" % axis, with_checksum)


def watchdog_feed(axis: int, with_checksum: bool = False) -> bytes:
    """``u AXIS``: feeds the axis watchdog (no reply)."""
    return command(b"u %d" % axis, with_checksum)


def read_property(path: str, with_checksum: bool = False) -> bytes:
    """``r PATH``: read a property (reply: its value as text, at most 9 characters)."""
    return command(b"r " + path.encode("ascii"), with_checksum)


def write_property(path: str, value: float | int | bool, with_checksum: bool = False) -> bytes:
    """``w PATH VALUE``: write a property (no reply unless it fails)."""
    text = str(int(value)) if isinstance(value, bool | int) else repr(float(value))
    return command(b"w %s %s" % (path.encode("ascii"), text.encode("ascii")), with_checksum)


def split_reply(line: bytes | bytearray) -> tuple[bytes, bool, bool]:
    """A reply line without its ``\\r\\n`` and checksum: (body, had a checksum, the checksum matched)."""
    body = bytes(line).rstrip(b"\r\n")
    star = body.rfind(b"*")
    if star < 0:
        return body, False, True
    digits = body[star + 1 :]
    ok = digits.isdigit() and int(digits) == checksum(body[:star])
    return body[:star], True, ok


def parse_feedback(line: bytes | bytearray, out: list[float], at: int = 0) -> int:
    """The reply to ``f``: writes POS [turn] and VEL [turn/s] into ``out[at]``, ``out[at + 1]``; returns a
    ``FEEDBACK_*`` status (``out`` untouched unless FEEDBACK_OK)."""
    body, had, ok = split_reply(line)
    if had and not ok:
        return FEEDBACK_BAD_CHECKSUM
    parts = body.split()
    if len(parts) != 2:
        return FEEDBACK_ERROR_REPLY if body[:1].isalpha() else FEEDBACK_BAD_FORMAT
    try:
        pos = float(parts[0])
        vel = float(parts[1])
    except ValueError:
        return FEEDBACK_BAD_FORMAT
    if not (math.isfinite(pos) and math.isfinite(vel)):
        return FEEDBACK_BAD_FORMAT
    out[at] = pos
    out[at + 1] = vel
    return FEEDBACK_OK


@dataclass(frozen=True)
class LineLoad:
    """The serial link's load at a loop rate: bytes per tick each way and the fraction of the baud rate used."""

    rate: float  # [Hz] the loop rate
    baud: int  # [bit/s]
    tx_bytes: int  # robot -> drive, per tick
    rx_bytes: int  # drive -> robot, per tick (worst case: the longest feedback replies)
    tx_load: float  # fraction of the link each way (a UART is full duplex)
    rx_load: float
    max_rate: float  # [Hz] the highest loop rate the link carries at 100 % of its worse direction

    def fits(self, margin: float = 0.8) -> bool:
        """Both directions at most ``margin`` of the link (room for jitter, a retry, a property read)."""
        return self.tx_load <= margin and self.rx_load <= margin


def line_load(rate: float, baud: int, axes: int = 2, mode: str = "torque", with_checksum: bool = False) -> LineLoad:
    """The per-tick traffic of a loop at ``rate`` [Hz] over ``baud`` (8N1) driving ``axes`` axes in ``mode``
    (``"torque"``: ``c`` lines; ``"velocity"``: ``v`` lines with feed-forward), each tick a command and an ``f``
    per axis and the ``f`` replies, the numbers at their longest."""
    if not (rate > 0.0 and baud > 0 and axes > 0):
        raise ValueError(f"line_load: rate, baud and axes must be > 0, got {rate!r}, {baud!r}, {axes!r}")
    big = -99.9999  # the longest command number at DECIMALS (|torque| < 100 N m, |vel| < 100 turn/s)
    cmd = torque_command(9, big, with_checksum) if mode == "torque" else velocity_command(9, big, big, with_checksum)
    tx = axes * (len(cmd) + len(feedback_request(9, with_checksum)))
    rx = axes * (MAX_FEEDBACK_REPLY + (len(b"*255") if with_checksum else 0))
    per_s = baud / BITS_PER_BYTE
    return LineLoad(
        rate=rate,
        baud=baud,
        tx_bytes=tx,
        rx_bytes=rx,
        tx_load=tx * rate / per_s,
        rx_load=rx * rate / per_s,
        max_rate=per_s / max(tx, rx),
    )


class LineSplitter:
    """Bytes as a serial read returns them, into reply lines: a preallocated buffer, lines ended by ``\\n`` (the
    firmware ends each with ``\\r\\n``). A line longer than the buffer is dropped and counted (a garbled link)."""

    def __init__(self, size: int = MAX_LINE) -> None:
        self.buf = bytearray(size)
        self.n = 0
        self.dropped = 0
        self._skip = False

    def feed(self, data: bytes | bytearray, lines: list[bytes]) -> None:
        """Append ``data``; every complete line (with its ``\\r\\n``) goes to ``lines``."""
        start = 0
        end = len(data)
        while start < end:
            nl = data.find(b"\n", start)
            stop = end if nl < 0 else nl + 1
            piece = data[start:stop]
            if self._skip:  # inside an over-long line: drop to its end
                if nl >= 0:
                    self._skip = False
                    self.dropped += 1
            elif self.n + len(piece) > len(self.buf):
                self.n = 0
                if nl >= 0:
                    self.dropped += 1
                else:
                    self._skip = True
            else:
                self.buf[self.n : self.n + len(piece)] = piece
                self.n += len(piece)
                if nl >= 0:
                    lines.append(bytes(self.buf[: self.n]))
                    self.n = 0
            start = stop
