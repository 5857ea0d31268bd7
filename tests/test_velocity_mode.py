"""Velocity mode: the firmware model's velocity PI, Set_Input_Vel and Set_Vel_Gains on the wire, the velocity-mode
baseline (``[controller] kind = "velocity"``) in lockstep, its stop paths, and torque mode left as it was."""

from __future__ import annotations

import math
import struct
from pathlib import Path
from typing import Any

import cantools
import numpy as np
import pytest

from firmware_model.odrive_axis import ANTI_WINDUP_DECAY, AxisConfig, ODriveAxis
from hil import metrics
from hil.emulator import DriveEmulator
from hil.faults import parse_fault
from hil.hil_run import HilResult, run_lockstep
from hil.loopback_io import LoopbackIO
from hil.scenario import load_scenario, load_scenario_data, scenario_from_dict
from wmr_rt.config.controller import EMULATED_WHEELS, VelocityLoopConfig
from wmr_rt.config.loader import ConfigError
from wmr_rt.config.trajectory import make_trajectory
from wmr_rt.drive.odrive_can import (
    INPUT_TORQUE,
    INPUT_VEL,
    SET_AXIS_STATE,
    SET_CONTROLLER_MODE,
    VEL_GAINS,
    AxisError05,
    AxisState,
    Cmd,
    ControlMode,
    InputMode,
    ODriveError06,
    Version,
    arbitration_id,
)
from wmr_rt.drive.wheels import DriveIO
from wmr_rt.flightlog.producer.step_record import COLUMNS, TELEMETRY
from wmr_rt.law.controller import Controller
from wmr_rt.loop.control_loop import ControlLoop
from wmr_rt.status import Status

DBC = Path(__file__).resolve().parent / "data" / "odrive-cansimple-0.5.6.dbc"  # its origin: tests/data/README.md
F32 = struct.Struct("<f")


def f32(x: float) -> float:
    """``x`` rounded to f32, as a frame carries it."""
    return float(F32.unpack(F32.pack(x))[0])


# --- the firmware model's velocity PI ----------------------------------------------------------------------------


def _axis(version: Version = Version.V0_6, **cfg: Any) -> tuple[ODriveAxis, list[tuple[int, bytes]]]:
    """An axis armed in VELOCITY_CONTROL / PASSTHROUGH (through its frames), and the frames it sends."""
    sent: list[tuple[int, bytes]] = []
    axis = ODriveAxis(AxisConfig(node_id=3, version=version, heartbeat_period=0.0, encoder_period=0.0, **cfg),
                      lambda i, d: sent.append((i, d)))  # fmt: skip
    _to(axis, Cmd.SET_CONTROLLER_MODE, SET_CONTROLLER_MODE.pack(ControlMode.VELOCITY_CONTROL, InputMode.PASSTHROUGH))
    _to(axis, Cmd.SET_AXIS_STATE, SET_AXIS_STATE.pack(AxisState.CLOSED_LOOP_CONTROL))
    assert axis.armed and axis.velocity_mode
    return axis, sent


def _to(axis: ODriveAxis, cmd: Cmd, data: bytes) -> None:
    assert axis.on_frame(arbitration_id(axis.node_id, cmd), data)


def _state(axis: ODriveAxis) -> int:
    """The axis state, read through a call (mypy keeps an attribute narrowed across the calls that change it)."""
    return int(axis.state)


def _saturated(drive: DriveIO) -> bool:
    return bool(drive.right.saturated)


def _vel(axis: ODriveAxis, vel: float, ff: float = 0.0) -> None:
    _to(axis, Cmd.SET_INPUT_VEL, INPUT_VEL.pack(vel, ff))


