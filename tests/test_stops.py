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


# --- item 1: a live reference moves the robot only within the limits, from the first packet on -------------------


def _pose_scenario(**kw: object) -> Any:
    from dataclasses import replace

    from wmr_rt.config.controller import InitialPose, LiveTrajectoryConfig

    sc = load_scenario("paper-multi")
    traj = LiveTrajectoryConfig(kind="live", mode="pose", port=0, **kw)  # type: ignore[arg-type]
    return replace(sc, trajectory=traj, initial=InitialPose(x=0.0, y=0.0, phi=0.0))


def test_a_first_pose_packet_far_from_the_robot_is_refused_and_the_robot_stays_at_rest(tmp_path: Path) -> None:
    """Lockstep over CAN, pose mode: the very first packet puts the reference 1,000 m away, then the stream stops.
    It is refused (before: accepted unchecked, the robot drove off at twice max_speed, status 0, "completed"): the
    robot never moves, the run is a controlled stop with status reference_refused and exit status 3, an event at
    the refusal names it, and the drives end IDLE."""
    from hil.hil_run import run_lockstep
    from wmr_rt.path.live_reference import pack

    sc = _pose_scenario(timeout=0.2, max_speed=0.5, max_accel=0.5, max_jump=0.05)

    def on_tick(t: float, emu: object, loop: Any) -> None:
        if round(t * 1000) == 100:
            loop.controller.trajectory.offer(pack(1, 1, (1000.0, 0.0, 0.0, 0.0, 0.0, 0.0)))

    log_path = tmp_path / "far.mcap"
    res = run_lockstep(sc, duration=2.0, on_tick=on_tick, log_path=log_path)
    rep = res.report
    assert rep is not None
    assert res.result == "controlled stop: reference_refused", res.result
    assert rep.status == status.REFERENCE_REFUSED and rep.exit_code == 3, rep
    assert rep.stop_time == pytest.approx(0.1, abs=0.002)
    c = res.counters
    assert c["reference_packets"] == 1 and c["reference_bad_packets"] == 1 and c["reference_refused_stops"] == 1
    x, y, v = res.sim.col("x"), res.sim.col("y"), res.sim.col("v")
    assert abs(v).max() < 1e-3 and abs(x).max() < 1e-3 and abs(y).max() < 1e-3  # it never drove
    assert all("IDLE" in s for s in res.axis_states), res.axis_states
    log = load(log_path)
    refusals = [(t, text) for t, _, text in log.events if text.startswith("live reference: refused 1 packet")]
    assert len(refusals) == 1 and "1000.000 m" in refusals[0][1] and "max_jump 0.05" in refusals[0][1], refusals
    assert any(text == "end: controlled stop: reference_refused" for _, _, text in log.events)


def test_a_pose_stream_near_the_robot_is_followed_and_its_end_brings_the_robot_to_rest() -> None:
    """The same run with a stream that starts at the robot's P_a (within max_jump) and stops after 1 s: followed
    (status 0, "completed"); after the stream stops the robot comes to rest near where the reference was."""
    from hil.hil_run import run_lockstep
    from wmr_rt.path.live_reference import pack

    sc = _pose_scenario(timeout=0.2, max_speed=0.5, max_accel=0.5, max_jump=0.05)
    seq = [0]

    def on_tick(t: float, emu: object, loop: Any) -> None:
        k = round(t * 1000)
        if k % 20 == 0 and t < 1.0:  # 50 Hz: x_d = 0.1 t, moving at 0.1 m/s along x
            seq[0] += 1
            loop.controller.trajectory.offer(pack(1, seq[0], (0.1 * t, 0.0, 0.1, 0.0, 0.0, 0.0)))

    res = run_lockstep(sc, duration=3.0, on_tick=on_tick)
    assert res.result == "completed" and res.report is not None and res.report.status == status.OK, res.result
    c = res.counters
    assert c["reference_packets"] == seq[0] == 50 and c["reference_bad_packets"] == 0
    assert c["reference_stale_stops"] == 1
    t, x, v = res.sim.col("t"), res.sim.col("x"), res.sim.col("v")
    assert v[(t > 0.5) & (t < 1.0)].mean() > 0.05  # it drove
    assert abs(v[t > 2.5]).max() < 0.01 and 0.08 < x[-1] < 0.15  # at rest, near where the reference was


def test_a_stream_resuming_far_from_the_robot_is_refused_though_near_the_reference() -> None:
    """The robot's own P_a counts when a stream starts or resumes: a reference at rest at (0, 0), a robot pushed to
    (0.3, 0) (its odometry), a first packet at the reference: refused, a controlled stop, counted; one at the
    robot's P_a would have been beyond the reference's max_jump, so nothing moves until the two agree."""
    from types import SimpleNamespace

    from wmr_rt.path.live_reference import AT_REST, POSE, REFUSED_ROBOT, STOPPING, LiveReference, pack

    ref = LiveReference("pose", max_jump=0.05, timeout=0.2)
    ref.start(0.0, 0.0, 0.0, 0.1)
    robot = SimpleNamespace(x=0.3, y=0.0)
    ref.watch(robot)
    out = [0.0] * 6
    ref.offer(pack(POSE, 1, (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)))
    ref.eval_into(0.0, out)
    assert ref.state in (STOPPING, AT_REST) and ref.refused == 1 and ref.refused_stops == 1
    assert ref.first_refused_why == REFUSED_ROBOT and ref.first_refused_value == pytest.approx(0.3)
    assert out == [0.0] * 6
    robot.x = 0.01  # the robot back at the reference: a stream resumes
    ref.offer(pack(POSE, 2, (0.0, 0.0, 0.1, 0.0, 0.0, 0.0)))
    ref.eval_into(0.001, out)
    assert ref.refused == 1 and out[2] == 0.1
