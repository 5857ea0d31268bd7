"""Benchmark: what serving emulated CiA 402 drives in real time costs (hil.cia402_server), per hardware profile.

    python -m tools.bench_cia402_server [--repeats 21] [--profiles ideal hoverboard geared]

Two nodes in OPERATION ENABLED under a CST torque, on a loopback transport with a hand-driven clock (no bus: the
server's own work). Cases: one server tick of a control period without frames (the plant's step, each motor's
drive cycles at the profile's drive rate, the nodes' clocks: heartbeat producer and consumer, automatic
transitions), and one with a SYNC and both nodes' RPDO1 (the window's RPDOs applied, four TPDOs packed and handed
to canopen's ``Network.send_message``). Each repeat times a block of 1000 ticks; the figure is the median over the
repeats per tick. The last column is the share of one core a 1 kHz server with 100 Hz SYNC takes. Figures only:
this machine is shared, nothing asserts a time.
"""

from __future__ import annotations

import argparse
import platform
import statistics
import struct
import time
from collections import deque
from collections.abc import Sequence
from typing import Any

from hil.cia402_server import Cia402Server, Frame

BLOCK = 1000


class _Null:
    """A transport: frames in from :attr:`inbox`, frames out counted and dropped."""

    def __init__(self) -> None:
        self.inbox: deque[Frame] = deque()
        self.sent = 0

    def send(self, msg: Any) -> None:
        self.sent += 1

    def recv(self, timeout: float) -> Frame | None:
        return self.inbox.popleft() if self.inbox else None

    def close(self) -> None:
        pass


class _Clock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def _server(profile: str) -> tuple[Cia402Server, _Null, _Clock]:
    clock = _Clock()
    null = _Null()
    server = Cia402Server(null, (1, 2), profile, clock=clock)
    null.inbox.append((0x000, bytes([0x01, 0])))  # NMT start, both
    for cw in (0x06, 0x07, 0x0F):
        for node in (1, 2):
            null.inbox.append((0x200 + node, struct.pack("<Hh", cw, 50)))
        null.inbox.append((0x080, b""))
        clock.t += server.h
        server.poll()
    assert all(a.drive.device.enabled for a in server.axes)
    return server, null, clock


def _block(server: Cia402Server, null: _Null, clock: _Clock, sync: bool) -> float:
    """Seconds per tick over one block of :data:`BLOCK` ticks."""
    h = server.h
    poll = server.poll
    rpdo1 = struct.pack("<Hh", 0x0F, 50)
    t0 = time.perf_counter()
    for _ in range(BLOCK):
        if sync:
            null.inbox.extend(((0x201, rpdo1), (0x202, rpdo1), (0x080, b"")))
        clock.t += h
        poll()
    return (time.perf_counter() - t0) / BLOCK


def run(profiles: Sequence[str], repeats: int) -> list[tuple[str, float, float, float]]:
    """(profile, us per tick, us per tick with a SYNC, share of a core at 1 kHz with 100 Hz SYNC)."""
    rows = []
    for name in profiles:
        server, null, clock = _server(name)
        plain = statistics.median(_block(server, null, clock, False) for _ in range(repeats))
        synced = statistics.median(_block(server, null, clock, True) for _ in range(repeats))
        share = (0.9 * plain + 0.1 * synced) / server.h
        rows.append((name, plain * 1e6, synced * 1e6, share))
    return rows


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m tools.bench_cia402_server", description=__doc__)
    ap.add_argument("--repeats", type=int, default=21)
    ap.add_argument("--profiles", nargs="+", default=["ideal", "hoverboard", "geared"])
    args = ap.parse_args(argv)
    print(f"CiA 402 server, two nodes, CST; {platform.python_implementation()} {platform.python_version()}")
    print(f"{'profile':<11} {'tick us':>9} {'tick+SYNC us':>13} {'core at 1 kHz, SYNC 100 Hz':>27}")
    for name, plain, synced, share in run(args.profiles, args.repeats):
        print(f"{name:<11} {plain:9.1f} {synced:13.1f} {share * 100:26.1f}%")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
