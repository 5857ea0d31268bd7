"""CiA 402: the robot's words and PDOs (wmr_rt.drive.cia402) and the emulated drive's state machine
(firmware_model.cia402_device), checked against the canopen package's own CiA 402 tables (issue 29)."""

from __future__ import annotations

import struct

import pytest
from canopen.profiles.p402 import State402

from firmware_model.cia402_device import Cia402Device
from wmr_rt.drive.cia402 import (
    CONTROLWORD,
    TARGET_TORQUE,
    Command,
    Mapped,
    PdoLayout,
    State,
    Units,
    decode_state,
    enable_step,
)

#: canopen's state names to ours.
NAMES = {s.name.replace("_", " "): s for s in State if s is not State.UNKNOWN}


def test_statusword_patterns_are_canopens() -> None:
    assert set(State402.SW_MASK) == set(NAMES)
    for name, (mask, value) in State402.SW_MASK.items():
        assert decode_state(value) is NAMES[name], name
        assert decode_state(value | (~mask & 0xFF90)) is NAMES[name], name  # whatever the other bits say
    # Literal statuswords as drives send them (bit 9 remote, bit 4 voltage enabled): 0x0250 switch on disabled,
    # 0x0231 ready to switch on, 0x0233 switched on, 0x0237 operation enabled, 0x0217 quick stop, 0x0218 fault.
    assert [decode_state(w) for w in (0x0250, 0x0231, 0x0233, 0x0237, 0x0217, 0x0218)] == [
        State.SWITCH_ON_DISABLED,
        State.READY_TO_SWITCH_ON,
        State.SWITCHED_ON,
        State.OPERATION_ENABLED,
        State.QUICK_STOP_ACTIVE,
        State.FAULT,
    ]


def st(d: Cia402Device) -> State:
    """The device's state (a call, so that mypy does not narrow it across the transitions a test makes)."""
    return d.state


def drive_to(state: State, option: int = 2) -> Cia402Device:
    """A device brought to ``state`` by the standard's path."""
    d = Cia402Device(quick_stop_option=option)
    path = {
        State.SWITCH_ON_DISABLED: [],
        State.READY_TO_SWITCH_ON: [0x06],
        State.SWITCHED_ON: [0x06, 0x07],
        State.OPERATION_ENABLED: [0x06, 0x07, 0x0F],
        State.QUICK_STOP_ACTIVE: [0x06, 0x07, 0x0F, 0x02],
    }
    if state is State.FAULT:
        d.fault(0x2310)
        d.step()
    else:
        for cw in path[state]:
            d.write_controlword(cw)
    assert st(d) is state and decode_state(d.statusword) is state
    return d


def test_every_commanded_transition_of_canopens_table() -> None:
    automatic = {("START", "NOT READY TO SWITCH ON"), ("NOT READY TO SWITCH ON", "SWITCH ON DISABLED"),
                 ("FAULT REACTION ACTIVE", "FAULT")}  # fmt: skip
    checked = 0
    for (frm, to), cw in State402.TRANSITIONTABLE.items():
        if (frm, to) in automatic:
            continue
        # 16 (quick stop -> operation enabled) exists only with a quick stop option 5-7
        d = drive_to(NAMES[frm], option=6 if (frm, to) == ("QUICK STOP ACTIVE", "OPERATION ENABLED") else 2)
        d.write_controlword(cw)
        assert decode_state(d.statusword) is NAMES[to], (frm, to, hex(cw))
        checked += 1
    assert checked == len(State402.TRANSITIONTABLE) - 3


def test_the_automatic_transitions() -> None:
    d = Cia402Device()
    assert st(d) is State.SWITCH_ON_DISABLED  # 0 and 1 at power-on
    d = drive_to(State.OPERATION_ENABLED)
    d.fault(0x4310)
    assert st(d) is State.FAULT_REACTION_ACTIVE and decode_state(d.statusword) is State.FAULT_REACTION_ACTIVE
    d.step()
    assert st(d) is State.FAULT and d.error_code == 0x4310
    assert [n for _, _, n in d.transitions] == [2, 3, 4, 13, 14]


def test_fault_reset_is_the_rising_edge_and_a_stuck_fault_stays() -> None:
    d = drive_to(State.FAULT)
    d.write_controlword(0x80)
    assert st(d) is State.SWITCH_ON_DISABLED and d.error_code == 0
    d = drive_to(State.OPERATION_ENABLED)
    d.write_controlword(0x8F)  # bit 7 held high while the fault comes: no edge afterwards
    d.fault(0x2310)
    d.step()
    d.write_controlword(0x80)
    assert st(d) is State.FAULT
    d.write_controlword(0x00)
    d.write_controlword(0x80)
    assert st(d) is State.SWITCH_ON_DISABLED
    d = drive_to(State.OPERATION_ENABLED)
    d.fault(0x3210, stuck=True)
    d.step()
    d.write_controlword(0x00)
    d.write_controlword(0x80)
    assert st(d) is State.FAULT
    d.clear_hardware_fault()
    d.write_controlword(0x00)
    d.write_controlword(0x80)
    assert st(d) is State.SWITCH_ON_DISABLED


def test_quick_stop_ends_by_its_option_code() -> None:
    d = drive_to(State.QUICK_STOP_ACTIVE)  # option 2: slow down, then switch on disabled
    assert d.braking
    d.step(speed_abs=1.0)
    assert st(d) is State.QUICK_STOP_ACTIVE
    d.step(speed_abs=0.0)
    assert st(d) is State.SWITCH_ON_DISABLED and d.transitions[-1][2] == 12
    d = drive_to(State.QUICK_STOP_ACTIVE, option=6)  # option 6: slow down and stay
    d.step(speed_abs=0.0)
    assert st(d) is State.QUICK_STOP_ACTIVE and d.statusword & 0x0400  # target reached: stopped
    d.write_controlword(0x0F)
    assert st(d) is State.OPERATION_ENABLED and d.transitions[-1][2] == 16
    with pytest.raises(ValueError, match="0x605A"):
        Cia402Device(quick_stop_option=4)


