"""Payload step, single vs multiple models: +50 % mass and inertia (theta x 1.5) at t = 30 s, mid figure-eight.

    python -m tools.payload_step [--at 30] [--duration 80]

Prints, for paper-single and paper-multi, the peak and RMS tracking error and the integral of e_v^2 + e_w^2 after
the step, and the settling time back below 1 mm. The paper studies only the initial uncertainty; this shows what
the switching buys when the load changes (the issue-7 study, run here on the offline simulator).
"""

from __future__ import annotations

import argparse

import numpy as np

from hil.plant import DiffDrivePlant
from hil.scenario import load_scenario
from hil.simulator import SimResult, simulate
from wmr_rt.law.controller import Controller


def run(name: str, at: float, duration: float, factor: float = 1.5) -> SimResult:
    """The scenario with the true theta multiplied by ``factor`` from ``at`` seconds on."""
    sc = load_scenario(name)
    m, inertia, mcd = sc.theta_true
    k_step = round(at / sc.controller.period)

    def step(k: int, ctrl: Controller, plant: DiffDrivePlant) -> None:
        if k == k_step:
            plant.set_theta((factor * m, factor * inertia, factor * mcd))

    return simulate(sc, duration=duration, on_step=step)


def after_step(res: SimResult, at: float) -> dict[str, float]:
    """Figures after the step."""
    t = res.col("t")
    err = np.hypot(res.col("x_d") - res.col("x"), res.col("y_d") - res.col("y"))
    sq = res.col("e_v") ** 2 + res.col("e_omega") ** 2
    keep = t >= at
    late = np.flatnonzero(keep & (err >= 1e-3))
    settle = float(t[late[-1] + 1] - at) if late.size and late[-1] + 1 < t.size else 0.0
    return {
        "peak": float(err[keep].max()),
        "rms": float(np.sqrt(np.mean(err[keep] ** 2))),
        "iae2": float(np.trapezoid(sq[keep], t[keep])),
        "settle_1mm": settle,
        "switches_after": float(np.count_nonzero(np.diff(res.col("active_model")[keep]))),
    }


def main() -> None:
    """Print the comparison."""
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--at", type=float, default=30.0)
    ap.add_argument("--duration", type=float, default=80.0)
    args = ap.parse_args()
    print(f"payload step: theta x 1.5 at t = {args.at:g} s; figures over t >= {args.at:g} s")
    cols = (("peak |h~| [m]", 15), ("RMS |h~| [m]", 15), ("int(e_v^2+e_w^2)", 18), ("back < 1 mm [s]", 17))
    print(" " * 14 + "".join(f"{c:>{w}}" for c, w in cols) + f"{'switches':>10}")
    for name in ("paper-single", "paper-multi"):
        f = after_step(run(name, args.at, args.duration), args.at)
        print(
            f"{name:14}{f['peak']:15.4e}{f['rms']:15.4e}{f['iae2']:18.4e}{f['settle_1mm']:17.3f}"
            f"{f['switches_after']:10.0f}"
        )


if __name__ == "__main__":
    main()
