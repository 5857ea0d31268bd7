"""ODrive "CAN Simple": framing, enumerations, and the message codecs of firmware 0.5 and 0.6.

11-bit id = node_id << 5 | cmd_id; little-endian payloads; floats are IEEE f32. The codecs are precompiled
:class:`struct.Struct` objects: ``pack_into``/``unpack_from`` on preallocated buffers on the hot path
(Get_Encoder_Estimates, Set_Input_Torque, Set_Input_Vel), plain ``pack``/``unpack`` elsewhere (bring-up, the
emulator). Set_Input_Vel (0x0D) and Set_Vel_Gains (0x1B) serve the velocity-mode baseline (``[controller] kind =
"velocity"``); their layouts are the same in 0.5 and 0.6.

Versions (:class:`Version`): 0.6 (ODrive Pro / S1) is the default, 0.5 (ODrive v3.6) is selectable. They differ in
Heartbeat 0x01, 0x03 (0.5 Get_Motor_Error u64 / 0.6 Get_Error active errors + disarm reason), Clear_Errors 0x18
(0.6 carries an Identify byte), 0x1C (0.5 Get_ADC_Voltage / 0.6 Get_Torques) and the error bits; 0x00 Get_Version
exists only in 0.6, which is how bring-up tells them apart. Layouts, states, modes and error bits follow ODrive's
documentation, firmware sources and DBC files (see docs/odrive-can.md for the table and its sources).
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from enum import Enum, IntEnum, IntFlag

NODE_ID_MAX = 0x3F  # 6 bits of node id above the 5-bit command id
CMD_MASK = 0x1F


class Version(Enum):
    """CAN Simple protocol generations."""

    V0_5 = "0.5"
    V0_6 = "0.6"


class Cmd(IntEnum):
    """Command ids (the low 5 bits of the arbitration id)."""

    GET_VERSION = 0x00  # 0.6 only
    HEARTBEAT = 0x01
    ESTOP = 0x02
    GET_ERROR = 0x03  # 0.5: Get_Motor_Error
    RX_SDO = 0x04  # 0.6 only (0.5: Get_Encoder_Error)
    TX_SDO = 0x05  # 0.6 only (0.5: Get_Sensorless_Error)
    ADDRESS = 0x06  # 0.6 (0.5: Set_Axis_Node_ID)
    SET_AXIS_STATE = 0x07
    GET_ENCODER_ESTIMATES = 0x09
    SET_CONTROLLER_MODE = 0x0B
    SET_INPUT_VEL = 0x0D
    SET_INPUT_TORQUE = 0x0E
    SET_LIMITS = 0x0F
    GET_IQ = 0x14
    GET_TEMPERATURE = 0x15  # 0.6 only (0.5: Get_Sensorless_Estimates)
    REBOOT = 0x16
    GET_BUS_VOLTAGE_CURRENT = 0x17
    CLEAR_ERRORS = 0x18
    SET_VEL_GAINS = 0x1B
    GET_TORQUES = 0x1C  # 0.5: Get_ADC_Voltage
    GET_POWERS = 0x1D  # 0.6 only (0.5: Get_Controller_Error)


#: The 0.5 names of the command ids whose meaning changed in 0.6 (0.5.6 can_simple.hpp, the 0.5.6 DBC).
NAMES_05 = {
    0x03: "Get_Motor_Error",
    0x04: "Get_Encoder_Error",
    0x05: "Get_Sensorless_Error",
    0x06: "Set_Axis_Node_ID",
    0x15: "Get_Sensorless_Estimates",
    0x1C: "Get_ADC_Voltage",
    0x1D: "Get_Controller_Error",
}

#: 0.6: the node id that addresses every ODrive on the bus, and the node id of an ODrive that has none yet
#: (unaddressed; ODrive's can_enumerate.py: ``BROADCAST_NODE_ID = 0x3f``, ``MAX_NODE_ID = 0x3e``).
BROADCAST_NODE_ID = 0x3F


class AxisState(IntEnum):
    """Axis states (both versions)."""

    UNDEFINED = 0
    IDLE = 1
    STARTUP_SEQUENCE = 2
    FULL_CALIBRATION_SEQUENCE = 3
    MOTOR_CALIBRATION = 4
    ENCODER_INDEX_SEARCH = 6
    ENCODER_OFFSET_CALIBRATION = 7
    CLOSED_LOOP_CONTROL = 8
    LOCKIN_SPIN = 9
    ENCODER_DIR_FIND = 10
    HOMING = 11


class ControlMode(IntEnum):
    """Controller modes (both versions)."""

    VOLTAGE_CONTROL = 0
    TORQUE_CONTROL = 1
    VELOCITY_CONTROL = 2
    POSITION_CONTROL = 3


class InputMode(IntEnum):
    """Input modes (both versions)."""

    INACTIVE = 0
    PASSTHROUGH = 1
    VEL_RAMP = 2
    POS_FILTER = 3
    MIX_CHANNELS = 4
    TRAP_TRAJ = 5
    TORQUE_RAMP = 6
    MIRROR = 7
    TUNING = 8


class AxisError05(IntFlag):
    """Firmware 0.5 ``axis.error`` (the Heartbeat's error word)."""

    NONE = 0
    INVALID_STATE = 0x1
    MOTOR_FAILED = 0x40
    SENSORLESS_ESTIMATOR_FAILED = 0x80
    ENCODER_FAILED = 0x100
    CONTROLLER_FAILED = 0x200
    WATCHDOG_TIMER_EXPIRED = 0x800
    MIN_ENDSTOP_PRESSED = 0x1000
    MAX_ENDSTOP_PRESSED = 0x2000
    ESTOP_REQUESTED = 0x4000
    HOMING_WITHOUT_ENDSTOP = 0x20000
    OVER_TEMP = 0x40000
    UNKNOWN_POSITION = 0x80000


class ODriveError06(IntFlag):
    """Firmware 0.6 ``ODriveError`` (Heartbeat error word, Get_Error active errors and disarm reason)."""

    NONE = 0
    INITIALIZING = 0x1
    SYSTEM_LEVEL = 0x2
    TIMING_ERROR = 0x4
    MISSING_ESTIMATE = 0x8
    BAD_CONFIG = 0x10
    DRV_FAULT = 0x20
    MISSING_INPUT = 0x40
    DC_BUS_OVER_VOLTAGE = 0x100
    DC_BUS_UNDER_VOLTAGE = 0x200
    DC_BUS_OVER_CURRENT = 0x400
    DC_BUS_OVER_REGEN_CURRENT = 0x800
    CURRENT_LIMIT_VIOLATION = 0x1000
    MOTOR_OVER_TEMP = 0x2000
    INVERTER_OVER_TEMP = 0x4000
    VELOCITY_LIMIT_VIOLATION = 0x8000
    POSITION_LIMIT_VIOLATION = 0x10000
    WATCHDOG_TIMER_EXPIRED = 0x01000000
    ESTOP_REQUESTED = 0x02000000
    SPINOUT_DETECTED = 0x04000000
    BRAKE_RESISTOR_DISARMED = 0x08000000
    THERMISTOR_DISCONNECTED = 0x10000000
    CALIBRATION_ERROR = 0x40000000


def arbitration_id(node_id: int, cmd: int) -> int:
    """The 11-bit identifier of command ``cmd`` for axis ``node_id``."""
    if not 0 <= node_id <= NODE_ID_MAX:
        raise ValueError(f"node id must be in 0..{NODE_ID_MAX}, got {node_id}")
    if not 0 <= cmd <= CMD_MASK:
        raise ValueError(f"command id must be in 0..{CMD_MASK}, got {cmd}")
    return (node_id << 5) | cmd


def split_id(can_id: int) -> tuple[int, int]:
    """(node_id, cmd_id) of an 11-bit identifier."""
    return (can_id >> 5) & NODE_ID_MAX, can_id & CMD_MASK


# --- layouts shared by both versions -------------------------------------------------------------------------
#: Set_Axis_State (0x07): Axis_Requested_State u32.
SET_AXIS_STATE = struct.Struct("<I")
#: Get_Encoder_Estimates (0x09): Pos_Estimate f32 [rev], Vel_Estimate f32 [rev/s].
ENCODER_ESTIMATES = struct.Struct("<ff")
#: Set_Controller_Mode (0x0B): Control_Mode u32, Input_Mode u32.
SET_CONTROLLER_MODE = struct.Struct("<II")
#: Set_Input_Vel (0x0D): Input_Vel f32 [rev/s], Input_Torque_FF f32 [Nm] (the 0.5.6 DBC mislabels their units
#: "rev" and "rev/s").
INPUT_VEL = struct.Struct("<ff")
#: Set_Input_Torque (0x0E): Input_Torque f32 [Nm].
INPUT_TORQUE = struct.Struct("<f")
#: Set_Limits (0x0F): Velocity_Limit f32 [rev/s], Current_Limit f32 [A].
SET_LIMITS = struct.Struct("<ff")
#: Get_Bus_Voltage_Current (0x17): Bus_Voltage f32 [V], Bus_Current f32 [A].
BUS_VOLTAGE_CURRENT = struct.Struct("<ff")
#: Set_Vel_Gains (0x1B): Vel_Gain f32 [Nm/(rev/s)], Vel_Integrator_Gain f32 [Nm/rev = (Nm/(rev/s))/s].
VEL_GAINS = struct.Struct("<ff")

# --- version-specific layouts --------------------------------------------------------------------------------
#: 0.5 Heartbeat: Axis_Error u32, Axis_State u8, Motor_Error_Flag u8, Encoder_Error_Flag u8,
#: byte 7 = Controller_Error_Flag (bit 0) | Trajectory_Done (bit 7).
HEARTBEAT_05 = struct.Struct("<IBBBB")
#: 0.6 Heartbeat: Axis_Error u32, Axis_State u8, Procedure_Result u8, Trajectory_Done (bit 0 of byte 6), reserved.
HEARTBEAT_06 = struct.Struct("<IBBBx")
#: 0.5 Get_Motor_Error (0x03): Motor_Error u64.
MOTOR_ERROR_05 = struct.Struct("<Q")
#: 0.6 Get_Error (0x03): Active_Errors u32, Disarm_Reason u32.
GET_ERROR_06 = struct.Struct("<II")
#: 0.6 Clear_Errors (0x18): Identify u8 (0.5: no payload).
CLEAR_ERRORS_06 = struct.Struct("<B")
#: 0.6 Get_Torques (0x1C): Torque_Target f32 [Nm], Torque_Estimate f32 [Nm].
GET_TORQUES_06 = struct.Struct("<ff")
#: 0.5 Get_ADC_Voltage (0x1C): ADC_Voltage f32 [V].
ADC_VOLTAGE_05 = struct.Struct("<f")
#: 0.6 Get_Version (0x00): protocol, hw major/minor/variant, fw major/minor/revision/unreleased (u8 each).
GET_VERSION_06 = struct.Struct("<8B")
#: Get_Iq (0x14, both versions): Iq_Setpoint f32 [A], Iq_Measured f32 [A].
GET_IQ = struct.Struct("<ff")
#: 0.6 Get_Temperature (0x15): FET_Temperature f32 [deg C], Motor_Temperature f32 [deg C].
GET_TEMPERATURE_06 = struct.Struct("<ff")
#: 0.6 Get_Powers (0x1D, 0.6.9+): Electrical_Power f32 [W], Mechanical_Power f32 [W].
GET_POWERS_06 = struct.Struct("<ff")
#: 0.6 Reboot (0x16): Action u8 (0 reboot, 1 save_configuration, 2 erase_configuration); 0.5: no payload.
REBOOT_06 = struct.Struct("<B")
REBOOT_ACTION_REBOOT = 0
REBOOT_ACTION_SAVE = 1
REBOOT_ACTION_ERASE = 2
#: 0.5 Set_Axis_Node_ID (0x06): Axis_Node_ID u32.
SET_AXIS_NODE_ID_05 = struct.Struct("<I")
#: 0.6 RxSdo (0x04, host -> ODrive) header: Opcode u8 (0 read, 1 write), Endpoint_ID u16, reserved u8; the value
#: (up to 4 bytes, the endpoint's type, little-endian) follows at byte 4. TxSdo (0x05, ODrive -> host) has the
#: same header with byte 0 reserved, and the value read at byte 4.
SDO_HEADER = struct.Struct("<BHB")
SDO_READ = 0
SDO_WRITE = 1
#: 0.6 Address (0x06): Node_ID u8, Serial_Number 48-bit little-endian (bytes 1..6), Connection_ID u8 (0.6.11).
ADDRESS_SERIAL_BYTES = 6
SERIAL_NUMBER_MAX = (1 << 48) - 1


def encode_address(node_id: int, serial_number: int, connection_id: int = 0) -> bytes:
    """0.6 Address payload (8 bytes): what an ODrive answers to discovery, and what a host sends (to the broadcast
    node id) to give the ODrive with ``serial_number`` the node id ``node_id``."""
    if not 0 <= node_id <= BROADCAST_NODE_ID:
        raise ValueError(f"node id must be in 0..{BROADCAST_NODE_ID}, got {node_id}")
    if not 0 <= serial_number <= SERIAL_NUMBER_MAX:
        raise ValueError(f"serial number must fit in 48 bits, got {serial_number:#x}")
    return bytes((node_id,)) + serial_number.to_bytes(ADDRESS_SERIAL_BYTES, "little") + bytes((connection_id & 0xFF,))


def decode_address(data: bytes | bytearray | memoryview) -> tuple[int, int]:
    """(node_id, serial_number) of a 0.6 Address payload (at least 7 bytes; raises ValueError on fewer)."""
    if len(data) < 1 + ADDRESS_SERIAL_BYTES:
        raise ValueError(f"an Address payload has at least 7 bytes, got {len(data)}")
    return data[0], int.from_bytes(bytes(data[1 : 1 + ADDRESS_SERIAL_BYTES]), "little")


def encode_sdo(opcode: int, endpoint_id: int, value: bytes = b"") -> bytes:
    """RxSdo payload: opcode, endpoint id, reserved 0, then ``value`` (0-4 bytes, the endpoint's type packed
    little-endian; empty for a read or a function call). TxSdo uses the same layout with ``opcode`` 0 (reserved)."""
    if len(value) > 4:
        raise ValueError(f"an SDO value has at most 4 bytes, got {len(value)}")
    return SDO_HEADER.pack(opcode, endpoint_id, 0) + value


def decode_sdo(data: bytes | bytearray | memoryview) -> tuple[int, int, bytes]:
    """(opcode or reserved byte, endpoint_id, value bytes) of an RxSdo / TxSdo payload (raises struct.error on a
    payload shorter than its 4-byte header)."""
    op, endpoint_id, _ = SDO_HEADER.unpack_from(data)
    return op, endpoint_id, bytes(data[4:8])


@dataclass(frozen=True)
class Heartbeat:
    """A decoded Heartbeat, whichever version sent it."""

    axis_error: int
    axis_state: int
    trajectory_done: bool
    procedure_result: int = 0  # 0.6 only
    motor_error_flag: bool = False  # 0.5 only
    encoder_error_flag: bool = False  # 0.5 only
    controller_error_flag: bool = False  # 0.5 only


@dataclass(frozen=True)
class ErrorReport:
    """A decoded 0x03 answer: 0.6 active errors and disarm reason, or the 0.5 motor error."""

    active_errors: int
    disarm_reason: int = 0
    motor_error: int = 0


class Profile:
    """The version-specific codecs and error bits of one protocol version."""

    def __init__(self, version: Version) -> None:
        self.version = version
        v06 = version is Version.V0_6
        self.has_get_version = v06
        self.has_torque_reports = v06  # Get_Torques (in 0.5 the same id is Get_ADC_Voltage)
        self.errors: type[IntFlag] = ODriveError06 if v06 else AxisError05
        self.WATCHDOG_TIMER_EXPIRED = int(
            ODriveError06.WATCHDOG_TIMER_EXPIRED if v06 else AxisError05.WATCHDOG_TIMER_EXPIRED
        )
        self.ESTOP_REQUESTED = int(ODriveError06.ESTOP_REQUESTED if v06 else AxisError05.ESTOP_REQUESTED)
        # The velocity estimate beyond vel_limit_tolerance * vel_limit: 0.5 sets the controller's OVERSPEED error,
        # which the axis reports as CONTROLLER_FAILED; 0.6 reports VELOCITY_LIMIT_VIOLATION.
        self.OVERSPEED = int(ODriveError06.VELOCITY_LIMIT_VIOLATION if v06 else AxisError05.CONTROLLER_FAILED)
        # Asking for a state the axis cannot enter: 0.5 INVALID_STATE; 0.6 reports it through the procedure
        # result (INVALID_STATE = 13) and keeps the error word clear.
        self.INVALID_STATE = 0 if v06 else int(AxisError05.INVALID_STATE)
        self.clear_errors_dlc = 1 if v06 else 0

    def encode_heartbeat(self, hb: Heartbeat) -> bytes:
        """Heartbeat payload (8 bytes)."""
        if self.version is Version.V0_6:
            return HEARTBEAT_06.pack(hb.axis_error, hb.axis_state, hb.procedure_result, 1 if hb.trajectory_done else 0)
        byte7 = (1 if hb.controller_error_flag else 0) | (0x80 if hb.trajectory_done else 0)
        return HEARTBEAT_05.pack(
            hb.axis_error, hb.axis_state, int(hb.motor_error_flag), int(hb.encoder_error_flag), byte7
        )

    def decode_heartbeat(self, data: bytes | bytearray | memoryview) -> Heartbeat:
        """Decode a Heartbeat payload (raises struct.error on a short payload)."""
        if self.version is Version.V0_6:
            err, state, result, done = HEARTBEAT_06.unpack_from(data)
            return Heartbeat(err, state, bool(done & 1), procedure_result=result)
        err, state, motor, encoder, byte7 = HEARTBEAT_05.unpack_from(data)
        return Heartbeat(
            err,
            state,
            bool(byte7 & 0x80),
            motor_error_flag=bool(motor & 1),
            encoder_error_flag=bool(encoder & 1),
            controller_error_flag=bool(byte7 & 1),
        )

    def encode_error(self, rep: ErrorReport) -> bytes:
        """0x03 payload: 0.6 Get_Error, 0.5 Get_Motor_Error."""
        if self.version is Version.V0_6:
            return GET_ERROR_06.pack(rep.active_errors, rep.disarm_reason)
        return MOTOR_ERROR_05.pack(rep.motor_error)

    def decode_error(self, data: bytes | bytearray | memoryview) -> ErrorReport:
        """Decode a 0x03 answer."""
        if self.version is Version.V0_6:
            active, reason = GET_ERROR_06.unpack_from(data)
            return ErrorReport(active, reason)
        (motor,) = MOTOR_ERROR_05.unpack_from(data)
        return ErrorReport(0, 0, motor)

    def clear_errors_payload(self, identify: bool = False) -> bytes:
        """Clear_Errors payload: empty in 0.5, the Identify byte in 0.6."""
        return CLEAR_ERRORS_06.pack(1 if identify else 0) if self.version is Version.V0_6 else b""

    def describe_errors(self, bits: int) -> str:
        """Error bits by name, e.g. ``WATCHDOG_TIMER_EXPIRED|ESTOP_REQUESTED`` (hex for unknown bits)."""
        if bits == 0:
            return "none"
        names = [m.name for m in self.errors if m.value and bits & m.value and m.name]
        known = 0
        for m in self.errors:
            if bits & m.value:
                known |= m.value
        if bits & ~known:
            names.append(f"{bits & ~known:#x}")
        return "|".join(str(n) for n in names)


PROFILES = {v: Profile(v) for v in Version}


def profile(version: Version | str) -> Profile:
    """The profile of a version given as :class:`Version` or ``"0.5"`` / ``"0.6"``."""
    v = version if isinstance(version, Version) else Version(version)
    return PROFILES[v]
