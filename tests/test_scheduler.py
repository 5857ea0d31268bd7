"""The fixed-rate loop in simulated time: absolute deadlines, the overrun policy, accounting, stop paths."""

from __future__ import annotations

import numpy as np
import pytest

from wmr_rt.loop import rt_setup
from wmr_rt.loop.scheduler import FixedRateScheduler, LoopResult, SimulatedClock

P = 0.001


def _sched(clock: SimulatedClock, **kw: object) -> FixedRateScheduler:
    return FixedRateScheduler(P, clock=clock.monotonic, sleep=clock.sleep, stats_capacity=4096, **kw)  # type: ignore[arg-type]


def test_deadlines_are_absolute_and_do_not_drift() -> None:
    clock = SimulatedClock(start=1000.0)
    s = _sched(clock)
    times: list[float] = []
    wakes: list[float] = []

    def tick(t: float) -> int:
        times.append(t)
        wakes.append(clock.now)
        clock.advance(0.0003)  # work inside the tick
        return 0

    assert s.run(tick, 100000) == LoopResult.COMPLETED
    assert len(times) == 100000
    # t is k * period exactly; every wake is at t0 + k * period (no accumulation of the work time).
    np.testing.assert_array_equal(np.array(times), np.arange(100000) * P)
    t0 = wakes[0]
    assert abs(wakes[-1] - (t0 + 99999 * P)) < 1e-9
    summary = s.stats.summary()
    assert summary.ticks == 100000 and summary.missed == 0 and summary.overruns == 0
    assert summary.lateness_max < 1e-9
    assert summary.duration_median == pytest.approx(0.0003)


def test_late_tick_runs_once_and_missed_periods_are_skipped() -> None:
    clock = SimulatedClock()
    s = _sched(clock)
    times: list[float] = []

    def tick(t: float) -> int:
        times.append(t)
        if len(times) == 10:
            clock.advance(3.5 * P)  # this tick overruns by 2.5 periods
        return 0

    assert s.run(tick, 20) == LoopResult.COMPLETED
    # Tick 9 (t = 9 ms) ends at 12.5 ms: deadlines 10 and 11 ms are skipped, 12 ms runs once, late, then 13 ms...
    assert times[9] == pytest.approx(9 * P)
    assert times[10] == pytest.approx(12 * P)
    assert times[11] == pytest.approx(13 * P)
    assert len(times) == 20
    stats = s.stats
    assert stats.missed_total == 2.0
    assert stats.overruns == 1.0
    lat, _, missed = stats.recorded()
    assert missed[9] == 2.0 and lat[10] == pytest.approx(0.5 * P)
    assert np.count_nonzero(lat > 1e-12) == 1


def test_consecutive_overruns_end_the_loop() -> None:
    clock = SimulatedClock()
    s = _sched(clock, max_consecutive_overruns=3)
    n = [0]

    def tick(t: float) -> int:
        n[0] += 1
        if n[0] >= 5:
            clock.advance(1.5 * P)
        return 0

    assert s.run(tick) == LoopResult.OVERRUN_LIMIT
    assert n[0] == 7  # ticks 5, 6, 7 overran
    assert s.stats.overruns == 3.0


def test_isolated_overruns_do_not_accumulate() -> None:
    clock = SimulatedClock()
    s = _sched(clock, max_consecutive_overruns=2)
    n = [0]

    def tick(t: float) -> int:
        n[0] += 1
        if n[0] % 2 == 0:
            clock.advance(1.2 * P)
        return 0

    assert s.run(tick, 50) == LoopResult.COMPLETED
    assert s.stats.overruns == 25.0


def test_tick_status_and_stop_request() -> None:
    clock = SimulatedClock()
    s = _sched(clock)
    assert s.run(lambda t: 17 if t >= 5 * P else 0) == LoopResult.TICK_STATUS
    assert s.last_status == 17
    count = [0]

    def tick(t: float) -> int:
        count[0] += 1
        if count[0] == 3:
            s.request_stop()
        return 0

    assert s.run(tick) == LoopResult.STOPPED
    assert count[0] == 3


