"""Benchmark: what the flight recorder costs the control loop, and how much headroom its writer has.

    python -m tools.bench_recorder [--seconds 20]

1. Encode cost per message: the per-message CDR encoder (a dict per message) and the block encoder the writer
   uses (``cdr.FixedLayout``: a block of ring rows at once), for the telemetry (10 models) and a CAN frame.
2. Writer capacity: the real writer process (``FlightRecorder``) fed flat out from the rings with the message mix
   of a 1 kHz run; messages per second of the writer's own CPU time, and per second of wall time.
3. The 1 kHz loop (the paper-multi rig: frames, 10-model step, plant) for ``--seconds`` without a recorder and
   with the writer process: wake lateness and step duration percentiles side by side, the records dropped, the
   run's message rate, the writer's CPU share, and the headroom = writer capacity / the run's message rate.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
import timeit
from pathlib import Path
from typing import Any

from hil.rig import LoopbackRig
from hil.scenario import load_scenario
from wmr_rt.flightlog.producer.telemetry import SCALARS, TelemetrySource
from wmr_rt.flightlog.recorder import FRAME_SCHEMA, TELEMETRY_SCHEMA, FlightRecorder
from wmr_rt.flightlog.writer.cdr import encoder
from wmr_rt.loop.scheduler import FixedRateScheduler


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
    import numpy as np

    from wmr_rt.flightlog.writer.cdr import FixedLayout

    lay = FixedLayout("wmr_rt/msg/Telemetry", TELEMETRY_SCHEMA, lengths={"cost": 10, "theta_hat": 30})
    rows = np.random.default_rng(0).random((4096, len(SCALARS) + 40))

    def block() -> bytes:
        rec = lay.empty(len(rows))
        for i, name in enumerate(SCALARS):
            rec[name] = rows[:, i]
        rec["cost"] = rows[:, len(SCALARS) : len(SCALARS) + 10]
        rec["theta_hat"] = rows[:, len(SCALARS) + 10 :]
        return bytes(rec.tobytes())

    blocks = 20
    block_us = timeit.timeit(block, number=blocks) / (blocks * len(rows)) * 1e6
    return {
        "telemetry block": block_us,
        "telemetry cdr": timeit.timeit(lambda: tel(msg), number=n) / n * 1e6,
        "telemetry json": timeit.timeit(lambda: json.dumps(msg).encode(), number=n) / n * 1e6,
        "frame cdr": timeit.timeit(lambda: fr(frame), number=n) / n * 1e6,
        "frame json": timeit.timeit(lambda: json.dumps(frame).encode(), number=n) / n * 1e6,
    }


def loop_run(seconds: float, record: str) -> dict[str, float]:
    """Lateness and step percentiles [us] of the 1 kHz rig, with or without the recorder (its writer process);
    ``record`` "live": the recorder with its live view, and a viewer (:mod:`tools.live_client`, another process)
    subscribed to every channel throughout."""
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
        live = "127.0.0.1:0" if record == "live" else ""
        recorder = FlightRecorder(Path(tmp.name) / "bench.mcap", src, live=live)  # returns once the writer writes
    viewer = None
    if recorder is not None and recorder.live_address:
        viewer = subprocess.Popen(
            [sys.executable, "-m", "tools.live_client", f"ws://{recorder.live_address}", "--seconds", str(seconds + 3)],
            stdout=subprocess.PIPE,
            text=True,
        )
        time.sleep(1.0)  # connected and subscribed before the loop starts
    cpu0 = _children_cpu()
    wall0 = time.perf_counter()
    try:
        sched.run(rig.tick, float(n))
    finally:
        wall = time.perf_counter() - wall0
        if recorder is not None:
            recorder.close()
    viewed = 0.0
    if viewer is not None:
        said, _ = viewer.communicate(timeout=seconds + 30)
        viewed = float(sum(c["messages"] for c in json.loads(said).values()))
    writer_cpu = _children_cpu() - cpu0  # the writer process, reaped by close()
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
        messages = recorder.source.ring.written + recorder.source.frames.written
        out["rate"] = messages / wall
        out["writer_cpu_share"] = writer_cpu / wall
        out["viewed"] = viewed
    tmp.cleanup()
    return {k: float(v) for k, v in out.items()}


def _children_cpu() -> float:
    import resource

    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def writer_capacity(ticks: int = 40000, frames_per_tick: float = 4.35) -> dict[str, float]:
    """The writer process fed flat out: ``ticks`` telemetry rows (10 models) and ``frames_per_tick`` CAN frames per
    row (the mix of a 1 kHz run over the paper's rig: 2 commands, ~2.35 feedback frames), produced as fast as the
    rings take them. Messages per second of the writer's CPU time (what an SBC several times slower must do per
    second) and of wall time (with the producer on the other core)."""
    rig = LoopbackRig(load_scenario("paper-multi"))
    src = TelemetrySource(rig.controller)
    payload = bytes(range(8))
    with tempfile.TemporaryDirectory() as tmp:
        recorder = FlightRecorder(Path(tmp) / "cap.mcap", src)
        cpu0 = _children_cpu()
        t0 = time.perf_counter()
        acc = 0.0
        for k in range(ticks):
            t = k * 0.001
            src.record_step(t, 0, 20e-6, 10e-6)
            acc += frames_per_tick
            while acc >= 1.0:
                acc -= 1.0
                src.record_frame(t, float(k & 1), k & 1, 9 if k & 1 else 14, payload, 8)
            if k % 256 == 0:
                recorder.wait_for_space(0.5)  # never drop: the producer waits for the writer here
        recorder.close()
        wall = time.perf_counter() - t0
        cpu = _children_cpu() - cpu0
        messages = src.ring.written + src.frames.written
        dropped = src.ring.dropped + src.frames.dropped
    return {
        "messages": messages,
        "cpu": cpu,
        "wall": wall,
        "per_cpu_s": messages / cpu,
        "per_wall_s": messages / wall,
        "dropped": dropped,
    }


def main() -> None:
    """Print the figures."""
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--rt", action="store_true", help="the loop under SCHED_FIFO 80 and mlockall (where permitted)")
    ap.add_argument("--cpu", type=int, default=None, help="with --rt: pin the loop to this CPU")
    ap.add_argument("--live", action="store_true", help="also: the log with its live view and a viewer subscribed")
    ap.add_argument("--switch-interval", type=float, default=0.0, help="sys.setswitchinterval for the run (0: keep)")
    args = ap.parse_args()
    print("encode cost per message [us]:")
    for k, v in encode_costs().items():
        print(f"  {k:<16}{v:8.2f}")
    cap = writer_capacity()
    print(
        f"writer capacity (the writer process fed flat out, {cap['messages']:,.0f} messages, 1 kHz mix): "
        f"{cap['per_cpu_s']:,.0f} messages per CPU second of the writer, {cap['per_wall_s']:,.0f} per wall second"
        f" ({cap['dropped']:.0f} dropped)"
    )
    print(f"1 kHz loop for {args.seconds:g} s [us]:")
    print(
        f"  {'recorder':<14}{'lat p50':>9}{'p99':>9}{'p99.9':>10}{'step p50':>10}{'p99':>8}{'missed':>8}{'dropped':>9}"
    )
    if args.switch_interval:
        sys.setswitchinterval(args.switch_interval)
    print(f"  (sys.getswitchinterval() = {sys.getswitchinterval() * 1e6:.0f} us)")
    runs = {}
    for record in ("", "process", *(("live",) if args.live else ())):
        if args.rt:
            from wmr_rt.loop import rt_setup

            report = rt_setup.apply(rt_setup.RtRequest(realtime=True, priority=80, cpu=args.cpu))
            for warning in report.warnings:
                print(f"  warning: {warning}")
            try:
                r = runs[record] = loop_run(args.seconds, record)
            finally:
                rt_setup.restore(report)
        else:
            r = runs[record] = loop_run(args.seconds, record)
        print(
            f"  {('writer ' + record) if record else 'none':<14}{r['lat50']:9.1f}{r['lat99']:9.1f}{r['lat999']:10.1f}"
            f"{r['step50']:10.1f}{r['step99']:8.1f}{r['missed']:8.0f}{r.get('dropped', 0.0):9.0f}"
            + (f"   {r['mb_per_min']:.1f} MB per minute" if record else "")
            + (f"; the viewer received {r['viewed']:,.0f} messages" if record == "live" else "")
        )
    w = runs["process"]
    print(
        f"1 kHz run with its log: {w['rate']:,.0f} messages/s; writer CPU share {100 * w['writer_cpu_share']:.1f} %"
        f" of one core; headroom {cap['per_cpu_s'] / w['rate']:.1f}x (writer capacity per CPU second / the rate),"
        f" {cap['per_wall_s'] / w['rate']:.1f}x per wall second; wake lateness p99 with the log / without"
        f" {w['lat99'] / runs['']['lat99']:.2f}x"
    )
    if args.live:
        lv = runs["live"]
        print(
            f"live view with a viewer subscribed to every channel: wake lateness p99 {lv['lat99'] / w['lat99']:.2f}x"
            f" the log's without a view, {lv['lat99'] / runs['']['lat99']:.2f}x no log's; writer CPU share"
            f" {100 * lv['writer_cpu_share']:.1f} % (without the view {100 * w['writer_cpu_share']:.1f} %)"
        )


if __name__ == "__main__":
    main()
