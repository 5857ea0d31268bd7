"""The emulated ODrive axis: states, errors, watchdog, cyclic messages, requests, Estop, both versions."""

from __future__ import annotations

import pytest

from firmware_model.odrive_axis import AxisConfig, ODriveAxis
from wmr_rt.drive.odrive_can import (
    ENCODER_ESTIMATES,
    INPUT_TORQUE,
    SET_AXIS_STATE,
    SET_CONTROLLER_MODE,
    AxisError05,
    AxisState,
    Cmd,
    ControlMode,
    InputMode,
    ODriveError06,
    Version,
    arbitration_id,
    profile,
)


class Wire:
    def __init__(self) -> None:
        self.frames: list[tuple[int, bytes]] = []

    def __call__(self, can_id: int, data: bytes) -> None:
        self.frames.append((can_id, data))

    def of(self, node: int, cmd: int) -> list[bytes]:
        return [d for i, d in self.frames if i == arbitration_id(node, cmd)]


def _axis(version: Version = Version.V0_6, **kw: object) -> tuple[ODriveAxis, Wire]:
    wire = Wire()
    cfg = AxisConfig(node_id=3, version=version, **kw)  # type: ignore[arg-type]
    return ODriveAxis(cfg, wire), wire


def _arm(axis: ODriveAxis) -> None:
    axis.on_frame(
        arbitration_id(3, Cmd.SET_CONTROLLER_MODE),
        SET_CONTROLLER_MODE.pack(ControlMode.TORQUE_CONTROL, InputMode.PASSTHROUGH),
    )
    axis.on_frame(arbitration_id(3, Cmd.SET_AXIS_STATE), SET_AXIS_STATE.pack(AxisState.CLOSED_LOOP_CONTROL))


@pytest.mark.parametrize("version", list(Version))
def test_closed_loop_and_torque_clamp(version: Version) -> None:
    axis, _ = _axis(version, torque_limit=2.0)
    assert axis.armed is False
    axis.on_frame(arbitration_id(3, Cmd.SET_INPUT_TORQUE), INPUT_TORQUE.pack(1.0))
    assert axis.torque == 0.0  # not armed
    _arm(axis)
    assert axis.state.name == "CLOSED_LOOP_CONTROL"
    axis.on_frame(arbitration_id(3, Cmd.SET_INPUT_TORQUE), INPUT_TORQUE.pack(5.0))
    assert axis.torque == 2.0
    axis.on_frame(arbitration_id(3, Cmd.SET_INPUT_TORQUE), INPUT_TORQUE.pack(-0.5))
    assert axis.torque == -0.5
    axis.on_frame(arbitration_id(3, Cmd.SET_AXIS_STATE), SET_AXIS_STATE.pack(AxisState.IDLE))
    assert axis.state.name == "IDLE" and axis.torque == 0.0


def test_frames_for_other_nodes_are_ignored() -> None:
    axis, _ = _axis()
    assert not axis.on_frame(arbitration_id(4, Cmd.ESTOP), b"")
    assert axis.state.name == "IDLE" and axis.error == 0


@pytest.mark.parametrize(
    ("version", "bit"),
    [(Version.V0_6, ODriveError06.WATCHDOG_TIMER_EXPIRED), (Version.V0_5, AxisError05.WATCHDOG_TIMER_EXPIRED)],
)
def test_watchdog_disarms_with_the_real_bit(version: Version, bit: int) -> None:
    axis, wire = _axis(version, watchdog_timeout=0.05, heartbeat_period=0.01)
    _arm(axis)
    t = 0.0
    for _ in range(40):  # fed every 10 ms: stays armed
        t += 0.01
        axis.advance(t)
        axis.on_frame(arbitration_id(3, Cmd.SET_INPUT_TORQUE), INPUT_TORQUE.pack(0.1))
    assert axis.armed
    for _ in range(6):  # 60 ms of silence
        t += 0.01
        axis.advance(t)
    assert axis.state.name == "IDLE" and axis.error & bit
    hb = profile(version).decode_heartbeat(wire.of(3, Cmd.HEARTBEAT)[-1])
    assert hb.axis_state == AxisState.IDLE and hb.axis_error & bit
    # Closed loop is refused while the error stands; Clear_Errors then allows it again.
    _arm(axis)
    assert axis.state.name == "IDLE"
    axis.on_frame(arbitration_id(3, Cmd.CLEAR_ERRORS), profile(version).clear_errors_payload())
    assert axis.error == 0
    _arm(axis)
    assert axis.armed


