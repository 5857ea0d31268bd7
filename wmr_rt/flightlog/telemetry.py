"""Telemetry and frame records handed from the control thread to the log writer through preallocated rings.

The control thread only copies floats into preallocated rows (no allocation); the writer process
(:mod:`wmr_rt.flightlog.writer`) drains the rings from an anonymous shared-memory file (``memfd``: it has no name, so
nothing can be left behind in ``/dev/shm`` however the processes end). A full ring never blocks the producer: it
overwrites the oldest unread row, so the newest rows (the safe stop's, after a writer stall) are the ones kept, and
the consumer counts what it lost (:class:`Ring`). One producer and one consumer per ring.

Every record carries the session's time ``stamp`` [s] (its clock less the clock at the session's start): the
writer turns it into the log time by adding the session's epoch, so frames, telemetry, events and truth share one
clock. The step's own loop time ``t`` (from the first control tick) stays in the telemetry.
"""

from __future__ import annotations

import mmap
import os
import time
from array import array
from collections.abc import Callable
from typing import Any

from wmr_rt import step_record
from wmr_rt.controller import Controller

#: Scalar telemetry fields, in row order: the step record's controller and loop fields (:mod:`wmr_rt.step_record`).
SCALARS: tuple[str, ...] = step_record.TELEMETRY
_CONTROLLER = step_record.ControllerFields(SCALARS)
_I = step_record.index(SCALARS)
_DURATION, _LATENESS, _STAMP = _I["step_duration"], _I["wake_lateness"], _I["stamp"]
N_SCALARS = len(SCALARS)

#: Frame record layout: t, direction (:data:`~wmr_rt.frame_io.RX` 0, ``TX`` 1, + ``REMOTE`` 2 for an RTR frame),
#: node id, command id, dlc, then the 8 payload bytes.
FRAME_WIDTH = 13


#: Counters per ring: written, read, dropped, claimed.
N_COUNTERS = 4


class Ring:
    """``capacity`` float rows of ``width``; single producer, single consumer; a full ring keeps the newest rows.

    ``rows`` and ``counters`` (written, read, dropped, claimed) are preallocated ``array('d')`` objects by
    default, or views of a shared-memory segment (:meth:`TelemetrySource.shared`) when the consumer is another
    process.

    Row ``s`` (the s-th claimed, from 0) lives in slot ``s % capacity``. The producer writes ``claimed`` and
    ``written`` only, and never waits: :meth:`claim` counts the row claimed, then the row is filled (overwriting
    row ``s - capacity`` if the consumer has not read it yet), then :meth:`publish` counts it written. The consumer
    writes ``read`` and ``dropped`` only. :meth:`take` skips the rows already overwritten, copies the oldest
    remaining published row into its own buffer and then reads ``claimed`` again, seqlock-style: row ``s``'s slot
    is overwritten only after row ``s + capacity`` has been claimed, so a copy after which ``claimed`` is still at
    most ``s + capacity`` is intact; otherwise the copy is discarded and the row counted lost. Every row is thus
    either delivered exactly once or counted in ``dropped`` exactly once. This relies on the producer's stores
    becoming visible in program order and the consumer's loads not being reordered (x86-64's TSO); CPython has
    no memory barriers to offer on weaker architectures (the published-count handshake relies on it as well).
    Decision D43.
    """

    def __init__(self, width: int, capacity: int, rows: list[Any] | None = None, counters: Any = None) -> None:
        if capacity < 2:
            raise ValueError(f"capacity must be >= 2, got {capacity}")
        self.width = width
        self.capacity = capacity
        self.rows = rows if rows is not None else [array("d", bytes(8 * width)) for _ in range(capacity)]
        self.c = counters if counters is not None else array("d", bytes(8 * N_COUNTERS))
        self._slots = list(range(capacity))
        self._last = self._slots[-1]
        self._wit: Any = iter(self._slots)
        self._copy = array("d", bytes(8 * width))  # the consumer's copy of the row it takes
        self._copy_view = memoryview(self._copy)

    @property
    def written(self) -> float:
        """Rows published."""
        return float(self.c[0])

    @property
    def read(self) -> float:
        """Rows the consumer has passed (delivered or counted lost)."""
        return float(self.c[1])

    @property
    def dropped(self) -> float:
        """Rows lost because the ring was full: those the consumer found overwritten, plus those overwritten that
        it has not reached yet (so the figure is right from the producer's side too, even with no consumer)."""
        c = self.c
        behind = c[3] - self.capacity - c[1]
        return float(c[2] + behind) if behind > 0.0 else float(c[2])

    def claim(self) -> Any:
        """The next row to fill (a full ring gives the slot of its oldest unread row); never None. Producer side."""
        self.c[3] += 1.0
        it = self._wit
        i = next(it)
        if i is self._last:
            it.__setstate__(0)
        return self.rows[i]

    def publish(self) -> None:
        """Make the claimed row visible to the consumer."""
        self.c[0] += 1.0

    def take(self) -> Any:
        """A copy of the oldest unread row still intact (valid until the next take), or None. Consumer side: call
        :meth:`release` after each row taken."""
        c = self.c
        cap = self.capacity
        copy = self._copy_view
        while True:
            s = c[1]
            if s >= c[0]:
                return None
            lost = c[3] - cap - s
            if lost > 0.0:  # rows s .. claimed - capacity - 1 were overwritten (or are being)
                c[2] += lost
                s += lost
                c[1] = s
            copy[:] = self.rows[int(s % cap)]
            if c[3] - s <= cap:  # row s + capacity not claimed yet: the copy is intact
                return self._copy
            c[2] += 1.0  # overwritten while it was copied: lost
            c[1] = s + 1.0

    def release(self) -> None:
        """Done with the row taken."""
        self.c[1] += 1.0


