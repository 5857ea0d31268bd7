"""Time-aligned odometry (``[controller.odometry] align``, decision D91) measured: tracking and odometry drift with and
without it, per hardware profile and controller, in lockstep.

    python -m tools.bench_odometry [--profiles geared,hoverboard] [--kinds velocity,hybrid,fixed,multi]
                                   [--align both|on|off] [--instant feedback|tick] [--duration 60] [--late 20]
                                   [--workers 2]

Runs each profile's shipped controller variants (``hil/scenarios/<profile>-<kind>.toml``: ``velocity`` the
velocity-mode baseline, ``hybrid``, ``fixed`` the law with Gamma = 0, ``multi`` the adaptive multi-model law, their
tuned gains as shipped) on the nominal figure-eight (no faults), each with ``--align`` off, on or both, and prints
per run over the late window (``--late`` s to the end, the campaigns' 20 s):

- ``RMS h~``: RMS ||h_d - h||, h the true position of Pa (the campaigns' ``rms_h_late``);
- ``drift``: RMS ||h_odo - h||, the controller's odometry of Pa against the truth (tools.kinematic_floor's split);
- ``energy``: int (tau_R^2 + tau_L^2) dt at the drives' motors (the campaigns' ``energy_drive``).

Then per profile the ratios of issue 27's goal: the velocity-mode baseline without alignment (what users run today)
over the best of the project's controllers (hybrid, fixed, multi) with alignment, and the same with the baseline
aligned too (alignment for everyone); each with that controller's energy over the baseline's.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass

import numpy as np

from hil.simulator import COL
from wmr_rt.cli.args import OneLineParser
from wmr_rt.config.loader import ConfigError

KINDS = ("velocity", "hybrid", "fixed", "multi")
#: The project's own controllers (the baseline is velocity mode).
PROJECT_KINDS = ("hybrid", "fixed", "multi")


@dataclass(frozen=True)
class Row:
    """One run's figures (RMS over the late window [m]; energy [N^2 m^2 s])."""

    profile: str
    kind: str
    align: bool
    rms: float
    drift: float
    energy: float
    result: str


def _rms(e: np.ndarray) -> float:
    return float(np.sqrt(np.mean(e * e))) if e.size else math.nan


def run_one(profile: str, kind: str, align: bool, instant: str, duration: float, late: float) -> Row:
    """``<profile>-<kind>`` in lockstep for ``duration`` s with ``[controller.odometry] align`` set (never raises for
    the run's own failure: its ``result``)."""
    from hil.campaign.runner import _DriveTorques
    from hil.hil_run import run_lockstep
    from hil.profiles import get_profile
    from hil.scenario import load_scenario_data, scenario_from_dict

    name = f"{profile}-{kind}"
    try:
        data = load_scenario_data(name)
        data["controller"]["odometry"] = {"align": align, "instant": instant}
        sc = scenario_from_dict(data, f"{name}.toml")
        prof = get_profile(sc.profile)
        meter = _DriveTorques(sc, prof.gear_efficiency)
        res = run_lockstep(sc, duration=duration, version=prof.firmware, on_tick=meter)
    except Exception as exc:  # a refused or blown-up run: reported in its row
        return Row(profile, kind, align, math.nan, math.nan, math.nan, f"{type(exc).__name__}: {exc}")
    d = res.sim.data
    sel = d[:, COL["t"]] >= late - 1e-12
    x, y = d[sel, COL["x"]], d[sel, COL["y"]]
    rms = _rms(np.hypot(d[sel, COL["x_d"]] - x, d[sel, COL["y_d"]] - y))
    drift = _rms(np.hypot(d[sel, COL["x_odo"]] - x, d[sel, COL["y_odo"]] - y))
    return Row(profile, kind, align, rms, drift, meter.energy, res.result)


def _best(rows: Sequence[Row]) -> Row | None:
    """The row of the lowest RMS among those that ran (NaN rows left out)."""
    ran = [r for r in rows if r.rms == r.rms]
    return min(ran, key=lambda r: r.rms) if ran else None


def _ratio(base: Row | None, best: Row | None) -> str:
    if base is None or best is None or not best.rms > 0.0:
        return "n/a"
    return f"{base.rms / best.rms:.2f}x ({best.kind}, energy {best.energy / base.energy:.2f}x the baseline's)"


