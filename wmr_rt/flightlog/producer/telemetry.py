"""Telemetry and frame records handed from the control thread to the log writer through preallocated rings.

The control thread only copies floats into preallocated rows (no allocation); the writer process
(:mod:`wmr_rt.flightlog.writer`) drains the rings from an anonymous shared-memory file (``memfd``: it has no name, so
nothing can be left behind in ``/dev/shm`` however the processes end). A full ring never blocks the producer: it
overwrites the oldest unread row, so the newest rows (the safe stop's, after a writer stall) are the ones kept, and
the consumer counts what it lost (:class:`Ring`). One producer and one consumer per ring. The hand-over holds on
weakly ordered memory too (aarch64): the producer's step stays plain stores, and the consumer alone pays for the
ordering, with membarrier(2) (:class:`Fence`).

Every record carries the session's time ``stamp`` [s] (its clock less the clock at the session's start): the
writer turns it into the log time by adding the session's epoch, so frames, telemetry, events and truth share one
clock. The step's own loop time ``t`` (from the first control tick) stays in the telemetry.
"""

from __future__ import annotations

import ctypes
import errno
import mmap
import os
import struct
import time
from array import array
from collections.abc import Callable
from typing import TYPE_CHECKING, Any, TypeAlias

from wmr_rt.flightlog.producer import step_record

if TYPE_CHECKING:  # the writer process imports this module: not the controller
    from wmr_rt.law.controller import Controller

#: Scalar telemetry fields, in row order: the step record's controller and loop fields
#: (:mod:`wmr_rt.flightlog.producer.step_record`).
SCALARS: tuple[str, ...] = step_record.TELEMETRY
N_SCALARS = len(SCALARS)
# The loop's fields of a row (the rest of the scalars are the controller's).
_STEP_DURATION, _WAKE_LATENESS, _FEEDBACK_AGE_RIGHT, _FEEDBACK_AGE_LEFT, _TAU_FF_RIGHT, _TAU_FF_LEFT, _STAMP = (
    SCALARS.index(name)
    for name in (
        "step_duration",
        "wake_lateness",
        "feedback_age_right",
        "feedback_age_left",
        "tau_ff_right",
        "tau_ff_left",
        "stamp",
    )
)

#: Frame record layout: t, direction (:data:`~wmr_rt.drive.frame_io.RX` 0, ``TX`` 1, + ``REMOTE`` 2 for an RTR frame),
#: node id, command id, dlc, then the 8 payload bytes as they are, in the last double's 8 bytes (one slice store
#: instead of eight int-to-float stores: 3 to 7x cheaper per frame; zero-padded past the dlc).
FRAME_WIDTH = 6
FRAME_PAYLOAD = 5  # the double holding the payload bytes
_ZEROS = tuple(bytes(n) for n in range(9))
# A frame row as bytes: time, direction, node id, command id, dlc (doubles), the payload's 8 bytes (zero-padded).
_FRAME_ROW = struct.Struct("=5d8s")  # the padding after n payload bytes is _ZEROS[8 - n]

#: Serial record layout (:meth:`TelemetrySource.serial_tap`): t, direction (RX 0, TX 1), the payload's byte count,
#: ``more`` (1: the bytes go on in the next record), then up to :data:`SERIAL_BYTES` bytes as they are, in the last
#: eight doubles. A record is one write (TX: one or more lines, each ended by ``\n``) or one line read (RX: without
#: its ``\n``); longer ones take several records, all but the last with ``more`` set.
SERIAL_BYTES = 64
SERIAL_PAYLOAD = 4  # the first double holding the payload bytes
SERIAL_WIDTH = SERIAL_PAYLOAD + SERIAL_BYTES // 8
_SERIAL_ROW = struct.Struct(f"=4d{SERIAL_BYTES}s")  # struct copies the first SERIAL_BYTES (zero-pads fewer)
_SERIAL_HEAD = struct.Struct("=4d")


_NAN = float("nan")

#: Counters per ring: written, read, dropped, claimed.
N_COUNTERS = 4

# --- the consumer's barrier (decision D43, amended) ----------------------------------------------------------------

#: Machines whose ordinary loads and stores are totally store ordered (x86 TSO): stores become visible in program
#: order and loads are not reordered with loads, which is all the ring's protocol needs; no fence there.
TSO_MACHINES = frozenset({"x86_64", "amd64", "i386", "i686"})

