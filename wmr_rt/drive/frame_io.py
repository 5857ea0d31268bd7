"""CAN frame I/O behind one small interface, with the per-tick calls allocation-conscious.

- :class:`PythonCanIO` wraps any python-can bus (virtual, socketcan, slcan, ...). It reuses one
  ``can.Message`` per transmitted id; python-can itself allocates per frame (the virtual bus deep-copies every
  message, ``recv`` builds a new ``Message``) — measured figures are in the closing notes and in
  ``tools/alloc_probe.py``.
- :class:`RawCanIO` talks to a raw ``AF_CAN`` socket directly: ``send`` of a preallocated 16-byte
  ``struct can_frame`` and ``recv_into`` preallocated slots, filled by a receiver thread blocked in
  ``recv_into`` (a non-blocking read would raise, and so allocate, whenever the queue is empty). It allocates
  nothing per frame. It also runs on any datagram socket carrying 16-byte frames, which is how it is tested
  where the kernel has no CAN. Its receiver survives receive errors (counted, the last one's text kept, a short
  back-off, then it reads again) and stops within a bounded time on :meth:`RawCanIO.close`.

Receive times: while a frame is handed to the handler, :attr:`FrameIO.rx_time` is the time it was received, on the
session's clock (:meth:`FrameIO.set_clock`), from the best source the backend has (:attr:`FrameIO.stamps`):

- ``"epoch"`` (:class:`PythonCanIO`'s default): python-can's ``Message.timestamp``, seconds since the epoch on
  ``time.time()``'s clock: socketcan's kernel receive time (``SO_TIMESTAMP``), the ``virtual`` and in-process buses'
  send time, slcan's parse time. Mapped to the session's clock by the offset ``clock() - time.time()`` taken at each
  poll (so a step of the wall clock moves no age by more than a poll's); a frame without a timestamp (0) gets the
  poll's time;
- ``"session"``: ``Message.timestamp`` is on the session's clock already (the lockstep harness's in-process bus,
  stamped with the simulated time, :mod:`hil.inprocess_bus`);
- ``"receiver"`` (:class:`RawCanIO`): the session's clock read by the receiver thread as its ``recv_into`` returns
  (kernel stamps would need ``recvmsg``, which builds a list, a tuple and a bytes object per frame): later than
  the kernel's stamp by the receiver thread's wake-up, which runs SCHED_FIFO above the loop;
- ``"poll"``: the time of the poll that delivered the frame (no timestamp source; a simulated session over a bus
  that stamps on the wall clock, whose times mean nothing on the simulated clock).

Waiting for a frame (the control loop's ``[loop] tick_on = "feedback"``, decision D85): :meth:`FrameIO.wait` blocks
until a frame may be there for :meth:`FrameIO.poll`, or until a time on the session's clock, without spinning.
:class:`PythonCanIO` blocks in python-can's ``recv`` with a timeout (at most :attr:`PythonCanIO.WAIT_SLICE` at a time,
so a stop request is seen within that) and holds the frame it returns for the next poll; :class:`RawCanIO` blocks on
a lock its receiver thread releases when it publishes a frame (and :meth:`FrameIO.wake` releases at once). A backend
without a way to block (``can_wait`` False) answers at once, and the loop sleeps to its fallback instead.

Received frames reach a handler as ``handler(node_id, cmd_id, data, dlc)``: the CAN Simple split of an
11-bit id (``node_id = id >> 5``, ``cmd_id = id & 0x1F``). Both halves are small ints, which CPython caches,
whereas building the full id above 256 would allocate an int per frame. Extended-id, remote and error frames
are counted and not delivered.
"""

from __future__ import annotations

import contextlib
import errno
import socket
import struct
import threading
import time
from abc import ABC, abstractmethod
from array import array
from collections.abc import Callable
from typing import Any, Self

try:
    from termios import error as _termios_error
