"""The excitation figure of a trajectory: ``python -m tools.excite_condition [CONFIG.toml ...] [--duration S]``.

For each robot configuration or scenario (default: the shipped ``excite`` example and the paper's figure-eight),
the condition numbers of the filtered regressor that a robot tracking its ``[trajectory]`` perfectly would give
over ``--duration`` seconds with its own alpha and period
(:func:`wmr_rt.ident.identify.reference_condition`): columns
equilibrated (as ``wmr-rt identify`` reports it) and Y1 diag(theta_true) (how evenly the parameters share the
torque), with the path's area, speed and acceleration peaks.
"""

from __future__ import annotations

import argparse
import sys

from hil.scenario import load_scenario
from wmr_rt.config.controller import ExciteConfig
from wmr_rt.config.trajectory import make_trajectory
from wmr_rt.ident.identify import reference_condition


def figure(name: str, duration: float) -> tuple[tuple[float, float], str]:
    sc = load_scenario(name)
    cfg = sc.trajectory
    traj = make_trajectory(cfg)
    dyn = sc.controller.dynamic
    cond = reference_condition(traj, duration, dyn.alpha, sc.controller.period, sc.robot.b, sc.theta_true)
    extra = ""
    if isinstance(cfg, ExciteConfig):
        v, a = cfg.peaks()
        extra = (
            f"; area {2 * cfg.half_width:g} m x {2 * cfg.half_height:g} m, peak speed {v:.2f} m/s,"
            f" peak acceleration {a:.2f} m/s^2"
        )
    return cond, f"{cfg.kind}{extra}"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scenarios", nargs="*", default=["excite", "paper-multi"])
    ap.add_argument("--duration", type=float, default=60.0)
    args = ap.parse_args()
    for name in args.scenarios:
        cond, what = figure(name, args.duration)
        print(
            f"{name:<16} condition number {cond[0]:6.3g} (columns equilibrated), {cond[1]:8.3g} (Y1 diag(theta))"
            f" over {args.duration:g} s ({what})"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
