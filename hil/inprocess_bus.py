"""An in-process python-can bus for the lockstep harness: python-can's Bus API without its per-frame cost.

python-can's ``virtual`` interface deep-copies every message it sends (about 50 heap allocations a frame, most of
a lockstep run's time). :class:`InProcessBus` is a ``can.BusABC`` whose buses on one channel share memory
directly: a send copies the frame's fields and payload bytes into a preallocated :class:`can.Message` in each
other bus's receive ring, and ``recv`` hands out that ring slot. Nothing is allocated per frame once a slot has
been used (the ring's slots are made on first use; indices are small ints, counters floats).

The contract:

- every other bus on the channel receives each frame, in send order (as python-can's ``virtual`` bus; the sender
  does not receive its own frames). The sender may reuse and change its ``Message`` right after ``send``;
- a received ``Message`` belongs to the ring: it stays intact until the receiver has taken :attr:`max_queue`
  further frames from this bus (the slot is then reused). ``copy.deepcopy`` it to keep it longer (``copy.copy``
  shares the payload's bytearray); the
  controller's :class:`~wmr_rt.drive.frame_io.PythonCanIO` and the emulator's port consume each frame at once;
- at most :attr:`max_queue` frames wait for a receiver; a send finding a receiver's ring full raises
  ``can.CanOperationError`` after delivering to the others (python-can's ``virtual`` bus with an ``rx_queue_size``
  does the same);
- ``recv(timeout)`` waits for a frame sent from another thread (a condition variable; a send signals it only when
  a receiver is waiting); filters are python-can's software filters (``_recv_internal`` reports them not
  applied); ``timestamp`` is the sending bus's clock at the send (``time.time()`` unless :meth:`InProcessBus.stamp_with`
  gave it another: the lockstep harness's simulated clock), or the time given to :meth:`InProcessBus.send_data`
  (a frame's simulated arrival time off a wire, :mod:`hil.wire`); ``is_rx`` is true, ``channel`` is the channel's
  name;
- several threads may send on one channel (each receive ring has a lock for its writers); each bus has one
  reader at a time, as python-can's buses do;
- :meth:`deliver_to` (the lockstep harness's emulator, which runs in the sender's thread anyway): the bus's frames
  go straight to a handler at each send, as :meth:`drain_frames` would hand them over, instead of its ring (with
  ``copy=False`` the payload handed over is the sender's own buffer, for the duration of the call);
- after :meth:`shutdown`, ``send`` and ``recv`` on the bus raise ``can.CanOperationError``, the other buses stop
  sending to it, and a receiver blocked in ``recv`` wakes up.
"""

from __future__ import annotations

import logging
import threading
import time
from typing import Any

import can

_LOG = logging.getLogger("can")  # BusABC.recv's logger: the fast paths log as it does
_RECV_LEVEL = can.BusABC.RECV_LOGGING_LEVEL
# logging's own per-level answer cache of that logger (the same dict for its lifetime: a level change clears it);
# reading it is what Logger.isEnabledFor does, without the Python call per frame.
_log_cache_get = _LOG._cache.get  # type: ignore[attr-defined]
_BLOCK = 256  # slots per block: every in-block index is a small (cached) int
_channels: dict[str, list[InProcessBus]] = {}
_channels_lock = threading.Lock()
_pair_counter = [0]


def _log_enabled() -> bool:
    """``_LOG.isEnabledFor(_RECV_LEVEL)``, from logging's cache when it has the answer."""
    if _LOG.disabled:
        return False
    enabled = _log_cache_get(_RECV_LEVEL)
    return _LOG.isEnabledFor(_RECV_LEVEL) if enabled is None else bool(enabled)