def test_the_pi_against_hand_computed_cycles() -> None:
    axis, _ = _axis(torque_limit=10.0, loop_rate=8000.0)
    _to(axis, Cmd.SET_VEL_GAINS, VEL_GAINS.pack(2.0, 8.0))  # exact in f32
    assert (axis.vel_gain, axis.vel_integrator_gain) == (2.0, 8.0)
    _vel(axis, 1.5, 0.25)
    assert axis.torque == 0.0  # nothing computed yet: the PI runs per cycle, not per frame
    axis.set_feedback(0.0, 0.5)
    axis.control_update()
    # v_err = 1; torque = ff + Kp v_err + integrator (before its update) = 0.25 + 2 + 0.
    assert axis.torque == pytest.approx(2.25, abs=1e-15)
    # integrator += Ki * (1/8000) * v_err.
    assert axis.vel_integrator_torque == pytest.approx(8.0 / 8000.0, abs=1e-15)
    axis.set_feedback(0.0, 0.75)
    axis.control_update()
    assert axis.torque == pytest.approx(0.25 + 2.0 * 0.75 + 0.001, abs=1e-15)
    assert axis.vel_integrator_torque == pytest.approx(0.001 + 8.0 / 8000.0 * 0.75, abs=1e-15)
    assert axis.vel_setpoint == 1.5 and axis.torque_target == axis.torque_output == axis.torque


def test_a_saturated_output_decays_the_integrator_instead_of_winding_it_up() -> None:
    axis, _ = _axis(torque_limit=3.0)
    _to(axis, Cmd.SET_VEL_GAINS, VEL_GAINS.pack(2.0, 8.0))
    _vel(axis, 1.0)
    axis.set_feedback(0.0, 0.0)
    for _ in range(4):  # unclamped: 2 + integrator < 3
        axis.control_update()
    integ = 4 * 8.0 / 8000.0
    assert axis.vel_integrator_torque == pytest.approx(integ, abs=1e-15)
    _vel(axis, 2.0)  # v_err 2: Kp * 2 = 4 > 3: the output clamps, the integrator decays by 0.99f per cycle
    axis.control_update()
    assert axis.torque == 3.0
    assert axis.vel_integrator_torque == pytest.approx(integ * ANTI_WINDUP_DECAY, abs=1e-15)
    axis.control_update()
    assert axis.vel_integrator_torque == pytest.approx(integ * ANTI_WINDUP_DECAY**2, abs=1e-15)
    assert ANTI_WINDUP_DECAY == f32(0.99) != 0.99
    _vel(axis, -5.0)  # the negative clamp too
    axis.control_update()
    assert axis.torque == -3.0


def test_the_setpoint_is_clamped_to_vel_limit_and_overspeed_disarms() -> None:
    for version, bit in (
        (Version.V0_6, ODriveError06.VELOCITY_LIMIT_VIOLATION),
        (Version.V0_5, AxisError05.CONTROLLER_FAILED),
    ):
        axis, _ = _axis(version, torque_limit=100.0, vel_limit=5.0)
        _to(axis, Cmd.SET_VEL_GAINS, VEL_GAINS.pack(1.0, 0.0))
        _vel(axis, 7.0)
        axis.set_feedback(0.0, 1.0)
        axis.control_update()
        assert axis.vel_setpoint == 5.0 and axis.torque == pytest.approx(4.0)  # (5 - 1), not (7 - 1)
        _vel(axis, -7.0)
        axis.control_update()
        assert axis.vel_setpoint == -5.0
        axis.set_feedback(0.0, 5.99)  # under vel_limit_tolerance 1.2 * 5: allowed
        axis.control_update()
        assert _state(axis) == AxisState.CLOSED_LOOP_CONTROL
        axis.set_feedback(0.0, 6.01)
        axis.control_update()
        assert _state(axis) == AxisState.IDLE and axis.error & bit
        assert axis.torque == 0.0


