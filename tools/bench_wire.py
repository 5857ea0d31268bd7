"""What the wire model costs and what the robot's pattern loads the bus with (hil.wire).

``python -m tools.bench_wire`` prints microseconds per :func:`hil.wire.frame_bits` call (8-byte payloads that change
every call, as the drives' encoder estimates do) and per submit + deliver of one frame through a
:class:`hil.wire.CanWire`, then the bus load of the robot's 1 kHz pattern (per ms: 2 Set_Input_Torque and 2
Get_Encoder_Estimates; 2 Heartbeats at 10 Hz; the drives on their own clocks) at 1 Mbit/s and 500 kbit/s, simulated
with the actual stuff bits, beside the analytic figure without stuffing and the worst case.
"""

from __future__ import annotations

import argparse
import random
import time

from hil.wire import CanWire, drive_clocks, frame_bits, robot_pattern_load, worst_case_bits


def _per_call_us(n: int) -> float:
    rng = random.Random(0)
    payloads = [rng.randbytes(8) for _ in range(1024)]
    ids = [rng.getrandbits(11) for _ in range(1024)]
    t0 = time.perf_counter()
    i = 0
    while i < n:
        frame_bits(ids[i & 1023], payloads[i & 1023])
        i += 1
    return (time.perf_counter() - t0) / n * 1e6


def _noop_drives(can_id: int, data: bytes, remote: bool) -> None:
    pass


def _noop_robot(can_id: int, data: bytes, t: float) -> None:
    pass


def _submit_deliver_us(n: int) -> float:
    rng = random.Random(1)
    payloads = [rng.randbytes(8) for _ in range(1024)]
    w = CanWire(1e6)
    t0 = time.perf_counter()
    i = 0
    while i < n:
        t = i * 250e-6  # four frames a ms, as the robot's pattern
        w.submit(t, 0x009 + (i & 1) * 0x20, payloads[i & 1023], to_robot=bool(i & 2))
        w.deliver(t + 250e-6, _noop_drives, _noop_robot)
        i += 1
    return (time.perf_counter() - t0) / n * 1e6


def pattern_load(bitrate: float, seconds: float, seed: int = 3) -> tuple[float, float]:
    """The simulated load of the robot's pattern over ``seconds`` and the longest queueing delay [s]."""
    w = CanWire(bitrate)
    clocks = drive_clocks(seed, 2, 50.0)
    rng = random.Random(seed)
    k = 0
    n = round(seconds / 1e-3)
    while k < n:
        t = k * 1e-3
        for node in (0, 1):
            w.submit(t + 50e-6, (node << 5) | 0x0E, rng.randbytes(4), to_robot=False)
            c = clocks[node]
            w.submit(c.global_(t), (node << 5) | 0x09, rng.randbytes(8), to_robot=True)
            if k % 100 == 0:
                w.submit(c.global_(t), (node << 5) | 0x01, bytes([0, 0, 0, 0, 8, 0, 0, 0]), to_robot=True)
        w.deliver(t + 1e-3, _noop_drives, _noop_robot)
        k += 1
    return w.load(seconds), w.max_queueing_delay


def main(argv: list[str] | None = None) -> int:
    """Print the figures."""
    p = argparse.ArgumentParser(prog="python -m tools.bench_wire", description=__doc__.splitlines()[0])
    p.add_argument("--calls", type=int, default=100_000, help="calls per timing (default 100000)")
    p.add_argument("--seconds", type=float, default=10.0, help="simulated seconds of the pattern (default 10)")
    args = p.parse_args(argv)
    _per_call_us(1000)
    print(f"frame_bits (8-byte payload, changing): {_per_call_us(args.calls):.2f} us per call")
    print(f"CanWire submit + deliver of one frame:  {_submit_deliver_us(args.calls):.2f} us per frame")
    print("bus load of the robot's pattern (2 torque + 2 encoder frames a ms, heartbeats at 10 Hz):")
    for bitrate in (1e6, 500e3):
        load, delay = pattern_load(bitrate, args.seconds)
        worst = (2 * worst_case_bits(4) + 2 * worst_case_bits(8)) * 1e3 / bitrate + 2 * worst_case_bits(
            8
        ) * 10 / bitrate
        print(
            f"  {bitrate / 1e3:5.0f} kbit/s: {100 * load:5.2f} % simulated with stuff bits "
            f"(analytic without stuffing {100 * robot_pattern_load(bitrate):5.2f} %, worst case {100 * worst:5.2f} %); "
            f"longest queueing {delay * 1e6:.1f} us"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
