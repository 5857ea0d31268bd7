"""The emulated CiA 402 drive on CANopen (firmware_model.cia402_node) driven by independent code: the canopen
package's own BaseNode402 master over a python-can virtual bus (issue 29 item 5)."""

from __future__ import annotations

import time
from collections.abc import Iterator
from itertools import count
from typing import Any

import canopen
import pytest
from canopen.profiles.p402 import BaseNode402

from firmware_model.cia402_node import EDS, EMCY_HEARTBEAT, Cia402Node
from wmr_rt.drive.cia402 import Mode, State

_channels = count()


class PatientNode402(BaseNode402):
    """canopen's master with its timeouts raised for a loaded machine (its defaults are 0.2-0.8 s)."""

    TIMEOUT_RESET_FAULT = 0.3  # a dead wait in canopen 2.4.1 (its FIXME: the edge comes after it), kept short
    TIMEOUT_SWITCH_STATE_FINAL = 20.0
    TIMEOUT_SWITCH_STATE_SINGLE = 10.0
    TIMEOUT_CHECK_TPDO = 5.0


@pytest.fixture
def pair() -> Iterator[tuple[PatientNode402, Cia402Node, canopen.Network]]:
    """Master and emulated drive (node 5) on one virtual channel; the drive booted, the master set up for 402."""
    ch = f"cia402-{next(_channels)}-{time.monotonic_ns()}"
    mnet = canopen.Network()
    mnet.connect(interface="virtual", channel=ch)
    snet = canopen.Network()
    snet.connect(interface="virtual", channel=ch)
    try:
        master = PatientNode402(5, str(EDS))
        mnet.add_node(master)
        drive = Cia402Node(snet, 5)
        drive.boot()
        master.nmt.wait_for_heartbeat(10.0)
        assert master.nmt.state == "PRE-OPERATIONAL"
        master.setup_402_state_machine()
        master.nmt.state = "OPERATIONAL"
        deadline = time.monotonic() + 10.0
        while not drive.operational and time.monotonic() < deadline:
            time.sleep(0.005)
        assert drive.operational and [c for c, _, _ in drive.rpdos] == [0x205, 0x305]
        mnet.sync.start(0.01)
        master.rpdo[1].start(0.01)
        # The master's statusword is its last TPDO's (0 until one came): wait for two, so the drive's is in hand.
        assert master.tpdo[1].wait_for_reception(10.0) and master.tpdo[1].wait_for_reception(10.0)
        yield master, drive, mnet
    finally:
        mnet.sync.stop()
        mnet.disconnect()
        snet.disconnect()


def test_canopens_master_brings_the_drive_to_operation_enabled_by_the_standard_path(
    pair: tuple[PatientNode402, Cia402Node, canopen.Network],
) -> None:
    master, drive, _ = pair
    assert master.state == "SWITCH ON DISABLED"
    master.state = "OPERATION ENABLED"
    assert master.state == "OPERATION ENABLED" and drive.device.state is State.OPERATION_ENABLED
    assert [n for _, _, n in drive.device.transitions] == [2, 3, 4]
    # The TPDO on SYNC carries the statusword as the drive has it: 0x0237 (operation enabled, voltage, remote).
    assert master.tpdo_values[0x6041] & 0x6F == 0x27


def test_quick_stop_and_a_fault_reach_the_master(pair: tuple[PatientNode402, Cia402Node, canopen.Network]) -> None:
    master, drive, _ = pair
    master.state = "OPERATION ENABLED"
    master.state = "QUICK STOP ACTIVE"  # transition 11
    assert drive.device.state is State.QUICK_STOP_ACTIVE and drive.device.braking
    drive.device.step(speed_abs=0.0)  # at rest: option 2 ends in SWITCH ON DISABLED (12)
    master.check_statusword()
    master.check_statusword()
    assert master.state == "SWITCH ON DISABLED"
    master.state = "OPERATION ENABLED"
    drive.fault(0x2310)  # over-current: EMCY, then FAULT at the next cycle
    drive.device.step()
    deadline = time.monotonic() + 10.0
    while not master.emcy.active and time.monotonic() < deadline:
        time.sleep(0.005)
    assert [e.code for e in master.emcy.active] == [0x2310]
    master.check_statusword()
    master.check_statusword()
    assert master.is_faulted()
    master.reset_from_fault()  # canopen's: 0x00, then the path to OPERATION ENABLED, whose first step is the edge
    assert master.state == "OPERATION ENABLED" and drive.device.error_code == 0
    assert [n for _, _, n in drive.device.transitions][-4:] == [15, 2, 3, 4]


def test_sdo_writes_reach_the_device_and_reads_come_from_it(
    pair: tuple[PatientNode402, Cia402Node, canopen.Network],
) -> None:
    master, drive, _ = pair
    # 0x6071 is also in RPDO1, which the master sends every 10 ms and the drive applies at each SYNC: as on a real
    # drive, that cyclic 0 would overwrite the SDO write (CI on 8e3c208 saw it on aarch64). So the cyclic RPDO
    # stops first, and two TPDOs (each sent after a SYNC has applied what was pending) flush one already in flight.
    master.rpdo[1].stop()
    assert master.tpdo[1].wait_for_reception(10.0) and master.tpdo[1].wait_for_reception(10.0)
    master.sdo[0x6060].raw = int(Mode.CSV)
    assert drive.device.mode == Mode.CSV and master.sdo[0x6061].raw == Mode.CSV
    master.sdo[0x6071].raw = -250
    assert drive.device.target_torque == -250
    drive.position = 123456
    assert master.sdo[0x6064].raw == 123456
    assert master.sdo[0x1000].raw == 0x00020192  # device type: CiA 402, servo drive


def test_the_heartbeat_consumer_faults_the_axis_when_the_master_goes_quiet() -> None:
    net = canopen.Network()  # no bus needed: the check runs on the times it is given
    drive = Cia402Node(net, 7)
    consumer: Any = drive.node.sdo[0x1016]
    consumer[1].raw = (1 << 16) | 200  # master node 1, 200 ms
    assert drive.check_master(0.0)  # nothing heard yet: not monitored
    drive.on_master_heartbeat(10.0)
    assert drive.check_master(10.15)
    with pytest.raises(RuntimeError, match="Not connected"):  # the EMCY needs a bus: the fault is still taken
        drive.check_master(10.25)
    assert drive.device.state is State.FAULT_REACTION_ACTIVE and drive.device.error_code == EMCY_HEARTBEAT
