"""The lockstep demo on each hardware profile against the same scenario on ``ideal``, in one run (issue 24's
figure: at most 1.5x), and the profile's tracking and feedback figures.

    python -m tools.bench_profiles [--duration 20] [--repeat 3] [--profiles hoverboard,geared]

For each profile, its own scenario (``hil/scenarios/<name>.toml``) runs ``--repeat`` times on the profile and on
``--profile ideal``, alternating, without a flight log; the medians of the wall times and their ratio are printed,
with the RMS and peak of ||h~|| after 20 s and the saturated ticks of the last run, and the percentiles of the age
of the encoder estimate each tick used (the right wheel, one more run).

Measured (decision D77 P4): before the emulator's optimisation about 2.4x on both profiles; after it, the same session
alternating the two trees on a shared 2-CPU machine, median of 3: wall-time ratio hoverboard 2.38 and 2.24 before,
2.11 and 2.46 after; geared 2.41 and 2.25 before, 2.15 and 2.32 after (CPU time, steadier: hoverboard 2.24 -> 2.07,
geared 2.62 -> 2.52, the medians of six runs). Issue 24's 1.5x is not reached (D77 P4 says what is left). On a loaded
machine the wall times of two rounds differ by up to 2x: compare ratios of one run, and several runs.
"""

from __future__ import annotations

import argparse
import math
import statistics
import time
from dataclasses import replace
from typing import Any

import numpy as np

from hil.hil_run import run_lockstep
from hil.metrics import Metrics, compute
from hil.profiles import PROFILES, get_profile
from hil.scenario import load_scenario


def _run(name: str, profile: str, duration: float, ages: list[float] | None = None) -> tuple[float, Metrics, float]:
    """One lockstep run of profile ``name``'s scenario on ``profile``; with ``ages``, the right wheel's feedback age
    of every tick [us] is appended to it (through the tick hook: that run's time includes the hook)."""
    sc = replace(load_scenario(get_profile(name).scenario), profile=profile)
    hook = None
    if ages is not None:
        add = ages.append

        def hook(t: float, emu: object, loop: Any) -> None:
            add(loop.feedback_age_right)

    t0 = time.perf_counter()
    res = run_lockstep(sc, duration=duration, version=get_profile(name).firmware, on_tick=hook)
    wall = time.perf_counter() - t0
    m = compute(res.sim)
    return wall, m, res.counters.get("saturated_ticks", 0.0)


def main(argv: list[str] | None = None) -> int:
    """Print the table."""
    ap = argparse.ArgumentParser(prog="python -m tools.bench_profiles", description=__doc__.split("\n\n")[0])
    ap.add_argument("--duration", type=float, default=20.0, help="robot time per run [s] (default 20)")
    ap.add_argument("--repeat", type=int, default=3, help="runs per profile and per ideal (default 3)")
    ap.add_argument("--profiles", default="hoverboard,geared", help="comma-separated (default hoverboard,geared)")
    args = ap.parse_args(argv)
    names = [n for n in args.profiles.split(",") if n]
    for n in names:
        get_profile(n)
    print(f"lockstep, {args.duration:g} s of robot time, median of {args.repeat} (no flight log)")
    print(
        f"{'profile':<12} {'wall [s]':>9} {'ideal [s]':>9} {'ratio':>6}  {'RMS h~ 20 s-end':>14} {'peak':>10} "
        f"{'sat. ticks':>10}  {'feedback age p50 / p99 [us]':>27}"
    )
    for name in names:
        walls: list[float] = []
        ideals: list[float] = []
        metrics: Metrics | None = None
        sat = 0.0
        for _ in range(args.repeat):
            w, metrics, sat = _run(name, name, args.duration)
            walls.append(w)
            ideals.append(_run(name, "ideal", args.duration)[0])
        wm = statistics.median(walls)
        im = statistics.median(ideals)
        assert metrics is not None
        ages: list[float] = []
        _run(name, name, args.duration, ages)  # once more, untimed, for the feedback age
        a = np.array(ages[1:])
        a = a[np.isfinite(a)]
        p50, p99 = np.percentile(a, [50, 99]) if a.size else (math.nan, math.nan)
        rms = metrics.rms_h_20_end
        print(
            f"{name:<12} {wm:9.3f} {im:9.3f} {wm / im:6.2f}  {rms:14.4e} {metrics.peak_h_20_end:10.3e} "
            f"{sat:10.0f}  {p50:12.0f} / {p99:12.0f}"
        )
    print("profiles known:", ", ".join(PROFILES))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
