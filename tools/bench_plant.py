"""Benchmark: the cost of one plant step [us], the ideal plant beside the realistic one (issue 24).

    python -m tools.bench_plant [--repeats 201] [--steps 20000] [--dt 1.25e-4]

Cases, each at the drive cycle dt (the HIL calls the plant 8 times per 1 ms control period):
DiffDrivePlant.step(..., 1 substep) (RK4); RealPlant.step with everything off (PlantRealism()); RealPlant.step
with everything on (friction, rolling resistance, caster and scrub, slip model, wheel inertia, backlash) under a
figure-eight torque input with torque reversals and a traction-exceeding burst 1 % of the time (so the slip and
gear-mode branches run too), and under a torque beyond traction, reversed every 62.5 ms (both wheels slipping).
Each repeat times a block of 1000 consecutive calls in a loop (the input runs on from block to block); the figure is the
median over the repeats per step, loop overhead included, as the emulator's loop pays it. Figures only: this
machine is shared, nothing asserts a time.
"""

from __future__ import annotations

import argparse
import gc
import math
import platform
import statistics
import time
from collections.abc import Callable

from hil.plant import DiffDrivePlant
from hil.plant_real import PlantRealism, RealPlant

THETA = (30.0, 15.0, 7.0)
R, B, A = 0.15, 0.75, 0.3
BLOCK = 1000  # steps per timed block

EVERYTHING_ON = PlantRealism(
    coulomb_torque=0.3,
    coulomb_width=0.02,
    viscous=0.01,
    rolling_resistance=0.015,
    caster_x=0.6,
    caster_rolling_resistance=0.03,
    scrub_torque=0.8,
    mu=0.6,
    J_w=0.05,
    J_motor=0.02,
    backlash=0.01,
)


def torques(n: int, dt: float) -> list[tuple[float, float]]:
    """A figure-eight-like input with torque reversals, within traction (mu N r = 8 N m here) but for a burst on
    the right wheel 1 % of the time."""
    out = []
    for k in range(n):
        t = k * dt
        common = 1.0 + 2.0 * math.sin(2.0 * math.pi * 2.0 * t)
        diff = 1.5 * math.sin(2.0 * math.pi * 1.5 * t)
        burst = 20.0 if (k % 200) < 2 else 0.0
        out.append((common + diff + burst, common - diff))
    return out


def time_steps(step: Callable[..., None], inputs: list[tuple[float, float]], dt: float, repeats: int) -> float:
    """Median over ``repeats`` blocks of the time per step [us]; each block is ``BLOCK`` consecutive inputs (short
    blocks, so a preempted one is an outlier the median drops; the input runs on from block to block)."""
    samples = []
    n = len(inputs)
    start = 0
    for _ in range(repeats):
        block = inputs[start : start + BLOCK]
        start = (start + BLOCK) % n
        t0 = time.perf_counter()
        for tr, tl in block:
            step(tr, tl, dt)
        samples.append((time.perf_counter() - t0) / len(block) * 1e6)
    return statistics.median(samples)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=201)
    ap.add_argument("--steps", type=int, default=20000)
    ap.add_argument("--dt", type=float, default=1.25e-4)
    args = ap.parse_args(argv)
    inputs = torques(args.steps, args.dt)
    ideal = DiffDrivePlant(THETA, R, B, A)
    off = RealPlant(THETA, R, B, A, PlantRealism())
    on = RealPlant(THETA, R, B, A, EVERYTHING_ON)
    slipping = RealPlant(THETA, R, B, A, EVERYTHING_ON)
    beyond = [(20.0, 18.0)] * (BLOCK // 2) + [(-20.0, -18.0)] * (BLOCK // 2)
    cases: list[tuple[str, Callable[..., None], list[tuple[float, float]]]] = [
        ("DiffDrivePlant.step (RK4, 1 substep)", ideal.step, inputs),
        ("RealPlant.step, everything off", off.step, inputs),
        ("RealPlant.step, everything on", on.step, inputs),
        ("RealPlant.step, everything on, both slip", slipping.step, beyond),
    ]
    print(f"python {platform.python_version()} on {platform.machine()}; dt = {args.dt:g} s; median of {args.repeats}")
    print(f"blocks of {BLOCK} steps [us per step]")
    gc.disable()
    try:
        for name, step, u in cases:
            print(f"  {name:<42} {time_steps(step, u, args.dt, args.repeats):6.2f}")
    finally:
        gc.enable()
    print(f"  (everything on ended at v = {on.v:.3f} m/s; the slipping one at {slipping.v:.1f} m/s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
