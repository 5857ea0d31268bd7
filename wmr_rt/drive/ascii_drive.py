"""ODrive's ASCII protocol over a serial line (USB CDC or UART) as a drive family (issue 29 item 3, D88).

One ODrive board, its two axes the two wheels (``[wheels.*] node_id`` is the axis number, 0 or 1), on
``[bus] interface = "serial"``, ``channel`` the port, ``baud`` its rate; the protocol is fw-v0.5.6's
(:mod:`wmr_rt.drive.odrive_ascii`).

Per tick the loop writes both axes' commands, each a fixed-width line with its GCode checksum (``c A +ddd.dddd*CCC``
torque [N m at the motor], or ``v A +ddd.dddd +fff.ffff*CCC`` velocity [turn/s] and torque feed-forward [N m at the
motor], 0 but with ``[controller] kind = "hybrid"``),
then, when the previous tick's requests are all answered, the requests of this tick: ``f A`` for both axes (the
replies are ``POS VEL`` [turn, turn/s]); every :data:`STATE_EVERY` ticks ``r axisA.current_state`` instead, and
half-way between those ``r axisA.error``: the axes' state and error word, what CAN Simple's heartbeat reports.
A reply carries no axis: replies are matched to requests in order (the board answers in order), and a request is
not repeated while one is unanswered, so a late reply is never taken for another axis's.

Every line of both directions carries a checksum: the firmware ignores a command whose checksum is wrong (its axis
then misses a command, and its feedback a reply: counted and, if it goes on, stale), and answers a checksummed
request with a checksummed reply. A reply whose checksum or shape is wrong, an error reply (``invalid property``...)
or one nothing asked for is a garbled line: the reply order can no longer be trusted, so both wheels are marked
faulted and the loop's next check stops the robot (``node_error``, the line in the stop's reason). A silent board
answers nothing: no feedback, and the loop stops with ``stale_feedback`` after ``[drive] stale_periods``.

The hot path allocates nothing: numbers are formatted into and parsed from preallocated ``bytearray`` buffers with
float arithmetic, digit by digit (small ints are cached), and the port is read and written through its file
descriptor (``io.FileIO.readinto`` / ``write``, non-blocking). pyserial opens and configures the port
(:meth:`SerialLink.open`).

Ticks on the feedback (``[loop] tick_on = "feedback"``, D85): :meth:`SerialLink.wait` blocks in ``select`` on the port
and a wake-up pipe, so a tick starts once both axes' ``f`` replies are in; the state and error ticks (2 of every
:data:`STATE_EVERY`), which ask for no ``f``, start at the fallback (deadline + margin). A reply's receive time is
the poll that read it (no kernel stamps on a tty): on the deadline the tick's own poll, so its feedback age reads
near 0 however long the reply waited (``tools.bench_fbsync --ascii`` prints the true age beside it).

The watchdog: ``c``/``v`` feed it every tick; bring-up feeds it with ``u A`` while it waits and writes the axes'
``config.watchdog_timeout`` (the configuration's ``[drive] watchdog_timeout``) and ``config.enable_watchdog``.
In velocity mode bring-up writes ``[controller.velocity]``'s gains (``controller.config.vel_gain``,
``vel_integrator_gain``) before the mode, as CAN Simple's Set_Vel_Gains.

The board reports no torque in velocity mode: :meth:`AsciiDrive.estimate_drive_torques` estimates it as CAN Simple
0.5's :meth:`~wmr_rt.drive.wheels.DriveIO.estimate_drive_torques` does (the same PI model; D88), for kind "hybrid"'s
identification filter.
"""

from __future__ import annotations

import contextlib
import io as _io
import math
import os
import select
import time
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

from wmr_rt.config.controller import VELOCITY_LOOP_KINDS, VelocityLoopConfig, WheelConfig
from wmr_rt.drive import odrive_ascii as oa
from wmr_rt.drive.bringup import BringupError, BringupSession, Timeouts
from wmr_rt.drive.frame_io import RX, TX
from wmr_rt.drive.interface import Bringup, Drive, WheelState, bounded
from wmr_rt.drive.odrive_can import AxisState

if TYPE_CHECKING:
    from wmr_rt.config.robot import RobotConfig

#: Ticks between two state requests (and between two error requests, half-way between those).
STATE_EVERY = 50
#: |position| above this many motor turns is implausible (as wheels.POSITION_LIMIT).
POSITION_LIMIT = 8388608.0
#: The largest command the fixed-width number carries: ``+ddd.dddd``.
NUMBER_LIMIT = 999.9999
NUMBER_WIDTH = 9
#: Bytes read per read call (a tick's replies are ~70; up to four reads a poll).
CHUNK = 256