#: membarrier(2)'s system call number per :func:`machine`; aarch64 and riscv64 use the generic table.
_MEMBARRIER_NR = {
    "x86_64": 324,
    "amd64": 324,
    "i386": 375,
    "i686": 375,
    "aarch64": 283,
    "arm64": 283,
    "riscv64": 283,
    "armv6l": 389,
    "armv7l": 389,
    "armv8l": 389,
    "ppc64le": 365,
    "ppc64": 365,
}
#: membarrier(2) commands (linux/membarrier.h).
MEMBARRIER_QUERY = 0
MEMBARRIER_GLOBAL = 1 << 0  # every thread of every process; an RCU grace period (ms); no registration
MEMBARRIER_GLOBAL_EXPEDITED = 1 << 1  # IPIs the CPUs running a registered process (us)
MEMBARRIER_REGISTER_GLOBAL_EXPEDITED = 1 << 2

#: What a ring's consumer is given to order its reads: ``"auto"`` (none on x86, membarrier elsewhere), ``"tso"``
#: (none; refused off x86), ``"membarrier"`` (always, where the kernel has it), or a callable (the tests' hooks).
FenceSpec: TypeAlias = str | Callable[[], None]
FENCE_KINDS = ("auto", "tso", "membarrier")

_syscall: Any = None
_registered: dict[int, bool] = {}  # pid -> registered for expedited barriers (a forked child asks again)


def machine() -> str:
    """This process's machine as the system call table sees it: ``os.uname().machine``, or its 32-bit ABI for a
    32-bit interpreter on a 64-bit kernel (whose calls go through the 32-bit table)."""
    m = os.uname().machine
    if ctypes.sizeof(ctypes.c_void_p) == 4:
        m = {"aarch64": "armv8l", "arm64": "armv8l", "x86_64": "i686", "amd64": "i686"}.get(m, m)
    return m


def _membarrier(cmd: int) -> int:
    """membarrier(cmd, 0): its result, or -errno; -ENOSYS where the machine's call number is not known."""
    global _syscall  # noqa: PLW0603 - one libc handle per process, made on first use
    nr = _MEMBARRIER_NR.get(machine())
    if nr is None:
        return -errno.ENOSYS
    if _syscall is None:
        fn = ctypes.CDLL(None, use_errno=True).syscall
        fn.restype = ctypes.c_long
        fn.argtypes = (ctypes.c_long, ctypes.c_int, ctypes.c_uint, ctypes.c_int)
        _syscall = fn
    r = int(_syscall(nr, cmd, 0, 0))
    return r if r >= 0 else -ctypes.get_errno()


def membarrier_commands() -> int:
    """The membarrier(2) commands this kernel offers (a bit mask; 0 when there is no membarrier, or a seccomp
    filter refuses it)."""
    r = _membarrier(MEMBARRIER_QUERY)
    return r if r > 0 else 0


def register_producer() -> bool:
    """Register this process for expedited global barriers (idempotent; once per process): a process that writes a
    shared :class:`Ring` must be registered, or the consumer's ``MEMBARRIER_CMD_GLOBAL_EXPEDITED`` skips its CPU.
    Every :class:`Ring` over shared buffers calls it where barriers are needed (off x86, or ``fence="membarrier"``),
    so a producer is registered whenever the kernel allows it. Not on x86 otherwise: a registered process takes an
    IPI whenever any process on the machine asks for an expedited barrier, which the loop's CPU is better without."""
    pid = os.getpid()
    ok = _registered.get(pid)
    if ok is None:
        ok = bool(membarrier_commands() & MEMBARRIER_REGISTER_GLOBAL_EXPEDITED)
        ok = ok and _membarrier(MEMBARRIER_REGISTER_GLOBAL_EXPEDITED) == 0
        _registered[pid] = ok
    return ok