class BatchTaker:
    """The consumer side of a :class:`Ring` whose rows lie contiguous in ``rows`` (a ``(capacity, width)`` numpy view
    of the shared buffer), many rows at a time: the writer process's reader. The same protocol as
    :meth:`Ring.take`: rows already overwritten are skipped and counted; the block is copied, then ``claimed`` is read
    again and the rows of the copy that may have been overwritten meanwhile are discarded and counted lost."""

    def __init__(self, ring: Ring, rows: Any, max_rows: int = 4096) -> None:
        import numpy as np

        self.c = ring.c
        self.cap = ring.capacity
        self.rows = rows
        self.out = np.empty((max_rows, ring.width))
        self._ring = ring

    @property
    def dropped(self) -> float:
        """Rows lost because the ring was full (:attr:`Ring.dropped`)."""
        return self._ring.dropped

    def take(self) -> Any:
        """A view of the next intact rows in order (at most ``max_rows``; empty when none); each is read once."""
        c = self.c
        cap = self.cap
        out = self.out
        s = c[1]
        if s >= c[0]:
            return out[:0]
        lost = c[3] - cap - s
        if lost > 0.0:  # rows s .. claimed - capacity - 1 were overwritten (or are being)
            c[2] += lost
            s += lost
            c[1] = s
        k = int(min(c[0] - s, len(out)))
        if k <= 0:
            return out[:0]
        i0 = int(s % cap)
        first = min(k, cap - i0)
        out[:first] = self.rows[i0 : i0 + first]
        if k > first:
            out[first:k] = self.rows[: k - first]
        bad = int(min(k, max(0.0, c[3] - cap - s)))  # row r's slot is reused once row r + capacity is claimed
        c[2] += bad
        c[1] = s + k
        return out[bad:k]


def blocks_over(buf: memoryview, n_models: int, capacity: int) -> tuple[BatchTaker, BatchTaker]:
    """Batch consumers of the two rings of :func:`rings_over` (the writer process's side)."""
    import numpy as np

    width, cap_t, cap_f = ring_layout(n_models, capacity)
    ring, frames = rings_over(buf, n_models, capacity)
    d = np.frombuffer(buf, dtype=np.float64)
    n = 2 * N_COUNTERS
    tel = d[n : n + cap_t * width].reshape(cap_t, width)
    base = n + cap_t * width
    fr = d[base : base + cap_f * FRAME_WIDTH].reshape(cap_f, FRAME_WIDTH)
    return BatchTaker(ring, tel), BatchTaker(frames, fr, max_rows=4 * 4096)


def ring_layout(n_models: int, capacity: int) -> tuple[int, int, int]:
    """(telemetry width, telemetry capacity, frame capacity) of a source."""
    return N_SCALARS + 4 * n_models, capacity, 4 * capacity


def rings_over(buf: memoryview, n_models: int, capacity: int) -> tuple[Ring, Ring]:
    """The two rings laid over a shared buffer: 2 x 4 counters, then the telemetry rows, then the frame rows."""
    width, cap_t, cap_f = ring_layout(n_models, capacity)
    d = buf.cast("d")
    n = 2 * N_COUNTERS
    tel_rows = [d[n + i * width : n + (i + 1) * width] for i in range(cap_t)]
    base = n + cap_t * width
    fr_rows = [d[base + i * FRAME_WIDTH : base + (i + 1) * FRAME_WIDTH] for i in range(cap_f)]
    return (
        Ring(width, cap_t, tel_rows, d[0:N_COUNTERS]),
        Ring(FRAME_WIDTH, cap_f, fr_rows, d[N_COUNTERS:n]),
    )


#: The last doubles of the shared buffer (indexes from its end): set by the recorder, read by both sides.
STOP_FLAG = -1  # the parent asks the writer to finish
FAILED_FLAG = -2  # the writer failed or died (set by the writer, or by the parent's watcher)
_CONTROL = 2


def shared_size(n_models: int, capacity: int) -> int:
    """Bytes of the shared buffer for :func:`rings_over` (+ the control doubles at its end)."""
    width, cap_t, cap_f = ring_layout(n_models, capacity)
    return 8 * (2 * N_COUNTERS + cap_t * width + cap_f * FRAME_WIDTH + _CONTROL)