def test_the_integrator_limit_and_the_resets() -> None:
    axis, _ = _axis(torque_limit=100.0, vel_integrator_limit=0.0015)
    _to(axis, Cmd.SET_VEL_GAINS, VEL_GAINS.pack(0.0, 8.0))
    _vel(axis, 1.0)
    axis.set_feedback(0.0, 0.0)
    axis.control_update()
    axis.control_update()
    assert axis.vel_integrator_torque == 0.0015  # 0.002 clamped
    # Back to torque control: the integrator is dropped and the torque input applies as before.
    _to(axis, Cmd.SET_CONTROLLER_MODE, SET_CONTROLLER_MODE.pack(ControlMode.TORQUE_CONTROL, InputMode.PASSTHROUGH))
    assert axis.vel_integrator_torque == 0.0 and not axis.velocity_mode
    _to(axis, Cmd.SET_INPUT_TORQUE, INPUT_TORQUE.pack(1.25))
    axis.control_update()  # does nothing outside velocity control
    assert axis.torque == 1.25 and axis.torque_target == 1.25
    # Re-arming in velocity control resets the PI's state (Motor::arm -> Controller::reset), not its inputs.
    _to(axis, Cmd.SET_CONTROLLER_MODE, SET_CONTROLLER_MODE.pack(ControlMode.VELOCITY_CONTROL, InputMode.PASSTHROUGH))
    axis.control_update()
    assert axis.vel_integrator_torque > 0.0
    _to(axis, Cmd.SET_AXIS_STATE, SET_AXIS_STATE.pack(AxisState.IDLE))
    assert axis.torque == 0.0
    axis.control_update()  # disarmed: nothing
    _to(axis, Cmd.SET_AXIS_STATE, SET_AXIS_STATE.pack(AxisState.CLOSED_LOOP_CONTROL))
    assert axis.vel_integrator_torque == 0.0 and axis.torque_output == 0.0 and axis.input_vel == 1.0


def test_non_finite_or_short_set_input_vel_is_ignored() -> None:
    axis, _ = _axis(torque_limit=2.0)
    _vel(axis, 1.0, 5.0)  # the feedforward is clamped to the torque limit
    assert axis.input_vel == 1.0 and axis.input_torque == 2.0
    _vel(axis, math.nan, math.inf)
    assert axis.input_vel == 1.0 and axis.input_torque == 2.0
    _to(axis, Cmd.SET_INPUT_VEL, INPUT_VEL.pack(3.0, 0.0)[:4])  # DLC 4
    assert axis.input_vel == 1.0


def test_get_torques_reports_the_pi_output_as_its_target() -> None:
    axis, sent = _axis(torque_limit=100.0, torques_period=0.01)
    _to(axis, Cmd.SET_VEL_GAINS, VEL_GAINS.pack(4.0, 0.0))
    _vel(axis, 0.5)
    axis.set_feedback(0.0, 0.0)
    axis.control_update()
    axis.advance(0.0)
    tid = arbitration_id(3, Cmd.GET_TORQUES)
    target, estimate = struct.unpack("<ff", [d for i, d in sent if i == tid][-1])
    assert target == estimate == 2.0


# --- the frames against ODrive's DBC -----------------------------------------------------------------------------


@pytest.fixture(scope="module")
def db() -> Any:
    assert DBC.is_file(), f"{DBC}: the vendor DBC is missing (tests/data)"
    return cantools.database.load_file(str(DBC))


@pytest.mark.parametrize("node", [0, 1, 7])
def test_set_input_vel_and_set_vel_gains_round_trip_through_the_dbc(db: Any, node: int) -> None:
    for cmd, name, codec, values, signals in (
        (Cmd.SET_INPUT_VEL, "Set_Input_Vel", INPUT_VEL, (-2.75, 0.5), ("Input_Vel", "Input_Torque_FF")),
        (Cmd.SET_VEL_GAINS, "Set_Vel_Gains", VEL_GAINS, (7264.125, 5.8e7), ("Vel_Gain", "Vel_Integrator_Gain")),
    ):
        msg = db.get_message_by_name(f"Axis{node}_{name}")
        assert msg.frame_id == arbitration_id(node, cmd) and msg.length == codec.size == 8
        decoded = msg.decode(codec.pack(*values), decode_choices=False)
        assert [decoded[s] for s in signals] == pytest.approx([f32(v) for v in values], rel=0, abs=0)
        assert codec.unpack(msg.encode(dict(zip(signals, values, strict=True)))) == pytest.approx(
            [f32(v) for v in values], rel=0, abs=0
        )