class Fence:
    """A full memory barrier across processes, issued by the consumer alone: ``membarrier(2)``.

    The producer runs Python, which has no barrier instruction to offer; membarrier is the kernel's documented way
    to pair a fast side that has only compiler ordering with a slow side that pays for both (membarrier(2): "replace,
    for these matching barriers, the fast-side memory barriers by simple compiler barriers [...] and replace the
    slow-side memory barriers by calls to membarrier()"). When the call
    returns, every thread of a registered process (``GLOBAL_EXPEDITED``; of every process with ``GLOBAL``) has
    executed a full barrier at some point of its program while the call ran (an IPI running ``smp_mb()`` on the
    CPUs that ran one; a thread that was not running passed through a context switch, itself a full barrier), and
    the caller has a full barrier at the call's entry and at its return. The producer's side of the pairing is
    CPython's: each of its stores is made by a separate call through the interpreter (the array's or memoryview's
    item assignment), which no compiler may move another store across.
    """

    def __init__(self, command: int) -> None:
        if command not in (MEMBARRIER_GLOBAL, MEMBARRIER_GLOBAL_EXPEDITED):
            raise ValueError(f"not a barrier command: {command}")
        self.command = command
        self.name = "membarrier-global-expedited" if command == MEMBARRIER_GLOBAL_EXPEDITED else "membarrier-global"

    def __call__(self) -> None:
        r = _membarrier(self.command)
        if r != 0:
            raise OSError(-r, f"{self.name}: {os.strerror(-r)}")

    def __repr__(self) -> str:
        return f"Fence({self.name})"


def choose_fence(kind: str, arch: str, commands: int, registered: bool) -> Fence | None:
    """The consumer's barrier for ``kind`` (:data:`FENCE_KINDS`) on machine ``arch`` with the membarrier
    ``commands`` the kernel offers (its query leaves ``GLOBAL`` out under nohz_full, where that command fails) and
    the producer's registration; None where none is needed (total store order). Raises
    RuntimeError where the hand-over cannot be ordered (a weakly ordered machine without membarrier): the flight
    recorder then fails at its start, a fault the loop sees, rather than logging rows it cannot show intact."""
    if kind not in FENCE_KINDS:
        raise ValueError(f"fence must be one of {FENCE_KINDS} or a callable, got {kind!r}")
    tso = arch in TSO_MACHINES
    if kind == "tso" or (kind == "auto" and tso):
        if not tso:
            raise RuntimeError(f"{arch} is not totally store ordered: the ring needs a barrier (membarrier)")
        return None
    if registered and commands & MEMBARRIER_GLOBAL_EXPEDITED:
        return Fence(MEMBARRIER_GLOBAL_EXPEDITED)
    if commands & MEMBARRIER_GLOBAL:
        return Fence(MEMBARRIER_GLOBAL)  # no expedited one (before 4.16): an RCU grace period a call, no registration
    raise RuntimeError(
        f"no membarrier(2) on this {arch} kernel (commands {commands:#x}): the telemetry hand-over cannot be "
        "ordered on weakly ordered memory"
    )


def handover_fence(kind: str = "auto") -> Fence | None:
    """:func:`choose_fence` for this machine, kernel and process (registering it: the caller's registration stands
    for the producer's, as the consumer runs the producer's kernel with the producer's seccomp filters or more)."""
    registered = register_producer()
    return choose_fence(kind, machine(), membarrier_commands(), registered)


