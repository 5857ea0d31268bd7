"""Time-aligned odometry (``[controller.odometry] align``, decision D91): each wheel's angle brought to one instant,
theta + omega (t_ref - t_rx) bounded to max_age, before the odometry integrates it; off, the angles as they arrived.
The correction's numbers by hand, the loop's use of it (which instant, which bound, NaN receive times), the config's
errors, and a lockstep run on ``geared`` (the drives on their own drifting clocks) whose odometry drifts less."""

from __future__ import annotations

import math
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest

from hil.hil_run import run_lockstep
from hil.inprocess_bus import inprocess_buses
from hil.scenario import load_scenario, scenario_from_dict
from hil.simulator import COL
from tests.conftest import scenario_dict
from wmr_rt.config.controller import OdometryConfig
from wmr_rt.config.loader import ConfigError
from wmr_rt.config.trajectory import make_trajectory
from wmr_rt.drive.frame_io import PythonCanIO
from wmr_rt.drive.wheels import DriveIO
from wmr_rt.law.controller import Controller
from wmr_rt.law.odometry import wheel_angle_at
from wmr_rt.loop.control_loop import ControlLoop
from wmr_rt.status import Status


def test_wheel_angle_at_extrapolates_by_speed_times_age() -> None:
    # 2 rad/s for 400 us: 0.8 mrad on top of 1 rad.
    assert wheel_angle_at(1.0, 2.0, 0.1, 0.1004, 0.002) == pytest.approx(1.0008, abs=1e-12)
    # Backwards in time (a receive time after the instant): -3 rad/s * -250 us = +0.75 mrad.
    assert wheel_angle_at(-0.5, -3.0, 10.00025, 10.0, 0.002) == pytest.approx(-0.5 + 0.00075, abs=1e-12)
    # At the instant itself: the angle, exactly.
    assert wheel_angle_at(0.3, 5.0, 2.0, 2.0, 0.002) == 0.3


def test_wheel_angle_at_is_bounded_to_max_age() -> None:
    # 5 ms old with a 2 ms bound: extrapolated by 2 ms only (2 rad/s -> 4 mrad), either way.
    assert wheel_angle_at(1.0, 2.0, 0.100, 0.105, 0.002) == pytest.approx(1.004, abs=1e-12)
    assert wheel_angle_at(1.0, 2.0, 0.105, 0.100, 0.002) == pytest.approx(0.996, abs=1e-12)
    # Just inside the bound: all of it.
    assert wheel_angle_at(1.0, 2.0, 0.100, 0.1019, 0.002) == pytest.approx(1.0038, abs=1e-12)


@pytest.mark.parametrize(("t_rx", "t_ref"), [(math.nan, 1.0), (1.0, math.nan), (math.nan, math.nan), (1.0, math.inf)])
def test_wheel_angle_at_without_a_time_leaves_the_angle(t_rx: float, t_ref: float) -> None:
    assert wheel_angle_at(0.25, 4.0, t_rx, t_ref, 0.002) == 0.25


@pytest.fixture
def io() -> Iterator[PythonCanIO]:
    robot, emu = inprocess_buses()
    io = PythonCanIO(robot)
    yield io
    io.close()
    robot.shutdown()
    emu.shutdown()


def _loop(io: PythonCanIO, **odometry: Any) -> tuple[ControlLoop, Controller]:
    """paper-single's controller and drives over an idle bus (nothing arrives: the test writes the feedback)."""
    data = scenario_dict("paper-single")
    if odometry:
        data["controller"]["odometry"] = odometry
    sc = scenario_from_dict(data, "paper-single.toml")
    ctrl = Controller(sc.robot, sc.controller, make_trajectory(sc.trajectory))
    loop = ControlLoop(ctrl, DriveIO(io, sc.wheels.right, sc.wheels.left))
    init = sc.initial
    loop.activate(init.x, init.y, init.heading)
    return loop, ctrl


def _feedback(loop: ControlLoop, right: tuple[float, float, float], left: tuple[float, float, float]) -> None:
    """(angle [rad], speed [rad/s], receive time [s]) of each wheel, as a decoded estimate leaves them."""
    for w, (angle, speed, rx) in ((loop.drive.right, right), (loop.drive.left, left)):
        w.angle, w.speed, w.rx_time, w.age = angle, speed, rx, 0.0