@pytest.mark.parametrize(
    ("version", "bit"), [(Version.V0_6, ODriveError06.ESTOP_REQUESTED), (Version.V0_5, AxisError05.ESTOP_REQUESTED)]
)
def test_estop(version: Version, bit: int) -> None:
    axis, _ = _axis(version)
    _arm(axis)
    axis.on_frame(arbitration_id(3, Cmd.ESTOP), b"")
    assert axis.state.name == "IDLE" and axis.error == bit


def test_cyclic_rates() -> None:
    axis, wire = _axis(encoder_period=0.002, heartbeat_period=0.1)
    axis.set_feedback(1.5, -0.25)
    for k in range(1, 1001):  # one second in 1 ms steps
        axis.advance(k * 0.001)
    assert len(wire.of(3, Cmd.GET_ENCODER_ESTIMATES)) in (500, 501)
    assert len(wire.of(3, Cmd.HEARTBEAT)) in (10, 11)
    assert ENCODER_ESTIMATES.unpack(wire.of(3, Cmd.GET_ENCODER_ESTIMATES)[-1]) == (1.5, -0.25)


@pytest.mark.parametrize("version", list(Version))
def test_requests_and_version(version: Version) -> None:
    axis, wire = _axis(version, encoder_period=0.0, heartbeat_period=0.0)
    axis.on_frame(arbitration_id(3, Cmd.GET_ENCODER_ESTIMATES), b"", is_remote=True)
    axis.on_frame(arbitration_id(3, Cmd.GET_BUS_VOLTAGE_CURRENT), b"", is_remote=True)
    axis.on_frame(arbitration_id(3, Cmd.GET_ERROR), b"", is_remote=True)
    axis.on_frame(arbitration_id(3, Cmd.GET_TORQUES), b"", is_remote=True)
    axis.on_frame(arbitration_id(3, Cmd.GET_VERSION), b"", is_remote=True)
    assert len(wire.of(3, Cmd.GET_ENCODER_ESTIMATES)) == 1
    assert len(wire.of(3, Cmd.GET_BUS_VOLTAGE_CURRENT)) == 1
    assert len(wire.of(3, Cmd.GET_ERROR)) == 1 and len(wire.of(3, Cmd.GET_TORQUES)) == 1
    # Get_Version exists only in 0.6: 0.5 ignores command 0x00.
    assert len(wire.of(3, Cmd.GET_VERSION)) == (1 if version is Version.V0_6 else 0)
    assert all(len(d) == 8 for _, d in wire.frames)


def test_invalid_state_request() -> None:
    # A drive whose saved configuration has no controller mode (the emulator's default has torque control).
    axis, _ = _axis(Version.V0_5, control_mode=None, input_mode=None)
    axis.on_frame(arbitration_id(3, Cmd.SET_AXIS_STATE), SET_AXIS_STATE.pack(AxisState.CLOSED_LOOP_CONTROL))
    assert axis.state.name == "IDLE" and axis.error & AxisError05.INVALID_STATE  # no controller mode yet
    axis6, _ = _axis(Version.V0_6)
    axis6.on_frame(arbitration_id(3, Cmd.SET_AXIS_STATE), SET_AXIS_STATE.pack(AxisState.MOTOR_CALIBRATION))
    assert axis6.state.name == "IDLE" and axis6.procedure_result == 13
