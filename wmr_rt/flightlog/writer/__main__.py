"""The flight recorder's writer process: ``python -m wmr_rt.flightlog.writer`` (started by FlightRecorder).

It maps the controller's anonymous shared buffer (a memfd passed as ``--fd``), reads run metadata, events and
truth records as JSON lines on stdin, and writes the MCAP file until the parent sets the stop flag, closes stdin,
or dies (then it finishes the file all the same). It prints ``ready`` once the file's header is on disk, or
``error: REASON`` (the path's OS error) and exits 1; a write error later is reported the same way, with the failed
flag set in the shared buffer, and the file is left as far as it got. A plain module run by the interpreter, not
multiprocessing: nothing of the parent's ``__main__`` is re-run.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import mmap
import os
import queue
import signal
import sys
import threading
from pathlib import Path
from typing import Any

import numpy as np

from wmr_rt.flightlog.producer.telemetry import FAILED_FLAG, STOP_FLAG, blocks_over, serial_blocks_over
from wmr_rt.flightlog.writer.sink import Sink
from wmr_rt.status import STOP_SIGNALS


def _ignore_stop_signals() -> None:
    """The parent decides when the log ends: every signal that would end this process is ignored (a hang-up, a
    SIGQUIT, a file-size limit, which is then an error to report). The parent blocks them around the start
    (FlightRecorder): the writer inherits them blocked, so one sent while it starts waits, and is ignored once they
    are unblocked here."""
    for s in STOP_SIGNALS:
        try:
            signal.signal(s, signal.SIG_IGN)
        except (OSError, ValueError):  # pragma: no cover - a signal the platform keeps for itself
            continue
    signal.pthread_sigmask(signal.SIG_UNBLOCK, STOP_SIGNALS)


def _say(line: str) -> None:
    # The parent reads these; a parent gone (its pipe closed) hears nothing, and the file is finished all the same.
    try:
        sys.stdout.write(line + "\n")
        sys.stdout.flush()
    except (OSError, ValueError):
        with contextlib.suppress(OSError):
            os.dup2(os.open(os.devnull, os.O_WRONLY), 1)  # the interpreter's own flush at exit would fail too


def _reason(exc: BaseException) -> str:
    if isinstance(exc, OSError) and exc.strerror:
        return f"[Errno {exc.errno}] {exc.strerror}"
    return f"{type(exc).__name__}: {exc}"


def _leave_the_loops_policy(avoid_cpu: int) -> None:
    """Never run at the control loop's real-time priority or on its CPU. A writer started after the real-time
    set-up (or by a process that has it) inherits SCHED_FIFO and the pinning, and would then take the loop's CPU
    from it whenever it drains: back to SCHED_OTHER. And off the loop's CPU: ``avoid_cpu`` (``[loop] cpu``, when
    the recorder starts before the loop pins itself), else the CPUs it inherited when they are not all of them (a
    pinned parent); with no other CPU, every CPU. On a kernel without full preemption a writer inside a long
    system call (a chunk's write) on the loop's CPU would hold the loop's wake-up until the call returns."""
    with contextlib.suppress(OSError, AttributeError):
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    with contextlib.suppress(OSError, AttributeError):
        cpus = set(range(os.cpu_count() or 1))
        inherited = os.sched_getaffinity(0)
        avoid = {avoid_cpu} if avoid_cpu >= 0 else (set(inherited) if inherited != cpus else set())
        os.sched_setaffinity(0, (cpus - avoid) or cpus)


def _keep_freed_memory() -> None:
    """Large blocks from the heap, kept there when freed (glibc: ``M_MMAP_THRESHOLD``, ``M_TRIM_THRESHOLD``).
    Each block of messages builds arrays of up to a few MiB; by default each is a fresh mmap, page-faulted in and
    unmapped again, and an unmap interrupts every CPU the process's memory was active on (TLB shootdown), the
    loop's included. Elsewhere (not glibc) nothing is changed."""
    with contextlib.suppress(OSError, AttributeError, TypeError):
        import ctypes

        libc = ctypes.CDLL(None)
        m_trim_threshold, m_mmap_threshold = -1, -3  # glibc's malloc.h
        libc.mallopt(m_mmap_threshold, 64 << 20)
        libc.mallopt(m_trim_threshold, 256 << 20)


def main() -> int:
    """Run the writer."""
    ap = argparse.ArgumentParser()
    ap.add_argument("--fd", type=int, required=True)
    ap.add_argument("--size", type=int, required=True)
    ap.add_argument("--models", type=int, required=True)
    ap.add_argument("--theta", type=int, default=3, help="entries of each model's theta_hat (7 with friction, D83)")
    ap.add_argument("--capacity", type=int, required=True)
    ap.add_argument("--path", required=True)
    ap.add_argument("--channel", default="can")
    ap.add_argument("--chunk", type=float, default=1.0)
    ap.add_argument("--poll", type=float, default=0.01)
    ap.add_argument("--epoch-ns", type=int, default=0)
    ap.add_argument("--parent", type=int, required=True)
    ap.add_argument("--live", default="", help="HOST:PORT: serve the log's channels to Foxglove too")
    ap.add_argument("--avoid-cpu", type=int, default=-1, help="the control loop's CPU: the writer runs elsewhere")
    args = ap.parse_args()
    _ignore_stop_signals()
    _leave_the_loops_policy(args.avoid_cpu)
    _keep_freed_memory()
    metadata = json.loads(sys.stdin.readline() or "{}")
    events: queue.SimpleQueue[tuple[float, str, str]] = queue.SimpleQueue()
    truth: queue.SimpleQueue[np.ndarray[Any, Any]] = queue.SimpleQueue()
    eof = threading.Event()

    def read_stdin() -> None:
        try:
            for line in sys.stdin:
                rec = json.loads(line)
                if "e" in rec:
                    events.put(tuple(rec["e"]))
                elif "trb" in rec:  # true poses: native doubles t, x, y, phi of each, in hex (FlightRecorder.truth)
                    truth.put(np.frombuffer(bytes.fromhex(rec["trb"]), dtype=np.float64).reshape(-1, 4))
        finally:
            eof.set()

    mm = mmap.mmap(args.fd, args.size)
    os.close(args.fd)
    buf = memoryview(mm)
    ctl = buf.cast("d")
    path = Path(args.path)
    try:
        # raises where the hand-over cannot be ordered
        ring, frames = blocks_over(buf, args.models, args.capacity, n_theta=args.theta)
        serial = serial_blocks_over(buf, args.models, args.capacity, n_theta=args.theta)
        sink = Sink(
            path, ring, frames, args.models, args.channel, metadata, events, truth, args.epoch_ns, args.theta, serial
        )
    except Exception as exc:
        _say(f"error: {_reason(exc)}")
        return 1
    live = None
    if args.live:
        from wmr_rt.flightlog.recorder import log_topics
        from wmr_rt.flightlog.writer.live import LiveError, LiveView, parse_address

        try:
            host, port = parse_address(args.live)
            live = sink.live = LiveView(host, port, log_topics(args.theta))
        except (LiveError, ValueError) as exc:
            _say(f"live-error: {exc}")  # the live view's, not the log's: the parent says which
            return 1
    _say("ready" if live is None else f"ready live={live.address}")
    threading.Thread(target=read_stdin, daemon=True).start()

    def stop() -> bool:
        return ctl[len(ctl) + STOP_FLAG] != 0.0 or eof.is_set() or os.getppid() != args.parent

    try:
        sink.run(stop, args.chunk, args.poll)
        # The parent sets the stop flag and then closes stdin: the events it wrote just before (the run's end, its
        # shutdown) may still be in the pipe. Wait for the end of stdin (not for a parent that is gone), then drain.
        if os.getppid() == args.parent:
            eof.wait(10.0)
        sink.drain()
        sink.finish()
        if live is not None:
            live.close()
    except Exception as exc:
        ctl[len(ctl) + FAILED_FLAG] = 1.0
        _say(f"error: {_reason(exc)}")
        return 1
    _say("written " + json.dumps(sink.written))
    return 0


if __name__ == "__main__":
    code = main()
    sys.stdout.flush()
    os._exit(code)  # the views of the shared buffer need no tidying: the mapping goes with the process
