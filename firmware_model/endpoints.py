"""The endpoints the emulated ODrive (firmware 0.6) serves over CAN Simple's parameter access (RxSdo 0x04 / TxSdo
0x05): a documented subset of the firmware's property tree, by the id and type a client finds in ODrive's
``flat_endpoints.json`` for its firmware release.

How a client uses them (ODrive's documentation, "CAN Protocol" > "Arbitrary parameter access", and its example
``can_parameter_access.py``/``can_simple_utils.py`` in ODriveResources): look the path up in ``flat_endpoints.json``
(``endpoints[path]['id']``, ``['type']``), send RxSdo ``struct.pack('<BHB' + fmt, opcode, endpoint_id, 0, value)``
with opcode 0 (read) or 1 (write), and for a read take TxSdo's value with ``struct.unpack_from('<BHB' + fmt,
msg.data)``, where ``fmt`` is the type's struct character (bool ``?``, uint8 ``B``, uint32 ``I``, float ``f``, ...).
The vendor's example writes and reads ``axis0.controller.config.vel_integrator_limit``; its other examples write
``axis0.controller.config.control_mode`` / ``input_mode`` and the CAN message rates, and read ``vbus_voltage``.

Sources of the ids (every id below is from the first; nothing is guessed):

- **[EP06]** a flat endpoint table for ODrive 0.6 (Pro / S1) in a third-party JS CAN library (the project's code
  search, file id 36399957291; the same ids as the vendor example's ``flat_endpoints.json``, e.g.
  ``vel_integrator_limit`` 387). Its types are coarse (``uint``, ``float``, ``boolean``), so the widths below are:
- **[API06]** ODrive's 0.6 API reference (docs.odriverobotics.com "API Reference"): floats are float32; the
  enums (AxisState, ControlMode, InputMode) are uint8 in ``flat_endpoints.json``; ``can.node_id`` and the message
  rates are uint32; error words are uint32. Assumption where the reference was not read for a given field: a
  uint is served as 4 bytes little-endian, so a client that unpacks a narrower type (``B``) reads the same value
  from the first byte.

Not served: ``serial_number`` (uint64: 8 bytes do not fit in the 4-byte value of one frame; discovery's Address
message carries it), the function endpoints (``save_configuration``, ``reboot``, ``clear_errors``: their ids are not
in [EP06]; the Reboot message 0x16 with its Action byte does the same over CAN Simple), and everything else in the
firmware's tree. A read or write of an unknown endpoint gets no answer (what the firmware does then is
UNCONFIRMED); a write to a read-only one is ignored.
"""

from __future__ import annotations

import struct
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

#: struct characters of flat_endpoints.json's types (ODrive's parameter-access example uses the same table).
FORMATS = {
    "bool": "?",
    "uint8": "B",
    "int8": "b",
    "uint16": "H",
    "int16": "h",
    "uint32": "I",
    "int32": "i",
    "float": "f",
}


@dataclass(frozen=True)
class Endpoint:
    """One endpoint: its path in the firmware's tree, id and type (flat_endpoints.json), and whether it is written."""

    path: str
    id: int
    type: str
    writable: bool

    @property
    def format(self) -> str:
        """The struct character of its type."""
        return FORMATS[self.type]

    def pack(self, value: Any) -> bytes:
        """The value as TxSdo carries it: 4 bytes, little-endian (a narrower type zero-padded)."""
        raw = struct.pack("<" + self.format, value)
        return raw + bytes(4 - len(raw))

    def unpack(self, raw: bytes) -> Any:
        """The value of an RxSdo write (``raw``: the bytes after the header, at least the type's size; a uint of
        fewer bytes than its width is zero-extended)."""
        size = struct.calcsize(self.format)
        if len(raw) < size:
            if self.type.startswith("uint") and raw:
                raw = raw + bytes(size - len(raw))
            else:
                raise ValueError(f"{self.path}: {len(raw)} bytes for a {self.type}")
        return struct.unpack_from("<" + self.format, raw)[0]


