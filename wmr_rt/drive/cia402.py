"""CANopen CiA 402 (drives and motion control) for the robot's hot path: the state machine's words and the PDOs
(issue 29 item 2, its allocation-free part; bring-up over SDO and NMT is the ``canopen`` package's).

The device profile (CiA 402, IEC 61800-7-201), as the ``canopen`` package's ``State402`` also tables it:

- **statusword** 0x6041 names the state by its low bits (mask, value): not ready to switch on (0x4F, 0x00), switch
  on disabled (0x4F, 0x40), ready to switch on (0x6F, 0x21), switched on (0x6F, 0x23), operation enabled (0x6F,
  0x27), quick stop active (0x6F, 0x07), fault reaction active (0x4F, 0x0F), fault (0x4F, 0x08);
- **controlword** 0x6040 commands a transition: shutdown 0x06 (2, 6, 8), switch on 0x07 (3), enable operation
  0x0F (4, 16), disable voltage 0x00 (7, 9, 10, 12), quick stop 0x02 (11: bit 2 low), fault reset 0x80 (15: bit 7's
  rising edge);
- **modes of operation** 0x6060 (int8): cyclic synchronous torque (CST) 10, velocity (CSV) 9, position (CSP) 8;
- CST's **target torque** 0x6071 (int16) and **torque actual** 0x6077 are in per mille of the **rated torque**
  0x6076 (uint32, mN m); CSV's **target velocity** 0x60FF and **velocity actual** 0x606C (int32) and **position
  actual** 0x6064 (int32) are in the drive's units (increments and increments/s unless the factor group says
  otherwise: :class:`Units` converts).

PDOs are fixed layouts of mapped objects (:class:`PdoLayout`): packed and unpacked with precompiled structs into
preallocated buffers, nothing allocated per frame but the floats the caller reads.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass
from enum import IntEnum

# Object dictionary indices (CiA 402 and CiA 301).
CONTROLWORD = 0x6040
STATUSWORD = 0x6041
QUICK_STOP_OPTION = 0x605A
MODES_OF_OPERATION = 0x6060
MODES_DISPLAY = 0x6061
POSITION_ACTUAL = 0x6064
VELOCITY_ACTUAL = 0x606C
TARGET_TORQUE = 0x6071
RATED_TORQUE = 0x6076
TORQUE_ACTUAL = 0x6077
TARGET_VELOCITY = 0x60FF
TORQUE_OFFSET = 0x60B2  # CSV's torque feed-forward [per mille of rated]
ERROR_CODE = 0x603F

# CiA 301 COB-ID bases (the predefined connection set).
NMT = 0x000
SYNC = 0x080
EMCY = 0x080  # + node id
TPDO1, RPDO1, TPDO2, RPDO2 = 0x180, 0x200, 0x280, 0x300  # + node id
HEARTBEAT = 0x700  # + node id


class State(IntEnum):
    """The CiA 402 power state machine's states."""

    NOT_READY_TO_SWITCH_ON = 0
    SWITCH_ON_DISABLED = 1
    READY_TO_SWITCH_ON = 2
    SWITCHED_ON = 3
    OPERATION_ENABLED = 4
    QUICK_STOP_ACTIVE = 5
    FAULT_REACTION_ACTIVE = 6
    FAULT = 7
    UNKNOWN = 8  # a statusword no state's pattern matches


class Mode(IntEnum):
    """Modes of operation (0x6060) this project drives."""

    CSP = 8
    CSV = 9
    CST = 10


class Command(IntEnum):
    """Controlword commands (bits 0-3 and 7)."""

    DISABLE_VOLTAGE = 0x00
    QUICK_STOP = 0x02
    SHUTDOWN = 0x06
    SWITCH_ON = 0x07
    ENABLE_OPERATION = 0x0F
    FAULT_RESET = 0x80