except ImportError:  # pragma: no cover - not a POSIX system: no serial drain to interrupt
    _termios_error = None  # type: ignore[assignment,misc]

#: ``handler(node_id, cmd_id, data, dlc) -> int``; the return value is ignored by the I/O layer.
FrameHandler = Callable[[int, int, Any, int], int]
#: ``tap(direction, node_id, cmd_id, data, dlc)``: sees every frame sent and every frame delivered (the flight log).
FrameTap = Callable[[float, int, int, Any, int], None]
#: Tap directions (floats: they go straight into the recorder's rows). A remote (RTR) frame adds :data:`REMOTE`.
RX = 0.0
TX = 1.0
REMOTE = 2.0

SEND_OK = 0
SEND_FAILED = 1

#: The most reads one :meth:`PythonCanIO.poll` makes (frames and empty reads of a partial slcan line): a tick reads
#: a handful of frames, a backlog after a stall drains over a few ticks, and input that arrives as fast as a loaded
#: machine parses it cannot hold the tick (and its stop checks) forever.
POLL_READS = 256

CAN_EFF_FLAG = 0x80000000
CAN_RTR_FLAG = 0x40000000
CAN_ERR_FLAG = 0x20000000
_CAN_FRAME = struct.Struct("=IB3x8s")  # struct can_frame: id, len, pad, res0, len8_dlc, data[8]
_RX_HEADER = struct.Struct("<BBxBB")  # id bytes 0, 1, flags byte 3 (EFF/RTR/ERR), len
CAN_FRAME_SIZE = _CAN_FRAME.size  # 16
_wall = time.time  # the epoch clock python-can's Message.timestamp is on


class TxSlot:
    """A transmit buffer for one identifier: pack the payload into ``data``, then ``FrameIO.send(slot)``."""

    def __init__(self, can_id: int, data: Any, native: Any) -> None:
        self.can_id = can_id
        self.node_id = can_id >> 5  # the CAN Simple split, once (small ints: the tap allocates nothing)
        self.cmd_id = can_id & 0x1F
        self.data = data  # writable buffer of exactly dlc bytes
        self.dlc = len(data)
        self.native = native  # the backend's object (a can.Message, or the whole can_frame bytearray)


