"""Split each campaign run's position error into the controller's own and the odometry's (issue 27, law (17) gains).

    python -m tools.kinematic_floor SPEC.toml [--workers 2] [--duration S] [--only SUBSTR,...]
                                    [--ablate LABEL,...] [--aligned-clocks]

Runs every run of the campaign spec (lockstep, as ``wmr-rt campaign``: the same scenario, faults, profile and
firmware) and prints per run, over the campaign's late window (20 s to the end by default):

- ``true``: RMS ||h_d - h||, h the true position of Pa (the campaign's ``rms_h_late``);
- ``own``: RMS ||h_d - h_odo||, h_odo the controller's odometry of Pa (record columns x_odo, y_odo): the error
  the controller sees, the only one law (17) can act on;
- ``odometry``: RMS ||h_odo - h||: the dead-reckoning's drift (wheel slip, the encoders' quantisation integrated,
  what the geometry known to the controller gets wrong); no controller sees it;
- ``energy``: int (tau_R^2 + tau_L^2) dt at the drives' motors (the campaign's ``energy_drive``; NaN on ``ideal``).

If ``own`` scales with 1/k of law (17) while ``true`` does not, the kinematic loop is not the floor: the
odometry is. Used for hil/campaigns/tuning/kinematic-gains.toml (docs/comparisons.md).

``--only`` keeps the runs whose controller name contains one of the substrings. ``--ablate`` runs each (kept)
run again on variants of its hardware profile with one effect off at a time, the effects of
``tools.identify_profiles``'s ablations whose label contains one of the substrings (e.g. ``slip,backlash,encoder,all
off``): which of the plant's or the drives' effects the odometry's drift comes from. ``--aligned-clocks`` also runs
each (kept) run, and each ablation, with the two drives' clocks in phase and without drift (a diagnosis only: in
this process :func:`hil.wire.drive_clocks` gives both drives phase 0 and drift 0 for that run; nobody's hardware):
whether the skew between the two wheels' samples is what the odometry integrates.
"""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from hil import wire
from hil.campaign.runner import _DriveTorques
from hil.campaign.spec import RunSpec, load_spec, plan
from hil.profiles import get_profile, variant
from hil.simulator import COL
from hil.wire import DriveClock
from tools.identify_profiles import ablations
from wmr_rt.cli.args import OneLineParser
from wmr_rt.config.loader import ConfigError


@dataclass(frozen=True)
class Split:
    """One run's error split (RMS over the late window [m]) and its torque energy at the motors."""

    controller: str
    scenario: str
    profile: str
    true: float
    own: float
    odometry: float
    energy: float
    result: str


def _rms(e: np.ndarray, mask: np.ndarray) -> float:
    sel = e[mask]
    return float(np.sqrt(np.mean(sel * sel))) if sel.size else math.nan


def _aligned_clocks(seed: int, n: int, max_drift_ppm: float = 0.0, period: float = 0.001) -> list[DriveClock]:
    """:func:`hil.wire.drive_clocks` for ``--aligned-clocks``: every drive at phase 0, without drift."""
    return [DriveClock(0.0, 0.0) for _ in range(n)]


