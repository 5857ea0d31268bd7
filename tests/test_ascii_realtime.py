"""The ODrive ASCII family in real time (issue 29 items 3-4): the emulated board in its own process on its own clock
(hil.ascii_rig.RealtimeBoard: the plant stepped to the wall clock, the UART's byte times at the configured baud
rate), the robot's loop on the system's clock over a pty opened by name with pyserial, with ticks on the deadline
and on the feedback; and the fault campaign's ASCII cases (a garbled line, a silent board, a board whose axis
resets), each judged a safe stop: the status named, zero torque at the board's axes, IDLE.

Real time on a shared machine: the limits come from the machine's measured stalls (tests/rt_limits.py) and a run
stopped by a stall it measured is run again; the assertions hold whatever the scheduler does (the bytes each way,
the tracking over the run, the stop's reason, the axes' end state)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from hil.ascii_rig import AsciiRealtimeRun, run_ascii_realtime
from hil.campaign.faults import PERIODS_GOAL, SERIAL_STATUS, Case, cases, run_case
from hil.scenario import load_scenario
from tests.rt_limits import judge_report, limits, until_completed
from wmr_rt.flightlog.reader.reader import load


@pytest.mark.parametrize(("tick_on", "baud"), [("deadline", 921_600), ("feedback", 2_000_000)])
def test_the_paper_scenario_tracks_in_real_time_over_the_pty(tick_on: str, baud: int, tmp_path: Path) -> None:
    lim = limits("tracking")
    sc = load_scenario("paper-multi")
    log_path = tmp_path / "rt.mcap"

    def run() -> AsciiRealtimeRun:
        return run_ascii_realtime(
            sc,
            7.0,
            log_path=log_path,
            baud=baud,
            tick_on=tick_on,
            stale_periods=lim.periods(sc.controller.period),
            watchdog_timeout=lim.watchdog,
            max_consecutive_overruns=lim.periods(sc.controller.period),
            timeouts=lim.timeouts(),
        )

    res = until_completed(run, lambda r: judge_report(lim, r.report, r.board_gap), f"ASCII real time ({tick_on})")
    rep = res.report
    assert rep.bringup[0].endswith("firmware 0.5.6") and rep.shutdown == [
        "axis 0 (right wheel): IDLE",
        "axis 1 (left wheel): IDLE",
    ]
    assert res.axes == [("IDLE", 0.0), ("IDLE", 0.0)]
    # Loose: a loaded machine skips ticks (measured 0.9 mm RMS on the feedback at 2 Mbaud, 2.3 mm on the deadline).
    assert res.rms_error < 0.02 and res.max_error < 0.05, (res.rms_error, res.max_error, lim.describe())
    c = rep.counters
    assert c["feedback_frames"] > 0.5 * c["ticks"] and c["rx_errors"] == c["send_errors"] == 0.0, c
    log = load(log_path)  # every byte each way is a line in the log: what the board's process read and wrote
    assert sum(len(s.data) + 1 for s in log.serial if s.tx) == res.bytes_to_board
    assert sum(len(s.data) + 1 for s in log.serial if not s.tx) == res.bytes_from_board
    age = res.feedback_age[~np.isnan(res.feedback_age)]
    assert age.size > 0.5 * res.ticks and np.all(age >= 0.0)  # each tick's feedback left the board before it
    if tick_on == "feedback":
        assert rep.loop is not None and rep.loop.fallbacks < rep.loop.ticks  # some ticks started on the replies


def _serial_cases() -> list[tuple[Case, str]]:
    return [(c, m) for c in cases(quick=True) if c.serial_fault for m in c.modes]


@pytest.mark.parametrize(("case", "mode"), _serial_cases(), ids=lambda x: x if isinstance(x, str) else x.name)
def test_the_campaigns_ascii_faults_end_in_a_safe_stop(case: Case, mode: str, tmp_path: Path) -> None:
    sc = load_scenario("paper-multi")
    row = run_case(case, mode, tmp_path, sc)
    assert not row.crashed, row.crashed
    assert row.detected and row.stop_reason.startswith(SERIAL_STATUS[case.serial_fault]), row.stop_reason
    assert row.t_detect >= -0.005  # not before the fault (real time: two processes' clocks, a few ms apart)
    assert row.final.startswith("safe stop: " + SERIAL_STATUS[case.serial_fault])
    assert row.final.endswith("IDLE, torque 0, IDLE, torque 0") or case.serial_fault == "silent", row.final
    assert "IDLE" in row.final and "not IDLE" not in row.final  # the board's axes at the end
    assert not math.isnan(row.zero_at)  # both axes at zero torque from then on
    if case.serial_fault == "silent":  # nothing reaches a silent board: its own watchdog zeroes the torque
        assert row.zero_note == "sent" or row.zero_periods <= PERIODS_GOAL  # (a stall can take the stop that late)
    elif mode == "lockstep":
        assert row.zero_periods <= PERIODS_GOAL, row.zero_periods  # the zero command at the board's axes
    else:  # real time: within the machine's stall tolerance (measured 1 to 4 periods idle, 15 beside two hogs)
        lim = limits("tracking")
        assert row.zero_periods <= lim.periods(sc.controller.period), (row.zero_periods, lim.describe())
    assert row.log_ok, row.log_note
    assert row.goals_met(case)
