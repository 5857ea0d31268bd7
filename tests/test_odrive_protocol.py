"""CAN Simple codecs against ODrive's own DBC (0.5.6, via cantools) and against frames built by hand (0.6)."""

from __future__ import annotations

import struct
from pathlib import Path
from typing import Any

import pytest

from wmr_rt.drive.odrive_can import (
    BUS_VOLTAGE_CURRENT,
    ENCODER_ESTIMATES,
    GET_TORQUES_06,
    GET_VERSION_06,
    INPUT_TORQUE,
    SET_AXIS_STATE,
    SET_CONTROLLER_MODE,
    SET_LIMITS,
    AxisError05,
    AxisState,
    ControlMode,
    ErrorReport,
    Heartbeat,
    InputMode,
    ODriveError06,
    Version,
    arbitration_id,
    profile,
)

cantools = pytest.importorskip("cantools")
DBC = Path(__file__).resolve().parent / "data" / "odrive-cansimple-0.5.6.dbc"  # its origin: tests/data/README.md


@pytest.fixture(scope="module")
def db() -> Any:
    if not DBC.is_file():
        pytest.fail(f"{DBC}: the vendor DBC is missing (tests/data)")
    return cantools.database.load_file(str(DBC))


# Messages whose layout 0.5 and 0.6 share: (cmd id, DBC name, our struct, our field values, DBC signal names).
SHARED = [
    (0x07, "Set_Axis_State", SET_AXIS_STATE, (8,), ("Axis_Requested_State",)),
    (0x09, "Get_Encoder_Estimates", ENCODER_ESTIMATES, (12.5, -3.25), ("Pos_Estimate", "Vel_Estimate")),
    (0x0B, "Set_Controller_Mode", SET_CONTROLLER_MODE, (1, 1), ("Control_Mode", "Input_Mode")),
    (0x0E, "Set_Input_Torque", INPUT_TORQUE, (-1.5,), ("Input_Torque",)),
    (0x0F, "Set_Limits", SET_LIMITS, (20.0, 35.5), ("Velocity_Limit", "Current_Limit")),
    (0x17, "Get_Bus_Voltage_Current", BUS_VOLTAGE_CURRENT, (24.25, 1.75), ("Bus_Voltage", "Bus_Current")),
]


@pytest.mark.parametrize("node", range(8))
@pytest.mark.parametrize(("cmd", "name", "codec", "values", "signals"), SHARED)
def test_shared_layouts_match_the_vendor_dbc(
    db: Any, node: int, cmd: int, name: str, codec: struct.Struct, values: tuple[Any, ...], signals: tuple[str, ...]
) -> None:
    msg = db.get_message_by_name(f"Axis{node}_{name}")
    assert msg.frame_id == arbitration_id(node, cmd)
    # Ours -> cantools.
    payload = codec.pack(*values).ljust(msg.length, b"\0")
    decoded = msg.decode(payload, decode_choices=False)
    for sig, val in zip(signals, values, strict=True):
        assert decoded[sig] == pytest.approx(val)
    # cantools -> ours.
    data = msg.encode(dict(zip(signals, values, strict=True)))
    assert codec.unpack_from(data) == pytest.approx(values)


def test_0_5_heartbeat_matches_the_dbc(db: Any) -> None:
    p = profile(Version.V0_5)
    msg = db.get_message_by_name("Axis3_Heartbeat")
    assert msg.frame_id == arbitration_id(3, 0x01)
    hb = Heartbeat(
        axis_error=int(AxisError05.WATCHDOG_TIMER_EXPIRED | AxisError05.ESTOP_REQUESTED),
        axis_state=int(AxisState.IDLE),
        trajectory_done=True,
        motor_error_flag=True,
        encoder_error_flag=False,
        controller_error_flag=True,
    )
    d = msg.decode(p.encode_heartbeat(hb), decode_choices=False)
    assert d["Axis_Error"] == 0x4800 and d["Axis_State"] == 1
    assert (d["Motor_Error_Flag"], d["Encoder_Error_Flag"], d["Controller_Error_Flag"], d["Trajectory_Done_Flag"]) == (
        1,
        0,
        1,
        1,
    )
    data = msg.encode(
        {
            "Axis_Error": 0x800,
            "Axis_State": 8,
            "Motor_Error_Flag": 0,
            "Encoder_Error_Flag": 1,
            "Controller_Error_Flag": 0,
            "Trajectory_Done_Flag": 0,
        }
    )
    back = p.decode_heartbeat(data)
    assert (back.axis_error, back.axis_state, back.encoder_error_flag, back.trajectory_done) == (0x800, 8, True, False)


