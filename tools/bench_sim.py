"""Benchmark: the offline simulator's real-time factor and the control step's cost.

    python -m tools.bench_sim [--repeats 5] [--steps 20000]

Prints (1) the wall time of the whole 160 s ``paper-single`` and ``paper-multi`` runs (median of the
repeats) as a real-time factor, and (2) the cost of one ``Controller.step`` in microseconds (median, p99,
p99.9) for banks of N = 1, 10 and 30 models, measured step by step inside a closed loop, beside the
straightforward numpy version of the same law (``tools.numpy_reference``) and the ratio. Figures only:
this machine is shared, so nothing here asserts a time.
"""

from __future__ import annotations

import argparse
import gc
import platform
import statistics
import time
from typing import Any

import numpy as np

from hil.plant import DiffDrivePlant
from hil.scenario import Scenario, load_scenario, load_scenario_data, scenario_from_dict
from hil.simulator import simulate
from tools.numpy_reference import NumpyController
from wmr_rt.config.trajectory import make_trajectory
from wmr_rt.law.controller import Controller


def bank_of(n: int) -> Scenario:
    """``paper-multi`` with N models spread over the paper's range [29, 11, 5] ... [56, 38, 23]."""

    data: dict[str, Any] = load_scenario_data("paper-multi")
    lo, hi = np.array([29.0, 11.0, 5.0]), np.array([56.0, 38.0, 23.0])
    models = [[20.0, 7.0, 3.0]] if n == 1 else [list(lo + (hi - lo) * i / (n - 1)) for i in range(n)]
    data["controller"]["bank"]["models"] = models
    data["name"] = f"bank-{n}"
    return scenario_from_dict(data, f"paper-multi with {n} models")


def step_costs(sc: Scenario, steps: int, use_numpy: bool) -> np.ndarray:
    """Per-step cost [us] of the controller in a closed loop with the plant (after a warm-up)."""
    init = sc.initial
    plant = DiffDrivePlant(sc.theta_true, sc.robot.r, sc.robot.b, sc.robot.a)
    plant.reset(init.x, init.y, init.heading)
    traj = make_trajectory(sc.trajectory)
    ctrl: Any = (NumpyController if use_numpy else Controller)(sc.robot, sc.controller, traj)
    ctrl.activate(init.x, init.y, init.heading, 0.0, 0.0)
    h = sc.controller.period
    warm = 2000
    costs = np.empty(steps)
    clock = time.perf_counter_ns
    step = ctrl.step
    for k in range(warm + steps):
        t = k * h
        a, b, wr, wl = plant.theta_right, plant.theta_left, plant.w_right, plant.w_left
        t0 = clock()
        step(t, a, b, wr, wl)
        t1 = clock()
        if k >= warm:
            costs[k - warm] = (t1 - t0) * 1e-3
        plant.step(ctrl.tau_right, ctrl.tau_left, h)
    return costs


def main() -> None:
    """Run the benchmark and print its figures."""
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=5, help="full 160 s runs per scenario")
    ap.add_argument("--steps", type=int, default=20000, help="timed steps per bank size")
    args = ap.parse_args()

    print(f"python {platform.python_version()}, numpy {np.__version__}, {platform.machine()}")
    print("\n== offline simulator, whole run (1 kHz control, RK4 plant at 1 kHz, every step recorded) ==")
    print(f"{'scenario':<14}{'robot s':>9}{'wall s (median)':>17}{'min':>8}{'max':>8}{'x real time':>13}")
    for name in ("paper-single", "paper-multi"):
        sc = load_scenario(name)
        walls = []
        for _ in range(args.repeats):
            gc.collect()
            walls.append(simulate(sc).wall_time)
        med = statistics.median(walls)
        dur = sc.sim.duration
        print(f"{name:<14}{dur:>9.1f}{med:>17.3f}{min(walls):>8.3f}{max(walls):>8.3f}{dur / med:>12.1f}x")

    print("\n== Controller.step cost in a closed loop [us] ==")
    print(f"{'models':>6}  {'median':>8}{'p99':>8}{'p99.9':>8}   {'numpy median':>12}{'p99':>8}   {'speed-up':>8}")
    for n in (1, 10, 30):
        sc = bank_of(n)
        fast = step_costs(sc, args.steps, use_numpy=False)
        ref = step_costs(sc, max(2000, args.steps // 10), use_numpy=True)
        fm, f99, f999 = np.percentile(fast, [50, 99, 99.9])
        rm, r99 = np.percentile(ref, [50, 99])
        print(f"{n:>6}  {fm:>8.2f}{f99:>8.2f}{f999:>8.2f}   {rm:>12.2f}{r99:>8.2f}   {rm / fm:>7.1f}x")


if __name__ == "__main__":
    main()