class Ring:
    """``capacity`` float rows of ``width``; single producer, single consumer; a full ring keeps the newest rows.

    ``rows`` and ``counters`` (written, read, dropped, claimed) are preallocated ``array('d')`` objects by
    default, or views of a shared-memory segment (:attr:`TelemetrySource.shared`) when the consumer is another
    process.

    Row ``s`` (the s-th claimed, from 0) lives in slot ``s % capacity``. The producer writes ``claimed`` and
    ``written`` only, and never waits: :meth:`claim` counts the row claimed (P1), then the row is filled (P2,
    overwriting row ``s - capacity`` if the consumer has not read it yet), then :meth:`publish` counts it written
    (P3). The consumer writes ``read`` and ``dropped`` only. Its one read, :meth:`seqlock_read` (behind :meth:`take`
    and :class:`BatchTaker`), reads ``written`` (C1), issues a full barrier (F1), skips the rows already
    overwritten, copies the oldest remaining published rows (C2), issues a second barrier (F2) and reads
    ``claimed`` again (C3), seqlock-style: row ``s``'s slot is overwritten only after row ``s + capacity`` has been
    claimed, so a copy of row ``s`` after which ``claimed`` is still at most ``s + capacity`` is intact; otherwise
    that copy is discarded and the row counted lost. Every row is thus either delivered exactly once or counted in
    ``dropped`` exactly once.

    Why no torn or half-written row gets through on weakly ordered memory (aarch64, where the producer's stores
    may become visible in any order and the consumer's loads may be satisfied in any order). The producer issues
    no barrier at all (Python has none): the consumer's barriers are :class:`Fence`, membarrier(2), which puts a
    full barrier M into the producer's instruction stream somewhere during the call, with full barriers at the
    call's entry and exit on the consumer's side. (1) The consumer read ``written`` = w at C1 before F1, so the
    store of w (P3 of row w - 1) was visible before F1 began; a store that follows M in program order cannot be
    visible before M runs, which is after F1 began, so that P3 precedes M, and so does everything before it in
    program order: P2 of every row below w. M makes them visible before F1 returns, so C2 reads row s < w's
    values or, by coherence, later ones. Rows at or above the ``written`` read at C1 are never copied before
    another C1 and F1. (2) If a load of C2 read any store of row s + capacity or later (P2 of a later lap), that
    store was visible before F2 began, so by the same argument it precedes F2's M, and so does that row's claim P1
    (program order): C3, after F2, reads ``claimed`` >= s + capacity + 1 and discards the copy. So an accepted
    copy holds exactly row s's values, whatever order the stores became visible in, with no probability involved
    (no checksum to collide). On x86-64 (TSO) P1 < P2 < P3 and C1 < C2 < C3 hold in hardware, and the barriers
    are left out (``fence="auto"``); rings in one process need none either (threads hand the GIL over with a mutex,
    a release and an acquire). What this relies on: the kernel's membarrier semantics; aligned 8-byte loads and
    stores being single-copy atomic (the counters are doubles; true for AArch64 and x86-64, not guaranteed for
    32-bit ARM); CPython making each store through a separate opaque call (no compiler reordering); and, for the
    expedited barrier, that the producer registered (:func:`register_producer`, which every ring over shared
    buffers calls where barriers are needed). Decision D43 (amended).
    """

    def __init__(
        self,
        width: int,
        capacity: int,
        rows: list[Any] | None = None,
        counters: Any = None,
        fence: FenceSpec = "auto",
    ) -> None:
        if capacity < 2:
            raise ValueError(f"capacity must be >= 2, got {capacity}")
        if not callable(fence) and fence not in FENCE_KINDS:
            raise ValueError(f"fence must be one of {FENCE_KINDS} or a callable, got {fence!r}")
        self.width = width
        self.capacity = capacity
        self.rows = rows if rows is not None else [array("d", bytes(8 * width)) for _ in range(capacity)]
        self.at = 0  # the index of the row claim() gave last
        self.c = counters if counters is not None else array("d", bytes(8 * N_COUNTERS))
        self.shared = counters is not None  # counters of a buffer another process may map
        if self.shared and (fence == "membarrier" or machine() not in TSO_MACHINES):
            register_producer()  # this process may be the producer: the consumer's expedited barrier must reach it
        self._fence_spec = fence
        self._fence: Callable[[], None] | None = None
        self._fence_known = False
        self._slots = list(range(capacity))
        self._last = self._slots[-1]
        self._wit: Any = iter(self._slots)
        self._copy = array("d", bytes(8 * width))  # the consumer's copy of the row it takes
        self._copy_view = memoryview(self._copy)

    def consumer_fence(self) -> Callable[[], None] | None:
        """The barrier the consumer issues between its reads (None: none needed), chosen on first use: the producer
        never asks. A ring in this process's own memory needs none (the GIL orders its threads)."""
        if not self._fence_known:
            spec = self._fence_spec
            if callable(spec):
                self._fence = spec
            elif self.shared or spec != "auto":
                self._fence = handover_fence(spec)
            self._fence_known = True
        return self._fence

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
        self.at = i  # the claimed row's index (views laid over the same rows use it)
        return self.rows[i]

    def publish(self) -> None:
        """Make the claimed row visible to the consumer."""
        self.c[0] += 1.0

    def seqlock_read(self, limit: int, copy: Callable[[int, int, int], object]) -> tuple[int, int]:
        """The consumer's read of the protocol above (C1, F1, C2, F2, C3), the one implementation of it that
        :meth:`take` and :class:`BatchTaker` share: up to ``limit`` published rows from the oldest unread one,
        copied by ``copy(at, slot, n)`` (``n`` rows from slot ``slot`` on into place ``at`` of the consumer's copy:
        once, or twice where the rows wrap round the ring's end). Rows found overwritten before the copy and rows
        of the copy that may have been overwritten during it are counted in ``dropped`` and passed (``read``).
        Returns ``(k, bad)``: places ``bad .. k - 1`` of the copy hold intact rows, in order, which the caller
        passes when done with them (``read`` += ``k - bad``); ``k`` is 0 when no row below the ``written`` read at
        C1 is left."""
        c = self.c
        cap = self.capacity
        s = c[1]
        w = c[0]  # C1: rows below w are published
        if s >= w:
            return 0, 0
        fence = self.consumer_fence()
        if fence is not None:
            fence()  # F1: rows below w are visible
        lost = c[3] - cap - s
        if lost > 0.0:  # rows s .. claimed - capacity - 1 were overwritten (or are being)
            c[2] += lost
            s += lost
            c[1] = s
        k = int(min(w - s, limit))  # rows published after C1 are not covered by F1: they wait for the next read
        if k <= 0:
            return 0, 0
        i0 = int(s % cap)
        first = min(k, cap - i0)
        copy(0, i0, first)  # C2
        if k > first:
            copy(first, 0, k - first)
        if fence is not None:
            fence()  # F2: a claim of a later lap whose stores the copy saw is visible
        bad = int(min(k, max(0.0, c[3] - cap - s)))  # C3: row r's slot is reused once row r + capacity is claimed
        if bad:
            c[2] += bad  # overwritten while they were copied: lost
            c[1] = s + bad
        return k, bad

    def _copy_row(self, at: int, slot: int, n: int) -> None:
        """:meth:`seqlock_read`'s copy for :meth:`take`: one row (``at`` 0, ``n`` 1) into the consumer's copy."""
        self._copy_view[:] = self.rows[slot]

    def take(self) -> Any:
        """A copy of the oldest unread row still intact (valid until the next take), or None. Consumer side: call
        :meth:`release` after each row taken. A row of the copy found torn is counted lost, and the next one read
        (:meth:`seqlock_read`)."""
        c = self.c
        copy = self._copy_row
        while True:
            k, bad = self.seqlock_read(1, copy)
            if k > bad:
                return self._copy
            if k == 0 and c[1] >= c[0]:  # nothing published unread (rows skipped as lost: read again)
                return None

    def release(self) -> None:
        """Done with the row taken."""
        self.c[1] += 1.0


