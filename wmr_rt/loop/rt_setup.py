"""Real-time set-up of the control thread: timer slack, SCHED_FIFO, CPU affinity, mlockall, a frozen GC, and
/dev/cpu_dma_latency held at 0 (as cyclictest does).

Each item is applied when the system permits it; when it does not, the report carries one clear warning naming
what was not applied and why (never an exception). :func:`restore` undoes what can be undone when the loop ends.

The I/O threads the loop depends on (the raw CAN socket's receiver, :meth:`wmr_rt.drive.frame_io.FrameIO.own_threads`)
get the real-time policy too, by native thread id: SCHED_FIFO one priority above the control thread
(:func:`io_priority`, capped at 99) and the control thread's CPU, each with its own line in the report (decision
D42). Memory locking is per process, so ``mlockall`` covers them as it is.
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import gc
import os
from collections.abc import Sequence
from dataclasses import dataclass, field

PR_SET_TIMERSLACK = 29
MCL_CURRENT = 1
MCL_FUTURE = 2


@dataclass(frozen=True)
class RtRequest:
    """What to ask for. ``timer_slack_ns`` is always applied; the rest only with ``realtime``."""

    realtime: bool = False
    priority: int = 80  # SCHED_FIFO priority, 1..99
    cpu: int | None = None  # pin the control thread to this CPU
    mlock: bool = True
    freeze_gc: bool = True
    dma_latency: bool = True  # hold /dev/cpu_dma_latency at 0 us (no deep C-states) for the loop's life
    timer_slack_ns: int = 1


@dataclass
class RtReport:
    """What was applied and, for what was not, one warning each."""

    applied: list[str] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    gc_was_enabled: bool = True
    previous_policy: tuple[int, int] | None = None
    previous_affinity: set[int] | None = None
    dma_latency_fd: int | None = None
    #: (native thread id, previous (policy, priority) or None, previous affinity or None) of each I/O thread
    thread_previous: list[tuple[int, tuple[int, int] | None, set[int] | None]] = field(default_factory=list)


def io_priority(priority: int) -> int:
    """The SCHED_FIFO priority of the loop's I/O threads: one above the control thread's (at most 99), so that a
    frame arriving while the loop runs is taken off the socket at once (its work per frame is a few
    microseconds, bounded by the bus's frame rate) and the loop finds it at its next tick."""
    return min(priority + 1, 99)


def _libc() -> ctypes.CDLL | None:
    name = ctypes.util.find_library("c")
    try:
        return ctypes.CDLL(name or "libc.so.6", use_errno=True)
    except OSError:
        return None


def apply(req: RtRequest, threads: Sequence[tuple[str, int]] = ()) -> RtReport:
    """Apply ``req`` to the calling thread and process, and its scheduling and CPU to ``threads`` ((name,
    native thread id) of the loop's I/O threads, at :func:`io_priority`)."""
    rep = RtReport()
    libc = _libc()
    if libc is None:
        rep.warnings.append("timer slack, mlockall: not applied (libc could not be loaded)")
    elif libc.prctl(PR_SET_TIMERSLACK, ctypes.c_ulong(req.timer_slack_ns), 0, 0, 0) == 0:
        rep.applied.append(f"timer slack {req.timer_slack_ns} ns")
    else:
        rep.warnings.append(f"timer slack: not applied ({os.strerror(ctypes.get_errno())})")
    if not req.realtime:
        return rep
    try:
        rep.previous_policy = (os.sched_getscheduler(0), os.sched_getparam(0).sched_priority)
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(req.priority))
        rep.applied.append(f"SCHED_FIFO priority {req.priority}")
    except (OSError, ValueError) as exc:
        rep.previous_policy = None
        rep.warnings.append(f"SCHED_FIFO priority {req.priority}: not applied ({exc}); needs CAP_SYS_NICE or rtprio")
    if req.cpu is not None:
        try:
            rep.previous_affinity = os.sched_getaffinity(0)
            os.sched_setaffinity(0, {req.cpu})
            rep.applied.append(f"CPU affinity {{{req.cpu}}}")
        except (OSError, ValueError) as exc:
            rep.previous_affinity = None
            rep.warnings.append(f"CPU affinity {{{req.cpu}}}: not applied ({exc})")
    for name, tid in threads:
        _apply_to_thread(req, name, tid, rep)
    if req.mlock:
        if libc is not None and libc.mlockall(MCL_CURRENT | MCL_FUTURE) == 0:
            rep.applied.append("mlockall(MCL_CURRENT | MCL_FUTURE)")
        else:
            err = os.strerror(ctypes.get_errno()) if libc is not None else "no libc"
            rep.warnings.append(f"mlockall: not applied ({err}); needs CAP_IPC_LOCK or a memlock limit")
    if req.dma_latency:
        try:
            fd = os.open("/dev/cpu_dma_latency", os.O_WRONLY)
            os.write(fd, (0).to_bytes(4, "little"))
            rep.dma_latency_fd = fd  # the request holds while the file stays open
            rep.applied.append("cpu_dma_latency 0 us")
        except OSError as exc:
            rep.warnings.append(f"cpu_dma_latency 0 us: not applied ({exc.strerror or exc})")
    if req.freeze_gc:
        rep.gc_was_enabled = gc.isenabled()
        gc.collect()
        gc.freeze()  # everything alive now moves to the permanent generation
        gc.disable()
        rep.applied.append("gc collected, frozen and disabled")
    return rep