class _Ring:
    """One bus's receive ring: ``blocks`` x 256 slots of preallocated Messages; written by the other buses'
    sends (under ``lock``), read by the bus's own ``recv``."""

    __slots__ = (
        "acquire",
        "buffers",
        "channel",
        "cond",
        "copy",
        "delivered",
        "limit",
        "lock",
        "nblocks",
        "rb",
        "release",
        "ro",
        "sink",
        "slots",
        "taken",
        "waiting",
        "wb",
        "wo",
        "written",
    )

    def __init__(self, blocks: int, channel: str) -> None:
        self.slots: list[list[can.Message | None]] = [[None] * _BLOCK for _ in range(blocks)]
        # Each slot's payload buffers by length, made on first use: a slot's Message gets the buffer of the
        # frame's length, so that ``len(msg.data) == msg.dlc`` as python-can builds them, with no allocation.
        self.buffers: list[list[dict[int, bytearray] | None]] = [[None] * _BLOCK for _ in range(blocks)]
        self.nblocks = blocks
        self.limit = float(blocks * _BLOCK // 2)  # frames waiting at most: half the ring (see the contract)
        self.wb = 0  # next slot to write: block, offset (writers only)
        self.wo = 0
        self.rb = 0  # next slot to read (the reader only)
        self.ro = 0
        self.written = 0.0  # frames published (writers only; the publishing store)
        self.taken = 0.0  # frames taken (the reader only)
        self.lock = threading.Lock()
        # Bound once: ``with lock`` builds two method objects (__enter__, __exit__) per use, an allocation each.
        self.acquire = self.lock.acquire
        self.release = self.lock.release
        self.cond = threading.Condition(threading.Lock())
        self.waiting = False
        self.channel = channel
        # A direct receiver (InProcessBus.deliver_to): its frames go to sink(can_id, payload, is_remote) instead,
        # the payload a bytes copy, or with ``copy`` false the sender's own buffer (read during the call only).
        self.sink: Any = None
        self.copy = True
        self.delivered = 0.0  # frames handed to the sink (a float: counting allocates nothing)

    def put(self, msg: can.Message, timestamp: float) -> bool:
        """Copy ``msg`` into the next slot and publish it; False if the ring is full."""
        sink = self.sink
        if sink is not None:  # _put's direct delivery, without unpacking the Message's every field first
            if not (msg.is_extended_id or msg.is_error_frame):
                self.delivered += 1.0
                sink(msg.arbitration_id, bytes(msg.data) if self.copy else msg.data, msg.is_remote_frame)
            return True
        return self._put(
            msg.arbitration_id,
            msg.data,
            timestamp,
            msg.is_extended_id,
            msg.is_remote_frame,
            msg.is_error_frame,
            msg.dlc,
            msg.is_fd,
            msg.bitrate_switch,
            msg.error_state_indicator,
        )

    def _put(
        self,
        can_id: int,
        data: Any,
        timestamp: float,
        extended: bool,
        remote: bool,
        error: bool,
        dlc: int,
        fd: bool,
        brs: bool,
        esi: bool,
    ) -> bool:
        sink = self.sink
        if sink is not None:  # delivered at once, in the sender's thread (lockstep: one thread does everything)
            if not (extended or error):
                self.delivered += 1.0
                sink(can_id, bytes(data) if self.copy else data, remote)
            return True
        self.acquire()
        try:
            if self.written - self.taken >= self.limit:
                return False
            b = self.wb
            o = self.wo
            block = self.slots[b]
            m = block[o]
            if m is None:
                m = block[o] = can.Message(is_rx=True, channel=self.channel)
            n = len(data)
            buf = m.data
            if len(buf) != n:
                buf = self._buffer(b, o, n)
                m.data = buf
            buf[:] = data
            m.arbitration_id = can_id
            m.is_extended_id = extended
            m.is_remote_frame = remote
            m.is_error_frame = error
            m.dlc = dlc
            m.is_fd = fd
            m.bitrate_switch = brs
            m.error_state_indicator = esi
            m.timestamp = timestamp
            o += 1
            if o == _BLOCK:
                o = 0
                b += 1
                if b == self.nblocks:
                    b = 0
                self.wb = b
            self.wo = o
            self.written += 1.0  # publish: the reader sees the slot from here on
            waiting = self.waiting
        finally:
            self.release()
        if waiting:
            with self.cond:
                self.cond.notify()
        return True

    def _buffer(self, b: int, o: int, n: int) -> bytearray:
        cache = self.buffers[b][o]
        if cache is None:
            cache = self.buffers[b][o] = {}
        buf = cache.get(n)
        if buf is None:
            buf = cache[n] = bytearray(n)
        return buf

    def take(self) -> can.Message:
        """The next published slot (the caller has checked that one is waiting)."""
        b = self.rb
        o = self.ro
        m = self.slots[b][o]
        o += 1
        if o == _BLOCK:
            o = 0
            b += 1
            if b == self.nblocks:
                b = 0
            self.rb = b
        self.ro = o
        self.taken += 1.0
        assert m is not None
        return m

    def wake(self) -> None:
        with self.cond:
            self.cond.notify_all()


class InProcessBus(can.BusABC):
    """A python-can bus whose frames reach the other :class:`InProcessBus` instances on the same ``channel`` in
    this process, without copying Messages (see the module's contract). ``blocks``: the receive ring's size in
    blocks of 256 frames (:attr:`max_queue` = half the ring)."""

    def __init__(
        self,
        channel: Any = "inprocess",
        can_filters: can.typechecking.CanFilters | None = None,
        blocks: int = 16,
        **kwargs: Any,
    ) -> None:
        if blocks < 1:
            raise ValueError(f"blocks must be >= 1, got {blocks}")
        self.channel = str(channel)
        self.channel_info = f"in-process channel {self.channel}"
        self._rx = _Ring(blocks, self.channel)
        self.max_queue = int(self._rx.limit)
        self._peers: tuple[_Ring, ...] = ()
        self._closed = False
        self.data_frames_sent = 0.0  # frames send_data delivered (a float: counting allocates nothing)
        self._stamp: Any = time.time  # the receive timestamp of the frames this bus sends (stamp_with)
        with _channels_lock:
            buses = _channels.setdefault(self.channel, [])
            for other in buses:
                other._peers = (*other._peers, self._rx)
            self._peers = tuple(other._rx for other in buses)
            buses.append(self)
        super().__init__(channel=channel, can_filters=can_filters, **kwargs)

    def stamp_with(self, clock: Any) -> None:
        """Stamp the frames this bus sends with ``clock()`` [s] (default ``time.time``): in lockstep the simulated
        clock, so that the receiver's ``Message.timestamp`` is the simulated time of the send."""
        self._stamp = clock

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """Deliver ``msg`` to every other bus on the channel (copying its fields; ``msg`` stays the caller's)."""
        if self._closed:
            raise can.CanOperationError("Cannot operate on a closed bus")
        ts = self._stamp()
        full = 0
        peers = self._peers
        i = 0
        n = len(peers)
        while i < n:  # not ``for``: a tuple iterator is an allocation per send
            if not peers[i].put(msg, ts):
                full += 1
            i += 1
        if full:
            raise self._full(full)

    def send_data(self, can_id: int, data: Any, timestamp: float | None = None) -> None:
        """``send`` of an 11-bit data frame (``can_id``, ``data``: up to 8 bytes) without building a Message: the
        emulator's port sends this way (:class:`hil.emulator.PythonCanPort`); :attr:`data_frames_sent` counts the
        frames it delivered. ``timestamp``: the receivers' ``Message.timestamp`` (default: this bus's clock, see
        :meth:`stamp_with`), e.g. the simulated time a frame's transmission completed on a wire."""
        if self._closed:
            raise can.CanOperationError("Cannot operate on a closed bus")
        n = len(data)
        if n > 8 or not 0 <= can_id <= 0x7FF:
            raise ValueError(f"an 11-bit data frame of at most 8 bytes expected, got id {can_id:#x}, {n} bytes")
        ts = self._stamp() if timestamp is None else timestamp
        full = 0
        peers = self._peers
        i = 0
        k = len(peers)
        while i < k:
            ring = peers[i]
            i += 1
            if not ring._put(can_id, data, ts, False, False, False, n, False, False, False):
                full += 1
        if full:
            raise self._full(full)
        self.data_frames_sent += 1.0

    def _full(self, n: int) -> can.CanOperationError:
        return can.CanOperationError(
            f"{self.channel_info}: could not send to {n} recipient(s): receive queue full ({self.max_queue} frames)"
        )

    def recv(self, timeout: float | None = None) -> can.Message | None:
        """python-can's ``recv``; an empty poll (``timeout`` 0) and a frame already waiting on a bus without filters are
        answered directly."""
        ring = self._rx
        if not self._closed:
            if ring.taken == ring.written:
                if timeout is not None and timeout <= 0.0:
                    return None  # what BusABC.recv answers after one empty _recv_internal
            elif self._filters is None:
                msg = ring.take()
                if _log_cache_get(_RECV_LEVEL) is not False and _log_enabled():  # False: cached "not enabled"
                    _LOG.log(_RECV_LEVEL, "Received: %s", msg)
                return msg
        return super().recv(timeout)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        if self._closed:
            raise can.CanOperationError("Cannot operate on a closed bus")
        ring = self._rx
        if ring.taken == ring.written:
            if timeout is not None and timeout <= 0.0:
                return None, False
            deadline = None if timeout is None else time.monotonic() + timeout
            with ring.cond:
                ring.waiting = True  # set before looking again: a send after this look signals
                try:
                    while ring.taken == ring.written:
                        if self._closed:
                            raise can.CanOperationError("Cannot operate on a closed bus")
                        if deadline is None:
                            ring.cond.wait()
                        else:
                            left = deadline - time.monotonic()
                            if left <= 0.0:
                                return None, False
                            ring.cond.wait(left)
                finally:
                    ring.waiting = False
        return ring.take(), False

    def drain_frames(self, handler: Any) -> int:
        """Take every waiting frame: ``handler(arbitration_id, payload, is_remote_frame)`` for each 11-bit, non-error
        one (``payload``: a ``bytes`` copy the handler may keep), the others only taken; returns how many were
        handed over, the filters (python-can's, in software) applied. What ``recv(0)`` in a loop until nothing is
        pending gives, without the Messages (the emulator's port reads this way)."""
        if self._closed:
            raise can.CanOperationError("Cannot operate on a closed bus")
        n = 0
        ring = self._rx
        log = _log_enabled()
        filtered = self._filters is not None
        take = ring.take
        while ring.taken != ring.written:
            m = take()
            if filtered and not self._matches_filters(m):
                continue
            if log:
                _LOG.log(_RECV_LEVEL, "Received: %s", m)
            if not (m.is_extended_id or m.is_error_frame):
                handler(m.arbitration_id, bytes(m.data), m.is_remote_frame)
                n += 1
        return n

    def deliver_to(self, handler: Any, copy: bool = True) -> None:
        """From now on, each frame another bus sends to this one is handed at once, in the sender's thread, to
        ``handler(arbitration_id, payload, is_remote_frame)`` (11-bit data and remote frames; 29-bit and error frames
        dropped, as :meth:`drain_frames` drops them; ``payload`` a ``bytes`` copy) instead of waiting in the ring for a
        ``recv``. For a receiver that would drain the ring right after each send in the same thread (the lockstep
        emulator): the same frames in the same order, without a ring write and read per frame. With ``copy=False``
        the payload is the sender's own buffer (a Message's bytearray, or what was given to :meth:`send_data`), for
        a handler that reads it during the call and keeps none of it: no copy per frame. A bus with filters refuses
        (they would be skipped); ``None`` goes back to the ring. :attr:`frames_delivered` counts the frames handed
        over."""
        if handler is not None and self._filters is not None:
            raise ValueError(f"{self.channel_info}: deliver_to bypasses the bus's filters; set no filters")
        self._rx.copy = copy
        self._rx.sink = handler

    @property
    def frames_delivered(self) -> int:
        """Frames handed to a :meth:`deliver_to` handler so far."""
        return int(self._rx.delivered)

    @property
    def pending(self) -> int:
        """Frames waiting to be received on this bus."""
        ring = self._rx
        return int(ring.written - ring.taken)

    def shutdown(self) -> None:
        """Leave the channel: further sends and receives here raise; a blocked ``recv`` returns."""
        super().shutdown()
        if self._closed:
            return
        self._closed = True
        with _channels_lock:
            buses = _channels.get(self.channel, [])
            if self in buses:
                buses.remove(self)
            for other in buses:
                other._peers = tuple(r for r in other._peers if r is not self._rx)
            if not buses:
                _channels.pop(self.channel, None)
        self._peers = ()
        self._rx.wake()


def inprocess_buses(channel: str | None = None, blocks: int = 16) -> tuple[InProcessBus, InProcessBus]:
    """Two connected in-process buses on one (fresh, unless named) channel: the robot's and the emulator's."""
    if channel is None:
        with _channels_lock:
            _pair_counter[0] += 1
            channel = f"wmr-rt-inprocess-{_pair_counter[0]}"
    return InProcessBus(channel, blocks=blocks), InProcessBus(channel, blocks=blocks)
