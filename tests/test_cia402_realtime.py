"""The robot's CiA 402 family in REAL TIME against the emulated nodes served on their own clock (issue 29 item 4):
``[drive] protocol = "cia402"`` with two single-axis nodes, bring-up over SDO and NMT, the PDOs and SYNC of every
tick on the system's clock, heartbeats both ways (hil.cia402_rig.run_cia402_realtime over
hil.cia402_server.Cia402Server). Limits from the machine's own stalls (tests/rt_limits.py)."""

from __future__ import annotations

from hil.cia402_rig import Cia402RealtimeRun, run_cia402_realtime
from hil.scenario import load_scenario
from tests.rt_limits import Limits, judge_report, limits, until_completed
from wmr_rt.drive.cia402 import State


def test_the_robot_tracks_in_real_time_on_cia402_drives_and_leaves_them_disabled() -> None:
    lim = limits("tracking")
    h = 0.001

    def attempt() -> Cia402RealtimeRun:
        run = run_cia402_realtime(
            load_scenario("paper-multi"),
            duration=8.0,
            stale_periods=lim.periods(h),
            watchdog_timeout=lim.watchdog,
            consumer_ms=max(60, round(1e3 * lim.tolerance)),
            max_consecutive_overruns=lim.periods(h),
            timeouts=lim.timeouts(),
        )
        note = f"{run.report.result}: {run.report.stop_reason}; {lim.describe()}"
        # Every run, stopped or not: bring-up reached OPERATION ENABLED on both nodes, shutdown disabled them.
        assert sum("OPERATION ENABLED, CST" in line for line in run.report.bringup) == 2, (run.report.bringup, note)
        for axis in run.server.axes:
            assert axis.drive.devices[0].state is not State.OPERATION_ENABLED, note
        assert run.server.syncs >= run.ticks - 1, (run.server.syncs, run.ticks, note)  # one SYNC a tick
        return run

    def ended(run: Cia402RealtimeRun, lim: Limits = lim) -> str:
        return judge_report(lim, run.report, run.server.max_gap)

    run = until_completed(attempt, ended, "the 8 s paper-multi run on CiA 402 drives")
    note = f"{run.report.result}; {lim.describe()}"
    assert run.rms < 0.03, (run.rms, note)  # the true plant against the reference after 5 s
