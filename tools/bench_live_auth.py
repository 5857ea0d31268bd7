"""Benchmark: the live reference's receiver cost per packet, unsigned and signed (issue 25, item 4).

    python -m tools.bench_live_auth [--packets 20000] [--repeat 7]

Times :meth:`wmr_rt.path.live_reference.LiveReference.offer` (what the receiver thread does with each datagram:
the checks, the MAC, the per-link state, the publication in the seqlock) over a stream of distinct valid packets,
prebuilt, fed as ``memoryview`` slices of a buffer as ``recvfrom_into`` leaves them; and a wrong-key packet (the MAC
computed and refused), the cheapest attack that costs the receiver a MAC. Prints the median over ``--repeat`` runs
of the mean per packet [us] and as a fraction of a 1 kHz tick (1 ms), and the Python heap blocks allocated per
packet (``sys.getallocatedblocks`` before and after a run: what stays allocated, 0 when nothing leaks). The
control step's side (``eval_into``) is the same for both and is covered by ``tools.alloc_probe``.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from collections.abc import Callable

from wmr_rt.path.live_reference import VELOCITY, LiveReference, pack, pack_signed, timestamp_now

KEY = bytes(range(32))
TICK_US = 1000.0  # a 1 kHz tick


def _stream(signed: bool, n: int) -> list[memoryview]:
    ts = timestamp_now()
    out = []
    for k in range(1, n + 1):
        v = 0.1 + 1e-6 * k
        data = pack_signed(KEY, 1, ts + k, VELOCITY, k, (v, 0.0)) if signed else pack(VELOCITY, k, (v, 0.0))
        buf = bytearray(len(data) + 1)
        buf[: len(data)] = data
        out.append(memoryview(buf)[: len(data)])
    return out


def _per_packet(make: Callable[[], LiveReference], packets: list[memoryview], expect: bool) -> float:
    ref = make()
    source = ("127.0.0.1", 40000)
    offer = ref.offer
    t0 = time.perf_counter()
    for p in packets:
        offer(p, source)
    dt = time.perf_counter() - t0
    taken = ref.packets
    assert (taken == len(packets)) if expect else (taken == 0), (taken, len(packets))
    return dt / len(packets) * 1e6


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--packets", type=int, default=20000)
    ap.add_argument("--repeat", type=int, default=7)
    args = ap.parse_args()
    n = args.packets
    unsigned = _stream(False, n)
    signed = _stream(True, n)
    wrong = [memoryview(pack_signed(bytes(32), 1, timestamp_now() + k, VELOCITY, k, (0.1, 0.0))) for k in range(n)]
    cases: list[tuple[str, Callable[[], LiveReference], list[memoryview], bool]] = [
        ("unsigned (allow_unsigned, no key)", lambda: LiveReference("velocity", timeout=1e9), unsigned, True),
        (
            "signed (HMAC-SHA256/48, per-link state)",
            lambda: LiveReference("velocity", timeout=1e9, key=KEY),
            signed,
            True,
        ),
        ("signed, wrong key (refused)", lambda: LiveReference("velocity", timeout=1e9, key=KEY), wrong, False),
    ]
    print(f"live reference receiver, {n} packets x {args.repeat} runs (median of the runs' means)")
    base = 0.0
    for name, make, packets, expect in cases:
        _per_packet(make, packets, expect)  # warm-up
        runs = [_per_packet(make, packets, expect) for _ in range(args.repeat)]
        med = statistics.median(runs)
        before = sys.getallocatedblocks()
        _per_packet(make, packets, expect)
        kept = (sys.getallocatedblocks() - before) / n
        if not base:
            base = med
        extra = f", +{med - base:.2f} us over unsigned" if med != base else ""
        print(
            f"  {name:42s} {med:6.2f} us/packet = {med / TICK_US * 100:.2f} % of a 1 kHz tick"
            f" (min {min(runs):.2f}, max {max(runs):.2f}{extra}); heap blocks kept per packet {kept:.3f}"
        )


if __name__ == "__main__":
    main()