class BatchTaker:
    """The consumer side of a :class:`Ring` whose rows lie contiguous in ``rows`` (a ``(capacity, width)`` numpy view
    of the shared buffer), many rows at a time: the writer process's reader. The protocol is the ring's own
    (:meth:`Ring.seqlock_read`, as for :meth:`Ring.take`), with a block copy: ``written`` is read, then a barrier,
    then rows already overwritten are skipped and counted and the block (of rows below that ``written``) is copied,
    then a barrier, then ``claimed`` is read again and the rows of the copy that may have been overwritten meanwhile
    are discarded and counted lost. The barrier is the ring's (:meth:`Ring.consumer_fence`, chosen here: a machine
    where the hand-over cannot be ordered raises RuntimeError now, before anything is logged)."""

    def __init__(self, ring: Ring, rows: Any, max_rows: int = 4096) -> None:
        import numpy as np

        self.c = ring.c
        self.cap = ring.capacity
        self.rows = rows
        self.out = np.empty((max_rows, ring.width))
        self._ring = ring
        self.fence = ring.consumer_fence()

    @property
    def dropped(self) -> float:
        """Rows lost because the ring was full (:attr:`Ring.dropped`)."""
        return self._ring.dropped

    def pending(self) -> bool:
        """Whether rows are published that have not been taken."""
        return bool(self.c[0] > self.c[1])

    def _copy(self, at: int, slot: int, n: int) -> None:
        """:meth:`Ring.seqlock_read`'s copy: ``n`` contiguous rows from slot ``slot`` into ``out[at:]``."""
        self.out[at : at + n] = self.rows[slot : slot + n]

    def take(self) -> Any:
        """A view of the next intact rows in order (at most ``max_rows``; empty when none); each is read once."""
        k, bad = self._ring.seqlock_read(len(self.out), self._copy)
        if k > bad:
            self.c[1] += k - bad
        return self.out[bad:k]