def test_drive_io_encodes_wheel_speeds_as_the_dbc_reads_them(db: Any) -> None:
    io = LoopbackIO()
    vel = VelocityLoopConfig(vel_gain=1.0, vel_limit=3.0)
    drive = DriveIO(io, EMULATED_WHEELS.right, EMULATED_WHEELS.left, velocity=vel)
    drive.encode_velocity(2.0 * math.pi, 2.0 * math.pi)  # one wheel turn per second: the left motor is mirrored
    right = db.get_message_by_name("Axis0_Set_Input_Vel").decode(bytes(drive.right.slot.data))
    left = db.get_message_by_name("Axis1_Set_Input_Vel").decode(bytes(drive.left.slot.data))
    assert (right["Input_Vel"], left["Input_Vel"]) == pytest.approx((1.0, -1.0))
    assert right["Input_Torque_FF"] == left["Input_Torque_FF"] == 0.0
    assert drive.right.applied_vel == pytest.approx(2.0 * math.pi)
    assert not _saturated(drive)
    drive.encode_velocity(40.0, math.nan)  # 6.4 turns/s: clamped to 3; NaN: 0 turns/s, counted
    assert INPUT_VEL.unpack(drive.right.slot.data) == (3.0, 0.0)
    assert _saturated(drive)
    assert INPUT_VEL.unpack(drive.left.slot.data) == (0.0, 0.0) and drive.left.nonfinite_commands == 1.0
    assert arbitration_id(0, Cmd.SET_INPUT_VEL) in io.slots and arbitration_id(0, Cmd.SET_INPUT_TORQUE) not in io.slots


# --- configuration -----------------------------------------------------------------------------------------------


def _variant(name: str, **controller: Any) -> Any:
    data = load_scenario_data(name)
    data["controller"].update(controller)
    return scenario_from_dict(data, f"{name}.toml")


def test_kind_is_checked() -> None:
    assert load_scenario("paper-single").controller.kind == "adaptive"  # the default
    with pytest.raises(ConfigError, match=r"\[controller\] kind: must be one of adaptive, fixed, velocity"):
        _variant("paper-single", kind="torque")
    with pytest.raises(ConfigError, match=r'"fixed" is the law without adaptation: it needs .* Gamma = \[0, 0, 0\]'):
        _variant("paper-single", kind="fixed")  # Gamma = 2
    with pytest.raises(ConfigError, match=r"2 models"):
        _variant("paper-fixed", bank={"models": [[20.0, 7.0, 3.0], [30.0, 9.0, 4.0]]})
    with pytest.raises(ConfigError, match=r"velocity.vel_gain: kind = \"velocity\" needs it > 0"):
        _variant("paper-single", kind="velocity")  # no [controller.velocity]
    with pytest.raises(ConfigError, match=r"velocity.vel_limit: kind = \"velocity\" needs it > 0"):
        _variant("paper-single", kind="velocity", velocity={"vel_gain": 1.0})
    with pytest.raises(ConfigError, match=r"\[controller.velocity\] vel_gain: must be in \[0, 100000\]"):
        _variant("paper-velocity", velocity={"vel_gain": 2e5, "vel_limit": 10.0})
    fixed = load_scenario("paper-fixed").controller
    assert fixed.kind == "fixed" and fixed.dynamic.Gamma == (0.0, 0.0, 0.0) and len(fixed.bank.models) == 1
    vel = load_scenario("paper-velocity").controller
    assert vel.kind == "velocity" and vel.velocity.vel_gain > 0.0 and vel.velocity.vel_limit > 0.0


def test_the_loop_refuses_a_controller_and_drives_in_different_modes() -> None:
    sc = load_scenario("paper-velocity")
    ctrl = Controller(sc.robot, sc.controller, make_trajectory(sc.trajectory))
    with pytest.raises(ValueError, match="kind 'velocity' needs drives in velocity mode, got torque mode"):
        ControlLoop(ctrl, DriveIO(LoopbackIO(), sc.wheels.right, sc.wheels.left))


def test_one_schema_records_the_wheel_speed_setpoints() -> None:
    for names in (COLUMNS, TELEMETRY):
        assert {"tau_right", "tau_left", "w_right_d", "w_left_d"} <= set(names)


# --- the velocity-mode baseline in lockstep ----------------------------------------------------------------------