def report(rows: Sequence[Row], profiles: Sequence[str], kinds: Sequence[str], aligns: Sequence[bool]) -> str:
    """The table and the goal's ratios, as printed."""
    by = {(r.profile, r.kind, r.align): r for r in rows}
    out: list[str] = []
    for p in profiles:
        out.append(f"profile {p}: RMS over the late window [mm], energy int tau^2 dt [N^2 m^2 s]")
        head = f"{'kind':>9}"
        for a in aligns:
            tag = "aligned" if a else "unaligned"
            head += f" {'RMS h~ ' + tag:>18} {'drift ' + tag:>17} {'energy ' + tag:>18}"
        if len(aligns) == 2:
            head += f" {'RMS off/on':>11}"
        out.append(head)
        for k in kinds:
            line = f"{k:>9}"
            for a in aligns:
                r = by.get((p, k, a))
                if r is None:
                    continue
                line += f" {1e3 * r.rms:18.3f} {1e3 * r.drift:17.3f} {r.energy:18.1f}"
            off, on = by.get((p, k, False)), by.get((p, k, True))
            if len(aligns) == 2 and off is not None and on is not None:
                line += f" {off.rms / on.rms:10.2f}x"
            bad = [r.result for a in aligns if (r := by.get((p, k, a))) is not None and r.result != "completed"]
            if bad:
                line += "  " + "; ".join(bad)
            out.append(line)
        base_off = by.get((p, "velocity", False))
        base_on = by.get((p, "velocity", True))
        best = _best([by[(p, k, True)] for k in PROJECT_KINDS if (p, k, True) in by])
        best_off = _best([by[(p, k, False)] for k in PROJECT_KINDS if (p, k, False) in by])
        out.append(f"  baseline unaligned / best project controller unaligned: {_ratio(base_off, best_off)}")
        out.append(f"  baseline unaligned / best project controller aligned:   {_ratio(base_off, best)}")
        out.append(f"  baseline aligned   / best project controller aligned:   {_ratio(base_on, best)}")
        out.append(f"  baseline unaligned / baseline aligned:                  {_ratio(base_off, base_on)}")
        out.append("")
    return "\n".join(out)


def main(argv: Sequence[str] | None = None) -> int:
    """Command line."""
    ap = OneLineParser(
        prog="python -m tools.bench_odometry",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    ap.add_argument("--profiles", default="geared,hoverboard", help="hardware profiles, comma-separated")
    ap.add_argument("--kinds", default=",".join(KINDS), help=f"controllers, comma-separated ({', '.join(KINDS)})")
    ap.add_argument("--align", choices=("both", "on", "off"), default="both", help="[controller.odometry] align")
    ap.add_argument("--instant", choices=("feedback", "tick"), default="feedback", help="[controller.odometry] instant")
    ap.add_argument("--duration", type=float, default=60.0, help="robot time of every run [s] (default 60)")
    ap.add_argument("--late", type=float, default=20.0, help="the late window's start [s] (default 20)")
    ap.add_argument("--workers", type=int, default=1, help="parallel processes, 1 or 2 (default 1)")
    args = ap.parse_args(argv)
    if args.workers not in (1, 2):
        ap.error(f"--workers: 1 or 2 on a shared machine, got {args.workers}")
    if not (args.duration > 0.0 and 0.0 <= args.late < args.duration):
        ap.error(f"--late must lie in [0, --duration), got {args.late} and {args.duration}")
    profiles = [p for p in args.profiles.split(",") if p]
    kinds = [k for k in args.kinds.split(",") if k]
    for k in kinds:
        if k not in KINDS:
            ap.error(f"--kinds: {k!r} is not one of {', '.join(KINDS)}")
    from hil.profiles import get_profile

    for p in profiles:
        try:
            ideal = get_profile(p, "--profiles").ideal
        except ConfigError as exc:
            ap.error(str(exc))
        if ideal:
            ap.error(f"--profiles: {p!r} has no drive clocks to align (a hardware profile: hoverboard, geared)")
    aligns = {"both": [False, True], "on": [True], "off": [False]}[args.align]
    jobs = [(p, k, a, args.instant, args.duration, args.late) for p in profiles for k in kinds for a in aligns]
    t0 = time.perf_counter()
    if args.workers > 1 and len(jobs) > 1:
        with ProcessPoolExecutor(max_workers=args.workers) as ex:
            rows = list(ex.map(run_one, *zip(*jobs, strict=True)))
    else:
        rows = [run_one(*j) for j in jobs]
    print(
        f"lockstep, nominal, {args.duration:g} s, late window {args.late:g} s-end, instant {args.instant!r}: "
        f"{len(jobs)} runs in {time.perf_counter() - t0:.0f} s wall"
    )
    print(report(rows, profiles, kinds, aligns))
    return 0


if __name__ == "__main__":
    sys.exit(main())