class TelemetrySource:
    """Writes one row per control step from the controller's state (hot path: float stores only)."""

    def __init__(
        self,
        ctrl: Controller,
        capacity: int = 8192,
        shared: bool = True,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.ctrl = ctrl
        self.n_models = ctrl.bank.n
        self.capacity = capacity
        self.width = N_SCALARS + 4 * self.n_models  # + J_j (N) + theta_hat_j (3N)
        self.clock = clock
        self.t0 = clock()  # the session's start: stamps are clock() - t0
        self.fd = -1  # the memfd of the shared buffer (-1: rings in this process only)
        self.size = shared_size(self.n_models, capacity)
        self._mm: Any = None
        if shared:
            self.fd = os.memfd_create("wmr-rt-telemetry", os.MFD_CLOEXEC)
            os.ftruncate(self.fd, self.size)
            self._mm = mmap.mmap(self.fd, self.size)
            self._buf = memoryview(self._mm)
            self.ring, self.frames = rings_over(self._buf, self.n_models, capacity)
            self.control: Any = self._buf.cast("d")
        else:
            self.ring = Ring(self.width, capacity)
            self.frames = Ring(FRAME_WIDTH, 4 * capacity)
            self.control = array("d", bytes(8 * _CONTROL))
        self._failed = len(self.control) + FAILED_FLAG  # index of the failed flag

    def set_clock(self, clock: Callable[[], float], t0: float) -> None:
        """Stamp records with ``clock() - t0`` (the session's clock and start)."""
        self.clock = clock
        self.t0 = t0

    def now(self) -> float:
        """The session time [s] a record made now gets."""
        return self.clock() - self.t0

    @property
    def failed(self) -> bool:
        """The writer failed or died (its flag in the shared buffer)."""
        return bool(self.control[self._failed] != 0.0)

    def release_shared(self) -> None:
        """Drop the views and unmap the shared buffer (after the consumer has finished)."""
        if self._mm is not None:
            self.ring.rows = []
            self.frames.rows = []
            self.ring.c = array("d", self.ring.c.tolist())  # the raw counters (dropped is derived from them)
            self.frames.c = array("d", self.frames.c.tolist())
            self.control = array("d", self.control.tolist())
            import gc

            gc.collect()
            try:
                self._buf.release()
                self._mm.close()
            except BufferError:
                pass  # a view is still alive somewhere: the mapping goes with the process
            self._mm = None
        if self.fd >= 0:
            os.close(self.fd)
            self.fd = -1

    def record_step(self, t: float, status: int, step_duration: float, wake_lateness: float) -> None:
        """One control step's telemetry."""
        row = self.ring.claim()
        c = self.ctrl
        bank = c.bank
        _CONTROLLER.write(row, t, c, status)
        row[_DURATION] = step_duration
        row[_LATENESS] = wake_lateness
        row[_STAMP] = self.clock() - self.t0
        n = self.n_models
        J = bank.J
        th1 = bank.th1
        th2 = bank.th2
        th3 = bank.th3
        j = 0
        k = N_SCALARS
        while j < n:
            row[k] = J[j]
            j += 1
            k += 1
        j = 0
        while j < n:
            row[k] = th1[j]
            row[k + 1] = th2[j]
            row[k + 2] = th3[j]
            j += 1
            k += 3
        self.ring.publish()

    def tap(self, direction: float, node_id: int, cmd_id: int, data: Any, dlc: int) -> None:
        """A frame the session's bus sent (``TX``) or received (``RX``), stamped now: the FrameIO's tap."""
        self.record_frame(self.clock() - self.t0, direction, node_id, cmd_id, data, dlc)

    def record_frame(self, t: float, direction: float, node_id: int, cmd_id: int, data: Any, dlc: int) -> None:
        """One CAN frame (received or sent) at session time ``t``."""
        row = self.frames.claim()
        row[0] = t
        row[1] = direction
        row[2] = node_id
        row[3] = cmd_id
        row[4] = dlc
        if dlc == 8 and len(data) >= 8:  # the usual frame, unrolled (a CAN Simple payload is 8 bytes)
            row[5] = data[0]
            row[6] = data[1]
            row[7] = data[2]
            row[8] = data[3]
            row[9] = data[4]
            row[10] = data[5]
            row[11] = data[6]
            row[12] = data[7]
            self.frames.publish()
            return
        n = dlc if dlc <= 8 else 8  # a CAN FD frame from another node: only the first 8 bytes fit the record
        m = len(data)
        if m < n:  # noqa: PLR1730 - a remote frame: a length, no payload (min() would cost an argument tuple)
            n = m
        i = 0
        while i < n:
            row[5 + i] = data[i]
            i += 1
        while i < 8:
            row[5 + i] = 0.0
            i += 1
        self.frames.publish()