class _Wire:
    """Every frame each emulated axis receives: (emulator time, cmd, payload)."""

    def __init__(self) -> None:
        self.frames: dict[int, list[tuple[float, int, bytes]]] = {}

    def tap(self, emu: DriveEmulator) -> None:
        for axis in emu.axes:
            log = self.frames.setdefault(axis.node_id, [])

            def on_frame(
                can_id: int,
                data: bytes | bytearray,
                is_remote: bool = False,
                inner: Any = axis.on_frame,
                log: Any = log,
            ) -> bool:
                mine = bool(inner(can_id, data, is_remote))
                if mine:
                    log.append((emu.now, can_id & 0x1F, bytes(data)))
                return mine

            axis.on_frame = on_frame  # type: ignore[method-assign]

    def cmds(self, node: int) -> list[int]:
        return [c for _, c, _ in self.frames[node]]


def _run(name: str, duration: float, **kw: Any) -> tuple[HilResult, _Wire, DriveEmulator]:
    wire = _Wire()
    emus: list[DriveEmulator] = []

    def setup(emu: DriveEmulator) -> None:
        wire.tap(emu)
        emus.append(emu)

    res = run_lockstep(load_scenario(name), duration=duration, setup=setup, **kw)
    return res, wire, emus[0]


@pytest.fixture(scope="module")
def velocity_run() -> tuple[HilResult, _Wire, DriveEmulator]:
    return _run("paper-velocity", 30.0)


def test_the_velocity_baseline_tracks_the_figure_eight(velocity_run: tuple[HilResult, _Wire, DriveEmulator]) -> None:
    res, _, emu = velocity_run
    assert res.result == "completed" and res.status == Status.OK
    m = metrics.compute(res.sim)
    # Settled: about 1e-6 m over 20-30 s with the tuned gains (python -m tools.tune_baseline); 1 mm is the margin.
    assert m.rms_h_20_end < 1e-3 and m.peak_h_20_end < 2e-3
    err = metrics.position_error(res.sim)
    assert err[0] > 1.0  # it started 1.1 m off the reference
    # The records carry what was commanded: the wheel speed setpoints, and the torques the drives reported.
    t = res.sim.col("t")
    late = t > 10.0
    w_r = res.sim.col("w_right_d")[late]
    v_d, w_d = res.sim.col("v_d")[late], res.sim.col("omega_d")[late]
    sc = res.sim.scenario
    assert w_r == pytest.approx((v_d + sc.robot.b * w_d) / sc.robot.r)
    assert np.count_nonzero(res.sim.col("tau_right")[late]) > 0.9 * np.count_nonzero(late)
    assert all(a.state == AxisState.IDLE for a in emu.axes)


def test_bring_up_sets_velocity_control_and_writes_the_gains(
    velocity_run: tuple[HilResult, _Wire, DriveEmulator],
) -> None:
    res, wire, emu = velocity_run
    vel = res.sim.scenario.controller.velocity
    for axis in emu.axes:
        cmds = wire.cmds(axis.node_id)
        # Clear_Errors, Set_Vel_Gains, Set_Controller_Mode, Set_Input_Vel 0, Set_Axis_State, in this order.
        first = [cmds.index(c) for c in (Cmd.CLEAR_ERRORS, Cmd.SET_VEL_GAINS, Cmd.SET_CONTROLLER_MODE,
                                         Cmd.SET_INPUT_VEL, Cmd.SET_AXIS_STATE)]  # fmt: skip
        assert first == sorted(first)
        assert Cmd.SET_INPUT_TORQUE not in cmds  # velocity mode never commands a torque
        assert axis.control_mode == ControlMode.VELOCITY_CONTROL and axis.input_mode == InputMode.PASSTHROUGH
        assert (axis.vel_gain, axis.vel_integrator_gain) == (f32(vel.vel_gain), f32(vel.vel_integrator_gain))
        assert axis.vel_limit == vel.vel_limit
    assert any("velocity mode (vel_gain" in line for line in res.bringup_log)


def _stop_sequence(wire: _Wire, node: int, after: float) -> list[tuple[int, bytes]]:
    return [(c, d) for t, c, d in wire.frames[node] if t >= after - 1e-9]