# (path, id [EP06], type [API06], writable)
_TABLE: tuple[tuple[str, int, str, bool], ...] = (
    ("vbus_voltage", 1, "float", False),
    ("ibus", 2, "float", False),
    ("fw_version_major", 10, "uint8", False),
    ("fw_version_minor", 11, "uint8", False),
    ("fw_version_revision", 12, "uint8", False),
    ("axis0.active_errors", 175, "uint32", False),
    ("axis0.disarm_reason", 176, "uint32", False),
    ("axis0.current_state", 180, "uint8", False),
    ("axis0.requested_state", 181, "uint8", True),
    ("axis0.pos_estimate", 182, "float", False),
    ("axis0.vel_estimate", 183, "float", False),
    ("axis0.config.startup_closed_loop_control", 189, "bool", True),
    ("axis0.config.watchdog_timeout", 200, "float", True),
    ("axis0.config.enable_watchdog", 201, "bool", True),
    ("axis0.config.can.node_id", 229, "uint32", True),
    ("axis0.config.can.heartbeat_msg_rate_ms", 231, "uint32", True),
    ("axis0.config.can.encoder_msg_rate_ms", 232, "uint32", True),
    ("axis0.config.can.torques_msg_rate_ms", 237, "uint32", True),
    ("axis0.config.motor.torque_constant", 259, "float", True),
    ("axis0.motor.foc.Iq_setpoint", 320, "float", False),
    ("axis0.motor.foc.Iq_measured", 326, "float", False),
    ("axis0.motor.fet_thermistor.temperature", 333, "float", False),
    ("axis0.motor.motor_thermistor.temperature", 334, "float", False),
    ("axis0.motor.torque_estimate", 350, "float", False),
    ("axis0.motor.mechanical_power", 351, "float", False),
    ("axis0.motor.electrical_power", 352, "float", False),
    ("axis0.controller.input_vel", 368, "float", True),
    ("axis0.controller.input_torque", 369, "float", True),
    ("axis0.controller.vel_setpoint", 371, "float", False),
    ("axis0.controller.vel_integrator_torque", 375, "float", False),
    ("axis0.controller.config.control_mode", 382, "uint8", True),
    ("axis0.controller.config.input_mode", 383, "uint8", True),
    ("axis0.controller.config.vel_gain", 385, "float", True),
    ("axis0.controller.config.vel_integrator_gain", 386, "float", True),
    ("axis0.controller.config.vel_integrator_limit", 387, "float", True),
    ("axis0.controller.config.vel_limit", 388, "float", True),
    ("axis0.controller.config.vel_limit_tolerance", 389, "float", True),
)

#: The served endpoints by id.
ENDPOINTS: dict[int, Endpoint] = {eid: Endpoint(path, eid, typ, rw) for path, eid, typ, rw in _TABLE}
#: The same by path.
BY_PATH: dict[str, Endpoint] = {e.path: e for e in ENDPOINTS.values()}


def _ms(period: float) -> int:
    return round(period * 1000.0)


def _rate(attr: str) -> Callable[[Any, Any], None]:
    def write(axis: Any, ms: Any) -> None:
        setattr(axis.cfg, attr, int(ms) / 1000.0)

    return write


def _set(attr: str) -> Callable[[Any, Any], None]:
    def write(axis: Any, value: Any) -> None:
        setattr(axis, attr, value)

    return write


