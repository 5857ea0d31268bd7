"""The real-time checks of the CiA 402 server (hil.cia402_server) from canopen's own master, shared by the host
tests (python-can's virtual bus, an slcan pty: tests/test_cia402_server.py) and the SocketCAN ones in the CAN VM
(vcan0: tests/test_cia402_vcan.py).

Every wait is for an event (a TPDO, a heartbeat, an EMCY, a state) with a generous bound: a loaded machine only
makes them slower, never wrong. "Nothing more arrives" is checked the same way: canopen's own wait times out once,
after at most a frame that was already on its way.
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from typing import Any

import can
import canopen
from canopen.nmt import NmtError
from canopen.profiles.p402 import BaseNode402

from firmware_model.cia402_node import EDS, EMCY_HEARTBEAT
from hil.cia402_server import Cia402Server
from wmr_rt.drive.cia402 import State

#: The master's own node id (its heartbeat, 0x700 + id, for the nodes' consumers).
MASTER_ID = 100
#: The nodes' heartbeat consumer time for the master [ms] (0x1016 sub 1); monitored only once a heartbeat came.
CONSUMER_MS = 1500
#: The bound of every wait [s].
WAIT = 30.0
SYNC_PERIOD = 0.01  # 100 Hz
#: canopen's SDO client's wait for each reply [s] (its default 0.3 s).
SDO_TIMEOUT = 5.0


class PatientNode402(BaseNode402):
    """canopen's master with its timeouts raised for a loaded machine (its defaults are 0.2-0.8 s)."""

    TIMEOUT_RESET_FAULT = 0.3  # a dead wait in canopen 2.4.1 (its FIXME: the edge comes after it), kept short
    TIMEOUT_SWITCH_STATE_FINAL = 20.0
    TIMEOUT_SWITCH_STATE_SINGLE = 10.0
    TIMEOUT_CHECK_TPDO = 5.0


def wait_until(cond: Callable[[], bool], what: str, timeout: float = WAIT) -> None:
    """Poll ``cond`` until true; AssertionError naming ``what`` after ``timeout`` [s]."""
    deadline = time.monotonic() + timeout
    while not cond():
        if time.monotonic() > deadline:
            raise AssertionError(f"not within {timeout:g} s: {what}")
        time.sleep(0.005)


@dataclass
class Link:
    """canopen's master network and one BaseNode402 per served node; ``server``: the in-process server (None:
    a second process)."""

    mnet: canopen.Network
    masters: dict[int, PatientNode402]
    server: Cia402Server | None


def socketcan_bus(channel: str) -> Any:
    """python-can's SocketCAN bus with its periodic sends (canopen's SYNC producer, the RPDOs) in a thread, as
    python-can does on other interfaces: the CAN VM's User-Mode Linux kernel has no CAN_BCM, which python-can's
    SocketCAN backend would use for them."""
    from can.interfaces.socketcan import SocketcanBus

    class ThreadCyclicSocketcanBus(SocketcanBus):
        def _send_periodic_internal(self, *args: Any, **kwargs: Any) -> Any:
            return can.BusABC._send_periodic_internal(self, *args, **kwargs)

    return ThreadCyclicSocketcanBus(channel=channel)


@contextlib.contextmanager
def master_link(
    connect: dict[str, Any] | Any, nodes: Sequence[int], server: Cia402Server | None = None
) -> Iterator[Link]:
    """canopen's master on the bus ``connect`` names (``Network.connect``'s arguments) or is (a python-can bus):
    each node seen booted (its
    heartbeat says PRE-OPERATIONAL), its consumer set to watch the master (``MASTER_ID``, ``CONSUMER_MS``), its PDOs
    read over SDO, NMT start, SYNC at 100 Hz and RPDO1 (controlword, target torque) every 10 ms, two TPDOs in."""
    if isinstance(connect, dict):
        mnet = canopen.Network()
        mnet.connect(**connect)
    else:
        mnet = canopen.Network(connect)
        mnet.connect()
    try:
        masters = {}
        for n in nodes:
            m = PatientNode402(n, str(EDS))
            # canopen's SDO client waits 0.3 s for each reply (its RESPONSE_TIMEOUT); on a loaded machine the
            # server's thread can miss that (an SdoCommunicationError in set-up at load 9).
            m.sdo.RESPONSE_TIMEOUT = SDO_TIMEOUT
            mnet.add_node(m)
            masters[n] = m
        for m in masters.values():
            m.nmt.wait_for_heartbeat(WAIT)
            assert m.nmt.state == "PRE-OPERATIONAL"
            consumer: Any = m.sdo[0x1016]
            consumer[1].raw = (MASTER_ID << 16) | CONSUMER_MS
            m.setup_402_state_machine()
        mnet.nmt.state = "OPERATIONAL"  # broadcast start (node 0)
        mnet.sync.start(SYNC_PERIOD)
        for m in masters.values():
            m.rpdo[1].start(SYNC_PERIOD)
        for m in masters.values():
            # The statusword is the last TPDO's (0 until one came): two, so the drive's is in hand.
            assert m.tpdo[1].wait_for_reception(WAIT) and m.tpdo[1].wait_for_reception(WAIT)
            assert m.nmt.wait_for_heartbeat(WAIT) == "OPERATIONAL"
        yield Link(mnet, masters, server)
    finally:
        mnet.sync.stop()
        mnet.disconnect()