def _check_zero_velocity_then_idle(wire: _Wire, node: int, after: float) -> None:
    seq = _stop_sequence(wire, node, after)
    idle = [
        i for i, (c, d) in enumerate(seq) if c == Cmd.SET_AXIS_STATE and SET_AXIS_STATE.unpack(d)[0] == AxisState.IDLE
    ]
    assert idle, f"node {node}: no IDLE request after t = {after}"
    before = [INPUT_VEL.unpack(d) for c, d in seq[: idle[0]] if c == Cmd.SET_INPUT_VEL]
    assert before and before[-1] == (0.0, 0.0), f"node {node}: the last velocity before IDLE was {before[-1:]}"
    assert all(c != Cmd.SET_INPUT_TORQUE for c, _ in seq)


def test_the_normal_end_sends_zero_velocity_then_idle(velocity_run: tuple[HilResult, _Wire, DriveEmulator]) -> None:
    res, wire, emu = velocity_run
    end = res.t0 + res.sim.col("t")[-1]
    for axis in emu.axes:
        _check_zero_velocity_then_idle(wire, axis.node_id, end)
        # The loop's last commands moved the wheels; only the stop path's are zero.
        last_loop = [INPUT_VEL.unpack(d) for t, c, d in wire.frames[axis.node_id] if c == Cmd.SET_INPUT_VEL and t < end]
        assert last_loop[-1][0] != 0.0


def test_a_safe_stop_sends_zero_velocity_then_idle() -> None:
    # The left drive falls silent at 2 s: stale feedback, a safe stop, then the session's shutdown.
    res, wire, emu = _run("paper-velocity", 4.0, faults=[parse_fault("silent:node=1,start=2")])
    assert res.status == Status.STALE_FEEDBACK and "stale_feedback" in res.result
    stop = res.t0 + res.stop_time
    for axis in emu.axes:
        _check_zero_velocity_then_idle(wire, axis.node_id, stop)
        # The loop's own stop sent zero velocity at once, in the stopping tick (before the shutdown's frames).
        seq = _stop_sequence(wire, axis.node_id, stop)
        assert seq[0][0] == Cmd.SET_INPUT_VEL and INPUT_VEL.unpack(seq[0][1]) == (0.0, 0.0)
        assert axis.state == AxisState.IDLE and axis.torque == 0.0


# --- torque mode unchanged ---------------------------------------------------------------------------------------


def test_torque_mode_still_commands_torques_only() -> None:
    res, wire, emu = _run("paper-single", 0.5)
    assert res.result == "completed"
    for axis in emu.axes:
        cmds = wire.cmds(axis.node_id)
        assert Cmd.SET_INPUT_TORQUE in cmds
        assert Cmd.SET_INPUT_VEL not in cmds and Cmd.SET_VEL_GAINS not in cmds
        assert axis.control_mode == ControlMode.TORQUE_CONTROL and axis.vel_integrator_torque == 0.0
    # The torque kinds record the wheel speeds (17) asks for, without sending them.
    assert np.all(np.isfinite(res.sim.col("w_right_d"))) and np.any(res.sim.col("w_right_d") != 0.0)


def test_the_emulator_runs_the_drive_cycles_only_in_velocity_mode() -> None:
    sc = load_scenario("paper-single")
    assert DriveEmulator(sc, lambda i, d: None).cycles == 8  # 8 kHz drives under a 1 kHz loop
    with pytest.raises(ValueError, match="whole multiple of the control rate"):
        DriveEmulator(sc, lambda i, d: None, loop_rate=7500.0)
    # Armed torque-mode axes: the torques held over each period, the PI never runs.
    emu = DriveEmulator(sc, lambda i, d: None)
    for axis, wheel in zip(emu.axes, emu.wheels, strict=True):
        node = axis.node_id
        mode = SET_CONTROLLER_MODE.pack(ControlMode.TORQUE_CONTROL, InputMode.PASSTHROUGH)
        axis.on_frame(arbitration_id(node, Cmd.SET_CONTROLLER_MODE), mode)
        axis.on_frame(arbitration_id(node, Cmd.SET_AXIS_STATE), SET_AXIS_STATE.pack(AxisState.CLOSED_LOOP_CONTROL))
        axis.on_frame(arbitration_id(node, Cmd.SET_INPUT_TORQUE), INPUT_TORQUE.pack(1.0 * wheel.direction))
        axis.control_update = None  # type: ignore[assignment,method-assign]  # would fail if called
    emu.advance_to(0.01)
    assert emu.plant.v > 0.0 and emu.plant.omega == 0.0