#: (mask, value) of each state's statusword pattern, tested in this order.
STATUS_PATTERNS: tuple[tuple[int, int, State], ...] = (
    (0x4F, 0x00, State.NOT_READY_TO_SWITCH_ON),
    (0x4F, 0x40, State.SWITCH_ON_DISABLED),
    (0x6F, 0x21, State.READY_TO_SWITCH_ON),
    (0x6F, 0x23, State.SWITCHED_ON),
    (0x6F, 0x27, State.OPERATION_ENABLED),
    (0x6F, 0x07, State.QUICK_STOP_ACTIVE),
    (0x4F, 0x0F, State.FAULT_REACTION_ACTIVE),
    (0x4F, 0x08, State.FAULT),
)

#: The controlword that takes each state one step toward OPERATION ENABLED (the bring-up path; FAULT first needs
#: its reset edge: :func:`enable_step` sends 0x00 then 0x80).
_TOWARD_ENABLED = {
    State.NOT_READY_TO_SWITCH_ON: Command.DISABLE_VOLTAGE,  # transition 1 is the drive's own
    State.SWITCH_ON_DISABLED: Command.SHUTDOWN,  # 2
    State.READY_TO_SWITCH_ON: Command.SWITCH_ON,  # 3
    State.SWITCHED_ON: Command.ENABLE_OPERATION,  # 4
    State.OPERATION_ENABLED: Command.ENABLE_OPERATION,  # stay
    State.QUICK_STOP_ACTIVE: Command.DISABLE_VOLTAGE,  # 12: through SWITCH ON DISABLED, as a fresh start
    State.FAULT_REACTION_ACTIVE: Command.DISABLE_VOLTAGE,  # 14 is the drive's own
    State.FAULT: Command.FAULT_RESET,  # 15 (on the rising edge)
    State.UNKNOWN: Command.DISABLE_VOLTAGE,
}


def decode_state(statusword: int) -> State:
    """The state a statusword shows (:data:`STATUS_PATTERNS`)."""
    for mask, value, state in STATUS_PATTERNS:
        if statusword & mask == value:
            return state
    return State.UNKNOWN


def enable_step(statusword: int, last_controlword: int) -> int:
    """The controlword for the next step of bring-up to OPERATION ENABLED from the state ``statusword`` shows.
    In FAULT, a fault reset is a rising edge of bit 7: after a controlword with bit 7 set, 0x00 comes first."""
    state = decode_state(statusword)
    if state is State.FAULT and last_controlword & 0x80:
        return int(Command.DISABLE_VOLTAGE)
    return int(_TOWARD_ENABLED[state])


#: The struct character of each CANopen basic type a PDO maps.
TYPE_CHARS = {"int8": "b", "uint8": "B", "int16": "h", "uint16": "H", "int32": "i", "uint32": "I", "real32": "f"}


@dataclass(frozen=True)
class Mapped:
    """One object mapped into a PDO: its index, sub-index and CANopen type."""

    index: int
    subindex: int
    type: str

    def __post_init__(self) -> None:
        if self.type not in TYPE_CHARS:
            raise ValueError(f"0x{self.index:04X}sub{self.subindex}: unknown PDO type {self.type!r}")


class PdoLayout:
    """A PDO's mapping (CiA 301 0x1600/0x1A00 entries), little-endian, at most 8 bytes: :meth:`pack_into` a
    preallocated buffer, :meth:`unpack` a frame's data (no allocation beyond the tuple of numbers)."""

    def __init__(self, entries: list[Mapped]) -> None:
        self.entries = tuple(entries)
        self._struct = struct.Struct("<" + "".join(TYPE_CHARS[e.type] for e in entries))
        if self._struct.size > 8:
            raise ValueError(f"a PDO carries at most 8 bytes; this mapping needs {self._struct.size}")
        self.size = self._struct.size
        self.buf = bytearray(self.size)

    def position(self, index: int, subindex: int = 0) -> int:
        """Where object ``index``/``subindex`` sits among the values; ValueError if not mapped."""
        for i, e in enumerate(self.entries):
            if (e.index, e.subindex) == (index, subindex):
                return i
        raise ValueError(f"0x{index:04X}sub{subindex} is not mapped in this PDO")

    def pack_into(self, *values: int | float) -> bytearray:
        """The values, in mapping order, into :attr:`buf` (returned)."""
        self._struct.pack_into(self.buf, 0, *values)
        return self.buf

    def unpack(self, data: bytes | bytearray) -> tuple[int | float, ...]:
        """The values of a received PDO; struct.error if the frame is shorter than the mapping."""
        return self._struct.unpack_from(data)


