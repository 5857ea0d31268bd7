"""The robot's CiA 402 family in REAL TIME against the emulated nodes served on their own clock (issue 29 item 4):
``[drive] protocol = "cia402"`` with two single-axis nodes, bring-up over SDO and NMT, the PDOs and SYNC of every
tick on the system's clock, heartbeats both ways (hil.cia402_rig.run_cia402_realtime over
hil.cia402_server.Cia402Server). Limits from the machine's own stalls (tests/rt_limits.py)."""

from __future__ import annotations

from hil.cia402_rig import Cia402RealtimeRun, run_cia402_realtime
from hil.scenario import load_scenario
from tests.rt_limits import Limits, judge_report, limits, until_completed


# Not run in the CAN VM: its one guest CPU, a share of a loaded host's, cannot carry the robot at 1 kHz and the
# server's plant beside it (every run there was a stall stop); run_cia402_realtime's "socketcan"/"raw" modes are for
# a bench or a quiet VM. The CANopen exchanges themselves run on vcan0 in tests/test_cia402_vcan.py.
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
            interface="virtual",
        )
        note = f"{run.report.result}: {run.report.stop_reason}; {lim.describe()}"
        # Every run, stopped or not: bring-up reached OPERATION ENABLED on both nodes, and no node is left enabled
        # or with torque (a stalled server may still be in its quick stop, or in FAULT 0x8130 once the robot's
        # heartbeat has been gone for its consumer time: what a drive does when its master has left).
        assert sum("OPERATION ENABLED, CST" in line for line in run.report.bringup) == 2, (run.report.bringup, note)
        for node in run.summary["nodes"]:
            assert node["state"] != "OPERATION_ENABLED" and node["torque"] == 0.0, (node, note)
        return run

    def ended(run: Cia402RealtimeRun, lim: Limits = lim) -> str:
        return judge_report(lim, run.report, run.summary["max_gap"])

    run = until_completed(attempt, ended, "the 8 s paper-multi run on CiA 402 drives (virtual)")
    note = f"{run.report.result}; {lim.describe()}"
    assert sum("voltage disabled, SWITCH ON DISABLED" in line for line in run.report.shutdown) == 2, note
    assert run.summary["syncs"] >= run.ticks - 1, (run.summary["syncs"], run.ticks, note)  # a SYNC a tick reached it
    assert run.report.tracking_error < 0.01, (run.report.tracking_error, note)  # the robot's own (odometry) error
    # The server in this process: its plant, the true pose, against the reference.
    assert run.rms < 0.03, (run.rms, note)