def test_loop_brings_both_angles_to_the_later_receive_time(io: PythonCanIO) -> None:
    loop, ctrl = _loop(io, align=True)
    # The right estimate came 600 us before the left one: it is brought forward by 600 us, the left one stays.
    _feedback(loop, (0.010, 4.0, 5.0000), (0.020, -2.0, 5.0006))
    assert loop.tick(0.0) == Status.OK
    odo = ctrl.odometry
    assert odo.last_right == pytest.approx(0.010 + 4.0 * 0.0006, abs=1e-12)
    assert odo.last_left == 0.020
    # The other way round, and beyond the bound (2 periods of 1 ms): the left is 3.5 ms older, moved by 2 ms.
    _feedback(loop, (0.030, 4.0, 5.0100), (0.040, -2.0, 5.0065))
    assert loop.tick(0.001) == Status.OK
    assert odo.last_right == 0.030
    assert odo.last_left == pytest.approx(0.040 - 2.0 * 0.002, abs=1e-12)


def test_loop_bound_is_in_periods(io: PythonCanIO) -> None:
    loop, ctrl = _loop(io, align=True, max_age=0.5)  # half a 1 ms period
    _feedback(loop, (0.010, 4.0, 5.0000), (0.020, -2.0, 5.0006))
    assert loop.tick(0.0) == Status.OK
    assert ctrl.odometry.last_right == pytest.approx(0.010 + 4.0 * 0.0005, abs=1e-12)


def test_loop_without_a_receive_time_moves_neither_angle(io: PythonCanIO) -> None:
    for right_rx, left_rx in ((math.nan, 5.0006), (5.0, math.nan)):
        loop, ctrl = _loop(io, align=True)
        _feedback(loop, (0.010, 4.0, right_rx), (0.020, -2.0, left_rx))
        assert loop.tick(0.0) == Status.OK
        assert (ctrl.odometry.last_right, ctrl.odometry.last_left) == (0.010, 0.020)


def test_loop_instant_tick_is_the_ticks_start(io: PythonCanIO) -> None:
    loop, ctrl = _loop(io, align=True, instant="tick")
    # A tick called by hand has no clock: no instant, nothing moved.
    _feedback(loop, (0.010, 4.0, 5.0000), (0.020, -2.0, 5.0006))
    assert loop.tick(0.0) == Status.OK
    assert (ctrl.odometry.last_right, ctrl.odometry.last_left) == (0.010, 0.020)
    # Under a clock (the scheduler's, here a constant): both brought to the tick's start, 5.0009 s.
    loop._clock = lambda: 5.0009
    loop._last_command = 5.0009
    _feedback(loop, (0.030, 4.0, 5.0000), (0.040, -2.0, 5.0006))
    assert loop.tick(0.001) == Status.OK
    assert ctrl.odometry.last_right == pytest.approx(0.030 + 4.0 * 0.0009, abs=1e-12)
    assert ctrl.odometry.last_left == pytest.approx(0.040 - 2.0 * 0.0003, abs=1e-12)


def test_off_the_loop_integrates_the_angles_as_they_arrived(io: PythonCanIO) -> None:
    loop, ctrl = _loop(io)
    assert not loop.align_odometry
    _feedback(loop, (0.010, 4.0, 5.0000), (0.020, -2.0, 5.0006))
    assert loop.tick(0.0) == Status.OK
    assert (ctrl.odometry.last_right, ctrl.odometry.last_left) == (0.010, 0.020)


def test_default_is_off() -> None:
    assert OdometryConfig() == OdometryConfig(align=False, instant="feedback", max_age=2.0)
    assert load_scenario("paper-multi").controller.odometry == OdometryConfig()
    assert load_scenario("geared-velocity").controller.odometry == OdometryConfig()


