"""The tick over frames: decode, step, encode; and its fault paths (stale feedback, bus error, bad frames)."""

from __future__ import annotations

import math
import struct

import numpy as np
import pytest

from hil.loopback_io import LoopbackIO
from hil.rig import LoopbackRig
from hil.scenario import load_scenario
from hil.simulator import simulate
from wmr_rt.config.controller import WheelConfig
from wmr_rt.drive.odrive_can import Cmd, arbitration_id, split_id
from wmr_rt.drive.wheels import FRAME_BAD_DLC, FRAME_NONFINITE, FRAME_OTHER, FRAME_USED, DriveIO
from wmr_rt.loop.control_loop import ControlLoop
from wmr_rt.status import Status


def test_ids() -> None:
    assert arbitration_id(3, Cmd.SET_INPUT_TORQUE) == 3 << 5 | 0x0E == 0x6E
    assert split_id(0x6E) == (3, 0x0E)
    with pytest.raises(ValueError, match="node id"):
        arbitration_id(64, 1)


def test_drive_decodes_turns_with_direction_and_gear() -> None:
    io = LoopbackIO()
    drive = DriveIO(
        io,
        WheelConfig(node_id=0, direction=1, torque_limit=10.0, gear_ratio=2.0),
        WheelConfig(node_id=1, direction=-1, torque_limit=10.0),
    )
    payload = struct.pack("<ff", 3.0, -1.5)
    assert drive.on_frame(0, Cmd.GET_ENCODER_ESTIMATES, payload, 8) == FRAME_USED
    assert drive.right.angle == pytest.approx(3.0 * 2 * math.pi / 2.0)
    assert drive.right.speed == pytest.approx(-1.5 * 2 * math.pi / 2.0)
    assert drive.on_frame(1, Cmd.GET_ENCODER_ESTIMATES, payload, 8) == FRAME_USED
    assert drive.left.angle == pytest.approx(-3.0 * 2 * math.pi)
    assert drive.on_frame(2, Cmd.GET_ENCODER_ESTIMATES, payload, 8) == FRAME_OTHER
    assert drive.on_frame(0, Cmd.GET_BUS_VOLTAGE_CURRENT, payload, 8) == FRAME_OTHER
    # Heartbeats of a wheel's node are read for its state and error word (the same bytes in 0.5 and 0.6).
    faults = [drive.right.fault]
    assert drive.on_frame(0, Cmd.HEARTBEAT, struct.pack("<IBBBB", 0, 8, 0, 1, 0), 8) == FRAME_USED
    faults.append(drive.right.fault)
    assert drive.right.axis_state == 8
    assert drive.on_frame(0, Cmd.HEARTBEAT, struct.pack("<IBBBB", 0x01000000, 1, 0, 1, 0), 8) == FRAME_USED
    faults.append(drive.right.fault)
    assert faults == [False, False, True]
    assert drive.on_frame(0, Cmd.GET_ENCODER_ESTIMATES, payload[:4], 4) == FRAME_BAD_DLC
    nan = struct.pack("<ff", math.nan, 0.0)
    assert drive.on_frame(0, Cmd.GET_ENCODER_ESTIMATES, nan, 8) == FRAME_NONFINITE
    assert drive.right.angle == pytest.approx(3.0 * math.pi)  # unchanged by the bad frames
    assert (drive.bad_dlc, drive.nonfinite) == (1.0, 1.0)


def test_drive_encodes_clamped_f32_torque() -> None:
    io = LoopbackIO()
    drive = DriveIO(
        io,
        WheelConfig(node_id=0, direction=1, gear_ratio=4.0, torque_limit=2.0),
        WheelConfig(node_id=1, direction=-1, torque_limit=10.0),
    )
    drive.encode(6.0, 3.3)
    right = io.sent(arbitration_id(0, Cmd.SET_INPUT_TORQUE)).data
    left = io.sent(arbitration_id(1, Cmd.SET_INPUT_TORQUE)).data
    assert struct.unpack("<f", right)[0] == pytest.approx(1.5)  # 6 N m at the wheel / gear 4
    assert struct.unpack("<f", left)[0] == pytest.approx(-3.3, rel=1e-6)  # mirrored motor
    assert drive.left.applied == struct.unpack("<f", left)[0] * -1.0
    drive.encode(100.0, 0.0)
    assert struct.unpack("<f", right)[0] == 2.0 and drive.right.saturated
    assert drive.right.applied == 8.0  # what the wheel really gets


def test_rig_over_frames_matches_the_offline_simulator() -> None:
    sc = load_scenario("paper-multi")
    rig = LoopbackRig(sc)
    n = 5001
    x = np.empty(n)
    y = np.empty(n)
    for k in range(n):
        assert rig.tick(k * sc.controller.period) == Status.OK
        x[k], y[k] = rig.plant.x, rig.plant.y
    res = simulate(sc, duration=5.0)
    # Only the f32 encoding of positions, speeds and torques separates the two.
    assert np.abs(x - res.col("x")).max() < 1e-6
    assert np.abs(y - res.col("y")).max() < 1e-6
    assert rig.controller.bank.switches == res.switches


