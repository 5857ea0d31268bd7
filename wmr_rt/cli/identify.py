"""``wmr-rt identify LOG.mcap``: theta = [m, I, m_c d] from the robot's flight log
(:mod:`wmr_rt.ident.identify`)."""

from __future__ import annotations

import argparse
import json
import math
import sys
from typing import Any

from wmr_rt.flightlog.reader.reader import LogError
from wmr_rt.ident.identify import SCRUB_WIDTH, SLIP_SPEED, TORQUE_SOURCES, Identification, identify_log
from wmr_rt.law.friction import COULOMB_WIDTH


def register(subparsers: Any) -> None:
    """Add the ``identify`` subcommand."""
    p: argparse.ArgumentParser = subparsers.add_parser(
        "identify",
        help="least-squares theta = [m, I, m_c d] from a flight log (the law's filtered regressor)",
        description="Least squares on the law's filtered regressor Y1 theta = tau_bar_f (36)-(38) over the log's"
        " usable steps (faults, stale feedback, slip, saturation and the drives' own clamps excluded and counted).",
    )
    p.add_argument("log", help="the flight log (.mcap); a truncated or damaged one identifies from what is intact")
    p.add_argument("--json", action="store_true", help="one JSON object (for scripts, `bank check --from`)")
    p.add_argument("--alpha", type=float, default=None, help="filter alpha [1/s] (default: the log's configuration)")
    p.add_argument("--period", type=float, default=None, help="control period [s] (default: the log's configuration)")
    p.add_argument("--from-t", type=float, default=-math.inf, help="use the steps from this loop time [s]")
    p.add_argument("--to-t", type=float, default=math.inf, help="use the steps before this loop time [s]")
    p.add_argument(
        "--stale-periods", type=float, default=2.0, help="an encoder estimate older than this many periods is stale"
    )
    p.add_argument(
        "--friction",
        action="store_true",
        help="per-wheel viscous and Coulomb friction too (theta gains f_v,R f_v,L f_c,R f_c,L; decision D80)",
    )
    p.add_argument(
        "--coulomb-width",
        type=float,
        default=COULOMB_WIDTH,
        help=f"the Coulomb term's tanh width [rad/s of the wheel] (default {COULOMB_WIDTH:g})",
    )
    p.add_argument(
        "--scrub",
        action="store_true",
        help="the chassis' scrub torque against turning too, T_s tanh(omega / w_s) (theta gains T_s; decision D80)",
    )
    p.add_argument(
        "--scrub-width",
        type=float,
        default=SCRUB_WIDTH,
        help=f"the scrub term's tanh width [rad/s of the turning rate] (default {SCRUB_WIDTH:g})",
    )
    p.add_argument(
        "--delay",
        type=float,
        default=0.0,
        help="the feedback's lag behind the torque [s]: about 2/encoder bandwidth + 1/current bandwidth (default 0)",
    )
    p.add_argument(
        "--lowpass",
        type=float,
        default=0.0,
        help="low-pass both sides of the fit at this corner [rad/s] against encoder noise (default 0: none)",
    )
    p.add_argument(
        "--iv",
        action="store_true",
        help="instrumental variables: the kinematic law's v_d, omega_d as instruments, against noisy measured"
        " velocities (hall sensors; decision D87)",
    )
    p.add_argument(
        "--smooth",
        type=float,
        default=0.0,
        help="build the friction and scrub columns from v, omega averaged over this half-width [s] centred on each"
        " step (hall sensors: 0.05; default 0: none)",
    )
    p.add_argument(
        "--slip-speed",
        type=float,
        default=SLIP_SPEED,
        help="flag a step as slip when its wheels' speeds are off the kinematic law's setpoints by more than this in"
        f" all, at the tyres [m/s] (default {SLIP_SPEED:g}; hall sensors: 0.6; 0: no slip flags; decision D87)",
    )
    p.add_argument(
        "--torque",
        choices=TORQUE_SOURCES,
        default="auto",
        help="the torque of the fit: commanded; target (the commanded, with the steps the drives' 0.6 Get_Torques"
        " Torque_Target reports clamped left out); estimate (the commanded plus the drives' Torque_Estimate"
        " departures from it); auto (default): target when the log holds both drives' reports, else commanded",
    )
    p.set_defaults(func=run)


def render(r: Identification) -> list[str]:
    """The human-readable report."""
    lines = [f"identify: {r.path}"]
    if not r.log_finished or r.damaged_chunks or r.log_problem:
        why = r.log_problem or "not finished"
        lines.append(
            f"  log: {'finished' if r.log_finished else 'unfinished (' + why + ')'};"
            f" {len(r.damaged_chunks)} damaged chunk(s) skipped: identified from what is intact"
        )
        for a, b, w in r.damaged_chunks:
            lines.append(f"    skipped {a:.3f}-{b:.3f} s (log time): {w}")
    ex = ", ".join(f"{k} {v}" for k, v in r.excluded.items() if v) or "none"
    lines.append(f"  usable: {r.usable} of {r.steps} steps ({100 * r.usable_fraction:.1f} %); excluded: {ex}")
    s = r.settings
    lines.append(f"  filter: alpha {s['alpha']:g} 1/s, period {s['period']:g} s (from {s['from']})")
    lines.append(f"  torque: {r.torque_source}")
    if s.get("iv") or s.get("smooth"):
        est = "instrumental variables (the kinematic law's v_d, omega_d)" if s.get("iv") else "least squares"
        smooth = f"; friction columns from +-{s['smooth']:g} s averages of v, omega" if s.get("smooth") else ""
        lines.append(f"  estimator: {est}{smooth}")
    if r.poor or r.unphysical:
        lines.extend(f"  {line}" for line in r.excitation_lines())
        lines.append(f"  regressor condition number {r.condition:.3g} (columns equilibrated)")
        return lines
    for name, unit, th, se in zip(r.params, r.units, r.theta, r.stderr, strict=True):
        lines.append(f"  {name:<6} {th:12.5g} {unit:<9} +- {se:.3g}")
    lines.append(
        f"  regressor condition number {r.condition:.3g} (columns equilibrated; {r.condition_raw:.3g} in its units)"
    )
    lines.append(f"  residual RMS: tau_v_f {r.residual_rms_v:.3g} N, tau_omega_f {r.residual_rms_omega:.3g} N m")
    lines.append("  theta for the bank: " + ",".join(f"{x:.6g}" for x in r.theta[:3]))
    return lines


def run(args: argparse.Namespace) -> int:
    try:
        r = identify_log(
            args.log,
            alpha=args.alpha,
            period=args.period,
            stale_periods=args.stale_periods,
            t_start=args.from_t,
            t_end=args.to_t,
            friction=args.friction,
            coulomb_width=args.coulomb_width,
            scrub=args.scrub,
            scrub_width=args.scrub_width,
            delay=args.delay,
            lowpass=args.lowpass,
            torque=args.torque,
            iv=args.iv,
            smooth=args.smooth,
            slip_speed=args.slip_speed,
        )
    except (LogError, OSError, ValueError) as exc:
        print(f"wmr-rt identify: {exc}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(r.to_json(), allow_nan=True))
    else:
        print("\n".join(render(r)))
    return 0 if not (r.poor or r.unphysical) else 1
