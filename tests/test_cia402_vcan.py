"""The CiA 402 server (hil.cia402_server) on SocketCAN vcan0, driven by canopen's own BaseNode402 master on a
second canopen Network on the same vcan0 (SocketCAN delivers each frame to every other socket): NMT boot-up, SDO,
the 402 transitions, PDOs on SYNC with the plant moving under a CST torque, EMCY, the heartbeat hooks and lost
SYNC; the server in its own thread and as a second process (issue 29 items 4-5).

Marked ``socketcan``: ``make test`` runs them in the CAN VM (``python -m ci.canvm``); elsewhere they skip. The same
checks (tests/cia402_checks.py) run on the host on python-can's virtual bus (tests/test_cia402_server.py).
"""

from __future__ import annotations

import json
import signal
from collections.abc import Iterator

import can
import pytest

from hil.cia402_server import CanBusTransport, Cia402Server, spawned
from tests import cia402_checks as checks

pytestmark = pytest.mark.socketcan
VCAN = {"interface": "socketcan", "channel": "vcan0"}


def _master_bus() -> object:
    return checks.socketcan_bus("vcan0")


@pytest.fixture
def vcan() -> Iterator[checks.Link]:
    """The server (geared, nodes 1 and 2) in its thread on its own vcan0 socket, canopen's master on another."""
    server = Cia402Server(CanBusTransport(can.Bus(interface="socketcan", channel="vcan0")), (1, 2), "geared")
    server.start()
    try:
        with checks.master_link(_master_bus(), (1, 2), server) as link:
            yield link
    finally:
        server.stop()


def test_vcan_nmt_boot_sdo_and_the_402_transitions(vcan: checks.Link) -> None:
    checks.check_sdo(vcan, 1)
    checks.check_bring_up_and_back(vcan, 1)
    checks.check_bring_up_and_back(vcan, 2)


def test_vcan_pdos_on_sync_move_the_plant_under_a_cst_torque(vcan: checks.Link) -> None:
    assert vcan.server is not None
    checks.check_torque_moves_the_plant(vcan, 2, vcan.server.axis(2).increments, wheel=1)


def test_vcan_emcy_reaches_the_masters_emcy_consumer(vcan: checks.Link) -> None:
    server = vcan.server
    assert server is not None
    checks.check_emcy(vcan, 1, 0x2310, lambda: server.emcy(1, 0x2310))


def test_vcan_the_nodes_consumer_faults_the_axis_when_the_master_stops_its_heartbeat(vcan: checks.Link) -> None:
    checks.check_consumer_faults_the_axis(vcan, 2)


def test_vcan_heartbeat_stop_and_lost_sync(vcan: checks.Link) -> None:
    server = vcan.server
    assert server is not None
    checks.check_sync_loss(vcan, 1, lambda: server.lose_sync(1), [2])
    checks.check_heartbeat_stops(vcan, 2, lambda: server.stop_heartbeat(2), [1])


def test_vcan_second_process_serves_until_sigterm_and_exits_0() -> None:
    args = ("--profile", "geared", "--interface", "socketcan", "--channel", "vcan0", "--nodes", "1", "2")
    faults = ("--fault", "emcy:node=2,start=0.5,code=0x4310", "--fault", "heartbeat-stop:node=1,start=5")
    with spawned(*args, *faults, ready="CIA402 socketcan vcan0") as (proc, line):
        assert line == "CIA402 socketcan vcan0 nodes 1 2"
        with checks.master_link(_master_bus(), (1, 2)) as link:
            checks.check_torque_moves_the_plant(link, 1, 8192, wheel=0)  # geared: 8192 increments per turn
            checks.check_emcy(link, 2, 0x4310)
            checks.check_heartbeat_stops(link, 1, None, [2])
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=30)
    assert proc.returncode == 0, err
    summary = json.loads(out.strip().splitlines()[-1])
    nodes = {n["node_id"]: n for n in summary["nodes"]}
    assert nodes[2]["emcy"] == [0x4310] and nodes[1]["state"] == "SWITCH_ON_DISABLED"
    assert [(f["kind"], f["node"]) for f in summary["faults"]] == [("emcy", 2), ("heartbeat-stop", 1)]
    assert nodes[1]["torque"] == nodes[2]["torque"] == 0.0