class FrameIO(ABC):
    """A CAN bus as the control loop sees it.

    ``can_wait``: :meth:`wait` blocks until a frame arrives (else it returns False at once).

    Template methods: :meth:`send`, :meth:`send_frame` and :meth:`poll` are the public calls; a backend implements
    ``_send``, ``_send_frame`` and ``_poll``. The public calls hand every frame sent and every frame delivered to
    ``tap`` when one is set (the flight recorder's: the log holds every frame of the session, bring-up and shutdown
    included), allocation-free on the hot path.
    """

    can_wait = False

    def __init__(self) -> None:
        self._last_error = ""  # the interface's own message for the last send failure (see last_error)
        self.send_errors = 0.0  # float counters: no allocation on the hot path
        self.interrupted_drains = 0.0  # sends whose serial drain a signal interrupted (sent all the same)
        self.ignored = 0.0  # extended-id, remote and error frames not delivered
        self.dropped = 0.0  # frames lost because a receive buffer was full
        self.rx_errors = 0.0  # receive calls that failed (malformed input, interface errors)
        self.rx_error = ""  # the interface's own message for the last failed receive (set only on failure)
        self.rx_since_error = 0.0  # frames received after the last failed receive
        self.tap: FrameTap | None = None
        self._handler: FrameHandler | None = None
        self._tapped: FrameHandler = self._deliver_tapped  # bound once: no method object per poll
        #: [s] on the session's clock: when the frame being handed to the handler was received (see the module's
        #: docstring); valid during the handler's call.
        self.rx_time = float("nan")
        #: where :attr:`rx_time` comes from: ``"epoch"``, ``"session"``, ``"receiver"`` or ``"poll"``.
        self.stamps = "poll"
        self._clock: Callable[[], float] = time.monotonic  # the session's clock (set_clock)

    def set_clock(self, clock: Callable[[], float], simulated: bool = False) -> None:
        """Give :attr:`rx_time` on ``clock``, the session's (at its configure, before any frame is read). In
        ``simulated`` time a backend's wall-clock stamps (``"epoch"``) mean nothing: the poll's time is used."""
        self._clock = clock
        if simulated and self.stamps == "epoch":
            self.stamps = "poll"

    def now(self) -> float:
        """The session's clock now (:meth:`set_clock`): for a family that stamps its feedback with the instant it
        asked for it (CiA 402's SYNC) rather than the instant it arrived."""
        return self._clock()

    def set_tap(self, tap: FrameTap | None) -> None:
        """Hand every frame sent and every frame delivered from now on to ``tap`` (the flight recorder's, set by the
        session at its configure: bring-up's first frame to shutdown's last); ``None`` removes it."""
        self.tap = tap

    @property
    def last_error(self) -> str:
        """What went wrong last, for messages (a safe stop's reason): the last failed send's message, then the
        last failed receive's with the count, e.g. ``receive error: [Errno 100] Network is down (3 receive errors,
        none received since)``; "" if nothing failed. Not for the hot path (it builds a string)."""
        send = self._last_error
        rx = self.rx_error
        if not rx:
            return send
        n = self.rx_errors
        since = self.rx_since_error
        text = f"receive error: {rx} ({n:.0f} receive error{'' if n == 1.0 else 's'}, " + (
            "none received since)" if since == 0.0 else f"{since:.0f} frames received since)"
        )
        return f"{send}; {text}" if send else text

    @last_error.setter
    def last_error(self, text: str) -> None:
        self._last_error = text

    def _receive_failed(self, text: str) -> None:
        """Account one failed receive (``text``: the interface's message)."""
        self.rx_errors += 1.0
        self.rx_error = text
        self.rx_since_error = 0.0

    def wait(self, until: float) -> bool:
        """Block until a frame may be there for :meth:`poll`, at most until the session's clock reads ``until`` [s]:
        True when one may be, False when the time is up, on :meth:`wake`, or earlier (a slice of the backend's
        blocking call; the caller looks at its clock and waits again). Allocation-free; never raises for a failed
        receive (counted as in :meth:`poll`). This base cannot block: False at once (``can_wait`` False)."""
        return False

    def wake(self) -> None:  # noqa: B027 - optional: a backend whose wait cannot be cut short
        """End a :meth:`wait` in progress (a stop request: safe from another thread and from a signal handler)."""

    def own_threads(self) -> list[tuple[str, int]]:
        """Start the backend's own threads if it has any (and they are not started yet) and return the name and
        native thread id of each: the session gives them the real-time policy after its set-up. Default: none."""
        return []

    @abstractmethod
    def tx_slot(self, can_id: int, dlc: int) -> TxSlot:
        """Preallocate the transmit buffer for an 11-bit id (configure time)."""

    def send(self, slot: TxSlot) -> int:
        """Transmit a slot's current payload: :data:`SEND_OK`, or :data:`SEND_FAILED` with ``last_error`` set."""
        r = self._send(slot)
        tap = self.tap
        if r == SEND_OK and tap is not None:
            tap(TX, slot.node_id, slot.cmd_id, slot.data, slot.dlc)
        return r

    def poll(self, handler: FrameHandler) -> int:
        """Deliver every frame received since the last call; returns how many were delivered."""
        if self.stamps == "poll":
            self.rx_time = self._clock()
        if self.tap is None:
            return self._poll(handler)
        self._handler = handler
        return self._poll(self._tapped)

    def _deliver_tapped(self, node_id: int, cmd_id: int, data: Any, dlc: int) -> int:
        tap = self.tap
        if tap is not None:
            tap(RX, node_id, cmd_id, data, dlc)
        handler = self._handler
        return handler(node_id, cmd_id, data, dlc) if handler is not None else 0

    def send_frame(self, can_id: int, data: bytes = b"", remote: bool = False, dlc: int | None = None) -> int:
        """Send a one-off frame (bring-up, shutdown, requests; may allocate). ``remote`` sends an RTR frame
        of ``dlc`` (default 8). Returns :data:`SEND_OK` or :data:`SEND_FAILED` with ``last_error`` set."""
        r = self._send_frame(can_id, data, remote, dlc)
        tap = self.tap
        if r == SEND_OK and tap is not None:
            n = (8 if dlc is None else dlc) if remote else len(data)
            tap(TX + REMOTE if remote else TX, can_id >> 5, can_id & 0x1F, b"" if remote else data, n)
        return r

    @abstractmethod
    def _send(self, slot: TxSlot) -> int:
        """Backend: transmit a slot."""

    @abstractmethod
    def _poll(self, handler: FrameHandler) -> int:
        """Backend: deliver the frames received since the last call."""

    @abstractmethod
    def _send_frame(self, can_id: int, data: bytes, remote: bool, dlc: int | None) -> int:
        """Backend: send a one-off frame."""

    @property
    def description(self) -> str:
        """The interface and channel, for messages."""
        return type(self).__name__

    def close(self) -> None:  # noqa: B027 - optional for backends without resources
        """Release the interface."""

    def __enter__(self) -> Self:
        """``with`` closes the interface however the block ends, as python-can's bus shuts down."""
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class PythonCanIO(FrameIO):
    """A python-can bus. ``bus`` is any ``can.BusABC``; this object does not own it unless ``own=True``."""

    can_wait = True
    #: [s] the longest single blocking receive of :meth:`wait`: a stop request ends a wait within it (python-can's
    #: ``recv`` cannot be woken)
    WAIT_SLICE = 0.002

    def __init__(
        self,
        bus: Any,
        own: bool = False,
        pending: Callable[[], bool] | None = None,
        name: str = "",
        stamps: str = "epoch",
    ) -> None:
        """``stamps``: what the bus's ``Message.timestamp`` is, ``"epoch"`` (``time.time()``'s clock: python-can's
        buses), ``"session"`` (the session's clock: the lockstep in-process bus) or ``"poll"`` (nothing usable: the
        poll's time); see the module's docstring."""
        super().__init__()
        if stamps not in ("epoch", "session", "poll"):
            raise ValueError(f"stamps must be 'epoch', 'session' or 'poll', got {stamps!r}")
        self.stamps = stamps
        self.name = name  # how errors name the interface ("slcan:/dev/ttyACM0"); default: python-can's channel_info
        import can  # imported here so that the raw path needs no python-can

        self._can = can
        self.bus = bus
        self._recv = bus.recv  # bound once: a bound method per poll is an allocation
        self.own = own
        # ``pending()`` says whether input is waiting. Given, poll() reads while it is true instead of until the
        # first empty answer: python-can's slcan answers None both for an adapter's acknowledgement line and
        # for an empty port, and an empty read there blocks for its serial timeout (1 ms).
        self.pending = pending
        self._held: Any = None  # a frame received by wait() (or not yet due, hold_future), delivered by the next poll
        #: ``"session"`` stamps only: a frame stamped after the poll's time is held for a later poll (a lockstep
        #: emulator that runs ahead of the robot's clock, :mod:`hil.hil_run`'s feedback-started ticks, D85)
        self.hold_future = False

    def wait(self, until: float) -> bool:
        """:meth:`FrameIO.wait`: python-can's ``recv`` with a timeout (at most :attr:`WAIT_SLICE`); the frame it
        returns is held for the next :meth:`poll`."""
        if self._held is not None:
            return True
        remaining = until - self._clock()
        if remaining <= 0.0:
            return False
        if remaining > self.WAIT_SLICE:  # noqa: PLR1730 - no min(): an argument tuple per call
            remaining = self.WAIT_SLICE
        pending = self.pending
        try:
            if pending is not None and pending():
                return True
            msg = self._recv(remaining)
        except (self._can.CanError, ValueError, OSError) as exc:
            self._receive_failed(f"{self.description}: {exc}")
            return False
        if msg is None:
            return False
        self._held = msg
        return True

    def tx_slot(self, can_id: int, dlc: int) -> TxSlot:
        msg = self._can.Message(arbitration_id=can_id, data=bytearray(dlc), is_extended_id=False)
        return TxSlot(can_id, msg.data, msg)

    def send(self, slot: TxSlot) -> int:
        """:meth:`FrameIO.send` with :meth:`_send` inlined: one call less per command frame, every tick."""
        try:
            self.bus.send(slot.native)
        except self._can.CanError as exc:
            return self._send_failed(exc)
        tap = self.tap
        if tap is not None:
            tap(TX, slot.node_id, slot.cmd_id, slot.data, slot.dlc)
        return SEND_OK

    def _send(self, slot: TxSlot) -> int:
        try:
            self.bus.send(slot.native)
        except self._can.CanError as exc:
            return self._send_failed(exc)
        return SEND_OK

    def _send_failed(self, exc: Exception) -> int:
        if _interrupted_drain(exc.__cause__):
            # slcan writes the line, then drains the port (pyserial's flush: tcdrain, which CPython does not retry
            # on EINTR, PEP 475 notwithstanding). A signal during the drain fails the send after the bytes were
            # written: the frame went out, and the session's own stop path handles the signal. Seen in CI as a
            # bus_error safe stop at the moment SIGVTALRM arrived.
            self.interrupted_drains += 1.0
            return SEND_OK
        self.send_errors += 1.0
        # python-can's wrapper hides what failed (slcan: "Could not write to serial device"): its cause says it,
        # e.g. "write failed: [Errno 5] Input/output error" when the adapter is gone.
        cause = exc.__cause__
        self.last_error = f"{self.description}: {exc}" + (f" ({cause})" if cause is not None else "")
        return SEND_FAILED

    def _send_frame(self, can_id: int, data: bytes, remote: bool, dlc: int | None) -> int:
        if remote:
            msg = self._can.Message(
                arbitration_id=can_id, is_remote_frame=True, dlc=8 if dlc is None else dlc, is_extended_id=False
            )
        else:
            msg = self._can.Message(arbitration_id=can_id, data=data, is_extended_id=False)
        try:
            self.bus.send(msg)
        except self._can.CanError as exc:
            return self._send_failed(exc)
        return SEND_OK

    @property
    def description(self) -> str:
        return self.name or f"{getattr(self.bus, 'channel_info', type(self.bus).__name__)}"

    def poll(self, handler: FrameHandler) -> int:
        """:meth:`FrameIO.poll` with the tap called in the receive loop itself: no wrapper call per frame."""
        return self._poll(handler, self.tap)

    def _poll(self, handler: FrameHandler, tap: FrameTap | None = None) -> int:
        n = 0
        recv = self._recv
        pending = self.pending
        now = self._clock()
        stamps = self.stamps
        epoch = stamps == "epoch"
        session = stamps == "session"
        hold = session and self.hold_future
        offset = now - _wall() if epoch else 0.0  # epoch stamps -> the session's clock
        # At most POLL_READS reads a poll: input that keeps coming as fast as a loaded machine reads it (slcan: a byte
        # stream parsed line by line) must not keep the tick from ending; what is left is read at the next poll.
        reads = 0
        while reads < POLL_READS:
            reads += 1
            msg = self._held
            if msg is not None:  # received by wait(), or held until it is due
                if hold and msg.timestamp > now:
                    return n
                self._held = None
            else:
                try:
                    # pending() asks the serial port too: a vanished adapter (EIO on a closed pty) fails right there.
                    if pending is not None and not pending():
                        return n
                    msg = recv(0.0)
                except (self._can.CanError, ValueError, OSError) as exc:
                    # A malformed or failed read (e.g. an slcan line python-can cannot parse): counted, reported,
                    # and the tick goes on with what it has; stale feedback is caught by the freshness check.
                    self._receive_failed(f"{self.description}: {exc}")
                    return n
                if msg is None:
                    if pending is None:
                        return n
                    continue
                if hold and msg.timestamp > now:  # not received yet on the session's clock
                    self._held = msg
                    return n
            if msg.is_extended_id or msg.is_remote_frame or msg.is_error_frame or msg.dlc > 8:
                self.ignored += 1.0
                continue
            can_id = msg.arbitration_id
            self.rx_since_error += 1.0
            node_id = can_id >> 5
            cmd_id = can_id & 0x1F
            if epoch:
                ts = msg.timestamp
                self.rx_time = ts + offset if ts > 0.0 else now
            elif session:
                self.rx_time = msg.timestamp
            else:
                self.rx_time = now
            if tap is not None:
                tap(RX, node_id, cmd_id, msg.data, msg.dlc)
            handler(node_id, cmd_id, msg.data, msg.dlc)
            n += 1
        return n

    def close(self) -> None:
        if self.own:
            self.bus.shutdown()