def blocks_over(
    buf: memoryview, n_models: int, capacity: int, fence: FenceSpec = "auto", n_theta: int = 3
) -> tuple[BatchTaker, BatchTaker]:
    """Batch consumers of the two rings of :func:`rings_over` (the writer process's side). Raises RuntimeError
    where the hand-over cannot be ordered (:func:`choose_fence`)."""
    import numpy as np

    width, cap_t, cap_f = ring_layout(n_models, capacity, n_theta)
    # The rings' counters only: the consumer reads the rows through numpy, not through a view per row (rings_over
    # makes ~40,000 of them, 26 ms of the writer's start).
    counters = buf.cast("d")
    ring = Ring(width, cap_t, [], counters[0:N_COUNTERS], fence)
    frames = Ring(FRAME_WIDTH, cap_f, [], counters[N_COUNTERS : 2 * N_COUNTERS], fence)
    d = np.frombuffer(buf, dtype=np.float64)
    n = 2 * N_COUNTERS
    tel = d[n : n + cap_t * width].reshape(cap_t, width)
    base = n + cap_t * width
    fr = d[base : base + cap_f * FRAME_WIDTH].reshape(cap_f, FRAME_WIDTH)
    return BatchTaker(ring, tel), BatchTaker(frames, fr, max_rows=4 * 4096)


def serial_blocks_over(
    buf: memoryview, n_models: int, capacity: int, fence: FenceSpec = "auto", n_theta: int = 3
) -> BatchTaker:
    """The batch consumer of :func:`serial_ring_over`'s ring (the writer process's side)."""
    import numpy as np

    at, cap_s = serial_layout(n_models, capacity, n_theta)
    counters = buf.cast("d")
    ring = Ring(SERIAL_WIDTH, cap_s, [], counters[at : at + N_COUNTERS], fence)
    d = np.frombuffer(buf, dtype=np.float64)
    base = at + N_COUNTERS
    return BatchTaker(ring, d[base : base + cap_s * SERIAL_WIDTH].reshape(cap_s, SERIAL_WIDTH), max_rows=4096)


def ring_layout(n_models: int, capacity: int, n_theta: int = 3) -> tuple[int, int, int]:
    """(telemetry width, telemetry capacity, frame capacity) of a source: a row holds the scalars, J_j of each model
    and its theta_hat_j of ``n_theta`` entries (7 with the friction terms, D83)."""
    return N_SCALARS + (1 + n_theta) * n_models, capacity, 4 * capacity


def serial_layout(n_models: int, capacity: int, n_theta: int = 3) -> tuple[int, int]:
    """(the serial ring's first double, its capacity): after the frame rows, its counters then its rows; two rows
    per telemetry row (a tick of the ASCII family writes two chunks and reads two lines)."""
    width, cap_t, cap_f = ring_layout(n_models, capacity, n_theta)
    return 2 * N_COUNTERS + cap_t * width + cap_f * FRAME_WIDTH, 2 * capacity


def rings_over(
    buf: memoryview, n_models: int, capacity: int, fence: FenceSpec = "auto", n_theta: int = 3
) -> tuple[Ring, Ring]:
    """The two rings laid over a shared buffer: 2 x 4 counters, then the telemetry rows, then the frame rows (then
    the serial ring, :func:`serial_ring_over`)."""
    width, cap_t, cap_f = ring_layout(n_models, capacity, n_theta)
    d = buf.cast("d")
    n = 2 * N_COUNTERS
    tel_rows = [d[n + i * width : n + (i + 1) * width] for i in range(cap_t)]
    base = n + cap_t * width
    fr_rows = [d[base + i * FRAME_WIDTH : base + (i + 1) * FRAME_WIDTH] for i in range(cap_f)]
    return (
        Ring(width, cap_t, tel_rows, d[0:N_COUNTERS], fence),
        Ring(FRAME_WIDTH, cap_f, fr_rows, d[N_COUNTERS:n], fence),
    )


def serial_ring_over(
    buf: memoryview, n_models: int, capacity: int, fence: FenceSpec = "auto", n_theta: int = 3
) -> Ring:
    """The serial lines' ring over a shared buffer, after the frame rows: its 4 counters, then its rows."""
    at, cap_s = serial_layout(n_models, capacity, n_theta)
    d = buf.cast("d")
    base = at + N_COUNTERS
    rows = [d[base + i * SERIAL_WIDTH : base + (i + 1) * SERIAL_WIDTH] for i in range(cap_s)]
    return Ring(SERIAL_WIDTH, cap_s, rows, d[at:base], fence)


#: The last doubles of the shared buffer (indexes from its end): set by the recorder, read by both sides.
STOP_FLAG = -1  # the parent asks the writer to finish
FAILED_FLAG = -2  # the writer failed or died (set by the writer, or by the parent's watcher)
_CONTROL = 2


