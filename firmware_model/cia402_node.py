"""An emulated CiA 402 drive on CANopen: canopen's LocalNode (the object dictionary from the EDS, its SDO server and
NMT slave) around a :class:`~firmware_model.cia402_device.Cia402Device` (issue 29 item 4).

What it does on the bus (CiA 301 and 402):

- **NMT**: the LocalNode's slave; boot-up message and PRE-OPERATIONAL at :meth:`Cia402Node.boot`; PDOs only in
  OPERATIONAL;
- **axes**: one, or two (``axes=2``: a dual-axis drive, one node for both wheels; the second axis's objects at the
  CiA 402 multi-axis offset +0x800, 0x6840 its controlword, 0x6871 its target torque...), each a
  :class:`~firmware_model.cia402_device.Cia402Device` (:attr:`Cia402Node.devices`; :attr:`Cia402Node.device` is
  the first);
- **SDO**: the LocalNode's server; a write of 0x6040 (controlword), 0x6060 (mode), 0x6071 / 0x60FF (targets),
  0x60B2 (torque offset), 0x605A (quick stop option) reaches the device at once; a read of 0x6041, 0x6061, 0x6064,
  0x606C, 0x6077, 0x603F reads the device's current value (each at +0x800 for the second axis);
- **PDOs on SYNC** (transmission type 1, the EDS's default): an RPDO received between two SYNCs takes effect at the
  next SYNC (the synchronous window); at each SYNC the TPDOs go out with the device's state after it. The mappings
  are read from 0x1600-0x1601 and 0x1A00-0x1A03 at each NMT start, so a master that remaps them over SDO is obeyed;
- **EMCY** on a fault (:meth:`Cia402Node.fault`): error code, error register 0x1001, five zero bytes;
- **heartbeat**: the LocalNode's producer at 0x1017 ms (canopen's periodic task on a real-time bus); on a lockstep
  bus the harness calls :meth:`Cia402Node.heartbeat` on its own clock instead;
- **heartbeat consumer** (0x1016 sub 1: node id << 16 | time [ms]): :meth:`Cia402Node.check_master` faults the
  axis with EMCY 0x8130 (life guard / heartbeat error) when the master's heartbeat is older than that.
"""

from __future__ import annotations

import struct
from pathlib import Path
from typing import Any

import canopen

from firmware_model.cia402_device import Cia402Device
from wmr_rt.drive.cia402 import (
    CONTROLWORD,
    ERROR_CODE,
    MODES_DISPLAY,
    MODES_OF_OPERATION,
    POSITION_ACTUAL,
    QUICK_STOP_OPTION,
    STATUSWORD,
    SYNC,
    TARGET_TORQUE,
    TARGET_VELOCITY,
    TORQUE_ACTUAL,
    TORQUE_OFFSET,
    VELOCITY_ACTUAL,
    Mapped,
    PdoLayout,
)

#: The emulated drive's EDS (firmware_model/data/wmr_rt_cia402.eds).
EDS = Path(__file__).with_name("data") / "wmr_rt_cia402.eds"
#: EMCY error code of a heartbeat (life guard) failure (CiA 301).
EMCY_HEARTBEAT = 0x8130
_TYPES = {0x2: "int8", 0x3: "int16", 0x4: "int32", 0x5: "uint8", 0x6: "uint16", 0x7: "uint32"}
#: The CiA 402 multi-axis offset: axis n's objects at 0x6000 + n * 0x800.
AXIS_OFFSET = 0x800


def axis_of(index: int) -> tuple[int, int]:
    """(axis, the first axis's index) of a device profile object (0x6000-0x6FFF); (0, index) for the others."""
    if 0x6000 <= index < 0x7000:
        axis = (index - 0x6000) // AXIS_OFFSET
        return axis, index - axis * AXIS_OFFSET
    return 0, index