def split(run: RunSpec, label: str = "", changes: dict[str, Any] | None = None, aligned: bool = False) -> Split:
    """Run ``run`` in lockstep (on the variant ``label`` of its profile with ``changes``, :func:`hil.profiles.variant`'s
    arguments) and split its error (never raises for the run's own failure: its ``result``)."""
    from hil.hil_run import run_lockstep

    name = str(run.data.get("profile", "ideal")) + (" (aligned clocks)" if aligned else "")
    saved = wire.drive_clocks
    if aligned:
        wire.drive_clocks = _aligned_clocks  # the emulator looks it up at its set-up
    try:
        sc = run.scenario_object()
        if changes is not None:
            name = f"{sc.profile}~{label}" + (" (aligned clocks)" if aligned else "")
            variant(sc.profile, name, **changes)  # registered in this process (a pool's worker has its own)
            sc = replace(sc, profile=name)
        prof = get_profile(sc.profile)
        meter = None if prof.ideal else _DriveTorques(sc, prof.gear_efficiency)
        hil = run_lockstep(sc, duration=run.duration, faults=run.faults, version=prof.firmware, on_tick=meter)
    except Exception as exc:  # a refused or blown-up run: reported in its row
        nan = math.nan
        return Split(run.controller, run.scenario, name, nan, nan, nan, nan, f"{type(exc).__name__}: {exc}")
    finally:
        wire.drive_clocks = saved
    d = hil.sim.data
    t = d[:, COL["t"]]
    late = t >= run.windows.late - 1e-12
    xd, yd = d[:, COL["x_d"]], d[:, COL["y_d"]]
    x, y = d[:, COL["x"]], d[:, COL["y"]]
    xo, yo = d[:, COL["x_odo"]], d[:, COL["y_odo"]]
    energy = meter.energy if meter is not None else math.nan
    return Split(
        run.controller,
        run.scenario,
        name,
        _rms(np.hypot(xd - x, yd - y), late),
        _rms(np.hypot(xd - xo, yd - yo), late),
        _rms(np.hypot(xo - x, yo - y), late),
        energy,
        hil.result,
    )


def main(argv: Sequence[str] | None = None) -> int:
    """Command line."""
    ap = OneLineParser(
        prog="python -m tools.kinematic_floor",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    ap.add_argument("spec", metavar="SPEC", help="a campaign spec (TOML)")
    ap.add_argument("--workers", type=int, default=1, help="parallel processes (default 1)")
    ap.add_argument("--duration", type=float, default=None, help="robot time of every run [s]")
    ap.add_argument("--only", default="", help="the controllers to run (comma-separated substrings of their names)")
    ap.add_argument("--ablate", default="", help="also on profile variants: ablation labels, comma-separated")
    ap.add_argument(
        "--aligned-clocks",
        action="store_true",
        help="also with the drives in phase, no drift",
    )
    args = ap.parse_args(argv)
    if args.workers < 1:
        ap.error(f"--workers: expected at least 1, got {args.workers}")
    try:
        runs = plan(load_spec(args.spec), runner="lockstep", duration=args.duration)
    except (ConfigError, OSError) as exc:
        ap.error(str(exc))
    only = [w for w in args.only.split(",") if w]
    runs = [r for r in runs if not only or any(w in r.controller for w in only)]
    if not runs:
        ap.error(f"--only: no controller of {args.spec} matches {args.only!r}")
    jobs: list[tuple[RunSpec, str, dict[str, Any] | None, bool]] = [(r, "", None, False) for r in runs]
    wanted = [w for w in args.ablate.split(",") if w]
    for r in runs if wanted else ():
        for label, changes in ablations(str(r.data.get("profile", "ideal"))).items():
            if any(w in label for w in wanted):
                jobs.append((r, label, changes, False))
    if args.aligned_clocks:
        jobs += [(r, label, changes, True) for r, label, changes, _ in list(jobs)]
    if args.workers > 1 and len(jobs) > 1:
        with ProcessPoolExecutor(max_workers=args.workers) as ex:
            rows = list(ex.map(split, *zip(*jobs, strict=True)))
    else:
        rows = [split(*j) for j in jobs]
    head = f"{'controller':>28} {'profile':>52} {'true [m]':>11} {'own [m]':>11} {'odometry [m]':>13}"
    print(f"{'scenario':>14} {head} {'energy [N^2m^2s]':>17}  result")
    for s in rows:
        print(
            f"{s.scenario:>14} {s.controller:>28} {s.profile:>52} {s.true:11.4e} {s.own:11.4e} {s.odometry:13.4e} "
            f"{s.energy:17.4g}  {s.result}"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
