"""Benchmark: the fixed-rate loop's wake lateness beside cyclictest's, and GC activity over a long run.

    python -m tools.bench_loop [--seconds 30] [--rates 500 1000 2000]
    python -m tools.bench_loop --gc-minutes 10

For every rate, with and without ``--rt`` (SCHED_FIFO 80, mlockall, frozen gc, cpu_dma_latency 0), it runs
our scheduler driving the real tick (the ``paper-multi`` rig: encoder frames, the 10-model control step,
torque frames, plant) for ``--seconds``, once spinning the last 200 us and once not, then ``cyclictest`` with
the same period, duration and policy (``-p 80`` or ``--policy=other``), and prints the lateness percentiles of
both and their ratio. cyclictest comes from Debian's rt-tests (``apt-get install rt-tests``).

``--gc-minutes`` runs the same tick with the garbage collector enabled and not frozen and reports how many
collections happened (the step allocates nothing, so the expectation is zero).
"""

from __future__ import annotations

import argparse
import gc
import math
import shutil
import subprocess
import tempfile
import time
from pathlib import Path

import numpy as np

from hil.rig import LoopbackRig
from hil.scenario import load_scenario, load_scenario_data, scenario_from_dict
from wmr_rt.loop import rt_setup
from wmr_rt.loop.scheduler import FixedRateScheduler


def _rig(rate: float) -> LoopbackRig:
    data = load_scenario_data("paper-multi")
    period = 1.0 / rate
    data["controller"]["period"] = period
    # T_min must stay a whole multiple of the period: 5 ms at 1 kHz and 2 kHz, 6 ms at 500 Hz.
    data["controller"]["switching"]["T_min"] = period * math.ceil(0.005 / period - 1e-9)
    return LoopbackRig(scenario_from_dict(data, f"paper-multi at {rate:g} Hz"))


def ours(rate: float, seconds: float, realtime: bool, spin: float) -> dict[str, float]:
    """Run the rig under the scheduler; lateness percentiles [us]."""
    rig = _rig(rate)
    period = 1.0 / rate
    n = round(seconds * rate)
    sched = FixedRateScheduler(period, spin=spin, max_consecutive_overruns=1 << 30, stats_capacity=n + 10)
    report = rt_setup.apply(rt_setup.RtRequest(realtime=realtime, priority=80))
    for w in report.warnings:
        print(f"  warning: {w}")
    try:
        sched.run(rig.tick, float(n))
    finally:
        rt_setup.restore(report)
    s = sched.stats.summary()  # percentiles over every tick, from the loop's fixed-memory histograms
    return {
        "p50": s.lateness_median * 1e6,
        "p99": s.lateness_p99 * 1e6,
        "p999": s.lateness_p999 * 1e6,
        "max": s.lateness_max * 1e6,
        "missed": float(s.missed),
        "step_p50": s.duration_median * 1e6,
    }


def cyclictest(rate: float, seconds: float, realtime: bool) -> dict[str, float] | None:
    """cyclictest with the same period and duration; percentiles from its 1 us histogram."""
    exe = shutil.which("cyclictest")
    if exe is None:
        return None
    interval = round(1e6 / rate)
    loops = round(seconds * rate)
    with tempfile.TemporaryDirectory() as tmp:
        hist = Path(tmp) / "hist.txt"
        cmd = [exe, "-q", "-t", "1", "-i", str(interval), "-l", str(loops), "-h", "100000", f"--histfile={hist}"]
        cmd += ["-p", "80", "-m"] if realtime else ["--policy=other"]
        proc = subprocess.run(cmd, capture_output=True, text=True, check=False, timeout=seconds * 3 + 60)
        if proc.returncode != 0 or not hist.exists():
            print(f"  cyclictest failed: {proc.stderr.strip()}")
            return None
        counts = np.zeros(100001)
        overflow = 0
        mx = 0.0
        for line in hist.read_text().splitlines():
            if line.startswith("# Histogram Overflows:"):
                overflow = int(line.split(":")[1].split()[0])
            elif line.startswith("# Max Latencies:"):
                mx = float(line.split(":")[1].split()[0])
            elif line and not line.startswith("#"):
                lat_us, cnt = line.split()[:2]
                counts[int(lat_us)] = int(cnt)
    counts[-1] += overflow
    cdf = np.cumsum(counts) / counts.sum()

    def pct(p: float) -> float:
        return float(np.searchsorted(cdf, p / 100.0))

    return {"p50": pct(50), "p99": pct(99), "p999": pct(99.9), "max": mx}