@pytest.mark.parametrize(
    ("odometry", "expected"),
    [
        ({"instant": "now"}, "bad.toml: [controller.odometry] instant: must be one of feedback, tick, got 'now'"),
        ({"max_age": 0.0}, "bad.toml: [controller.odometry] max_age: must be in (0, 10] control periods, got 0.0"),
        ({"max_age": 11}, "bad.toml: [controller.odometry] max_age: must be in (0, 10] control periods, got 11"),
        ({"align": 1}, "bad.toml: [controller.odometry] align: expected"),
        ({"aligned": True}, "bad.toml: [controller.odometry] unknown key 'aligned'"),
    ],
)
def test_config_errors(odometry: dict[str, Any], expected: str) -> None:
    data = scenario_dict("paper-multi")
    data["controller"]["odometry"] = odometry
    with pytest.raises(ConfigError) as info:
        scenario_from_dict(data, "bad.toml")
    assert expected in str(info.value)


def _geared_velocity(align: bool) -> Any:
    data = scenario_dict("geared-velocity")
    data["controller"]["odometry"] = {"align": align}
    return scenario_from_dict(data, "geared-velocity.toml")


def _drift(align: bool) -> float:
    """RMS ||h_odo - h|| [m] from 5 s to the end of a 20 s lockstep run of geared-velocity."""
    res = run_lockstep(_geared_velocity(align), duration=20.0)
    assert res.result == "completed"
    d = res.sim.data
    late = d[:, COL["t"]] >= 5.0
    e = np.hypot(d[:, COL["x_odo"]] - d[:, COL["x"]], d[:, COL["y_odo"]] - d[:, COL["y"]])[late]
    return float(np.sqrt(np.mean(e * e)))


def test_geared_aligned_odometry_drifts_less() -> None:
    # geared: the two drives on their own phases with +-50 ppm drift (hil.wire.drive_clocks, the profile's seed).
    # Measured: 4.3 mm unaligned, 2.3 mm aligned (deterministic: the same seed, simulated time).
    off = _drift(False)
    on = _drift(True)
    assert off > 2e-3  # the drift the alignment is for is there
    assert on < 0.7 * off


def test_bench_report_ratios() -> None:
    from tools.bench_odometry import Row, report

    rows = [
        Row("geared", "velocity", False, 2.0e-3, 2.0e-3, 100.0, "completed"),
        Row("geared", "velocity", True, 1.0e-3, 1.0e-3, 100.0, "completed"),
        Row("geared", "hybrid", False, 2.2e-3, 2.2e-3, 80.0, "completed"),
        Row("geared", "hybrid", True, 0.8e-3, 0.8e-3, 90.0, "completed"),
        Row("geared", "fixed", True, math.nan, math.nan, math.nan, "ValueError: refused"),
    ]
    text = report(rows, ["geared"], ["velocity", "hybrid", "fixed"], [False, True])
    # baseline unaligned 2.0 mm / best aligned (hybrid 0.8 mm) = 2.5x at 0.9x its energy; aligned baseline: 1.25x.
    assert "baseline unaligned / best project controller aligned:   2.50x (hybrid, energy 0.90x" in text
    assert "baseline aligned   / best project controller aligned:   1.25x (hybrid, energy 0.90x" in text
    assert "baseline unaligned / best project controller unaligned: 0.91x (hybrid, energy 0.80x" in text
    assert "ValueError: refused" in text


def test_a_plant_fault_keeps_the_wires_arrival_stamps_so_alignment_is_the_same_until_it() -> None:
    # A payload step (or a floor change) puts the drives behind hil.faults.FaultInjector; frames no fault touches
    # must keep the wire's arrival stamps, which the alignment corrects by. Until the step at 3 s the faulted run
    # is the nominal run, bit for bit (with the injector stamping on emission it was not: 4.8 against 0.7 mm RMS
    # on hoverboard over 20-29 s, before any step).
    from hil.faults import FaultSpec

    sc = _geared_velocity(True)
    nominal = run_lockstep(sc, duration=2.9)
    faulted = run_lockstep(sc, duration=2.9, faults=[FaultSpec("payload", start=3.0, factor=1.5)])
    assert nominal.result == faulted.result == "completed"
    np.testing.assert_array_equal(faulted.sim.data, nominal.sim.data)
