"""The closed loop paced by the real scheduler (wall clock): it tracks, and its record matches its ticks."""

from __future__ import annotations

from typing import Any

import numpy as np

from hil.scenario import load_scenario
from tests.paced_rig import simulate_realtime
from tests.rt_limits import judge, limits, until_completed
from wmr_rt.loop.rt_setup import RtRequest


def test_realtime_run_tracks_and_accounts() -> None:
    """2 s paced by the wall clock. The accounting holds whatever the scheduler does; the run may end early only by
    the overrun limit (stated in time: tests/rt_limits.py) with a step that is itself fast."""
    lim = limits("tracking")

    def ended(rr: Any) -> str:
        return judge(
            lim,
            code=rr.sim.final_status,
            reason=rr.result,
            period=1e-3,
            loop_gap=rr.loop.gap_max,
            peer_gap=0.0,  # the plant runs in the loop's own tick: no other side can stall
            step_median=rr.loop.duration_median,
        )

    # A run a measured stall stopped is run again (at most STALL_RETRIES times): the one judged here completed.
    rr = until_completed(
        lambda: simulate_realtime(
            load_scenario("paper-multi"), duration=2.0, max_consecutive_overruns=lim.periods(1e-3)
        ),
        ended,
        "the 2 s paced run",
    )
    res = rr.sim
    t = res.col("t")
    # Every recorded tick is at a deadline k * h; missed deadlines leave gaps but never duplicates.
    k = np.round(t / 1e-3)
    np.testing.assert_allclose(t, k * 1e-3, atol=1e-12)
    assert np.all(np.diff(k) >= 1)
    assert rr.loop.ticks == len(t) + 1  # the final tick only ends the run
    # Deadlines skipped between recorded ticks are all counted (the final, unrecorded tick may add more).
    assert int(np.sum(np.diff(k) - 1)) <= rr.loop.missed
    # The run ends at the first deadline past 2 s: a stall can skip the deadlines just before it (not recorded).
    assert rr.result == "completed" and t[-1] >= 2.0 - rr.loop.gap_max - 1e-9
    # Tracking: the initial 1.1 m error has come down (no timing assertion on this shared machine).
    err = np.hypot(res.col("x_d") - res.col("x"), res.col("y_d") - res.col("y"))
    assert err[-1] < 0.05 < err[0]


def test_realtime_with_rt_request_does_not_crash() -> None:
    rr = simulate_realtime(
        load_scenario("line"), duration=0.3, rt=RtRequest(realtime=True, cpu=100000), max_consecutive_overruns=1 << 30
    )
    assert rr.result == "completed"  # no overrun limit: the point is the RT set-up's warnings, not the timing
    assert any("CPU affinity" in w for w in rr.rt.warnings)