def test_stale_feedback_zeroes_torque_and_latches() -> None:
    sc = load_scenario("paper-multi")
    rig = LoopbackRig(sc)
    h = sc.controller.period
    for k in range(100):
        assert rig.tick(k * h) == Status.OK
    assert rig.right.wheel_torque() != 0.0
    # The left drive falls silent: the tick publishes only the right wheel from now on.
    codes = []
    for k in range(100, 110):
        rig.advance_plant(k * h)
        p = rig.plant
        rig.right.publish(p.theta_right, p.w_right)
        codes.append(rig.loop.tick(k * h))
    stale = rig.loop.stale_ticks
    assert codes[: int(stale)] == [Status.OK] * int(stale)
    assert codes[int(stale)] == Status.STALE_FEEDBACK
    assert rig.right.wheel_torque() == 0.0 and rig.left.wheel_torque() == 0.0
    assert rig.controller.status == Status.STALE_FEEDBACK
    # Feedback returns, but the robot does not restart by itself.
    assert rig.tick(0.2) == Status.STALE_FEEDBACK
    assert rig.right.wheel_torque() == 0.0


def test_bus_error_stops() -> None:
    rig = LoopbackRig(load_scenario("paper-single"))
    assert rig.tick(0.0) == Status.OK
    rig.io.fail_sends = True
    assert rig.tick(0.001) == Status.BUS_ERROR
    assert rig.controller.status == Status.BUS_ERROR
    assert rig.io.last_error == "loopback: sends disabled"
    assert rig.controller.tau_right == 0.0


def test_other_frames_are_counted_and_ignored() -> None:
    rig = LoopbackRig(load_scenario("paper-single"))
    rig.io.inject(5, Cmd.HEARTBEAT, 8)
    rig.io.inject(0, Cmd.GET_BUS_VOLTAGE_CURRENT, 8)
    assert rig.tick(0.0) == Status.OK
    assert rig.loop.other_frames == 2.0


def test_overrun_limit_takes_the_safe_stop_path() -> None:
    from wmr_rt.loop.scheduler import FixedRateScheduler, LoopResult, SimulatedClock

    rig = LoopbackRig(load_scenario("paper-single"))
    clock = SimulatedClock()
    sched = FixedRateScheduler(rig.h, clock=clock.monotonic, sleep=clock.sleep, max_consecutive_overruns=3)
    n = [0]

    def slow_tick(t: float) -> int:
        n[0] += 1
        rig.advance_plant(t)
        rig.publish_feedback()
        st = ControlLoop.tick(rig.loop, t)
        if n[0] > 20:
            clock.advance(2.5 * rig.h)  # the step has become too slow for its period
        return st

    rig.loop.tick = slow_tick  # type: ignore[method-assign]
    assert rig.loop.run(sched) == LoopResult.OVERRUN_LIMIT
    assert n[0] == 23
    assert rig.controller.status == Status.OVERRUN_LIMIT
    assert rig.right.wheel_torque() == 0.0 and rig.left.wheel_torque() == 0.0


def test_normal_end_sends_zero_torque() -> None:
    from wmr_rt.loop.scheduler import FixedRateScheduler, LoopResult, SimulatedClock

    rig = LoopbackRig(load_scenario("paper-single"))
    clock = SimulatedClock()
    sched = FixedRateScheduler(rig.h, clock=clock.monotonic, sleep=clock.sleep)

    def tick(t: float) -> int:
        rig.advance_plant(t)
        rig.publish_feedback()
        return ControlLoop.tick(rig.loop, t)

    rig.loop.tick = tick  # type: ignore[method-assign]
    assert rig.loop.run(sched, 50) == LoopResult.COMPLETED
    assert rig.right.wheel_torque() == 0.0 and rig.left.wheel_torque() == 0.0


@pytest.mark.parametrize(("stall", "stops"), [(0.040, False), (0.060, True)])
def test_a_gap_in_the_loops_own_commands_is_a_safe_stop(stall: float, stops: bool) -> None:
    """A stall inside one tick (simulated: the clock jumps by ``stall`` after its command went out): the next tick
    finds the gap since the last torque command above the 50 ms limit, commands zero torque and stops with the
    gap's length; a 40 ms stall stays under the limit and the loop runs on."""
    from wmr_rt.loop.scheduler import FixedRateScheduler, LoopResult, SimulatedClock

    rig = LoopbackRig(load_scenario("paper-single"))
    clock = SimulatedClock()
    sched = FixedRateScheduler(rig.h, clock=clock.monotonic, sleep=clock.sleep, max_consecutive_overruns=1000)
    loop = rig.loop
    loop.command_gap = 0.05  # [s] as [loop] command_gap sets it
    n = [0]

    def tick(t: float) -> int:
        n[0] += 1
        rig.advance_plant(t)
        rig.publish_feedback()
        st = ControlLoop.tick(loop, t)
        if n[0] == 100:
            clock.advance(stall)  # the process was not scheduled for `stall` seconds after this tick's send
        return st

    loop.tick = tick  # type: ignore[method-assign]
    result = loop.run(sched, 200)
    if not stops:
        assert result == LoopResult.COMPLETED and loop.status == Status.OK
        assert stall - 1e-9 <= loop.max_command_gap <= stall + rig.h + 1e-9
        return
    assert result == LoopResult.TICK_STATUS and n[0] == 101  # the tick after the stall
    assert loop.status == Status.COMMAND_GAP == rig.controller.status
    assert stall - 1e-9 <= loop.stop_gap <= stall + rig.h + 1e-9  # the stall, plus at most the period's wait
    assert rig.right.wheel_torque() == 0.0 and rig.left.wheel_torque() == 0.0
    assert loop.describe_stop() == (
        f"command_gap: {loop.stop_gap * 1e3:.1f} ms since the last torque command (limit 50.0 ms): the loop stalled"
    )
