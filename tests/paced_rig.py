"""The controller alone, paced by the real fixed-rate scheduler in wall-clock time (a test helper: the loop's
timing is the controller's own, with no bus and no emulator thread; ``wmr-rt sim --realtime`` runs the robot's
session instead).

Each tick runs the rig of :mod:`hil.rig` (plant -> encoder frames -> ControlLoop -> torque frames) at the
scheduler's deadline. When deadlines are missed the plant catches up by whole periods, so plant time stays wall
time, as it would on hardware. The per-tick record is written element by element into a preallocated array (a
row assignment from a list would allocate), so the tick allocates nothing and the loop's timing is the
controller's own.
"""

from __future__ import annotations

import time
from array import array
from dataclasses import dataclass

import numpy as np

from hil.progress import ProgressBar
from hil.rig import LoopbackRig
from hil.scenario import Scenario
from hil.simulator import COLUMNS, SimResult, fill_row
from wmr_rt import status
from wmr_rt.loop import rt_setup
from wmr_rt.loop.scheduler import FixedRateScheduler, LoopResult
from wmr_rt.loop.stats import LoopSummary
from wmr_rt.status import Status

_END = -1  # tick result that ends the run at its duration


@dataclass
class RealtimeResult:
    """A paced run: the record (as the offline simulator's), the loop's timing and what RT set-up did."""

    sim: SimResult
    loop: LoopSummary
    rt: rt_setup.RtReport
    result: str


def simulate_realtime(
    sc: Scenario,
    duration: float | None = None,
    *,
    spin: float = 0.0,
    rt: rt_setup.RtRequest | None = None,
    max_consecutive_overruns: int = 50,
    progress: ProgressBar | None = None,
) -> RealtimeResult:
    """Run ``sc`` for ``duration`` seconds of wall-clock time at the controller's period."""
    h = sc.controller.period
    T = sc.sim.duration if duration is None else duration
    n = round(T / h) + 1
    rig = LoopbackRig(sc)
    data = np.zeros((n, len(COLUMNS)))
    row = array("d", bytes(8 * len(COLUMNS)))
    ncol = len(COLUMNS)
    rows = list(range(n))  # preallocated row indices
    it = iter(rows)
    plant = rig.plant
    ctrl = rig.controller
    tick_rig = rig.tick
    sched = FixedRateScheduler(
        h, spin=min(spin, 0.5 * h), max_consecutive_overruns=max_consecutive_overruns, stats_capacity=n
    )
    written = [0]
    report_every = float(max(1, n // 100))
    countdown = [report_every]  # float countdown: no int arithmetic per tick

    t_end = T + 0.5 * h

    def tick(t: float) -> int:
        if t > t_end:
            return _END
        i = next(it, -1)
        if i < 0:
            return _END  # the record is full
        st = tick_rig(t)
        fill_row(row, t, plant, ctrl, st)
        j = 0
        while j < ncol:
            data[i, j] = row[j]
            j += 1
        written[0] = i
        if progress is not None:
            c = countdown[0] - 1.0
            if c <= 0.0:
                c = report_every
                progress(i / n)
            countdown[0] = c
        return st

    report = rt_setup.apply(rt or rt_setup.RtRequest())
    t0 = time.perf_counter()
    try:
        code = sched.run(tick)
    finally:
        rt_setup.restore(report)
        rig.drive.zero()
    if code == LoopResult.OVERRUN_LIMIT:
        rig.loop.stop(Status.OVERRUN_LIMIT)  # the controller's safe-stop path
    wall = time.perf_counter() - t0
    if progress is not None:
        progress(1.0)
    last = written[0] + 1
    th = ctrl.bank.models[ctrl.bank.active].theta_hat
    sim = SimResult(
        scenario=sc,
        data=data[:last],
        switches=ctrl.bank.switches,
        theta_hat_final=(th[0], th[1], th[2]),
        final_status=ctrl.status,
        wall_time=wall,
    )
    ended = code == LoopResult.TICK_STATUS and sched.last_status == _END
    result = "completed" if ended else LoopResult(code).text
    if code == LoopResult.TICK_STATUS and not ended:
        result = f"stopped by status {status.name(sched.last_status)}"
    return RealtimeResult(sim=sim, loop=sched.stats.summary(), rt=report, result=result)