def _transitions(link: Link, node: int) -> list[int]:
    assert link.server is not None
    return [n for _, _, n in link.server.axis(node).drive.device.transitions]


def target_torque(m: PatientNode402, permille: int) -> None:
    """0x6071 in the master's cyclic RPDO1 [per mille of 0x6076]."""
    var: Any = m.rpdo_pointers[0x6071]
    var.raw = permille


def wait_state(m: PatientNode402, state: str) -> None:
    """Until the master's statusword (its TPDOs on SYNC) shows ``state``."""

    def there() -> bool:
        m.check_statusword()
        return bool(m.state == state)

    wait_until(there, f"node {m.id} in {state} (statusword 0x{m.statusword:04X})")


def check_bring_up_and_back(link: Link, node: int) -> None:
    """canopen's master takes the node to OPERATION ENABLED by the standard path (2, 3, 4) and back to SWITCH ON
    DISABLED (9); the statusword on SYNC says so."""
    m = link.masters[node]
    assert m.state == "SWITCH ON DISABLED"
    m.state = "OPERATION ENABLED"
    assert m.statusword & 0x6F == 0x27 and m.statusword & 0x0210 == 0x0210  # operation enabled, voltage, remote
    assert m.sdo[0x6061].raw == 10  # CST (the EDS's default mode)
    m.state = "SWITCH ON DISABLED"
    assert m.statusword & 0x4F == 0x40
    if link.server is not None:
        assert _transitions(link, node) == [2, 3, 4, 9]


def check_sdo(link: Link, node: int) -> None:
    """SDO reads and writes: the device type, the rated torque the server set, a target velocity (not in the
    cyclic RPDO1) written and read back, the quick stop option written to the device."""
    m = link.masters[node]
    assert m.sdo[0x1000].raw == 0x00020192  # CiA 402, servo drive
    rated = m.sdo[0x6076].raw
    assert rated > 0
    m.sdo[0x60FF].raw = -123456
    assert m.sdo[0x60FF].raw == -123456
    m.sdo[0x605A].raw = 6
    assert m.sdo[0x605A].raw == 6
    if link.server is not None:
        axis = link.server.axis(node)
        assert axis.rated == rated / 1000.0
        assert axis.drive.device.target_velocity == -123456 and axis.drive.device.quick_stop_option == 6
    m.sdo[0x605A].raw = 2
    m.sdo[0x60FF].raw = 0


def check_torque_moves_the_plant(link: Link, node: int, increments: float, wheel: int) -> None:
    """CST at 100 Hz SYNC: a positive target torque (RPDO1) speeds the motor up (0x606C on TPDO1 rising past 1
    turn/s, 0x6077 positive), the plant's wheel ``wheel`` (0 right, 1 left) turning its way; a quick stop then brakes
    it to rest, into SWITCH ON DISABLED (option 2, transition 12)."""
    m = link.masters[node]
    m.state = "OPERATION ENABLED"
    target_torque(m, 300)  # per mille of 0x6076
    seen: list[tuple[int, int]] = []

    def fast() -> bool:
        m.tpdo[1].wait_for_reception(WAIT)
        seen.append((m.tpdo_values[0x606C], m.tpdo_values[0x6077]))
        return bool(m.tpdo_values[0x606C] > increments)

    wait_until(fast, f"node {node}'s motor past 1 turn/s under 300 per mille (last {seen[-3:]})")
    assert any(tq > 100 for _, tq in seen), seen  # the torque the drive applies, on TPDO1
    if link.server is not None:
        axis = link.server.axis(node)
        w = link.server.wheel_speeds()[wheel]
        assert w * axis.k_turns > 0.5  # the plant's wheel turns the motor forward
    target_torque(m, 0)
    m.controlword = 0x02  # quick stop (bit 2 low): 11, then 12 once at rest
    wait_state(m, "SWITCH ON DISABLED")
    assert abs(m.tpdo_values[0x606C]) < 0.05 * increments
    if link.server is not None:
        assert _transitions(link, node)[-2:] == [11, 12]
    m.state = "SWITCH ON DISABLED"