class Cia402Node:
    """One CiA 402 drive (one or two axes) on a canopen :class:`canopen.Network` (connected to any python-can bus)."""

    def __init__(self, network: canopen.Network, node_id: int, eds: str | Path = EDS, axes: int = 1) -> None:
        if axes not in (1, 2):
            raise ValueError(f"a CiA 402 node of one or two axes, got {axes!r}")
        self.network = network
        self.node = canopen.LocalNode(node_id, str(eds))
        network.add_node(self.node)
        self.id = node_id
        od: Any = self.node.object_dictionary  # its entries are a union of variable, array and record
        self.devices = [
            Cia402Device(quick_stop_option=int(od[QUICK_STOP_OPTION + n * AXIS_OFFSET].default)) for n in range(axes)
        ]
        for n, dev in enumerate(self.devices):
            dev.mode = int(od[MODES_OF_OPERATION + n * AXIS_OFFSET].default)
        self.device = self.devices[0]
        # per axis: position actual 0x6064 [increments], velocity actual 0x606C [increments/s], torque actual 0x6077
        # [per mille of rated]; the first axis's also as position, velocity, torque_actual
        self.actual = [[0, 0, 0] for _ in range(axes)]
        self.rpdos: list[tuple[int, PdoLayout, list[Mapped]]] = []  # (COB-ID, layout, entries)
        self.tpdos: list[tuple[int, PdoLayout, list[Mapped]]] = []
        self._pending: dict[int, tuple[int | float, ...]] = {}  # RPDO COB-ID -> values, applied at SYNC
        self.master_heartbeat_at: float | None = None
        self.emcy_sent: list[int] = []
        self._master_cob: int | None = None
        self.node.add_write_callback(self._on_write)
        self.node.add_read_callback(self._on_read)
        network.subscribe(SYNC, self._on_sync)
        network.subscribe(0, self._on_nmt)  # after the LocalNode's own NMT slave (subscribed by add_node)

    # --- NMT ----------------------------------------------------------------------------------------------

    def boot(self) -> None:
        """Power-on: boot-up message, then PRE-OPERATIONAL (the LocalNode's NMT slave, CiA 301)."""
        self.node.nmt.state = "INITIALISING"
        self.node.nmt.state = "PRE-OPERATIONAL"

    @property
    def position(self) -> int:
        return self.actual[0][0]

    @position.setter
    def position(self, value: int) -> None:
        self.actual[0][0] = value

    @property
    def velocity(self) -> int:
        return self.actual[0][1]

    @velocity.setter
    def velocity(self, value: int) -> None:
        self.actual[0][1] = value

    @property
    def torque_actual(self) -> int:
        return self.actual[0][2]

    @torque_actual.setter
    def torque_actual(self, value: int) -> None:
        self.actual[0][2] = value

    @property
    def operational(self) -> bool:
        return bool(self.node.nmt.state == "OPERATIONAL")

    # --- the object dictionary ------------------------------------------------------------------------------

    def _on_write(self, index: int, subindex: int, od: Any, data: bytes) -> None:
        value = od.decode_raw(data)
        axis, index = axis_of(index)
        if axis >= len(self.devices):
            return
        dev = self.devices[axis]
        if index == CONTROLWORD:
            dev.write_controlword(int(value))
        elif index == MODES_OF_OPERATION:
            dev.mode = int(value)
        elif index == TARGET_TORQUE:
            dev.target_torque = int(value)
        elif index == TARGET_VELOCITY:
            dev.target_velocity = int(value)
        elif index == TORQUE_OFFSET:
            dev.torque_offset = int(value)
        elif index == QUICK_STOP_OPTION:
            dev.quick_stop_option = int(value)

    def _on_read(self, index: int, subindex: int, od: Any) -> int | None:
        axis, index = axis_of(index)
        if axis >= len(self.devices):
            return None
        dev = self.devices[axis]
        pos, vel, torque = self.actual[axis]
        values = {
            STATUSWORD: dev.statusword,
            MODES_DISPLAY: dev.mode,
            POSITION_ACTUAL: pos,
            VELOCITY_ACTUAL: vel,
            TORQUE_ACTUAL: torque,
            ERROR_CODE: dev.error_code,
            CONTROLWORD: dev.controlword,
            MODES_OF_OPERATION: dev.mode,
        }
        return values.get(index)

    def _u32(self, index: int, subindex: int) -> int:
        return int(struct.unpack("<I", self.node.get_data(index, subindex))[0])

    def _layouts(self, comm: int, mapping: int) -> list[tuple[int, PdoLayout, list[Mapped]]]:
        """The PDOs as the object dictionary maps them now (COB-ID bit 31 set: the PDO is off)."""
        out = []
        od: Any = self.node.object_dictionary
        for n in range(4):
            if comm + n not in od:
                continue
            cob = self._u32(comm + n, 1)
            if cob & 0x80000000:
                continue
            count = self.node.get_data(mapping + n, 0)[0]
            entries = []
            for sub in range(1, count + 1):
                word = self._u32(mapping + n, sub)
                index, sub_i = word >> 16, (word >> 8) & 0xFF
                entry: Any = self.node.object_dictionary[index]
                var = entry if sub_i == 0 and not hasattr(entry, "subindices") else entry[sub_i]
                entries.append(Mapped(index, sub_i, _TYPES[int(var.data_type)]))
            out.append((cob & 0x7FF, PdoLayout(entries), entries))
        return out

    def _on_nmt(self, can_id: int, data: bytes | bytearray, timestamp: float) -> None:
        """After the LocalNode's NMT slave took the command: a start (1) loads the PDO mappings as they are now (a
        master may have remapped them over SDO); a reset (129, 130) boots the node again into PRE-OPERATIONAL, as a
        real node does (canopen's slave stays in INITIALISING)."""
        if len(data) < 2 or data[1] not in (0, self.id):
            return
        if data[0] == 1 and self.operational:
            self._load_pdos()
        elif data[0] in (129, 130):
            for cob, _, _ in self.rpdos:
                self.network.unsubscribe(cob, self._on_rpdo)
            self.rpdos, self.tpdos = [], []
            self._pending.clear()
            self.boot()

    def start(self) -> None:
        """NMT start from the node's side (as a master's NMT "start" does): OPERATIONAL with the PDOs loaded."""
        self.node.nmt.state = "OPERATIONAL"
        self._load_pdos()

    def _load_pdos(self) -> None:
        """Entering OPERATIONAL: the PDO mappings read from the dictionary, the RPDOs and the master's heartbeat
        (0x1016 sub 1) subscribed."""
        for cob, _, _ in self.rpdos:
            self.network.unsubscribe(cob, self._on_rpdo)
        if self._master_cob is not None:
            self.network.unsubscribe(self._master_cob, self._on_master)
            self._master_cob = None
        self.rpdos = self._layouts(0x1400, 0x1600)
        self.tpdos = self._layouts(0x1800, 0x1A00)
        for cob, _, _ in self.rpdos:
            self.network.subscribe(cob, self._on_rpdo)
        master = (self._u32(0x1016, 1) >> 16) & 0x7F
        if master:
            self._master_cob = 0x700 + master
            self.network.subscribe(self._master_cob, self._on_master)

    def _on_master(self, can_id: int, data: bytes | bytearray, timestamp: float) -> None:
        self.on_master_heartbeat(timestamp)

    # --- the cyclic exchange ----------------------------------------------------------------------------------

    def _on_rpdo(self, can_id: int, data: bytes | bytearray, timestamp: float) -> None:
        if not self.operational:
            return
        for cob, layout, _ in self.rpdos:
            if cob == can_id and len(data) >= layout.size:
                self._pending[cob] = layout.unpack(data)

    def _on_sync(self, can_id: int, data: bytes | bytearray, timestamp: float) -> None:
        if not self.operational:
            return
        for cob, _, entries in self.rpdos:  # the synchronous window's RPDOs take effect now
            received = self._pending.pop(cob, None)
            if received is None:
                continue
            for e, v in zip(entries, received, strict=True):
                self._apply(e.index, int(v))
        for cob, layout, entries in self.tpdos:
            values = [self._on_read(e.index, e.subindex, None) or 0 for e in entries]
            self.network.send_message(cob, bytes(layout.pack_into(*values)))

    def _apply(self, index: int, value: int) -> None:
        axis, index = axis_of(index)
        if axis >= len(self.devices):
            return
        dev = self.devices[axis]
        if index == CONTROLWORD:
            dev.write_controlword(value)
        elif index == TARGET_TORQUE:
            dev.target_torque = value
        elif index == TARGET_VELOCITY:
            dev.target_velocity = value
        elif index == TORQUE_OFFSET:
            dev.torque_offset = value
        elif index == MODES_OF_OPERATION:
            dev.mode = value

    # --- faults, heartbeat ----------------------------------------------------------------------------------

    def fault(self, error_code: int, stuck: bool = False, axis: int | None = None) -> None:
        """A fault in the drive: the device's transition 13 (``axis``'s, or every axis's: None), and EMCY (code,
        error register, five zero bytes)."""
        for n, dev in enumerate(self.devices):
            if axis is None or n == axis:
                dev.fault(error_code, stuck)
        register = 0x01 | (0x10 if error_code >> 12 == 0x8 else 0)  # generic; communication for 0x8xxx
        self.network.send_message(0x80 + self.id, struct.pack("<HB5x", error_code, register))
        self.emcy_sent.append(error_code)

    def heartbeat(self) -> None:
        """One heartbeat (0x700 + id, the NMT state's code), for a harness that keeps the time itself."""
        codes = {"INITIALISING": 0, "STOPPED": 4, "OPERATIONAL": 5, "PRE-OPERATIONAL": 127}
        self.network.send_message(0x700 + self.id, bytes([codes.get(self.node.nmt.state, 127)]))

    def on_master_heartbeat(self, timestamp: float) -> None:
        """The master's heartbeat arrived at ``timestamp`` [s]."""
        self.master_heartbeat_at = timestamp

    def check_master(self, now: float) -> bool:
        """The heartbeat consumer (0x1016 sub 1): False, and the axis faulted with EMCY 0x8130, when the master's
        heartbeat is older than its consumer time (0: not monitored)."""
        word = self._u32(0x1016, 1)
        limit = (word & 0xFFFF) / 1000.0
        if limit <= 0.0 or self.master_heartbeat_at is None:
            return True
        if now - self.master_heartbeat_at > limit:
            if any(d.state.name not in ("FAULT", "FAULT_REACTION_ACTIVE") for d in self.devices):
                self.fault(EMCY_HEARTBEAT)
            return False
        return True