def shared_size(n_models: int, capacity: int, n_theta: int = 3) -> int:
    """Bytes of the shared buffer for :func:`rings_over` and :func:`serial_ring_over` (+ the control doubles at its
    end)."""
    at, cap_s = serial_layout(n_models, capacity, n_theta)
    return 8 * (at + N_COUNTERS + cap_s * SERIAL_WIDTH + _CONTROL)


#: The node id of a serial line's pieces in the frame channels of logs written before the serial channel: the
#: log's id was ``SERIAL_NODE << 5 | piece`` (0x800 + the 8-byte piece's index), beyond every 11-bit CAN id
#: (``wmr-rt log frames`` still reads them). New logs have the serial ring and ``/serial/lines``.
SERIAL_NODE = 64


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
        self.n_theta = ctrl.bank.n_theta  # 3, 7 with the friction terms (D83)
        self.capacity = capacity
        self.width = ring_layout(self.n_models, capacity, self.n_theta)[0]  # + J_j (N) + theta_hat_j (n_theta N)
        self.clock = clock
        self.t0 = clock()  # the session's start: stamps are clock() - t0
        self.fd = -1  # the memfd of the shared buffer (-1: rings in this process only)
        self.size = shared_size(self.n_models, capacity, self.n_theta)
        self._mm: Any = None
        if shared:
            self.fd = os.memfd_create("wmr-rt-telemetry", os.MFD_CLOEXEC)
            os.ftruncate(self.fd, self.size)
            self._mm = mmap.mmap(self.fd, self.size)
            self._buf = memoryview(self._mm)
            self.ring, self.frames = rings_over(self._buf, self.n_models, capacity, n_theta=self.n_theta)
            self.serial = serial_ring_over(self._buf, self.n_models, capacity, n_theta=self.n_theta)
            self.control: Any = self._buf.cast("d")
        else:
            self.ring = Ring(self.width, capacity)
            self.frames = Ring(FRAME_WIDTH, 4 * capacity)
            self.serial = Ring(SERIAL_WIDTH, serial_layout(self.n_models, capacity, self.n_theta)[1])
            self.control = array("d", bytes(8 * _CONTROL))
        self._failed = len(self.control) + FAILED_FLAG  # index of the failed flag
        # Each frame row's payload double as its 8 bytes (record_frame stores a frame's payload in one slice).
        off = 8 * FRAME_PAYLOAD
        self._payload = [memoryview(r).cast("B")[off : off + 8] for r in self.frames.rows]
        # The controller's fields of the row and the per-model arrays after the scalars (the law's reads).
        self._store_step = step_record.ControllerFields(SCALARS, n_models=self.n_models, n_theta=self.n_theta).write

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
            self.serial.rows = []
            self._payload = []
            self.ring.c = array("d", self.ring.c.tolist())  # the raw counters (dropped is derived from them)
            self.frames.c = array("d", self.frames.c.tolist())
            self.serial.c = array("d", self.serial.c.tolist())
            self.control = array("d", self.control.tolist())
            try:  # the views are gone with their lists (no cycles hold them): no collection needed, as a rule
                self._buf.release()
                self._mm.close()
            except BufferError:  # one is still referenced from a cycle: collect (tens of ms in a big heap), retry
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

    def record_step(
        self,
        t: float,
        status: int,
        step_duration: float,
        wake_lateness: float,
        feedback_age_right: float = _NAN,
        feedback_age_left: float = _NAN,
        tau_ff_right: float = _NAN,
        tau_ff_left: float = _NAN,
    ) -> None:
        """One control step's telemetry (the feedback's ages [us] and the torque feed-forwards the drives received
        [N m at the wheel]: NaN where there is no bus, the offline simulator): the claim, the row (the scalars of
        :data:`SCALARS`: the controller's by the law's reads,
        :class:`~wmr_rt.flightlog.producer.step_record.ControllerFields`, then the loop's; then J_j of each model, then
        theta_hat of each, ``n_theta`` entries: :func:`wmr_rt.law.dynamics.theta_names`), the publish: the ring's P1,
        P2, P3 (:class:`Ring`)."""
        ring = self.ring
        c = ring.c
        c[3] += 1.0  # P1: claim (Ring.claim, inlined as in tap)
        it = ring._wit
        i = next(it)
        if i is ring._last:
            it.__setstate__(0)
        row = ring.rows[i]
        self._store_step(row, t, self.ctrl, status)
        row[_STEP_DURATION] = step_duration
        row[_WAKE_LATENESS] = wake_lateness
        row[_FEEDBACK_AGE_RIGHT] = feedback_age_right
        row[_FEEDBACK_AGE_LEFT] = feedback_age_left
        row[_TAU_FF_RIGHT] = tau_ff_right
        row[_TAU_FF_LEFT] = tau_ff_left
        row[_STAMP] = self.clock() - self.t0
        c[0] += 1.0  # P3: publish

    def tap(self, direction: float, node_id: int, cmd_id: int, data: Any, dlc: int) -> None:
        """A frame the session's bus sent (``TX``) or received (``RX``), stamped now: the FrameIO's tap. Every frame of
        the session passes here, so the common case (a payload of ``dlc`` <= 8 bytes, a bytes or bytearray) is
        :meth:`record_frame` inlined: the claim, one ``pack_into`` of the row (its five numbers and its payload,
        zero-padded to 8 bytes), the publish: the ring's P1, P2, P3 in that order (:class:`Ring`)."""
        kind = type(data)
        if not ((kind is bytearray or kind is bytes) and len(data) == dlc <= 8):  # remote, CAN FD, a view
            self.record_frame(self.clock() - self.t0, direction, node_id, cmd_id, data, dlc)
            return
        fr = self.frames
        c = fr.c
        c[3] += 1.0  # P1: claim
        it = fr._wit
        i = next(it)
        if i is fr._last:
            it.__setstate__(0)
        # struct packs into the row's doubles view as into bytes (a writable buffer is all it needs)
        _FRAME_ROW.pack_into(fr.rows[i], 0, self.clock() - self.t0, direction, node_id, cmd_id, dlc, data)
        c[0] += 1.0  # P3: publish

    def serial_tap(self, direction: float, data: Any, n: int) -> None:
        """The first ``n`` bytes of ``data`` (a bytearray or bytes) the session's port sent (TX: a write, its lines
        each ended by ``\\n``) or received (RX: one line without its ``\\n``), stamped now: the ASCII family's
        tap (:class:`~wmr_rt.drive.ascii_drive.SerialLink`), the serial channel's records (:data:`SERIAL_WIDTH`).
        Up to :data:`SERIAL_BYTES` bytes (every line of a tick) is one record and one ``pack_into``, the claim
        and the publish around it: allocation-free, as :meth:`tap`. Longer ones (bring-up's, a garbled line) take
        a record per :data:`SERIAL_BYTES`, ``more`` set on all but the last."""
        sr = self.serial
        c = sr.c
        t = self.clock() - self.t0
        if n <= SERIAL_BYTES:
            c[3] += 1.0  # P1: claim
            it = sr._wit
            i = next(it)
            if i is sr._last:
                it.__setstate__(0)
            _SERIAL_ROW.pack_into(sr.rows[i], 0, t, direction, n, 0.0, data)  # bytes past n: not read
            c[0] += 1.0  # P3: publish
            return
        view = memoryview(data)
        off = 8 * SERIAL_PAYLOAD
        k = 0
        while k < n:  # not the tick's lines: a view per record is fine here
            m = min(SERIAL_BYTES, n - k)
            row = sr.claim()
            _SERIAL_HEAD.pack_into(row, 0, t, direction, m, 1.0 if k + m < n else 0.0)
            memoryview(row).cast("B")[off : off + m] = view[k : k + m]
            sr.publish()
            k += m

    def record_frame(self, t: float, direction: float, node_id: int, cmd_id: int, data: Any, dlc: int) -> None:
        """One CAN frame (received or sent) at session time ``t``."""
        row = self.frames.claim()
        row[0] = t
        row[1] = direction
        row[2] = node_id
        row[3] = cmd_id
        row[4] = dlc
        pay = self._payload[self.frames.at]
        m = len(data)
        n = dlc if dlc <= 8 else 8  # the bytes recorded: the dlc's (a CAN FD frame from another node: its first 8)
        if m < n:  # noqa: PLR1730 - a remote frame: a length, no payload (min() would cost an argument tuple)
            n = m
        if m <= 8:  # every CAN Simple frame: its buffer in one slice store, zeros from the dlc on
            pay[0:m] = data
            pay[n:8] = _ZEROS[8 - n]
        else:  # CAN FD, more than 8 bytes: not a tick's frame (a view is an allocation)
            pay[0:8] = memoryview(data)[0:8]
        self.frames.publish()
