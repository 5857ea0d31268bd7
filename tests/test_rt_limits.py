"""The real-time tests' judge: a stop passes only when a stall the run measured explains it."""

from __future__ import annotations

import os

import pytest

from tests.rt_limits import COMPLETED, STALL_STOP, Limits, Stalls, judge, measure
from wmr_rt.status import Status

H = 0.001
LIM = Limits(tolerance=0.25, stalls=Stalls(0.002, 0.001, 1.0, "host"), purpose="tracking")


def _judge(code: int, loop_gap: float = 0.002, peer_gap: float = 0.002, step: float = 100e-6) -> str:
    return judge(
        LIM, code=code, reason="", period=H, loop_gap=loop_gap, peer_gap=peer_gap, step_median=step, record=False
    )


def _judge_recorded(code: int, loop_gap: float = 0.002, peer_gap: float = 0.002, step: float = 100e-6) -> str:
    return judge(LIM, code=code, reason="", period=H, loop_gap=loop_gap, peer_gap=peer_gap, step_median=step)


def test_limits_are_times_and_counts_derived_from_them() -> None:
    assert LIM.periods(H) == 250 and LIM.periods(0.01) == 25
    assert LIM.watchdog == 0.5  # beyond the stale limit: the controller sees missing feedback first
    assert LIM.drive_config(H).stale_periods == 250 and LIM.loop_config(1.0, H).max_consecutive_overruns == 250
    assert LIM.loop_config(1.0, H).command_gap == 0.25 < LIM.drive_config(H).watchdog_timeout == 0.5
    assert LIM.timeouts().heartbeat == LIM.heartbeat >= 2.0
    assert "250 ms" in LIM.describe() and "host" in LIM.describe()


def test_a_run_without_a_stop_is_completed() -> None:
    assert _judge(Status.OK) == COMPLETED
    assert _judge(Status.NOT_ACTIVE) == COMPLETED


def test_stale_feedback_passes_only_with_an_emulator_stall_of_the_limit() -> None:
    assert _judge(Status.STALE_FEEDBACK, peer_gap=0.249) == STALL_STOP
    with pytest.raises(AssertionError, match="not explained by a measured stall"):
        _judge(Status.STALE_FEEDBACK, peer_gap=0.1)
    with pytest.raises(AssertionError):  # the controller's own stall skips ticks: it cannot age the feedback
        _judge(Status.STALE_FEEDBACK, loop_gap=1.0, peer_gap=0.01)


def test_a_watchdog_trip_needs_a_stall_of_the_watchdog_on_either_side() -> None:
    assert _judge(Status.NODE_ERROR, loop_gap=0.6) == STALL_STOP
    assert _judge(Status.NODE_ERROR, peer_gap=0.6) == STALL_STOP
    with pytest.raises(AssertionError):
        _judge(Status.NODE_ERROR, loop_gap=0.3, peer_gap=0.3)


def test_the_overrun_limit_passes_only_with_a_fast_step() -> None:
    assert _judge(Status.OVERRUN_LIMIT, step=200e-6) == STALL_STOP
    with pytest.raises(AssertionError):  # a step slower than half its period: the code, not the machine
        _judge(Status.OVERRUN_LIMIT, step=800e-6)


def test_a_command_gap_needs_the_loops_own_stall_of_the_tolerance_and_a_fast_step() -> None:
    assert _judge(Status.COMMAND_GAP, loop_gap=0.3) == STALL_STOP
    with pytest.raises(AssertionError):  # the emulator's stall cannot delay the loop's commands
        _judge(Status.COMMAND_GAP, loop_gap=0.01, peer_gap=1.0)
    with pytest.raises(AssertionError):  # a slow step: the code, not the machine
        _judge(Status.COMMAND_GAP, loop_gap=0.3, step=800e-6)


@pytest.mark.parametrize("code", [Status.BUS_ERROR, Status.NONFINITE_INPUT, Status.NONFINITE_OUTPUT, Status.SAFE_STOP])
def test_other_stops_are_never_a_stall(code: int) -> None:
    with pytest.raises(AssertionError):
        _judge(code, loop_gap=10.0, peer_gap=10.0)


def test_the_probe_measures_a_stall_it_is_shown() -> None:
    import threading
    import time

    def hog() -> None:  # holds the GIL for 30 ms at a time: the probe's busy loop cannot run meanwhile
        end = time.monotonic() + 0.4
        while time.monotonic() < end:
            sum(range(300_000))

    t = threading.Thread(target=hog)
    t.start()
    try:
        st = measure(0.4)
    finally:
        t.join()
    assert st.worst >= 0.001, st.describe()


def test_a_run_stopped_by_stalls_every_time_fails_past_the_retries() -> None:
    """until_completed: a stall stop is run again, at most STALL_RETRIES times; past that the test fails."""
    from tests import rt_limits

    calls = []

    def run() -> int:
        calls.append(1)
        return len(calls)

    assert rt_limits.until_completed(run, lambda n: COMPLETED if n == 2 else "stall stop", "x") == 2
    calls.clear()
    before = list(rt_limits._outcomes)
    try:
        rt_limits._outcomes.append("stall stop (test)")
        with pytest.raises(AssertionError, match=r"3 runs in a row stopped by a measured stall"):
            rt_limits.until_completed(run, lambda n: "stall stop", "x")
    finally:
        rt_limits._outcomes[:] = before
    assert len(calls) == 1 + rt_limits.STALL_RETRIES


def test_a_session_whose_runs_stall_too_often_fails() -> None:
    from tests import rt_limits

    before = list(rt_limits._outcomes)
    try:
        rt_limits._outcomes[:] = ["stall stop (earlier)"] * rt_limits.SESSION_STALL_STOPS
        with pytest.raises(AssertionError, match="too few of them ran their subject"):
            _judge_recorded(Status.NODE_ERROR, loop_gap=0.6)
    finally:
        rt_limits._outcomes[:] = before


def test_only_the_projects_names_in_dev_shm_are_compared() -> None:
    from tests.rt_limits import project_shm

    if not os.path.isdir("/dev/shm"):
        pytest.skip("no /dev/shm here")
    other = "/dev/shm/sem.mp-wmr-test-" + str(os.getpid())  # another program's semaphore, made meanwhile
    before = project_shm()
    with open(other, "w"):
        pass
    try:
        assert project_shm() == before
        mine = f"/dev/shm/wmr-rt-test-{os.getpid()}"
        with open(mine, "w"):
            pass
        try:
            assert project_shm() == before | {os.path.basename(mine)}
        finally:
            os.unlink(mine)
    finally:
        os.unlink(other)