def gc_run(minutes: float) -> None:
    """Count GC collections while the 1 kHz tick runs with the collector enabled and unfrozen."""
    rig = LoopbackRig(load_scenario("paper-multi"))
    n = round(minutes * 60 * 1000)
    sched = FixedRateScheduler(0.001, spin=200e-6, max_consecutive_overruns=1 << 30, stats_capacity=1 << 16)
    gc.enable()
    before = [s["collections"] for s in gc.get_stats()]
    t0 = time.monotonic()
    # The rig's controller never returns a fault here: the figure-eight runs for the whole time.
    sched.run(rig.tick, float(n))
    wall = time.monotonic() - t0
    after = [s["collections"] for s in gc.get_stats()]
    print(f"gc run: {n} ticks at 1 kHz in {wall:.1f} s wall, gc enabled and not frozen")
    print(f"  collections per generation during the loop: {[a - b for a, b in zip(after, before, strict=True)]}")
    print(f"  missed periods: {sched.stats.summary().missed}, controller status: {rig.controller.status}")


def main() -> None:
    """Print the loop-timing table (or the GC figure)."""
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=30.0)
    ap.add_argument("--rates", type=float, nargs="+", default=[500.0, 1000.0, 2000.0])
    ap.add_argument("--gc-minutes", type=float, default=None)
    args = ap.parse_args()
    if args.gc_minutes is not None:
        gc_run(args.gc_minutes)
        return
    print(f"wake lateness [us], {args.seconds:g} s per run; ratio = ours / cyclictest (same period and policy)")
    header = f"{'rate':>6} {'mode':>5} {'run':<18}{'p50':>8}{'p99':>8}{'p99.9':>9}{'max':>9}{'missed':>8}"
    print(header + f"{'p99 ratio':>11}{'p99.9 ratio':>13}")
    for rate in args.rates:
        for realtime in (False, True):
            mode = "rt" if realtime else "plain"
            ct = cyclictest(rate, args.seconds, realtime)
            rows = [("wmr-rt spin 200us", ours(rate, args.seconds, realtime, min(200e-6, 0.5 / rate)))]
            rows.append(("wmr-rt no spin", ours(rate, args.seconds, realtime, 0.0)))
            for label, r in rows:
                ratio99 = f"{r['p99'] / ct['p99']:>10.2f}x" if ct and ct["p99"] > 0 else f"{'-':>11}"
                ratio999 = f"{r['p999'] / ct['p999']:>12.2f}x" if ct and ct["p999"] > 0 else f"{'-':>13}"
                print(
                    f"{rate:>6.0f} {mode:>5} {label:<18}{r['p50']:>8.1f}{r['p99']:>8.1f}{r['p999']:>9.1f}"
                    f"{r['max']:>9.0f}{r['missed']:>8.0f}{ratio99}{ratio999}"
                )
            if ct:
                cells = f"{ct['p50']:>8.1f}{ct['p99']:>8.1f}{ct['p999']:>9.1f}{ct['max']:>9.0f}"
                print(f"{rate:>6.0f} {mode:>5} {'cyclictest':<18}{cells}")
            else:
                print(f"{rate:>6.0f} {mode:>5} cyclictest not available (apt-get install rt-tests)")


if __name__ == "__main__":
    main()