def test_spin_sleeps_short_of_the_deadline() -> None:
    clock = SimulatedClock()
    sleeps: list[float] = []

    def sleep(d: float) -> None:
        sleeps.append(d)
        clock.sleep(d)

    spins = [0]

    def mono() -> float:
        spins[0] += 1
        if len(sleeps) and spins[0] % 3 == 0:
            clock.now += 0.00005  # the busy-wait sees time pass
        return clock.now

    s = FixedRateScheduler(P, spin=0.0002, clock=mono, sleep=sleep)
    s.run(lambda t: 0, 5)
    assert sleeps and all(d <= P - 0.0002 + 1e-12 for d in sleeps[1:])


def test_summary_counts_late_ticks() -> None:
    clock = SimulatedClock()
    s = _sched(clock)
    lateness = [0.0, 150e-6, 600e-6, 0.0, 20e-6]
    i = [0]

    def sleep(d: float) -> None:
        clock.sleep(d + lateness[i[0] % len(lateness)])  # the OS wakes us late
        i[0] += 1

    s.sleep = sleep
    s.run(lambda t: 0, 5)
    summ = s.stats.summary()
    assert summ.over_100us == 2 and summ.over_500us == 1 and summ.over_period == 0
    assert summ.lateness_max == pytest.approx(600e-6)
    assert "wake lateness" in summ.format()


def test_ring_wraps_and_keeps_the_latest() -> None:
    clock = SimulatedClock()
    s = FixedRateScheduler(P, clock=clock.monotonic, sleep=clock.sleep, stats_capacity=8)
    d = [0.0]

    def tick(t: float) -> int:
        d[0] += 1e-6
        clock.advance(d[0])
        return 0

    s.run(tick, 20)
    _, dur, _ = s.stats.recorded()
    assert dur.size == 8
    np.testing.assert_allclose(dur, np.arange(13, 21) * 1e-6, rtol=1e-6)
    assert s.stats.summary().ticks == 20


def test_real_clock_runs() -> None:
    # On the real clock, with no overrun limit to trip: the point is that it runs its ticks, not their timing.
    s = FixedRateScheduler(P, spin=0.0001, max_consecutive_overruns=1 << 30)
    assert s.run(lambda t: 0, 200) == LoopResult.COMPLETED
    summary = s.stats.summary()
    assert summary.ticks == 200
    assert summary.gap_max >= P - 1e-4  # ticks start a period apart at least (the spin lets one start early)


def test_bad_parameters() -> None:
    with pytest.raises(ValueError, match="period"):
        FixedRateScheduler(0.0)
    with pytest.raises(ValueError, match="spin"):
        FixedRateScheduler(P, spin=P)
    with pytest.raises(ValueError, match="max_consecutive_overruns"):
        FixedRateScheduler(P, max_consecutive_overruns=0)


def test_rt_setup_warns_instead_of_failing() -> None:
    rep = rt_setup.apply(rt_setup.RtRequest(realtime=True, cpu=100000, priority=1, mlock=False))
    try:
        assert any("timer slack" in a for a in rep.applied)
        assert any(w.startswith("CPU affinity {100000}: not applied") for w in rep.warnings)
        assert "gc collected, frozen and disabled" in rep.applied
        import gc

        assert not gc.isenabled()
    finally:
        rt_setup.restore(rep)
    import gc

    assert gc.isenabled()


def test_a_stop_requested_before_the_run_ends_it_before_its_first_tick_and_is_then_spent() -> None:
    """A signal between bring-up and the loop (the session's ACTIVE phase) asks the scheduler to stop before its
    run: the run must honour it (with no duration it would otherwise run forever), and the next run starts clean."""
    clock = SimulatedClock()
    s = _sched(clock)
    ticks = [0]

    def tick(t: float) -> int:
        ticks[0] += 1
        return 0

    s.request_stop()
    assert s.run(tick, max_ticks=3) == LoopResult.STOPPED and ticks[0] == 0  # (bounded: a lost stop fails, not hangs)
    assert s.run(tick, max_ticks=5) == LoopResult.COMPLETED and ticks[0] == 5