@dataclass(frozen=True)
class Units:
    """The drive's scale: rated torque [N m] (0x6076 is in mN m), and increments per motor turn for position and
    velocity (the factor group's result; 1 if the drive reports turns... as configured)."""

    rated_torque: float  # [N m]
    increments_per_turn: float = 1.0

    def torque_permille(self, torque: float) -> int:
        """A motor torque [N m] as CST's target torque: per mille of the rated torque, rounded, within int16."""
        if not math.isfinite(torque):
            return 0
        x = round(1000.0 * torque / self.rated_torque)
        return 32767 if x > 32767 else (-32768 if x < -32768 else x)

    def torque_from_permille(self, permille: int) -> float:
        """0x6077 (or 0x6071) back to N m."""
        return permille * self.rated_torque / 1000.0

    def velocity_units(self, vel_turns: float) -> int:
        """A motor velocity [turn/s] as CSV's target velocity (increments/s), within int32."""
        if not math.isfinite(vel_turns):
            return 0
        x = round(vel_turns * self.increments_per_turn)
        return 2147483647 if x > 2147483647 else (-2147483648 if x < -2147483648 else x)

    def turns(self, increments: int) -> float:
        """Position or velocity in increments (per s) to turns (per s)."""
        return increments / self.increments_per_turn


# --- the CiA 402 family's PDO layouts (wmr_rt.drive.cia402_drive's hot path, cia402_bringup's mapping) --------

#: The CiA 402 multi-axis offset: axis n's objects at 0x6000 + n * 0x800.
AXIS_OFFSET = 0x800
#: NMT state codes of a heartbeat (CiA 301).
NMT_STATES = {0: "BOOT-UP", 4: "STOPPED", 5: "OPERATIONAL", 127: "PRE-OPERATIONAL"}


def rpdo_layout(kind: str, axis: int) -> PdoLayout:
    """The RPDO of one axis for ``[controller] kind`` (torque kinds: CST; "velocity", "hybrid": CSV)."""
    o = axis * AXIS_OFFSET
    entries = [Mapped(CONTROLWORD + o, 0, "uint16")]
    if kind == "hybrid":
        entries += [Mapped(TARGET_VELOCITY + o, 0, "int32"), Mapped(TORQUE_OFFSET + o, 0, "int16")]
    elif kind == "velocity":
        entries.append(Mapped(TARGET_VELOCITY + o, 0, "int32"))
    else:
        entries.append(Mapped(TARGET_TORQUE + o, 0, "int16"))
    return PdoLayout(entries)


def feedback_layout(axis: int) -> PdoLayout:
    """The feedback TPDO of one axis: position actual, velocity actual."""
    o = axis * AXIS_OFFSET
    return PdoLayout([Mapped(POSITION_ACTUAL + o, 0, "int32"), Mapped(VELOCITY_ACTUAL + o, 0, "int32")])


def state_layout(axis: int) -> PdoLayout:
    """The state TPDO of one axis: statusword, torque actual, error code."""
    o = axis * AXIS_OFFSET
    return PdoLayout(
        [
            Mapped(STATUSWORD + o, 0, "uint16"),
            Mapped(TORQUE_ACTUAL + o, 0, "int16"),
            Mapped(ERROR_CODE + o, 0, "uint16"),
        ]
    )


def pdo_cobs(node: int, axis: int) -> tuple[int, int, int]:
    """(RPDO, feedback TPDO, state TPDO) COB-IDs of an axis: axis 0 on RPDO1, TPDO1 and TPDO2 (0x200, 0x180, 0x280 +
    node), axis 1 of a dual-axis drive on RPDO2, TPDO3 and TPDO4 (0x300, 0x380, 0x480 + node)."""
    if axis == 0:
        return (RPDO1 + node, TPDO1 + node, TPDO2 + node)
    return (RPDO2 + node, 0x380 + node, 0x480 + node)


