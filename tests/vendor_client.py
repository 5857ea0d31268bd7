"""A CAN Simple client written from ODrive's documented exchanges (docs.odriverobotics.com "CAN Protocol" and the
vendor's python-can examples: ``can_simple.py``, ``can_watchdog.py``, ``can_enumerate.py``, the parameter-access
example), for the vendor-exchange tests. It packs its frames itself with ``struct``, as those examples do, and
uses none of the project's codecs, so the tests check the emulator against the documented bytes, not against the
project's own reading of them.

``pump`` is called after every send and before every wait: over a simulated-time rig (tests/test_vendor_exchanges.py)
it delivers the frames and moves the emulator's clock; against a free-running emulator (another process) it does
nothing.
"""

from __future__ import annotations

import struct
from collections.abc import Callable
from typing import Any

BROADCAST = 0x3F
GET_VERSION, HEARTBEAT, RX_SDO, TX_SDO, ADDRESS, SET_AXIS_STATE = 0x00, 0x01, 0x04, 0x05, 0x06, 0x07
GET_ENCODER_ESTIMATES, SET_INPUT_VEL, SET_INPUT_TORQUE = 0x09, 0x0D, 0x0E
GET_IQ, GET_TEMPERATURE, REBOOT, GET_BUS_VOLTAGE_CURRENT, GET_POWERS = 0x14, 0x15, 0x16, 0x17, 0x1D
OPCODE_READ, OPCODE_WRITE = 0x00, 0x01
CLOSED_LOOP_CONTROL, IDLE = 8, 1
# flat_endpoints.json ids (0.6) of the endpoints the vendor's examples use (see firmware_model/endpoints.py).
VBUS_VOLTAGE = (1, "f")
VEL_INTEGRATOR_LIMIT = (387, "f")
CONTROL_MODE = (382, "B")
ENABLE_WATCHDOG = (201, "?")
WATCHDOG_TIMEOUT = (200, "f")
NODE_ID = (229, "I")


class VendorClient:
    """The host side of the vendor's examples on one python-can bus."""

    def __init__(self, bus: Any, pump: Callable[[float], None] = lambda dt: None, timeout: float = 10.0) -> None:
        self.bus = bus
        self.pump = pump
        self.timeout = timeout  # [s] of waiting for an answer that must come (a generous bound, not a measurement)

    def flush(self) -> None:
        while self.bus.recv(timeout=0) is not None:
            pass

    def send(self, node_id: int, cmd: int, data: bytes = b"", remote: bool = False) -> None:
        import can

        msg = can.Message(arbitration_id=(node_id << 5) | cmd, data=data, is_extended_id=False, is_remote_frame=remote)
        self.bus.send(msg)
        self.pump(0.0)

    def await_msg(self, node_id: int | None, cmd: int, step: float = 0.01) -> Any:
        """The next frame with this command id (from this node, or from any with ``node_id`` None)."""
        waited = 0.0
        while waited <= self.timeout:
            msg = self.bus.recv(timeout=0.05)
            if msg is None:
                self.pump(step)
                waited += max(step, 0.05)
                continue
            if msg.arbitration_id & 0x1F == cmd and (node_id is None or msg.arbitration_id >> 5 == node_id):
                return msg
        raise AssertionError(f"no answer {cmd:#04x} from node {node_id}")

    def pending(self) -> list[Any]:
        """The frames already received (none waited for)."""
        out = []
        msg = self.bus.recv(timeout=0)
        while msg is not None:
            out.append(msg)
            msg = self.bus.recv(timeout=0)
        return out

    # --- the documented exchanges ---------------------------------------------------------------------------

    def discover(self, rounds: int = 1) -> dict[int, int]:
        """can_enumerate.py: an Address RTR to the broadcast node; every ODrive answers node id + 48-bit serial."""
        found: dict[int, int] = {}
        self.flush()
        for _ in range(rounds):
            self.send(BROADCAST, ADDRESS, remote=True)
        self.pump(0.0)
        for msg in self.pending():
            if msg.arbitration_id & 0x1F == ADDRESS:
                found[int.from_bytes(bytes(msg.data[1:7]), "little")] = msg.data[0]
        return found

    def set_address(self, serial_number: int, node_id: int) -> None:
        """can_enumerate.py: node id + serial number to the broadcast node."""
        self.send(BROADCAST, ADDRESS, bytes([node_id]) + serial_number.to_bytes(6, byteorder="little"))

    def version(self, node_id: int) -> tuple[int, ...]:
        self.flush()
        self.send(node_id, GET_VERSION, b"")
        return struct.unpack("<BBBBBBBB", bytes(self.await_msg(node_id, GET_VERSION).data))

    def write(self, node_id: int, endpoint: tuple[int, str], value: Any) -> None:
        eid, fmt = endpoint
        self.send(node_id, RX_SDO, struct.pack("<BHB" + fmt, OPCODE_WRITE, eid, 0, value))

    def read(self, node_id: int, endpoint: tuple[int, str]) -> Any:
        eid, fmt = endpoint
        self.flush()
        self.send(node_id, RX_SDO, struct.pack("<BHB", OPCODE_READ, eid, 0))
        msg = self.await_msg(node_id, TX_SDO)
        _, got, _, value = struct.unpack_from("<BHB" + fmt, bytes(msg.data))
        assert got == eid, (got, eid)
        return value

    def request(self, node_id: int, cmd: int) -> bytes:
        """A Get_* message by RTR (the documented way to request one)."""
        self.flush()
        self.send(node_id, cmd, remote=True)
        return bytes(self.await_msg(node_id, cmd).data)

    def set_state(self, node_id: int, state: int) -> None:
        self.send(node_id, SET_AXIS_STATE, struct.pack("<I", state))

    def await_state(self, node_id: int, state: int) -> tuple[int, int, int]:
        """can_simple.py: heartbeats until the axis reports ``state``; (error, state, procedure result)."""
        waited = 0
        while True:
            msg = self.await_msg(node_id, HEARTBEAT)
            error, got, result, _ = struct.unpack("<IBBB", bytes(msg.data[:7]))
            if got == state or waited > 50:
                return error, got, result
            waited += 1

    def set_velocity(self, node_id: int, vel: float, torque_ff: float = 0.0) -> None:
        self.send(node_id, SET_INPUT_VEL, struct.pack("<ff", vel, torque_ff))

    def encoder(self, node_id: int) -> tuple[float, float]:
        self.flush()
        msg = self.await_msg(node_id, GET_ENCODER_ESTIMATES)
        pos, vel = struct.unpack("<ff", bytes(msg.data))
        return pos, vel