def _interrupted_drain(cause: BaseException | None) -> bool:
    """``cause`` is a serial drain (``termios.tcdrain``) interrupted by a signal: termios.error(EINTR, ...)."""
    return _termios_error is not None and isinstance(cause, _termios_error) and cause.args[:1] == (errno.EINTR,)


def slcan_pending(bus: Any) -> Callable[[], bool]:
    """Whether python-can's slcan bus has input waiting: bytes at the serial port, a partial line in its
    buffer, or parsed lines in its queue (python-can internals, read-only)."""
    port = bus.serialPortOrig

    def pending() -> bool:
        return bool(port.in_waiting or bus._buffer or bus._queue.qsize())

    return pending


class RawCanIO(FrameIO):
    """A raw CAN socket (``AF_CAN``, ``CAN_RAW``), or any datagram socket carrying ``struct can_frame``.

    The receiver thread starts at the first :meth:`poll` (or :meth:`own_threads`), so that it is created after the
    session's real-time set-up, which then gives it the loop's policy (:func:`wmr_rt.loop.rt_setup.apply`); an opened
    socket queues what arrives meanwhile. It blocks in ``recv_into`` with a receive timeout (``SO_RCVTIMEO``,
    :attr:`RX_TIMEOUT`) and looks at its stop flag whenever the timeout expires: a raw CAN socket has no
    ``shutdown()`` (Linux answers EOPNOTSUPP), so the timeout is what bounds :meth:`close` (by about
    :attr:`RX_TIMEOUT`). The timeout only expires on a bus silent for that long (the drives' feedback arrives
    every period while the loop runs); each expiry costs the receiver thread one exception object, never the
    control thread. A failed receive (ENETDOWN when the interface goes down, ENOBUFS, ...) is counted in
    ``rx_errors`` with its text in ``rx_error``; the thread backs off (:attr:`BACKOFF_MIN` doubling up to
    :attr:`BACKOFF_MAX`) and reads again, so feedback resumes when the interface does, and a stop caused by the
    missing feedback names the error (:attr:`FrameIO.last_error`).
    """

    RING = 256  # receive slots; a power of two not above 256, so that every slot index is a cached int
    RX_TIMEOUT = 0.1  # [s] receive timeout: the longest a blocked receive ignores close()
    BACKOFF_MIN = 0.001  # [s] the first wait after a failed receive
    BACKOFF_MAX = 0.1  # [s] the longest (a persistent failure costs at most ~10 attempts a second)
    STACK_SIZE = 256 * 1024  # [bytes] the receiver thread's stack: mlockall locks a thread's whole stack
    can_wait = True

    def __init__(self, sock: socket.socket) -> None:
        super().__init__()
        self.sock = sock
        sock.setblocking(True)
        sec = int(self.RX_TIMEOUT)
        sock.setsockopt(
            socket.SOL_SOCKET, socket.SO_RCVTIMEO, struct.pack("@ll", sec, round((self.RX_TIMEOUT - sec) * 1e6))
        )
        self.stamps = "receiver"
        self._slots = [bytearray(CAN_FRAME_SIZE) for _ in range(self.RING)]
        self._times = array("d", bytes(8 * self.RING))  # each slot's receive time on the session's clock
        self._payloads = [memoryview(b)[8:16] for b in self._slots]  # preallocated views of data[8]
        # Bound once: reading ``Struct.unpack_from`` as an attribute builds a new method object each time.
        self._unpack_header = _RX_HEADER.unpack_from
        self._write = 0  # next slot the receiver fills (written by the receiver thread only)
        self._read = 0  # next slot poll() reads (written by the control thread only)
        self._closing = False
        self._wake = threading.Event()  # set by close(): ends a back-off wait at once
        self._thread: threading.Thread | None = None
        self._start_lock = threading.Lock()
        # wait(): blocks acquiring this lock, held (locked) while no frame is signalled; the receiver releases it
        # when it publishes a frame while a wait is under way (_waiting), wake() at once.
        self._signal = threading.Lock()
        self._signal.acquire()
        self._signal_acquire = self._signal.acquire  # bound once: no method object per wait
        self._waiting = False

    @classmethod
    def open(cls, channel: str) -> RawCanIO:
        """Open and bind a raw CAN socket on ``channel`` (vcan0, can0, ...)."""
        af_can = getattr(socket, "AF_CAN", None)
        if af_can is None:
            raise OSError(f"{channel}: this Python has no AF_CAN support")
        sock = socket.socket(af_can, socket.SOCK_RAW, socket.CAN_RAW)
        try:
            sock.bind((channel,))
        except OSError:
            sock.close()
            raise
        return cls(sock)

    @property
    def receiver(self) -> threading.Thread | None:
        """The receiver thread (None before it is started)."""
        return self._thread

    def start(self) -> threading.Thread:
        """Start the receiver thread if it is not running yet (the first poll() does it too)."""
        with self._start_lock:
            t = self._thread
            if t is None:
                t = threading.Thread(target=self._receive, name="wmr-rt-can-rx", daemon=True)
                previous = threading.stack_size(self.STACK_SIZE)
                try:
                    t.start()
                finally:
                    threading.stack_size(previous)
                self._thread = t
            return t

    def own_threads(self) -> list[tuple[str, int]]:
        t = self.start()
        return [] if t.native_id is None else [(f"CAN receiver {t.name}", t.native_id)]

    def _receive(self) -> None:
        slots = self._slots
        mask = self.RING - 1
        recv_into = self.sock.recv_into
        times = self._times
        backoff = self.BACKOFF_MIN
        while not self._closing:
            w = self._write
            # Slot w is not visible to poll() until published, so it can always be received into.
            try:
                n = recv_into(slots[w], CAN_FRAME_SIZE)
            except BlockingIOError:  # the receive timeout: nothing for RX_TIMEOUT, look at the stop flag
                continue
            except OSError as exc:
                if self._wake.is_set():  # closing (set with _closing)
                    return
                self._receive_failed(str(exc))
                self._wake.wait(backoff)
                backoff = min(2.0 * backoff, self.BACKOFF_MAX)
                continue
            if n != CAN_FRAME_SIZE:
                if n == 0 and not self._wake.is_set():  # a socket shut down under us: never spin on it
                    self._receive_failed("the socket was shut down")
                    self._wake.wait(self.BACKOFF_MAX)
                continue
            times[w] = self._clock()  # the receive time (the clock is read here: set_clock may change it)
            backoff = self.BACKOFF_MIN
            self.rx_since_error += 1.0
            nxt = (w + 1) & mask
            if nxt == self._read:  # full: this frame is lost (its slot is reused for the next one)
                self.dropped += 1.0
                continue
            self._write = nxt  # publish (one attribute store: atomic under the GIL)
            if self._waiting:  # read after the publish: a wait that set it before its last look is woken
                self._release_signal()

    def _release_signal(self) -> None:
        """Wake a :meth:`wait` (the lock is released at most once however many frames or wakes come)."""
        sig = self._signal
        if sig.locked():
            try:  # noqa: SIM105 - not contextlib.suppress: an object per call
                sig.release()
            except RuntimeError:  # released meanwhile by the other releaser
                pass

    def wait(self, until: float) -> bool:
        """:meth:`FrameIO.wait`: blocks on the lock the receiver thread releases when it publishes a frame."""
        if self._thread is None:
            self.start()
        if self._read != self._write:
            return True
        remaining = until - self._clock()
        if remaining <= 0.0:
            return False
        self._waiting = True
        try:
            if self._read == self._write:  # a last look after announcing the wait: no frame is missed
                self._signal_acquire(True, remaining)
        finally:
            self._waiting = False
        return self._read != self._write

    def wake(self) -> None:
        """End a :meth:`wait` in progress at once."""
        self._release_signal()

    def tx_slot(self, can_id: int, dlc: int) -> TxSlot:
        if not 0 <= can_id <= 0x7FF:
            raise ValueError(f"11-bit id expected, got {can_id:#x}")
        if not 0 <= dlc <= 8:
            raise ValueError(f"dlc must be 0..8, got {dlc}")
        frame = bytearray(_CAN_FRAME.pack(can_id, dlc, bytes(8)))
        return TxSlot(can_id, memoryview(frame)[8 : 8 + dlc], frame)

    def _send(self, slot: TxSlot) -> int:
        try:
            self.sock.send(slot.native)
        except OSError as exc:
            self.send_errors += 1.0
            self.last_error = f"send {slot.can_id:#05x}: {exc}"
            return SEND_FAILED
        return SEND_OK

    def _send_frame(self, can_id: int, data: bytes, remote: bool, dlc: int | None) -> int:
        length = (8 if dlc is None else dlc) if remote else len(data)
        flags = CAN_RTR_FLAG if remote else 0
        frame = _CAN_FRAME.pack(can_id | flags, length, b"" if remote else bytes(data))
        try:
            self.sock.send(frame)
        except OSError as exc:
            self.send_errors += 1.0
            self.last_error = f"send {can_id:#05x}: {exc}"
            return SEND_FAILED
        return SEND_OK

    def _poll(self, handler: FrameHandler) -> int:
        if self._thread is None:
            self.start()
        n = 0
        slots = self._slots
        payloads = self._payloads
        mask = self.RING - 1
        unpack = self._unpack_header
        times = self._times
        r = self._read
        while r != self._write:
            b0, b1, flags, dlc = unpack(slots[r])
            if flags & 0xE0 or dlc > 8:  # EFF, RTR or ERR flag (bits 31..29), or a malformed length
                self.ignored += 1.0
            else:
                self.rx_time = times[r]
                handler((b0 >> 5) | ((b1 & 0x07) << 3), b0 & 0x1F, payloads[r], dlc)
                n += 1
            r = (r + 1) & mask
            self._read = r
        return n

    def close(self) -> None:
        """Stop the receiver (within about :attr:`RX_TIMEOUT`) and close the socket."""
        self._closing = True
        self._wake.set()
        # Wakes a blocked receive at once on a socket pair; a raw CAN socket has no shutdown (EOPNOTSUPP), and
        # there the receive timeout ends the wait.
        with contextlib.suppress(OSError):
            self.sock.shutdown(socket.SHUT_RDWR)
        with self._start_lock:
            t = self._thread
        if t is not None:
            t.join(timeout=self.RX_TIMEOUT + 2.0)  # bounded even if the thread is starved
        self.sock.close()