# --- a frame in words (``wmr-rt log frames`` of a CiA 402 robot's log) ---------------------------------------------

#: NMT commands (CiA 301, COB-ID 0x000: command, node id; 0 = all nodes).
NMT_COMMANDS = {0x01: "start", 0x02: "stop", 0x80: "enter pre-operational", 0x81: "reset node", 0x82: "reset comm"}
#: SDO command specifiers (bits 5-7 of byte 0): a client's request (0x600 + node) and the server's response (0x580).
_SDO_REQUEST = {0: "download segment", 1: "download", 2: "upload", 3: "upload segment", 4: "abort"}
_SDO_RESPONSE = {0: "upload segment", 1: "download segment", 2: "upload", 3: "download", 4: "abort"}


def _words(data: bytes, fmt: str) -> tuple[int, ...]:
    return struct.unpack_from("<" + fmt, data)


def _state_text(statusword: int) -> str:
    return f"{decode_state(statusword).name} ({statusword:#06x})"


def describe_frame(can_id: int, data: bytes) -> str:
    """A frame of this family's traffic in words, by its COB-ID (CiA 301's predefined connection set) and the PDO
    layouts above (:func:`rpdo_layout` by its length, :func:`feedback_layout`, :func:`state_layout`). Values are the
    drive's units (increments, increments/s, per mille of the rated torque): the scales are the robot's config."""
    fn, node = can_id & 0x780, can_id & 0x7F
    try:
        if can_id == NMT:
            cmd, target = _words(data, "BB")
            return f"NMT {NMT_COMMANDS.get(cmd, f'{cmd:#04x}')} (node {target or 'all'})"
        if can_id == SYNC:
            return "SYNC"
        if fn == EMCY:
            code, register = _words(data, "HB")
            return f"node {node} EMCY {code:#06x} register {register:#04x}" + (" (reset)" if code == 0 else "")
        if fn == HEARTBEAT:
            state = data[0] & 0x7F
            return f"node {node} heartbeat {NMT_STATES.get(state, f'state {state}')}"
        if fn in (TPDO1, 0x380):  # an axis's feedback: position actual, velocity actual
            pos, vel = _words(data, "ii")
            return f"node {node} axis {int(fn == 0x380)} TPDO position {pos} inc velocity {vel} inc/s"
        if fn in (TPDO2, 0x480):  # an axis's state: statusword, torque actual, error code
            sw, torque, err = _words(data, "HhH")
            axis = int(fn == 0x480)
            return f"node {node} axis {axis} TPDO {_state_text(sw)} torque {torque} permille error {err:#06x}"
        if fn in (RPDO1, RPDO2):  # an axis's command: controlword and the target of its mode (by the length)
            axis = int(fn == RPDO2)
            cw = _words(data, "H")[0]
            head = f"node {node} axis {axis} RPDO controlword {cw:#06x}"
            if len(data) == 4:
                return f"{head} target torque {_words(data[2:], 'h')[0]} permille"
            if len(data) == 6:
                return f"{head} target velocity {_words(data[2:], 'i')[0]} inc/s"
            if len(data) == 8:
                vel, offset = _words(data[2:], "ih")
                return f"{head} target velocity {vel} inc/s torque offset {offset} permille"
            return f"{head} ({len(data)} bytes)"
        if fn in (0x580, 0x600):
            spec = data[0] >> 5
            names = _SDO_RESPONSE if fn == 0x580 else _SDO_REQUEST
            what = names.get(spec, f"specifier {spec}")
            side = "response" if fn == 0x580 else "request"
            if spec in ((0, 1) if fn == 0x580 else (0, 3)):  # segments carry data, no index
                return f"node {node} SDO {side} {what}"
            index, sub = _words(data[1:], "HB")
            return f"node {node} SDO {side} {what} {index:#06x}:{sub}"
    except (struct.error, IndexError):
        return f"COB-ID {can_id:#05x} (malformed)"
    return f"COB-ID {can_id:#05x}"