def _apply_to_thread(req: RtRequest, name: str, tid: int, rep: RtReport) -> None:
    """SCHED_FIFO at :func:`io_priority` and the control thread's CPU for the thread ``tid``."""
    prio = io_priority(req.priority)
    previous_policy: tuple[int, int] | None = None
    previous_affinity: set[int] | None = None
    try:
        policy = os.sched_getscheduler(tid), os.sched_getparam(tid).sched_priority
        os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(prio))
        previous_policy = policy
        rep.applied.append(f"{name} (thread {tid}): SCHED_FIFO priority {prio}")
    except (OSError, ValueError) as exc:
        rep.warnings.append(
            f"{name} (thread {tid}): SCHED_FIFO priority {prio}: not applied ({exc}); needs CAP_SYS_NICE or rtprio"
        )
    if req.cpu is not None:
        try:
            affinity = os.sched_getaffinity(tid)
            os.sched_setaffinity(tid, {req.cpu})
            previous_affinity = affinity
            rep.applied.append(f"{name} (thread {tid}): CPU affinity {{{req.cpu}}}")
        except (OSError, ValueError) as exc:
            rep.warnings.append(f"{name} (thread {tid}): CPU affinity {{{req.cpu}}}: not applied ({exc})")
    rep.thread_previous.append((tid, previous_policy, previous_affinity))


def restore(rep: RtReport) -> None:
    """Undo the scheduling, affinity and GC changes of :func:`apply` (memory stays locked)."""
    for tid, thread_policy, thread_affinity in rep.thread_previous:
        if thread_policy is not None:
            with contextlib.suppress(OSError):  # ESRCH: the thread has ended
                os.sched_setscheduler(tid, thread_policy[0], os.sched_param(thread_policy[1]))
        if thread_affinity is not None:
            with contextlib.suppress(OSError):
                os.sched_setaffinity(tid, thread_affinity)
    rep.thread_previous = []
    if rep.previous_policy is not None:
        policy, prio = rep.previous_policy
        with contextlib.suppress(OSError):
            os.sched_setscheduler(0, policy, os.sched_param(prio))
    if rep.previous_affinity is not None:
        with contextlib.suppress(OSError):
            os.sched_setaffinity(0, rep.previous_affinity)
    if rep.dma_latency_fd is not None:
        with contextlib.suppress(OSError):
            os.close(rep.dma_latency_fd)
        rep.dma_latency_fd = None
    if "gc collected, frozen and disabled" in rep.applied:
        gc.unfreeze()
        if rep.gc_was_enabled:
            gc.enable()