_CLOSED_LOOP = int(AxisState.CLOSED_LOOP_CONTROL)
_fmod = math.fmod
_isfinite = math.isfinite
_NAN = math.nan
# what an expected reply is: (kind << 1) | wheel (0 right, 1 left)
_FEEDBACK, _STATE, _ERROR = 0, 1, 2
_PLUS, _MINUS, _DOT, _STAR, _SPACE, _CR, _NL, _ZERO = 43, 45, 46, 42, 32, 13, 10, 48


def fixed_line(body: bytes) -> bytearray:
    """``body`` with its checksum as three digits (``*CCC``) and ``\\n``: the fixed-width lines of the hot path."""
    return bytearray(b"%s*%03d\n" % (body, oa.checksum(body)))


class SerialLink:
    """A serial port as the ASCII family's transport: non-blocking reads and writes on its file descriptor; the
    counters and the error text the loop reports (:class:`~wmr_rt.drive.interface.Transport`); the flight log's tap
    told every write and every line read (``tap(direction, buffer, n)``: the first ``n`` bytes of ``buffer``, the
    caller's own, copied before the call returns; direction FrameIO's TX or RX)."""

    def __init__(self, fd: int, name: str, owner: Any = None) -> None:
        """``fd``: the port's descriptor (set non-blocking here); ``owner``: what holds it open (a pyserial
        ``Serial``), closed by :meth:`close`."""
        os.set_blocking(fd, False)
        self.fd = fd
        self.name = name
        self.owner = owner
        self._file = _io.FileIO(fd, "r+b", closefd=False)
        self._readinto = self._file.readinto
        self._write = self._file.write
        self.send_errors = float(0)
        self.rx_errors = float(0)
        self.dropped = float(0)
        self.last_error = ""
        self.clock: Callable[[], float] = time.monotonic
        self.tap: Callable[[float, Any, int], None] | None = None
        self.bytes_out = float(0)
        self.bytes_in = float(0)
        # The feedback wait (wait/wake): select(2) on the port and on a wake-up pipe; the lists made once.
        r, w = os.pipe2(os.O_NONBLOCK | os.O_CLOEXEC)
        self._wake_file = _io.FileIO(r, "rb", closefd=True)
        self._wake_w = w
        self._wake_buf = bytearray(64)
        self._watch = [fd, r]  # the port and the wake-up pipe; the pipe alone once the port is gone
        self._wake_only = [r]
        self._none: list[int] = []
        self._select = select.select
        self._bytes_at_ready = -1.0  # bytes_in when the port was last found ready (a float: no int per wait)

    @classmethod
    def open(cls, channel: str, baud: int) -> SerialLink:
        """Open ``channel`` (a device path) at ``baud`` 8N1 with pyserial (raw mode, no flow control)."""
        import serial  # type: ignore[import-untyped]  # pyserial ships no types

        port = serial.Serial(channel, baudrate=baud, timeout=0, write_timeout=0, exclusive=True)
        return cls(port.fileno(), f"serial:{channel}@{baud}", owner=port)

    @property
    def description(self) -> str:
        return self.name

    def set_clock(self, clock: Callable[[], float], simulated: bool = False) -> None:
        """The session's clock: the receive time of every reply."""
        self.clock = clock

    def set_tap(self, tap: Callable[[float, Any, int], None] | None) -> None:
        """Told every write (TX: its lines, each with its ``\\n``) and every line received (RX: without its
        ``\\n``), as ``tap(direction, buffer, n)`` (the flight log's serial records,
        :meth:`~wmr_rt.flightlog.producer.telemetry.TelemetrySource.serial_tap`); None: none."""
        self.tap = tap

    def own_threads(self) -> list[tuple[str, int]]:
        return []

    def read(self, buf: bytearray) -> int:
        """Whatever has arrived, into ``buf`` from its start: the byte count (0: nothing, or a failed read)."""
        try:
            n = self._readinto(buf)
        except OSError as exc:
            self._port_gone(f"read failed: {exc}")
            return 0
        if n is None:  # EAGAIN; a port with nothing to read and VMIN = 0 (pyserial's timeout=0) answers 0 instead
            return 0
        self.bytes_in += n
        return n

    def write(self, buf: bytearray) -> int:
        """All of ``buf`` or a failure: 0 sent, 1 failed (counted, the error text kept)."""
        try:
            n = self._write(buf)
        except OSError as exc:
            self.send_errors += 1.0
            self.last_error = f"{self.name}: write failed: {exc}"
            return 1
        if n != len(buf):
            self.send_errors += 1.0
            self.last_error = f"{self.name}: the port took {n or 0} of {len(buf)} bytes (the board is not reading)"
            return 1
        self.bytes_out += n
        tap = self.tap
        if tap is not None:
            tap(TX, buf, n)
        return 0

    #: :meth:`wait` blocks until bytes arrive (``[loop] tick_on = "feedback"``, D85).
    can_wait = True

    def wait(self, until: float) -> bool:
        """The feedback wait's block (D85, as :meth:`~wmr_rt.drive.frame_io.FrameIO.wait`): ``select(2)`` on the
        port and the wake-up pipe (a timeout to the microsecond: ``poll``'s milliseconds would overshoot a
        fallback by up to one) until bytes may be there for a read, at most until the session's clock reads
        ``until`` [s]. True: the port has input; False: the time is up, or :meth:`wake` (a stop request). No
        spinning: a port whose read fails, or that is found ready twice with nothing read in between (a hung-up
        terminal: a USB adapter pulled, a pty's other side closed), is left out from then on, and the wait blocks
        on the wake-up pipe alone to ``until`` (the loop's stale-feedback stop follows). Allocation-free but for
        the one-entry list ``select`` returns when it has something (its item array: one small allocation; an
        empty answer allocates nothing), measured by ``python -m tools.alloc_probe``."""
        remaining = until - self.clock()
        if remaining <= 0.0:
            return False
        ready = self._select(self._watch, self._none, self._none, remaining)[0]
        if not ready:
            return False
        port = False
        n = len(ready)
        i = 0
        while i < n:  # not a for loop: no iterator object
            if ready[i] == self.fd:
                port = True
            else:
                self._drain_wake()  # woken (a stop request: the loop looks at it next)
            i += 1
        if port:
            # Ready twice with no byte read between (the caller reads after each True): a hung-up terminal, whose
            # reads answer 0 (as an empty one does with VMIN = 0) while select says ready for ever.
            if self.bytes_in == self._bytes_at_ready:
                self._port_gone("the port hung up (ready with nothing to read: the device is gone)")
                return False
            self._bytes_at_ready = self.bytes_in
        return port

    def _drain_wake(self) -> None:
        """Empty the wake-up pipe (one wake-up ends one wait; several while none waited: one)."""
        with contextlib.suppress(OSError):
            while self._wake_file.readinto(self._wake_buf):
                pass

    def _port_gone(self, why: str) -> None:
        """The port failed or ended: counted, said, and left out of the wait (no wait returns at once on it)."""
        self.rx_errors += 1.0
        self.last_error = f"{self.name}: {why}"
        self._watch = self._wake_only

    def wake(self) -> None:
        """End a :meth:`wait` in progress at once (a stop request: safe from another thread and from a signal
        handler): a byte into the wake-up pipe (a full pipe holds a wake-up already)."""
        with contextlib.suppress(OSError):
            os.write(self._wake_w, b"w")

    def close(self) -> None:
        self._file.close()
        self._wake_file.close()
        with contextlib.suppress(OSError):
            os.close(self._wake_w)
        if self.owner is not None:
            self.owner.close()

    def __enter__(self) -> SerialLink:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class AsciiDrive(Drive):
    """Both wheels on one ODrive board over :class:`SerialLink` (module docstring)."""

    family = "ascii"
    io: SerialLink
    right: WheelState
    left: WheelState

    def __init__(
        self,
        link: SerialLink,
        right: WheelConfig,
        left: WheelConfig,
        velocity: VelocityLoopConfig | None = None,
        watchdog_timeout: float = 0.0,
    ) -> None:
        if right.node_id == left.node_id or {right.node_id, left.node_id} - {0, 1}:
            raise ValueError(f"the two wheels must be axes 0 and 1 of the board, got {right.node_id}, {left.node_id}")
        for w in (right, left):
            if w.torque_limit > NUMBER_LIMIT:
                raise ValueError(f"axis {w.node_id}: torque_limit {w.torque_limit} beyond the line's {NUMBER_LIMIT}")
        self.io = link
        self.velocity = velocity
        self.velocity_mode = velocity is not None
        self.watchdog_timeout = watchdog_timeout
        lim = velocity.vel_limit if velocity is not None else 0.0
        if lim > NUMBER_LIMIT:
            raise ValueError(f"vel_limit {lim} turn/s beyond the line's {NUMBER_LIMIT}")
        self.right = WheelState(right, lim)
        self.left = WheelState(left, lim)
        ar, al = right.node_id, left.node_id
        if velocity is not None:
            lines = (b"v %d +000.0000 +000.0000" % ar, b"v %d +000.0000 +000.0000" % al)
        else:
            lines = (b"c %d +000.0000" % ar, b"c %d +000.0000" % al)
        first = fixed_line(lines[0])
        self._cmd = first + fixed_line(lines[1])
        self._num = (4, len(first) + 4)  # where each axis's number starts
        ff = 5 + NUMBER_WIDTH  # the v line's second number, the feed-forward: after the first and a space
        self._ff_num = (ff, len(first) + ff)
        self._star = (len(lines[0]), len(first) + len(lines[1]))  # where each line's '*' is
        # the XOR of each line's bytes but its numbers: the checksum is that ^ the numbers'
        end = ff + NUMBER_WIDTH if velocity is not None else ff  # c lines: no second number
        self._fixed_xor = tuple(oa.checksum(b[:4] + b[4 + NUMBER_WIDTH : ff] + b[end:]) for b in lines)
        self._req_feedback = fixed_line(b"f %d" % ar) + fixed_line(b"f %d" % al)
        self._req_state = fixed_line(b"r axis%d.current_state" % ar) + fixed_line(b"r axis%d.current_state" % al)
        self._req_error = fixed_line(b"r axis%d.error" % ar) + fixed_line(b"r axis%d.error" % al)
        self._chunk = bytearray(CHUNK)
        self._line = bytearray(oa.MAX_LINE)
        self._ln = 0
        self._overlong = False
        self._expect = [0, 0, 0, 0, 0, 0, 0, 0]  # a ring of expected replies: (kind << 1) | wheel
        self._head = 0
        self._pending = 0
        self._ticks = float(0)  # requests sent (a float: counting allocates nothing)
        self._x = 0  # the XOR of the number last formatted
        self._value = 0.0  # the number last parsed
        self._poll_bound = self.poll  # bound once
        self.reset_counters()
        self.garbled = float(0)  # replies with a wrong checksum or shape, error replies, replies not asked for
        self.unanswered = float(0)  # ticks whose requests waited for the previous ones' replies
        self.garbled_line = b""  # the first garbled line (for the stop's reason)

    @classmethod
    def from_config(cls, link: SerialLink, cfg: RobotConfig) -> AsciiDrive:
        """The board a robot configuration states: its wheels (axes), ``[controller] kind``'s commands, its
        ``[drive] watchdog_timeout`` (written at bring-up)."""
        c = cfg.controller
        return cls(
            link,
            cfg.wheels.right,
            cfg.wheels.left,
            velocity=c.velocity if c.kind in VELOCITY_LOOP_KINDS else None,  # v lines
            watchdog_timeout=cfg.drive.watchdog_timeout,
        )

    # --- commands ---------------------------------------------------------------------------------------------

    def _put(self, buf: bytearray, at: int, x: float) -> float:
        """``x`` as ``+ddd.dddd`` at ``buf[at:at + 9]`` (rounded to 1e-4, |x| <= NUMBER_LIMIT); returns the value
        written (what the firmware's sscanf reads) and leaves its bytes' XOR in ``self._x``."""
        neg = x < 0.0
        q = (-x if neg else x) * 1e4 + 0.5
        q -= _fmod(q, 1.0)  # an integer-valued float: exact below 2^53
        value = q / 1e4
        sign = _MINUS if neg and q != 0.0 else _PLUS
        buf[at] = sign
        xor = sign ^ _DOT
        buf[at + 4] = _DOT
        d = _fmod(q, 10.0)
        q = (q - d) / 10.0
        c = _ZERO + int(d)
        buf[at + 8] = c
        xor ^= c
        d = _fmod(q, 10.0)
        q = (q - d) / 10.0
        c = _ZERO + int(d)
        buf[at + 7] = c
        xor ^= c
        d = _fmod(q, 10.0)
        q = (q - d) / 10.0
        c = _ZERO + int(d)
        buf[at + 6] = c
        xor ^= c
        d = _fmod(q, 10.0)
        q = (q - d) / 10.0
        c = _ZERO + int(d)
        buf[at + 5] = c
        xor ^= c
        d = _fmod(q, 10.0)
        q = (q - d) / 10.0
        c = _ZERO + int(d)
        buf[at + 3] = c
        xor ^= c
        d = _fmod(q, 10.0)
        q = (q - d) / 10.0
        c = _ZERO + int(d)
        buf[at + 2] = c
        xor ^= c
        c = _ZERO + int(_fmod(q, 10.0))
        buf[at + 1] = c
        self._x = xor ^ c
        return -value if sign == _MINUS else value

    def _put_checksum(self, buf: bytearray, star: int, cs: int) -> None:
        buf[star + 1] = _ZERO + cs // 100
        buf[star + 2] = _ZERO + (cs // 10) % 10
        buf[star + 3] = _ZERO + cs % 10

    def _command(self, w: WheelState, i: int, m: float) -> float:
        buf = self._cmd
        value = self._put(buf, self._num[i], m)
        self._put_checksum(buf, self._star[i], self._fixed_xor[i] ^ self._x)
        return value

    def _velocity(self, w: WheelState, i: int, speed: float, ff: float) -> None:
        """One axis of :meth:`encode_velocity`: as CAN Simple's ``DriveIO._encode_velocity``, the feed-forward
        mapped as a torque command and bounded by the torque limit, the speed by ``vel_limit`` (either clamped:
        ``saturated``; non-finite: 0, counted), both written into the line and its checksum updated."""
        f = bounded(w, ff * w.to_motor_torque, w.limit)
        ff_sat = w.saturated
        buf = self._cmd
        f = self._put(buf, self._ff_num[i], f)
        x = self._x
        m = self._put(buf, self._num[i], bounded(w, speed * w.to_motor_vel, w.vel_limit))
        if ff_sat:
            w.saturated = True
        self._put_checksum(buf, self._star[i], self._fixed_xor[i] ^ x ^ self._x)
        w.motor_vel = m
        w.applied_vel = m * w.to_wheel
        w.motor_ff = f
        w.applied_ff = f / w.to_motor_torque

    def encode(self, tau_right: float, tau_left: float) -> None:
        """``c`` lines: the wheel torques [N m] at the motor (clamped to its limit; non-finite: 0), as
        DriveIO.encode; ``applied`` is what the line carries (rounded to 1e-4 N m) mapped back to the wheel."""
        w = self.right
        m = self._command(w, 0, bounded(w, tau_right * w.to_motor_torque, w.limit))
        w.prev_motor_torque = w.motor_torque
        w.motor_torque = m
        w.applied = m / w.to_motor_torque
        w = self.left
        m = self._command(w, 1, bounded(w, tau_left * w.to_motor_torque, w.limit))
        w.prev_motor_torque = w.motor_torque
        w.motor_torque = m
        w.applied = m / w.to_motor_torque

    def encode_velocity(self, w_right: float, w_left: float, ff_right: float = 0.0, ff_left: float = 0.0) -> None:
        """``v`` lines: the wheel speeds [rad/s] at the motor [turn/s] (clamped to vel_limit; non-finite: 0) and the
        wheel torque feed-forwards [N m] (``kind = "hybrid"``; 0 for ``"velocity"``) at the motor [N m] (clamped to
        the torque limit; non-finite: 0), as DriveIO.encode_velocity; ``applied_vel``/``applied_ff`` are what the
        line carries (rounded to 1e-4) mapped back to the wheel."""
        self._velocity(self.right, 0, w_right, ff_right)
        self._velocity(self.left, 1, w_left, ff_left)

    def send(self) -> int:
        """Both command lines, then this tick's requests if the last ones are answered; failed writes."""
        io = self.io
        failed = io.write(self._cmd)
        if self._pending != 0:
            self.unanswered += 1.0
            return failed
        self._ticks += 1.0
        phase = _fmod(self._ticks, STATE_EVERY)
        if phase == 0.0:
            kind, req = _STATE, self._req_state
        elif phase == STATE_EVERY // 2:
            kind, req = _ERROR, self._req_error
        else:
            kind, req = _FEEDBACK, self._req_feedback
        ring = self._expect
        at = (self._head + self._pending) & 7
        ring[at] = kind << 1
        ring[(at + 1) & 7] = (kind << 1) | 1
        self._pending += 2
        return failed + io.write(req)

    # --- replies ----------------------------------------------------------------------------------------------

    def poller(self) -> Callable[[], int]:
        return self._poll_bound

    def poll(self) -> int:
        """Read what arrived and take every complete reply; returns the replies taken."""
        io = self.io
        chunk = self._chunk
        line = self._line
        size = oa.MAX_LINE
        taken = 0
        reads = 0
        while reads < 4:
            n = io.read(chunk)
            if n == 0:
                break
            reads += 1
            t = io.clock()
            ln = self._ln
            i = 0
            while i < n:
                c = chunk[i]
                i += 1
                if c == _NL:
                    if self._overlong:
                        self._overlong = False
                        self._garbled(line, 0)
                    else:
                        self._reply(line, ln, t)
                        taken += 1
                    ln = 0
                elif ln < size:
                    line[ln] = c
                    ln += 1
                else:
                    self._overlong = True
                    ln = 0
            self._ln = ln
            if n < CHUNK:
                break
        return taken

    def _number(self, line: bytearray, j: int, end: int) -> int:
        """A ``%f`` number at ``line[j:end]`` into ``self._value``: the index after it, or -1 (not a number)."""
        neg = False
        if j < end and line[j] == _MINUS:
            neg = True
            j += 1
        ip = 0.0
        digits = 0
        while j < end:
            c = line[j]
            if 48 <= c <= 57:
                ip = ip * 10.0 + (c - 48)
                digits += 1
                j += 1
            else:
                break
        if digits == 0:
            return -1
        if j < end and line[j] == _DOT:
            j += 1
            frac = 0.0
            scale = 1.0
            while j < end:
                c = line[j]
                if 48 <= c <= 57:
                    frac = frac * 10.0 + (c - 48)
                    scale *= 10.0
                    j += 1
                else:
                    break
            ip += frac / scale
        self._value = -ip if neg else ip
        return j

    def _reply(self, line: bytearray, ln: int, t: float) -> None:
        """One reply line (without its ``\\n``): its checksum, then what the oldest request asked for."""
        tap = self.io.tap
        if tap is not None:
            tap(RX, line, ln)
        end = ln
        if end > 0 and line[end - 1] == _CR:
            end -= 1
        star = -1
        xor = 0
        j = 0
        while j < end:
            c = line[j]
            if c == _STAR:
                star = j
                break
            xor ^= c
            j += 1
        if star < 0 or self._pending == 0:
            self._garbled(line, ln)
            return
        cs = 0.0
        j = star + 1
        if j == end:
            self._garbled(line, ln)
            return
        while j < end:
            c = line[j]
            if not 48 <= c <= 57:
                self._garbled(line, ln)
                return
            cs = cs * 10.0 + (c - 48)
            j += 1
        if cs != xor:
            self._garbled(line, ln)
            return
        code = self._expect[self._head]
        self._head = (self._head + 1) & 7
        self._pending -= 1
        w = self.left if code & 1 else self.right
        kind = code >> 1
        j = self._number(line, 0, star)
        if j < 0:
            self._garbled(line, ln)
            return
        if kind != _FEEDBACK:  # one unsigned integer
            if j != star:
                self._garbled(line, ln)
                return
            v = self._value
            if kind == _STATE:
                w.axis_state = int(v)
                w.heartbeats += 1.0
            else:
                w.axis_error = v != 0.0
            w.fault = w.axis_error or w.axis_state != _CLOSED_LOOP
            return
        pos = self._value
        if j >= star or line[j] != _SPACE:
            self._garbled(line, ln)
            return
        j = self._number(line, j + 1, star)
        if j != star:
            self._garbled(line, ln)
            return
        vel = self._value
        if abs(vel) > w.speed_limit or abs(pos) > POSITION_LIMIT:
            self.out_of_range += 1.0
            return
        if w.age == 0.0:
            self.extra_feedback += 1.0
        k = w.to_wheel
        w.angle = k * pos
        w.speed = k * vel
        w.rx_time = t
        w.age = 0.0
        w.received += 1.0

    def _garbled(self, line: bytearray, ln: int) -> None:
        """A reply that cannot be trusted: both wheels faulted (the loop stops), the first such line kept."""
        self.garbled += 1.0
        if self._pending > 0:  # it took a reply's place: the request it answered is done with
            self._head = (self._head + 1) & 7
            self._pending -= 1
        if not self.garbled_line:
            self.garbled_line = bytes(line[:ln]) or b"(a line over the firmware's 256 bytes)"
            self.io.last_error = f"{self.io.name}: garbled reply {self.garbled_line!r}: the reply order is lost"
        self.right.fault = True
        self.left.fault = True
        self.right.axis_error = True
        self.left.axis_error = True

    def forget_replies(self) -> None:
        """Drop the expected replies and a part line (after bring-up, which talks to the board itself)."""
        self._pending = 0
        self._head = 0
        self._ln = 0
        self._overlong = False

    def bringup(
        self,
        clock: Callable[[], float],
        sleep: Callable[[float], None],
        timeouts: Any,
        on_line: Callable[[str], None] | None = None,
    ) -> Bringup:
        return AsciiBringup(self, clock, sleep, timeouts, on_line)


_STATE_NAMES = {int(s): s.name for s in AxisState}


class AsciiBringup(BringupSession[AsciiDrive, SerialLink]):
    """Bring-up and shutdown of the board (the drive interface's :class:`~wmr_rt.drive.interface.Bringup`):
    request and reply, one line at a time, with the session's clock and sleep.

    Bring-up: the firmware version (``r fw_version_*``: a board that does not answer within ``timeouts.heartbeat``
    stops here, named), ``sc`` (clear errors), per axis ``config.watchdog_timeout`` and ``config.enable_watchdog``
    (``[drive] watchdog_timeout``), in velocity mode the two gains, the zero command (``c A 0``, or ``v A 0 0``: the
    control mode), ``w axisA.requested_state 8``; then, feeding the watchdogs (``u A``) while it waits up to
    ``timeouts.closed_loop``, ``r axisA.current_state`` = 8 and ``r axisA.error`` = 0 on both, and an ``f A`` reply.
    Any failure raises :class:`~wmr_rt.drive.bringup.BringupError` naming the axis, after the shutdown. Shutdown:
    the zero command and ``w axisA.requested_state 1`` to both, confirmed by ``r axisA.current_state``."""

    def __init__(
        self,
        drive: AsciiDrive,
        clock: Callable[[], float],
        sleep: Callable[[float], None],
        timeouts: Timeouts | None,
        on_line: Callable[[str], None] | None,
    ) -> None:
        super().__init__(drive, drive.io, clock, sleep, timeouts, on_line)
        self.axes = ((drive.right.node_id, "right wheel"), (drive.left.node_id, "left wheel"))
        self._buf = bytearray(CHUNK)
        self._rx = bytearray()
        self._skip = 0  # replies still owed to the loop's last requests: not this one's

    def waiting(self) -> str:
        axes = ", ".join(f"{a} ({name})" for a, name in self.axes)
        return f"waiting for the ODrive's replies (axes {axes}) on {self.io.description}"

    # --- one line at a time -----------------------------------------------------------------------------------

    def _tap_line(self, nl: int) -> None:
        """The line at the start of what has arrived (``nl`` its ``\\n``) to the flight log's tap, then dropped."""
        tap = self.io.tap
        if tap is not None:
            tap(RX, self._rx, nl)
        del self._rx[: nl + 1]

    def _drain(self) -> None:
        """Drop what has arrived (each line told to the tap); the loop's requests still unanswered are owed replies
        that come first."""
        self._skip += self.drive._pending
        self.drive.forget_replies()
        while True:
            n = self.io.read(self._buf)
            if n == 0:
                break
            self._rx += self._buf[:n]
        nl = self._rx.find(b"\n")
        while nl >= 0:
            self._tap_line(nl)
            self._skip = max(0, self._skip - 1)
            nl = self._rx.find(b"\n")

    def send(self, body: bytes) -> None:
        """One command line (checksummed); a failed write is a BringupError."""
        if self.io.write(bytearray(oa.command(body, with_checksum=True))) != 0:
            raise BringupError(f"sending {body.decode()!r} failed: {self.io.last_error}")

    def query(self, body: bytes, timeout: float) -> str | None:
        """Send ``body`` and wait up to ``timeout`` for its reply (checked, without its checksum); None: none."""
        self._drain()
        self.send(body)
        end = self.clock() + timeout
        while True:
            n = self.io.read(self._buf)
            if n:
                self._rx += self._buf[:n]
                nl = self._rx.find(b"\n")
                while nl >= 0 and self._skip > 0:  # a reply to the loop's last requests
                    self._tap_line(nl)
                    self._skip -= 1
                    nl = self._rx.find(b"\n")
                if nl >= 0:
                    reply = bytes(self._rx[: nl + 1])
                    self._tap_line(nl)
                    text, had, ok = oa.split_reply(reply)
                    if not (had and ok):
                        raise BringupError(f"a garbled reply to {body.decode()!r}: {reply!r}")
                    return text.decode("ascii", "replace")
            if self.clock() >= end:
                return None
            self.sleep(self.timeouts.poll_interval)

    def _read_int(self, path: str, timeout: float) -> int | None:
        reply = self.query(b"r " + path.encode(), timeout)
        if reply is None:
            return None
        try:
            return int(reply)
        except ValueError:
            raise BringupError(f"r {path}: the board answered {reply!r}") from None

    def _zero(self) -> None:
        vel = self.drive.velocity_mode
        for a, _ in self.axes:
            self.send(b"v %d 0 0" % a if vel else b"c %d 0" % a)

    # --- the Bringup ------------------------------------------------------------------------------------------

    def bring_up(self) -> list[str]:
        t = self.timeouts
        d = self.drive
        vel = d.velocity
        if vel is not None:
            mode = f"velocity mode (vel_gain {vel.vel_gain:g}, vel_integrator_gain {vel.vel_integrator_gain:g})"
        else:
            mode = "torque mode"
        try:
            fw = []
            for part in ("major", "minor", "revision"):
                v = self._read_int(f"fw_version_{part}", t.heartbeat)
                if v is None:
                    raise BringupError(
                        f"the ODrive on {self.io.description} does not answer (no reply to 'r fw_version_{part}'"
                        f" within {t.heartbeat:g} s): is it powered, on this port, at this baud rate?"
                    )
                fw.append(str(v))
            self.say(f"board on {self.io.description}: firmware {'.'.join(fw)}")
            self.send(b"sc")
            for a, _ in self.axes:
                self.send(b"w axis%d.config.watchdog_timeout %r" % (a, float(d.watchdog_timeout)))
                self.send(b"w axis%d.config.enable_watchdog %d" % (a, 1 if d.watchdog_timeout > 0.0 else 0))
                if vel is not None:  # the gains before the mode: the loop never runs with the previous ones
                    self.send(b"w axis%d.controller.config.vel_gain %r" % (a, float(vel.vel_gain)))
                    self.send(
                        b"w axis%d.controller.config.vel_integrator_gain %r" % (a, float(vel.vel_integrator_gain))
                    )
            self._zero()
            for a, _ in self.axes:
                self.send(b"w axis%d.requested_state %d" % (a, _CLOSED_LOOP))
            end = self.clock() + t.closed_loop
            states: dict[int, tuple[int | None, int | None]] = {}
            while True:
                for a, _ in self.axes:
                    self.send(b"u %d" % a)
                    states[a] = (
                        self._read_int(f"axis{a}.current_state", t.poll_interval * 10 + 0.01),
                        self._read_int(f"axis{a}.error", t.poll_interval * 10 + 0.01),
                    )
                if all(s == (_CLOSED_LOOP, 0) for s in states.values()) or self.clock() >= end:
                    break
                self.sleep(t.poll_interval)
            for a, name in self.axes:
                state, error = states[a]
                if (state, error) != (_CLOSED_LOOP, 0):
                    shown = "no reply" if state is None else _STATE_NAMES.get(state, f"state {state}")
                    raise BringupError(
                        f"axis {a} ({name}) did not enter CLOSED_LOOP_CONTROL within {t.closed_loop:g} s: {shown},"
                        f" error {error}"
                    )
                reply = self.query(b"f %d" % a, t.closed_loop)
                if reply is None or oa.parse_feedback(reply.encode(), [0.0, 0.0]) != oa.FEEDBACK_OK:
                    raise BringupError(f"axis {a} ({name}): no feedback reply to 'f {a}' (got {reply!r})")
                self.say(f"axis {a} ({name}): CLOSED_LOOP_CONTROL, {mode}, no errors")
        except BaseException:
            self.shut_down()
            raise
        self._zero()
        d.forget_replies()
        for w in (d.right, d.left):
            w.axis_state = _CLOSED_LOOP
            w.axis_error = False
            w.fault = False
        return self.log

    def shut_down(self) -> list[str]:
        """The zero command and IDLE to both axes, confirmed by their state where the board answers. Never raises
        for the link."""
        out: list[str] = []
        try:
            self._zero()
            for a, _ in self.axes:
                self.send(b"w axis%d.requested_state %d" % (a, int(AxisState.IDLE)))
        except BringupError as exc:
            out.append(f"shutdown: {exc}")
        for a, name in self.axes:
            try:
                state = self._read_int(f"axis{a}.current_state", self.timeouts.shutdown)
            except BringupError as exc:
                state = None
                out.append(f"shutdown: {exc}")
            idle = state == int(AxisState.IDLE)
            out.append(f"axis {a} ({name}): {'IDLE' if idle else 'IDLE requested, not confirmed'}")
        self.drive.forget_replies()
        self.log.extend(out)
        return out