#: How each endpoint reads from / writes to an :class:`~firmware_model.odrive_axis.ODriveAxis` (typed ``Any``: this
#: module does not import the axis). A read returns the endpoint's value; a write takes the decoded value.
READ: dict[str, Callable[[Any], Any]] = {
    "vbus_voltage": lambda a: a.bus_voltage,
    "ibus": lambda a: a.bus_current,
    "fw_version_major": lambda a: a.cfg.firmware[0],
    "fw_version_minor": lambda a: a.cfg.firmware[1],
    "fw_version_revision": lambda a: a.cfg.firmware[2],
    "axis0.active_errors": lambda a: a.error,
    "axis0.disarm_reason": lambda a: a.disarm_reason,
    "axis0.current_state": lambda a: int(a.state),
    "axis0.requested_state": lambda a: 0,  # the firmware resets it to UNDEFINED once handled
    "axis0.pos_estimate": lambda a: a.pos,
    "axis0.vel_estimate": lambda a: a.vel,
    "axis0.config.startup_closed_loop_control": lambda a: a.cfg.startup_closed_loop_control,
    "axis0.config.watchdog_timeout": lambda a: a.watchdog_setting,
    "axis0.config.enable_watchdog": lambda a: a.watchdog_enabled,
    "axis0.config.can.node_id": lambda a: a.node_id,
    "axis0.config.can.heartbeat_msg_rate_ms": lambda a: _ms(a.cfg.heartbeat_period),
    "axis0.config.can.encoder_msg_rate_ms": lambda a: _ms(a.cfg.encoder_period),
    "axis0.config.can.torques_msg_rate_ms": lambda a: _ms(a.cfg.torques_period),
    "axis0.config.motor.torque_constant": lambda a: a.cfg.torque_constant,
    "axis0.motor.foc.Iq_setpoint": lambda a: a.iq()[0],
    "axis0.motor.foc.Iq_measured": lambda a: a.iq()[1],
    "axis0.motor.fet_thermistor.temperature": lambda a: a.temperatures()[0],
    "axis0.motor.motor_thermistor.temperature": lambda a: a.temperatures()[1],
    "axis0.motor.torque_estimate": lambda a: a.torque,
    "axis0.motor.mechanical_power": lambda a: a.powers()[1],
    "axis0.motor.electrical_power": lambda a: a.powers()[0],
    "axis0.controller.input_vel": lambda a: a.input_vel,
    "axis0.controller.input_torque": lambda a: a.input_torque,
    "axis0.controller.vel_setpoint": lambda a: a.vel_setpoint,
    "axis0.controller.vel_integrator_torque": lambda a: a.vel_integrator_torque,
    "axis0.controller.config.control_mode": lambda a: a.control_mode if a.control_mode is not None else 0,
    "axis0.controller.config.input_mode": lambda a: a.input_mode if a.input_mode is not None else 0,
    "axis0.controller.config.vel_gain": lambda a: a.vel_gain,
    "axis0.controller.config.vel_integrator_gain": lambda a: a.vel_integrator_gain,
    "axis0.controller.config.vel_integrator_limit": lambda a: a.cfg.vel_integrator_limit,
    "axis0.controller.config.vel_limit": lambda a: a.vel_limit,
    "axis0.controller.config.vel_limit_tolerance": lambda a: a.cfg.vel_limit_tolerance,
}

WRITE: dict[str, Callable[[Any, Any], None]] = {
    "axis0.requested_state": lambda a, v: a.request_state(int(v)),
    "axis0.config.startup_closed_loop_control": lambda a, v: setattr(a.cfg, "startup_closed_loop_control", bool(v)),
    "axis0.config.watchdog_timeout": lambda a, v: a.configure_watchdog(timeout=float(v)),
    "axis0.config.enable_watchdog": lambda a, v: a.configure_watchdog(enabled=bool(v)),
    "axis0.config.can.node_id": lambda a, v: a.set_node_id(int(v)),
    "axis0.config.can.heartbeat_msg_rate_ms": _rate("heartbeat_period"),
    "axis0.config.can.encoder_msg_rate_ms": _rate("encoder_period"),
    "axis0.config.can.torques_msg_rate_ms": _rate("torques_period"),
    "axis0.config.motor.torque_constant": lambda a, v: setattr(a.cfg, "torque_constant", float(v)),
    "axis0.controller.input_vel": _set("input_vel"),
    "axis0.controller.input_torque": lambda a, v: a.set_input_torque(float(v)),
    "axis0.controller.config.control_mode": lambda a, v: a.set_controller_mode(int(v), a.input_mode),
    "axis0.controller.config.input_mode": lambda a, v: a.set_controller_mode(a.control_mode, int(v)),
    "axis0.controller.config.vel_gain": _set("vel_gain"),
    "axis0.controller.config.vel_integrator_gain": _set("vel_integrator_gain"),
    "axis0.controller.config.vel_integrator_limit": lambda a, v: setattr(a.cfg, "vel_integrator_limit", float(v)),
    "axis0.controller.config.vel_limit": _set("vel_limit"),
    "axis0.controller.config.vel_limit_tolerance": lambda a, v: setattr(a.cfg, "vel_limit_tolerance", float(v)),
}

assert set(READ) == set(BY_PATH) and set(WRITE) == {e.path for e in ENDPOINTS.values() if e.writable}