def test_enable_step_brings_every_state_to_operation_enabled() -> None:
    for start in (State.SWITCH_ON_DISABLED, State.READY_TO_SWITCH_ON, State.SWITCHED_ON, State.QUICK_STOP_ACTIVE,
                  State.FAULT):  # fmt: skip
        d = drive_to(start)
        last = d.controlword
        for _ in range(6):
            if st(d) is State.OPERATION_ENABLED:
                break
            last = enable_step(d.statusword, last)
            d.write_controlword(last)
        assert st(d) is State.OPERATION_ENABLED, start
    assert enable_step(0x0218, 0x80) == Command.DISABLE_VOLTAGE  # fault with bit 7 still high: drop it first
    assert enable_step(0x0218, 0x00) == Command.FAULT_RESET


def test_pdo_layouts_pack_and_unpack_the_mapped_objects() -> None:
    rpdo = PdoLayout([Mapped(CONTROLWORD, 0, "uint16"), Mapped(TARGET_TORQUE, 0, "int16")])
    buf = rpdo.pack_into(0x0F, -250)
    assert bytes(buf) == b"\x0f\x00\x06\xff" and buf is rpdo.buf  # -250 = 0xFF06, little-endian
    # A dual-axis drive's TPDO: statusword, and each wheel's torque actual (sub-indices 1 and 2 of 0x6077).
    tpdo = PdoLayout([Mapped(0x6041, 0, "uint16"), Mapped(0x6077, 1, "int16"), Mapped(0x6077, 2, "int16"),
                      Mapped(0x6064, 0, "int16")])  # fmt: skip
    assert tpdo.size == 8 and tpdo.position(0x6077, 2) == 2
    assert tpdo.unpack(b"\x37\x02\xe8\x03\x18\xfc\x00\x00") == (0x0237, 1000, -1000, 0)
    with pytest.raises(ValueError, match="not mapped"):
        tpdo.position(0x60FF)
    with pytest.raises(ValueError, match="at most 8 bytes"):
        PdoLayout([Mapped(0x6064, 0, "int32")] * 3)
    with pytest.raises(ValueError, match="unknown PDO type"):
        Mapped(0x6064, 0, "int64")
    with pytest.raises(struct.error):
        rpdo.unpack(b"\x0f")


def test_units_per_mille_of_rated_torque() -> None:
    u = Units(rated_torque=3.0, increments_per_turn=4096.0)
    assert u.torque_permille(1.5) == 500 and u.torque_permille(-0.003) == -1
    assert u.torque_permille(1e6) == 32767 and u.torque_permille(float("nan")) == 0
    assert u.torque_from_permille(-500) == -1.5
    assert u.velocity_units(2.5) == 10240 and u.turns(10240) == 2.5


def test_a_frame_in_words_by_its_cob_id() -> None:
    # wmr-rt log frames of a CiA 402 robot: each of the family's frames named and its fields read from the bytes.
    from wmr_rt.drive.cia402 import describe_frame

    cases = [
        (0x000, bytes([0x01, 0]), "NMT start (node all)"),
        (0x000, bytes([0x81, 5]), "NMT reset node (node 5)"),
        (0x080, b"", "SYNC"),
        (0x085, struct.pack("<HB5x", 0x8130, 0x11), "node 5 EMCY 0x8130 register 0x11"),
        (0x705, bytes([0x05]), "node 5 heartbeat OPERATIONAL"),
        (0x77F, bytes([0x7F]), "node 127 heartbeat PRE-OPERATIONAL"),
        (0x185, struct.pack("<ii", 196608, -32768), "node 5 axis 0 TPDO position 196608 inc velocity -32768 inc/s"),
        (0x385, struct.pack("<ii", 1, 2), "node 5 axis 1 TPDO position 1 inc velocity 2 inc/s"),
        (
            0x285,
            struct.pack("<HhH", 0x0237, -250, 0x2310),
            "node 5 axis 0 TPDO OPERATION_ENABLED (0x0237) torque -250 permille error 0x2310",
        ),
        (0x205, struct.pack("<Hh", 0x0F, 125), "node 5 axis 0 RPDO controlword 0x000f target torque 125 permille"),
        (0x305, struct.pack("<Hi", 0x02, -7), "node 5 axis 1 RPDO controlword 0x0002 target velocity -7 inc/s"),
        (
            0x205,
            struct.pack("<Hih", 0x0F, 4096, -30),
            "node 5 axis 0 RPDO controlword 0x000f target velocity 4096 inc/s torque offset -30 permille",
        ),
        (0x605, bytes([0x2B, 0x40, 0x60, 0, 0x06, 0, 0, 0]), "node 5 SDO request download 0x6040:0"),
        (0x585, bytes([0x43, 0x76, 0x60, 0, 0, 0, 0, 0]), "node 5 SDO response upload 0x6076:0"),
        (0x585, bytes([0x00] * 8), "node 5 SDO response upload segment"),
        (0x285, b"\x37", "COB-ID 0x285 (malformed)"),
        (0x7E5, b"\x00", "COB-ID 0x7e5"),  # LSS, not a heartbeat (those are 0x701-0x77F)
        (0x765, b"\x00", "node 101 heartbeat BOOT-UP"),
    ]
    for can_id, data, text in cases:
        assert describe_frame(can_id, data) == text, (hex(can_id), data)