def test_0_5_motor_error_and_clear_errors_match_the_dbc(db: Any) -> None:
    p = profile(Version.V0_5)
    msg = db.get_message_by_name("Axis0_Get_Motor_Error")
    assert msg.decode(p.encode_error(ErrorReport(0, 0, motor_error=0x10)), decode_choices=False)["Motor_Error"] == 0x10
    assert p.decode_error(msg.encode({"Motor_Error": 0x1000})).motor_error == 0x1000
    assert db.get_message_by_name("Axis0_Clear_Errors").length == 0 == len(p.clear_errors_payload())


def test_dbc_enumerations_match_ours(db: Any) -> None:
    hb = db.get_message_by_name("Axis0_Heartbeat")
    states = {int(k): str(v) for k, v in hb.get_signal_by_name("Axis_State").choices.items()}
    for s in AxisState:
        assert states[int(s)] == s.name
    errors = {int(k): str(v) for k, v in hb.get_signal_by_name("Axis_Error").choices.items()}
    for e in AxisError05:
        if e.value:
            assert errors[e.value] == e.name
    modes = db.get_message_by_name("Axis0_Set_Controller_Mode")
    cm = {int(k): str(v) for k, v in modes.get_signal_by_name("Control_Mode").choices.items()}
    im = {int(k): str(v) for k, v in modes.get_signal_by_name("Input_Mode").choices.items()}
    assert all(cm[int(m)] == m.name for m in ControlMode)
    assert all(im[int(m)] == m.name for m in InputMode)


# --- 0.6-only layouts, against frames built by hand from the documentation ------------------------------


def test_0_6_heartbeat_by_hand() -> None:
    p = profile(Version.V0_6)
    # Axis_Error u32 = WATCHDOG_TIMER_EXPIRED, Axis_State 1 (IDLE), Procedure_Result 0, Trajectory_Done bit0 of byte 6.
    frame = bytes([0x00, 0x00, 0x00, 0x01, 0x01, 0x00, 0x01, 0x00])
    hb = p.decode_heartbeat(frame)
    assert hb.axis_error == ODriveError06.WATCHDOG_TIMER_EXPIRED and hb.axis_state == 1 and hb.trajectory_done
    assert p.encode_heartbeat(hb) == frame
    closed = p.encode_heartbeat(Heartbeat(0, 8, False, procedure_result=13))
    assert closed == bytes([0, 0, 0, 0, 8, 13, 0, 0])


def test_0_6_get_error_clear_errors_torques_version_by_hand() -> None:
    p = profile(Version.V0_6)
    frame = bytes([0x00, 0x00, 0x00, 0x02, 0x40, 0x00, 0x00, 0x00])  # active ESTOP_REQUESTED, disarm MISSING_INPUT
    rep = p.decode_error(frame)
    assert rep.active_errors == ODriveError06.ESTOP_REQUESTED and rep.disarm_reason == ODriveError06.MISSING_INPUT
    assert p.encode_error(rep) == frame
    assert p.clear_errors_payload() == b"\x00" and p.clear_errors_payload(identify=True) == b"\x01"
    torques = struct.pack("<ff", 1.25, -0.5)
    assert GET_TORQUES_06.unpack(torques) == (1.25, -0.5)
    assert GET_VERSION_06.unpack(bytes([2, 5, 2, 0, 0, 6, 10, 0]))[4:7] == (0, 6, 10)


def test_error_bits_by_name() -> None:
    assert profile("0.6").describe_errors(0x03000000) == "WATCHDOG_TIMER_EXPIRED|ESTOP_REQUESTED"
    assert profile("0.5").describe_errors(0x4801) == "INVALID_STATE|WATCHDOG_TIMER_EXPIRED|ESTOP_REQUESTED"
    assert profile("0.5").describe_errors(0) == "none"
    assert profile("0.6").describe_errors(0x80) == "0x80"