def check_emcy(link: Link, node: int, code: int, inject: Callable[[], object] | None = None) -> None:
    """An EMCY with ``code`` reaches canopen's EMCY consumer; the statusword shows FAULT, 0x603F the code; canopen's
    fault reset brings the node back to OPERATION ENABLED. ``inject``: what makes the node fault (None: a fault
    scheduled on the server's command line)."""
    m = link.masters[node]
    if inject is not None:
        m.state = "OPERATION ENABLED"
        inject()
    wait_until(lambda: any(e.code == code for e in m.emcy.log), f"EMCY 0x{code:04X} from node {node}")
    assert [e.code for e in m.emcy.active] == [code]
    wait_state(m, "FAULT")
    assert m.sdo[0x603F].raw == code
    m.reset_from_fault()
    assert m.state == "OPERATION ENABLED" and m.sdo[0x603F].raw == 0
    m.state = "SWITCH ON DISABLED"


def _goes_quiet(wait_once: Callable[[], bool], what: str, timeout: float = WAIT) -> None:
    """``wait_once`` (a canopen wait of a second for the next frame) comes back empty before ``timeout`` [s]:
    frames already on their way, and those before a fault scheduled later, may still come first."""
    deadline = time.monotonic() + timeout
    while wait_once():
        if time.monotonic() > deadline:
            raise AssertionError(f"still coming after {timeout:g} s: {what}")


def check_heartbeat_stops(link: Link, node: int, stop: Callable[[], object] | None, others: Sequence[int]) -> None:
    """The node's heartbeat producer goes silent: canopen's heartbeat consumer (NmtMaster.wait_for_heartbeat) times
    out, while the other nodes' heartbeats go on. ``stop``: the hook (None: scheduled on the command line)."""
    m = link.masters[node]
    if stop is not None:
        stop()

    def beat() -> bool:
        try:
            m.nmt.wait_for_heartbeat(1.0)
        except NmtError:
            return False
        return True

    _goes_quiet(beat, f"node {node}'s heartbeat")
    for other in others:
        assert link.masters[other].nmt.wait_for_heartbeat(WAIT) == "OPERATIONAL"


def check_sync_loss(link: Link, node: int, lose: Callable[[], object] | None, others: Sequence[int]) -> None:
    """The node ignores SYNC: its TPDOs stop (canopen's wait for TPDO1 times out) while SYNC goes on, the other
    nodes' TPDOs still come on it and the node's heartbeat still comes (it is alive)."""
    m = link.masters[node]
    if lose is not None:
        lose()
    _goes_quiet(lambda: m.tpdo[1].wait_for_reception(1.0) is not None, f"node {node}'s TPDO1 after lost SYNC")
    for other in others:
        assert link.masters[other].tpdo[1].wait_for_reception(WAIT) is not None
    assert m.nmt.wait_for_heartbeat(WAIT) == "OPERATIONAL"
    if link.server is not None:
        syncs = link.server.syncs
        wait_until(lambda: link.server is not None and link.server.syncs > syncs + 5, "SYNCs still reaching the server")


def check_consumer_faults_the_axis(link: Link, node: int) -> None:
    """The master's heartbeat (every 50 ms) is watched by the node's consumer (0x1016: ``CONSUMER_MS``); when the
    master stops it, the axis faults with EMCY 0x8130, which canopen's EMCY consumer receives."""
    server = link.server
    assert server is not None
    m = link.masters[node]
    m.state = "OPERATION ENABLED"
    producer = link.mnet.send_periodic(0x700 + MASTER_ID, bytes([5]), 0.05)
    try:
        wait_until(lambda: server.axis(node).drive.master_heartbeat_at is not None, "the master's heartbeat heard")
        assert m.state == "OPERATION ENABLED" and server.axis(node).consumer_faults == 0
    finally:
        producer.stop()
    wait_until(lambda: any(e.code == EMCY_HEARTBEAT for e in m.emcy.log), "EMCY 0x8130 (heartbeat consumer)")
    wait_state(m, "FAULT")
    assert server.axis(node).consumer_faults == 1
    assert server.axis(node).drive.device.state is State.FAULT
