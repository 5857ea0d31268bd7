"""The telemetry ring's hand-over between processes on weakly ordered memory (issue 15 item 4; D43 amended).

Rows are self-describing: word j of row k is ``k * 1024 + j``, so a row made of words of two rows, or of a row and
whatever its slot held before, cannot pass for an intact one. A producer process writes at full speed, word by
word as the step does, while this process takes; and a hook in the consumer's barrier plays the producer's side by
hand to force the two states a weakly ordered machine could make visible (a later lap's half-written row inside a
copy, whose claim shows only after the barrier; a published count ahead of its row's data).

    python -m tests.test_ring_handover    # the hand-over's figures as JSON (rows/s, drops, per fence)
"""

from __future__ import annotations

import json
import mmap
import multiprocessing
import os
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any

import numpy as np
import pytest

from wmr_rt.flightlog.producer import telemetry
from wmr_rt.flightlog.producer.telemetry import (
    MEMBARRIER_GLOBAL,
    MEMBARRIER_GLOBAL_EXPEDITED,
    N_COUNTERS,
    BatchTaker,
    Fence,
    FenceSpec,
    Ring,
    choose_fence,
    ring_layout,
)

WIDTH = ring_layout(10, 1)[0]  # an N = 10 telemetry row: 69 words
STRIDE = 1024.0  # word j of row k is k * STRIDE + j


def value(k: int, j: int) -> float:
    """Word ``j`` of row ``k``."""
    return k * STRIDE + j


class Shared:
    """A ring's counters and rows in an anonymous shared mapping (the layout :func:`telemetry.rings_over` uses)."""

    def __init__(self, width: int, cap: int) -> None:
        self.width, self.cap = width, cap
        size = 8 * (N_COUNTERS + cap * width)
        self.fd = os.memfd_create("ring-handover")
        os.ftruncate(self.fd, size)
        self.mm = mmap.mmap(self.fd, size)
        self.d = memoryview(self.mm).cast("d")

    def ring(self, fence: FenceSpec = "auto") -> Ring:
        """A Ring over the mapping (each side makes its own, as the writer process does)."""
        n, w = N_COUNTERS, self.width
        rows = [self.d[n + i * w : n + (i + 1) * w] for i in range(self.cap)]
        return Ring(w, self.cap, rows, self.d[0:n], fence)

    def block(self) -> Any:
        """The rows as one ``(capacity, width)`` numpy view, for a BatchTaker."""
        n = N_COUNTERS
        return np.frombuffer(self.mm, dtype=np.float64)[n : n + self.cap * self.width].reshape(self.cap, self.width)

    def slot(self, k: int) -> Any:
        """The numpy view of row ``k``'s slot."""
        return self.block()[k % self.cap]


@contextmanager
def shared(width: int, cap: int) -> Iterator[Shared]:
    sh = Shared(width, cap)
    try:
        yield sh
    finally:
        os.close(sh.fd)  # the mapping goes with its views


def write_row(row: Any, k: int, words: range | None = None) -> None:
    """Row ``k``'s words into ``row``, one store each (the step's way), or only ``words``."""
    kk = k * STRIDE
    for j in words if words is not None else range(len(row)):
        row[j] = kk + j


def torn(rows: Any) -> Any:
    """Per row: True where its words are not all from one row."""
    k = np.floor(rows[:, 0] / STRIDE)
    return np.any(rows != k[:, None] * STRIDE + np.arange(rows.shape[1]), axis=1)


# --- a producer process at full speed, a consumer here ---------------------------------------------------------------


def _produce(sh: Shared, seconds: float, fence: str) -> None:
    """The producer process: rows 0, 1, 2 ... as fast as it can for ``seconds``; then exits."""
    ring = sh.ring(fence)  # with "membarrier" (or off x86): registered for the consumer's expedited barriers
    width = sh.width
    deadline = time.monotonic() + seconds
    k = 0
    while True:
        row = ring.claim()
        kk = k * STRIDE
        j = 0
        while j < width:
            row[j] = kk + j
            j += 1
        ring.publish()
        k += 1
        if not k & 255 and time.monotonic() >= deadline:
            break
    os._exit(0)


