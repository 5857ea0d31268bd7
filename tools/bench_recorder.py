"""Benchmark: what the flight recorder costs the control loop, and what its encodings cost.

    python -m tools.bench_recorder [--seconds 20]

1. Encode cost per message, ros2msg+cdr (mcap-ros2-support) beside json, for the telemetry (10 models) and a CAN
   frame: the figures behind the choice of encoding.
2. The 1 kHz loop (the paper-multi rig: frames, 10-model step, plant) for ``--seconds`` without a recorder, with
   the writer as a thread (competing for the GIL) and with the writer as a process (rings in shared memory):
   wake lateness and step duration percentiles side by side, and the records dropped.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
import timeit
from pathlib import Path
from typing import Any

from hil.rig import LoopbackRig
from hil.scenario import load_scenario
from wmr_rt.flightlog.cdr import encoder
from wmr_rt.flightlog.recorder import FRAME_SCHEMA, TELEMETRY_SCHEMA, FlightRecorder
from wmr_rt.flightlog.telemetry import SCALARS, TelemetrySource
from wmr_rt.scheduler import FixedRateScheduler


def encode_costs() -> dict[str, float]:
    """Microseconds per encoded message."""
    tel = encoder("wmr_rt/msg/Telemetry", TELEMETRY_SCHEMA)
    fr = encoder("can_msgs/msg/Frame", FRAME_SCHEMA)
    msg: dict[str, Any] = dict.fromkeys(SCALARS, 0.5)
    msg.update(active_model=3, status=0, cost=[0.1] * 10, theta_hat=[1.0] * 30)
    frame = {
        "header": {"stamp": {"sec": 1, "nanosec": 2}, "frame_id": "can0"},
        "id": 14,
        "is_rtr": False,
        "is_extended": False,
        "is_error": False,
        "dlc": 4,
        "data": [1, 2, 3, 4, 0, 0, 0, 0],
    }
    n = 5000
    return {
        "telemetry cdr": timeit.timeit(lambda: tel(msg), number=n) / n * 1e6,
        "telemetry json": timeit.timeit(lambda: json.dumps(msg).encode(), number=n) / n * 1e6,
        "frame cdr": timeit.timeit(lambda: fr(frame), number=n) / n * 1e6,
        "frame json": timeit.timeit(lambda: json.dumps(frame).encode(), number=n) / n * 1e6,
    }


def loop_run(seconds: float, record: str) -> dict[str, float]:
    """Lateness and step percentiles [us] of the 1 kHz rig, with or without the recorder (its writer process)."""
    rig = LoopbackRig(load_scenario("paper-multi"))
    n = round(seconds * 1000)
    sched = FixedRateScheduler(0.001, max_consecutive_overruns=1 << 30, stats_capacity=n + 10)
    recorder = None
    tmp = tempfile.TemporaryDirectory()
    if record:
        src = TelemetrySource(rig.controller)
        rig.loop.telemetry = src
        rig.io.tap = src.tap
        rig.loop.stats = sched.stats
        recorder = FlightRecorder(Path(tmp.name) / "bench.mcap", src)  # returns once the writer writes
    try:
        sched.run(rig.tick, float(n))
    finally:
        if recorder is not None:
            recorder.close()
    size = (Path(tmp.name) / "bench.mcap").stat().st_size if record else 0
    s = sched.stats.summary()  # percentiles over every tick, from the loop's fixed-memory histograms
    out = {
        "lat50": s.lateness_median * 1e6,
        "lat99": s.lateness_p99 * 1e6,
        "lat999": s.lateness_p999 * 1e6,
        "step50": s.duration_median * 1e6,
        "step99": s.duration_p99 * 1e6,
        "missed": sched.stats.missed_total,
    }
    if recorder is not None:
        out["dropped"] = recorder.source.ring.dropped + recorder.source.frames.dropped
        out["mb_per_min"] = size / 1e6 * 60.0 / seconds
    tmp.cleanup()
    return {k: float(v) for k, v in out.items()}


def throughput(steps: int = 20000) -> float:
    """Messages per second the writer sustains: a lockstep run logging as fast as the writer takes it."""
    from hil.hil_run import run_lockstep

    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "t.mcap"
        t0 = time.perf_counter()
        run_lockstep(load_scenario("paper-multi"), duration=steps / 1000.0, log_path=path)
        wall = time.perf_counter() - t0
        from wmr_rt.flightlog.reader import load

        n = sum(load(path).counts.values())
    return n / wall


def main() -> None:
    """Print the figures."""
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--switch-interval", type=float, default=0.0, help="sys.setswitchinterval for the run (0: keep)")
    args = ap.parse_args()
    print("encode cost per message [us]:")
    for k, v in encode_costs().items():
        print(f"  {k:<16}{v:8.2f}")
    print(f"writer throughput (lockstep run, writer as the bottleneck): {throughput():,.0f} messages/s")
    print(f"1 kHz loop for {args.seconds:g} s [us]:")
    print(
        f"  {'recorder':<14}{'lat p50':>9}{'p99':>9}{'p99.9':>10}{'step p50':>10}{'p99':>8}{'missed':>8}{'dropped':>9}"
    )
    import sys

    if args.switch_interval:
        sys.setswitchinterval(args.switch_interval)
    print(f"  (sys.getswitchinterval() = {sys.getswitchinterval() * 1e6:.0f} us)")
    for record in ("", "process"):
        r = loop_run(args.seconds, record)
        print(
            f"  {('writer ' + record) if record else 'none':<14}{r['lat50']:9.1f}{r['lat99']:9.1f}{r['lat999']:10.1f}"
            f"{r['step50']:10.1f}{r['step99']:8.1f}{r['missed']:8.0f}{r.get('dropped', 0.0):9.0f}"
            + (f"   {r['mb_per_min']:.1f} MB per minute" if record else "")
        )


if __name__ == "__main__":
    main()
