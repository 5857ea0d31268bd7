"""Issue 25, items 1-3: motion only within limits from the first packet on, every way the process can end a
controlled stop, and stalls seen wherever in a tick they happen. Each test drives the real thing (frames on a bus,
a real subprocess that gets the signal, the flight log read back) and waits for events, not for time."""

from __future__ import annotations

import math
import time
from pathlib import Path
from typing import Any

import pytest

from hil.rig import LoopbackRig
from hil.scenario import load_scenario
from tests.rt_limits import limits
from wmr_rt import status
from wmr_rt.flightlog.reader import load
from wmr_rt.loop.control_loop import ControlLoop

ROOT = Path(__file__).resolve().parents[1]


# --- item 3: the gap between consecutive sends, wherever in the tick they fall ----------------------------------


@pytest.mark.parametrize(("stall", "stops"), [(0.040, False), (0.124, True)])
def test_a_stall_after_the_poll_inside_one_tick_is_a_command_gap(stall: float, stops: bool) -> None:
    """The clock jumps by ``stall`` inside tick 100, after its poll (simulated: the bus's poll takes that long).
    The gap between that tick's send and the one before is the stall: above the 50 ms limit the late command is
    not sent, zero torque is, and the stop is ``command_gap`` with the stall's length (before: the gap was read at
    the next tick's start, from the late send, and nothing stopped)."""
    from wmr_rt.loop.scheduler import COMPLETED, TICK_STATUS, FixedRateScheduler, SimulatedClock

    rig = LoopbackRig(load_scenario("paper-single"))
    clock = SimulatedClock()
    sched = FixedRateScheduler(rig.h, clock=clock.monotonic, sleep=clock.sleep, max_consecutive_overruns=1000)
    loop = rig.loop
    loop.command_gap = 0.05
    n = [0]
    poll = rig.io.poll
    torques: list[tuple[float, float]] = []

    def stalling_poll(handler: Any) -> int:
        got = poll(handler)
        if n[0] == 100:
            clock.advance(stall)  # the tick stalls after polling, before its step and send
        return got

    rig.io.poll = stalling_poll  # type: ignore[method-assign]

    def tick(t: float) -> int:
        n[0] += 1
        rig.advance_plant(t)
        rig.publish_feedback()
        st = ControlLoop.tick(loop, t)
        torques.append((rig.right.wheel_torque(), rig.left.wheel_torque()))
        return st

    loop.tick = tick  # type: ignore[method-assign]
    result = loop.run(sched, 200)
    assert all(r != 0.0 and lw != 0.0 for r, lw in torques[10:99])  # it was driving
    if not stops:
        assert result == COMPLETED and loop.status == status.OK
        assert stall - 1e-9 <= loop.max_command_gap <= stall + rig.h + 1e-9
        return
    assert result == TICK_STATUS and n[0] == 100  # the stalled tick itself
    assert loop.status == status.COMMAND_GAP == rig.controller.status
    assert stall - 1e-9 <= loop.stop_gap <= stall + rig.h + 1e-9
    assert torques[99] == (0.0, 0.0)  # the stalled tick's frames on the bus: zero torque, not the late command
    assert loop.describe_stop() == (
        f"command_gap: {loop.stop_gap * 1e3:.1f} ms since the last torque command (limit 50.0 ms): the loop stalled"
    )


def test_a_stall_inside_a_real_time_tick_stops_the_robot_before_the_watchdog(tmp_path: Path) -> None:
    """In real time, one tick stalls inside its poll (its frame handler sleeps 1.5x the command-gap limit, under
    the drives' watchdog): that tick's send finds the gap, sends zero torque and stops with ``command_gap`` and the
    gap's length, in the report and the flight log; the drives never tripped their watchdog and end IDLE."""
    from hil.hil_run import run_realtime

    lim = limits("tracking")
    h = 0.001
    stall = 1.5 * lim.tolerance
    stalled = [math.nan]
    armed = [False]

    def on_tick(t: float, loop: ControlLoop) -> None:
        if t >= 0.5 and not armed[0]:
            armed[0] = True
            inner = loop.drive.on_frame

            def slow(node_id: int, cmd_id: int, data: Any, dlc: int) -> int:
                if stalled[0] != stalled[0]:
                    stalled[0] = loop.last_t
                    time.sleep(stall)  # inside the next tick, after it started and checked its gap
                return inner(node_id, cmd_id, data, dlc)

            loop._on_frame = slow

    log_path = tmp_path / "gap.mcap"
    for _attempt in range(3):  # a stall of the machine's own before the injected one says nothing: run again
        stalled[0] = math.nan
        armed[0] = False
        res = run_realtime(
            load_scenario("line"),
            duration=3.0,
            stale_periods=lim.periods(h),
            watchdog_timeout=lim.watchdog,
            max_consecutive_overruns=lim.periods(h),
            timeouts=lim.timeouts(),
            on_tick=on_tick,
            command_gap=lim.tolerance,
            log_path=log_path,
        )
        if stalled[0] == stalled[0]:
            break
    note = f"{res.result}: {res.stop_reason}; {lim.describe()}"
    assert stalled[0] == stalled[0], note
    assert res.status == status.COMMAND_GAP, note
    rep = res.report
    assert rep is not None
    gap_ms = float(rep.stop_reason.split(": ")[1].split(" ms")[0])
    assert stall * 1e3 <= gap_ms < (stall + lim.tolerance) * 1e3, note
    assert all("IDLE" in s and "error 0x0" in s for s in res.axis_states), (res.axis_states, note)
    events = [text for _, _, text in load(log_path).events]
    assert any(e.startswith("safe stop at t = ") and f"command_gap: {gap_ms:.1f} ms" in e for e in events), events