def hand_over(fence: str, consumer: str, seconds: float, cap: int = 64) -> dict[str, Any]:
    """Run a producer process for ``seconds`` against a consumer here (``batch``: BatchTaker, the writer's; ``row``:
    Ring.take) and return what the consumer saw. Every 16th block the consumer waits until the producer has lapped
    it (a condition, not a time), so the overwrite paths run whatever the machine's load."""
    with shared(WIDTH, cap) as sh:
        ring = sh.ring(fence)
        taker = BatchTaker(ring, sh.block()) if consumer == "batch" else None
        proc = multiprocessing.get_context("fork").Process(target=_produce, args=(sh, seconds, fence))
        t0 = time.monotonic()
        proc.start()
        accepted = n_torn = blocks = lapped = 0
        last = -1.0
        increasing = True
        done = False
        while True:
            if taker is not None:
                rows = taker.take()
            else:
                one = ring.take()
                rows = np.asarray(one, dtype=np.float64).reshape(1, WIDTH) if one is not None else np.empty((0, WIDTH))
            if len(rows) == 0:
                if done and ring.read >= ring.written:
                    break
                if not proc.is_alive():
                    proc.join()
                    done = True  # the producer's stores are all visible once it has been reaped
                else:
                    time.sleep(0.0002)
                continue
            n_torn += int(np.count_nonzero(torn(rows)))
            ks = rows[:, 0] // STRIDE
            increasing = increasing and bool(ks[0] > last and np.all(np.diff(ks) > 0))
            last = float(ks[-1])
            accepted += len(rows)
            if taker is None:
                ring.release()
            blocks += 1
            if blocks % 16 == 0:
                while ring.c[3] - ring.c[1] <= 2 * cap and proc.is_alive():
                    time.sleep(0.0001)
                lapped += ring.c[3] - ring.c[1] > 2 * cap  # rows were overwritten unread: the next take skips them
        elapsed = time.monotonic() - t0
        fence_name = getattr(ring.consumer_fence(), "name", "none")
        out = {
            "consumer": consumer,
            "fence": fence_name,
            "capacity": cap,
            "width": WIDTH,
            "seconds": round(elapsed, 3),
            "written": ring.written,
            "read": ring.read,
            "accepted": accepted,
            "dropped": ring.dropped,
            "torn_accepted": n_torn,
            "increasing": increasing,
            "last": last,
            "blocks": blocks,
            "lapped_on_purpose": lapped,
            "exitcode": proc.exitcode,
            "rows_per_s_written": round(ring.written / elapsed),
            "rows_per_s_accepted": round(accepted / elapsed),
        }
        del taker, ring
        return out


@pytest.mark.parametrize(
    ("fence", "consumer", "seconds"),
    [("auto", "batch", 2.0), ("membarrier", "batch", 2.0), ("membarrier", "row", 1.0)],
)
def test_concurrent_hand_over_accepts_no_torn_row_and_counts_every_drop(
    fence: str, consumer: str, seconds: float
) -> None:
    r = hand_over(fence, consumer, seconds)
    print(json.dumps(r))
    assert r["exitcode"] == 0
    assert r["accepted"] > 0
    assert r["torn_accepted"] == 0, r
    assert r["increasing"], r  # strictly increasing: none twice, none out of order
    assert r["written"] == r["read"] == r["accepted"] + r["dropped"], r  # every row delivered or counted, once
    assert r["last"] == r["written"] - 1  # the newest row is kept
    if r["lapped_on_purpose"]:
        assert r["dropped"] > 0  # the consumer waited to be lapped: the overwrite paths ran


# --- the states a weakly ordered machine can make visible, forced by hand -------------------------------------------


class Hooks:
    """A consumer barrier that runs the producer's next moves: ``at[i]`` is called at the i-th barrier (from 1). The
    moves made at a barrier are the stores that the real barrier (membarrier) makes visible by its return."""

    def __init__(self, **at: Callable[[], None]) -> None:
        self.at = {int(k[1:]): f for k, f in at.items()}
        self.calls = 0

    def __call__(self) -> None:
        self.calls += 1
        move = self.at.get(self.calls)
        if move is not None:
            move()


def _publish(prod: Ring, ks: range) -> None:
    for k in ks:
        write_row(prod.claim(), k)
        prod.publish()


def test_a_later_laps_half_row_inside_a_block_copy_is_rejected_and_counted() -> None:
    """The consumer reads written = 6 and copies rows 0..5 while the producer, two rows on, has claimed row 8
    (slot 0, row 0's) and written half of it: the copy of row 0 is half row 8. On a weakly ordered machine that
    claim may be invisible during the copy; the second barrier makes it visible, and row 0 is rejected."""
    cap = 8
    with shared(WIDTH, cap) as sh:
        prod = sh.ring()
        _publish(prod, range(6))
        half = range(WIDTH // 2)

        def lap_and_tear() -> None:  # at F1: rows 6, 7 published; row 8 half written, its claim not yet visible
            _publish(prod, range(6, 8))
            write_row(sh.slot(8), 8, half)

        def claim_shows() -> None:  # at F2: the claim of row 8 (made before its stores) is visible now
            sh.d[3] = 9.0

        hooks = Hooks(f1=lap_and_tear, f2=claim_shows)
        cons = sh.ring(hooks)
        taker = BatchTaker(cons, sh.block())
        rows = taker.take()
        assert hooks.calls == 2
        copied = taker.out[0]  # what was copied of row 0: really torn (half row 8, half row 0)
        assert copied[0] == value(8, 0) and copied[-1] == value(0, WIDTH - 1)
        assert [int(k) for k in rows[:, 0] // STRIDE] == [1, 2, 3, 4, 5]
        assert not torn(rows).any()
        assert cons.dropped == 1 and cons.read == 6  # rejected and counted
        write_row(sh.slot(8), 8, range(WIDTH // 2, WIDTH))  # the producer finishes row 8
        prod.publish()
        rows = taker.take()
        assert [int(k) for k in rows[:, 0] // STRIDE] == [6, 7, 8] and not torn(rows).any()
        assert prod.written == 9 == 5 + 3 + cons.dropped
        del taker, rows, copied


def test_a_later_laps_half_row_inside_a_row_copy_is_rejected_and_counted() -> None:
    """The same tear against Ring.take: row 0's copy is half row 8, rejected after the second barrier; the take goes
    on to row 1, intact."""
    cap = 8
    with shared(WIDTH, cap) as sh:
        prod = sh.ring()
        _publish(prod, range(8))

        def tear() -> None:  # at F1: row 8 claimed (not visible yet) and half written into slot 0
            write_row(sh.slot(8), 8, range(0, WIDTH, 2))

        def claim_shows() -> None:
            sh.d[3] = 9.0

        cons = sh.ring(Hooks(f1=tear, f2=claim_shows))
        row = cons.take()
        assert row is not None
        assert list(row) == [value(1, j) for j in range(WIDTH)]
        assert cons.dropped == 1 and cons.read == 1  # row 0 rejected and counted; row 1 not released yet
        cons.release()
        n = 1
        while (row := cons.take()) is not None:
            assert list(row) == [value(int(row[0] // STRIDE), j) for j in range(WIDTH)]
            cons.release()
            n += 1
        assert n == 7 and cons.written == 8 == n + cons.dropped


def test_a_count_visible_ahead_of_its_row_is_never_copied_before_the_barrier() -> None:
    """A weakly ordered machine may show ``written`` before the row's stores: here rows 0..3 are published with
    only half their words in the slot, and the other half lands at the consumer's first barrier (what membarrier
    guarantees by its return). The consumer copies only after that barrier, and only rows below the count it read
    before it: rows 4..5, published (half written) during the take, wait for the next take and its barrier."""
    cap = 16
    with shared(WIDTH, cap) as sh:
        prod = sh.ring()
        first, second = range(WIDTH // 2), range(WIDTH // 2, WIDTH)

        def publish_half(ks: range) -> None:
            for k in ks:
                write_row(prod.claim(), k, first)
                prod.publish()

        def land(ks: range) -> Callable[[], None]:
            def move() -> None:
                for k in ks:
                    write_row(sh.slot(k), k, second)

            return move

        publish_half(range(4))

        def f1() -> None:  # rows 0..3's late halves land; rows 4, 5 are published half written meanwhile
            land(range(4))()
            publish_half(range(4, 6))

        hooks = Hooks(f1=f1, f3=land(range(4, 6)))
        cons = sh.ring(hooks)
        taker = BatchTaker(cons, sh.block())
        rows = taker.take()
        assert [int(k) for k in rows[:, 0] // STRIDE] == [0, 1, 2, 3] and not torn(rows).any()
        rows = taker.take()
        assert [int(k) for k in rows[:, 0] // STRIDE] == [4, 5] and not torn(rows).any()
        assert hooks.calls == 4 and cons.dropped == 0 and cons.read == cons.written == 6
        del taker, rows


# --- the barrier chosen -----------------------------------------------------------------------------------------------


def test_the_barrier_is_chosen_by_the_machine_and_the_kernel() -> None:
    every = MEMBARRIER_GLOBAL | MEMBARRIER_GLOBAL_EXPEDITED
    assert choose_fence("auto", "x86_64", 0, registered=False) is None  # TSO: the protocol needs none
    f = choose_fence("auto", "aarch64", every, registered=True)
    assert isinstance(f, Fence) and f.command == MEMBARRIER_GLOBAL_EXPEDITED
    f = choose_fence("auto", "aarch64", every, registered=False)  # expedited would skip an unregistered producer
    assert isinstance(f, Fence) and f.command == MEMBARRIER_GLOBAL
    f = choose_fence("membarrier", "x86_64", every, registered=True)
    assert isinstance(f, Fence) and f.command == MEMBARRIER_GLOBAL_EXPEDITED
    with pytest.raises(RuntimeError, match="cannot be ordered"):
        choose_fence("auto", "aarch64", 0, registered=False)
    with pytest.raises(RuntimeError, match="not totally store ordered"):
        choose_fence("tso", "aarch64", every, registered=True)
    with pytest.raises(ValueError, match="fence must be"):
        choose_fence("none", "x86_64", every, registered=True)


def test_this_kernels_barrier_runs_and_rings_in_one_process_need_none() -> None:
    f = telemetry.handover_fence("membarrier")  # Linux >= 4.16 offers the expedited one; a producer registers
    assert f is not None
    f()
    assert Ring(4, 2).consumer_fence() is None  # private arrays: the consumer is a thread here, the GIL orders


def test_a_consumer_that_cannot_order_the_hand_over_refuses_at_its_start(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(telemetry, "membarrier_commands", lambda: 0)  # a kernel (or seccomp filter) without it
    with shared(WIDTH, 4) as sh:
        ring = sh.ring("membarrier")
        with pytest.raises(RuntimeError, match="no membarrier"):
            BatchTaker(ring, sh.block())
        del ring


if __name__ == "__main__":
    for fence, consumer in (("auto", "batch"), ("membarrier", "batch"), ("membarrier", "row")):
        print(json.dumps(hand_over(fence, consumer, 2.0)))
