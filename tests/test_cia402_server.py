"""The CiA 402 server (hil.cia402_server): emulated CANopen drives on the profile's plant, in real time on their own
clock (issue 29 items 4-5).

Two kinds of test. On a loopback transport with a hand-driven clock: the bytes the nodes send (heartbeats on the
node's drifting clock, TPDOs on SYNC with the plant's state, EMCY) read back exactly. In real time, in the server's
own thread on python-can's virtual bus or an slcan pty, and as a second process: canopen's own BaseNode402 master
at 100 Hz SYNC (tests/cia402_checks.py, the same checks the CAN VM runs on vcan0 in tests/test_cia402_vcan.py).
"""

from __future__ import annotations

import json
import math
import signal
import struct
import time
from collections import deque
from collections.abc import Iterator
from itertools import count
from typing import Any

import can
import pytest

from firmware_model.cia402_node import EMCY_HEARTBEAT
from hil.cia402_server import (
    CanBusTransport,
    Cia402Server,
    Frame,
    NodeClock,
    NodeFault,
    PtyTransport,
    main,
    parse_fault,
    spawned,
)
from tests import cia402_checks as checks
from wmr_rt.config.loader import ConfigError
from wmr_rt.drive.cia402 import State

_channels = count()


class Loopback:
    """A transport the test drives: frames in from :attr:`inbox`, frames out into :attr:`out` as (id, bytes)."""

    def __init__(self) -> None:
        self.inbox: deque[Frame] = deque()
        self.out: list[tuple[int, bytes]] = []

    def send(self, msg: can.Message) -> None:
        self.out.append((msg.arbitration_id, bytes(msg.data)))

    def recv(self, timeout: float) -> Frame | None:
        return self.inbox.popleft() if self.inbox else None

    def close(self) -> None:
        pass

    def sent(self, can_id: int) -> list[bytes]:
        return [d for i, d in self.out if i == can_id]


class FakeClock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def _lockstep(profile: str = "ideal", nodes: tuple[int, ...] = (1,), **kw: Any) -> tuple[Cia402Server, Loopback, Any]:
    clock = FakeClock()
    lo = Loopback()
    return Cia402Server(lo, nodes, profile, clock=clock, **kw), lo, clock


def _run(server: Cia402Server, clock: FakeClock, seconds: float, sync_every: int = 0, step: float = 1e-3) -> None:
    """``seconds`` of the hand-driven clock in ``step`` ticks; a SYNC every ``sync_every`` ticks (0: none)."""
    transport: Any = server.transport
    for k in range(round(seconds / step)):
        clock.t += step
        if sync_every and k % sync_every == 0:
            transport.inbox.append((0x080, b""))
        server.poll()


def _start(server: Cia402Server, lo: Loopback, clock: FakeClock, node: int = 1) -> None:
    lo.inbox.append((0x000, bytes([0x01, node])))  # NMT start
    _run(server, clock, 0.002)
    assert all(a.drive.operational for a in server.axes if node in (0, a.id))


# --- on a loopback transport, by a hand-driven clock ---------------------------------------------------------------


def test_node_clock_drifts_by_its_ppm_and_stays_continuous() -> None:
    c = NodeClock()
    assert c.local(10.0) == 10.0
    c.set_drift(500.0, 10.0)
    assert c.local(10.0) == 10.0 and c.local(20.0) == pytest.approx(20.005, abs=1e-12)
    c.set_drift(-500.0, 20.0)
    assert c.local(20.0) == pytest.approx(20.005, abs=1e-12) and c.local(30.0) == pytest.approx(30.0, abs=1e-12)
    with pytest.raises(ValueError, match="drift"):
        c.set_drift(math.nan, 0.0)


def test_boot_up_then_heartbeats_on_the_nodes_own_clock_and_a_drift_moves_them() -> None:
    server, lo, clock = _lockstep(nodes=(1, 2), faults=[NodeFault("drift", 2, ppm=50_000.0)])
    # Boot-up (state 0) first, at power-on: canopen's NmtSlave, before any heartbeat.
    assert lo.sent(0x701)[:1] == [b"\x00"] and lo.sent(0x702)[:1] == [b"\x00"]
    _run(server, clock, 0.0015)
    lo.inbox.append((0x000, bytes([0x01, 0])))  # NMT start, both nodes: node 2's drift starts there
    _run(server, clock, 10.0)
    beats1, beats2 = lo.sent(0x701)[1:], lo.sent(0x702)[1:]
    assert set(beats1) == set(beats2) == {b"\x05"}  # OPERATIONAL (the first, before the start, PRE-OPERATIONAL)
    # 0x1017 = 100 ms by each node's clock over 10 s: node 1 on time, node 2 5 % fast (50,000 ppm) since its start.
    assert len(beats1) == 100 + 0
    assert len(beats2) == 105
    assert server.applied == [{"kind": "drift", "node": 2, "time": pytest.approx(100.0015 - 100.0, abs=2e-3)}]


def test_the_heartbeat_stop_hook_silences_one_node_and_not_the_other() -> None:
    server, lo, clock = _lockstep(nodes=(1, 2), faults=[NodeFault("heartbeat-stop", 1, start=0.5)])
    _start(server, lo, clock, 0)
    _run(server, clock, 2.0)
    assert len(lo.sent(0x701)) == 1 + 5  # the boot-up, then 0.1 ... 0.5 s
    assert len(lo.sent(0x702)) == 1 + 20
    assert server.axis(1).heartbeats == 5


def test_tpdos_on_sync_carry_the_plant_moving_under_a_cst_torque() -> None:
    server, lo, clock = _lockstep()
    _start(server, lo, clock)
    axis = server.axis(1)
    for cw in (0x06, 0x07, 0x0F):  # shutdown, switch on, enable operation (RPDO1: controlword, target torque)
        lo.inbox.append((0x201, struct.pack("<Hh", cw, 0)))
        _run(server, clock, 0.01, sync_every=10)
    assert axis.drive.device.state is State.OPERATION_ENABLED
    lo.inbox.append((0x201, struct.pack("<Hh", 0x0F, 400)))  # 400 per mille of 0x6076
    lo.out.clear()
    _run(server, clock, 1.0, sync_every=10)
    lo.inbox.append((0x080, b""))  # one more SYNC, at the instant the plant has reached
    server.poll()
    tpdo1 = [struct.unpack("<Hhi", d) for d in lo.sent(0x181)]
    tpdo2 = [struct.unpack("<iH", d) for d in lo.sent(0x281)]
    assert len(tpdo1) == len(tpdo2) == 101  # one of each per SYNC
    assert all(sw & 0x6F == 0x27 for sw, _, _ in tpdo1)
    # ideal: the torque asked is the torque applied (the first TPDO was sent as the SYNC applied the RPDO)
    assert tpdo1[0][1] == 0 and all(tq == 400 for _, tq, _ in tpdo1[1:])
    speeds = [v for _, _, v in tpdo1]
    # The motor speeds up (for 0.3 s: later the paper's robot, turning about its one driven wheel, slows it again).
    assert speeds[1] > 0 and speeds[1:31] == sorted(speeds[1:31])
    # The last TPDO is the plant's state at that SYNC: 0x606C and 0x6064 in increments of the motor's turn.
    w = server.plant.w_right * axis.k_turns
    assert speeds[-1] == round(w * axis.increments)
    assert tpdo2[-1][0] == math.floor(server.plant.theta_right * axis.k_turns * axis.increments)
    assert tpdo2[-1][1] == 0  # 0x603F: no error


def test_the_geared_motor_model_holds_the_torque_at_its_current_limit() -> None:
    server, lo, clock = _lockstep("geared")
    axis = server.axis(1)
    assert axis.rated == pytest.approx(30.0 * 8.27 / 270.0, abs=1e-3)  # current_lim * torque_constant, in mN m
    _start(server, lo, clock)
    for cw in (0x06, 0x07, 0x0F):
        lo.inbox.append((0x201, struct.pack("<Hh", cw, 0)))
        _run(server, clock, 0.01, sync_every=10)
    lo.inbox.append((0x201, struct.pack("<Hh", 0x0F, 2000)))  # twice the rated torque: the current limit holds it
    lo.out.clear()
    _run(server, clock, 0.05, sync_every=10)
    torques = [struct.unpack("<Hhi", d)[1] for d in lo.sent(0x181)]
    assert len(torques) == 5 and torques[0] == 0  # sent as the first SYNC applied the RPDO
    assert all(990 <= tq <= 1000 for tq in torques[1:]), torques  # 0x6076 is the torque at current_lim


def test_sync_loss_stops_the_tpdos_and_emcy_faults_the_axis_with_its_bytes() -> None:
    server, lo, clock = _lockstep(
        nodes=(1, 2), faults=[NodeFault("sync-loss", 1, start=0.5), NodeFault("emcy", 2, start=0.3, code=0x4310)]
    )
    _start(server, lo, clock, 0)
    _run(server, clock, 1.0, sync_every=10)
    assert len(lo.sent(0x181)) == len(lo.sent(0x281)) == 50  # SYNCs at 0, 10, ... 490 ms
    assert len(lo.sent(0x182)) == 100
    assert lo.sent(0x82) == [bytes([0x10, 0x43, 0x01, 0, 0, 0, 0, 0])]  # code 0x4310, error register 1 (generic)
    sw, _, _ = struct.unpack("<Hhi", lo.sent(0x182)[-1])
    assert sw & 0x4F == 0x08 and server.axis(2).drive.device.error_code == 0x4310  # FAULT
    assert server.syncs == 100


def test_the_heartbeat_consumer_times_the_master_by_the_nodes_clock() -> None:
    server, lo, clock = _lockstep()
    consumer: Any = server.axis(1).drive.node.sdo[0x1016]
    consumer[1].raw = (100 << 16) | 200  # master node 100, 200 ms
    _start(server, lo, clock)
    for _ in range(10):
        lo.inbox.append((0x764, b"\x05"))
        _run(server, clock, 0.15)
    assert server.axis(1).consumer_faults == 0 and not lo.sent(0x81)
    _run(server, clock, 0.3)  # the master quiet for more than 200 ms
    assert lo.sent(0x81) == [struct.pack("<HB5x", EMCY_HEARTBEAT, 0x11)]
    assert server.axis(1).consumer_faults == 1
    _run(server, clock, 1.0)  # the consumer waits for the next heartbeat: one EMCY, not one per tick
    assert len(lo.sent(0x81)) == 1


def test_shutdown_zeroes_the_motor_torques() -> None:
    server, lo, clock = _lockstep("geared")
    _start(server, lo, clock)
    for cw in (0x06, 0x07, 0x0F):
        lo.inbox.append((0x201, struct.pack("<Hh", cw, 500)))
        _run(server, clock, 0.01, sync_every=10)
    assert server.axis(1).torque_reported > 0.1 and server.axis(1).motor is not None
    server.stop()
    axis = server.axis(1)
    assert axis.torque_reported == 0.0 and axis.motor is not None and axis.motor.iq_measured == 0.0
    assert server.summary()["nodes"][0]["torque"] == 0.0


def test_bad_configuration_is_refused_by_name() -> None:
    with pytest.raises(ConfigError, match="one or two distinct"):
        Cia402Server(Loopback(), (1, 1), "ideal")
    with pytest.raises(ConfigError, match="node 3 is not served"):
        Cia402Server(Loopback(), (1, 2), "ideal", faults=[NodeFault("emcy", 3)])
    with pytest.raises(ConfigError, match="fault kind 'garble'"):
        parse_fault("garble:node=1")
    with pytest.raises(ConfigError, match="which node"):
        parse_fault("emcy:start=1")
    with pytest.raises(ConfigError, match="not a number"):
        parse_fault("emcy:node=1,code=overcurrent")
    with pytest.raises(ConfigError, match="EMCY error code"):
        parse_fault("emcy:node=1,code=0x12")
    assert parse_fault("drift:node=2,ppm=-30,start=1.5") == NodeFault("drift", 2, start=1.5, ppm=-30.0)


def test_the_command_line_checks_its_input(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["--check", "--profile", "geared", "--interface", "virtual", "--channel", "x", "--nodes", "1"]) == 0
    assert main(["--check", "--interface", "virtual", "--channel", "x", "--fault", "emcy:node=9"]) == 2
    assert "error: fault emcy: node 9 is not served" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:
        main(["--interface", "slcan-pty", "--channel", "vcan0"])
    assert exc.value.code == 2
    with pytest.raises(SystemExit) as exc:
        main(["--interface", "virtual", "--channel", "x", "--nodes", "0"])
    assert exc.value.code == 2
    assert main(["--interface", "socketcan", "--channel", "no-such-can9"]) == 2
    assert "cannot open socketcan channel 'no-such-can9'" in capsys.readouterr().err


# --- in real time: the server's thread, canopen's master (tests/cia402_checks.py) ---------------------------------


@pytest.fixture
def virtual() -> Iterator[checks.Link]:
    """The server (geared, nodes 1 and 2) in its thread on a virtual channel, canopen's master on the same."""
    ch = f"cia402-server-{next(_channels)}-{time.monotonic_ns()}"
    server = Cia402Server(CanBusTransport(can.Bus(interface="virtual", channel=ch)), (1, 2), "geared")
    server.start()
    try:
        with checks.master_link({"interface": "virtual", "channel": ch}, (1, 2), server) as link:
            yield link
    finally:
        server.stop()


def test_realtime_bring_up_and_back_on_both_nodes(virtual: checks.Link) -> None:
    checks.check_bring_up_and_back(virtual, 1)
    checks.check_bring_up_and_back(virtual, 2)


def test_realtime_sdo(virtual: checks.Link) -> None:
    checks.check_sdo(virtual, 2)


def test_realtime_cst_torque_at_100_hz_sync_moves_each_wheel(virtual: checks.Link) -> None:
    assert virtual.server is not None
    checks.check_torque_moves_the_plant(virtual, 1, virtual.server.axis(1).increments, wheel=0)
    checks.check_torque_moves_the_plant(virtual, 2, virtual.server.axis(2).increments, wheel=1)


def test_realtime_emcy_hook_reaches_canopens_emcy_consumer(virtual: checks.Link) -> None:
    server = virtual.server
    assert server is not None
    checks.check_emcy(virtual, 2, 0x4310, lambda: server.emcy(2, 0x4310))


def test_realtime_heartbeat_stop_hook_times_out_canopens_consumer(virtual: checks.Link) -> None:
    server = virtual.server
    assert server is not None
    checks.check_heartbeat_stops(virtual, 1, lambda: server.stop_heartbeat(1), [2])
    beats = server.axis(1).heartbeats
    assert server.axis(2).heartbeats > beats  # node 2's producer went on; node 1's sent none since


def test_realtime_lost_sync_stops_the_tpdos(virtual: checks.Link) -> None:
    server = virtual.server
    assert server is not None
    checks.check_sync_loss(virtual, 2, lambda: server.lose_sync(2), [1])


def test_realtime_heartbeat_consumer_faults_the_axis_when_the_master_goes_quiet(virtual: checks.Link) -> None:
    checks.check_consumer_faults_the_axis(virtual, 1)


def test_realtime_on_an_slcan_pty_with_pythoncans_slcan_master() -> None:
    pty = PtyTransport()
    server = Cia402Server(pty, (3,), "hoverboard")
    server.start()
    try:
        with checks.master_link(
            {"interface": "slcan", "channel": pty.path, "bitrate": 1_000_000}, (3,), server
        ) as link:
            checks.check_bring_up_and_back(link, 3)
            checks.check_torque_moves_the_plant(link, 3, server.axis(3).increments, wheel=0)
    finally:
        server.stop()
    assert server.summary()["nodes"][0]["state"] == "SWITCH_ON_DISABLED"


def _second_process(sig: int) -> None:
    args = (
        "--profile",
        "geared",
        "--interface",
        "slcan-pty",
        "--nodes",
        "1",
        "2",
        "--fault",
        "emcy:node=1,start=0.5,code=0x4310",
        "--fault",
        "sync-loss:node=2,start=5",
    )
    with spawned(*args, ready="SLCAN_PTY") as (proc, line):
        path = line.split()[1]
        assert line.endswith("nodes 1 2")
        with checks.master_link({"interface": "slcan", "channel": path, "bitrate": 1_000_000}, (1, 2)) as link:
            checks.check_emcy(link, 1, 0x4310)
            checks.check_sync_loss(link, 2, None, [1])
        proc.send_signal(sig)
        out, err = proc.communicate(timeout=30)
    assert proc.returncode == 0, err
    summary = json.loads(out.strip().splitlines()[-1])
    nodes = {n["node_id"]: n for n in summary["nodes"]}
    assert nodes[1]["emcy"] == [0x4310] and nodes[2]["emcy"] == []
    assert [(f["kind"], f["node"]) for f in summary["faults"]] == [("emcy", 1), ("sync-loss", 2)]
    assert nodes[1]["torque"] == nodes[2]["torque"] == 0.0  # torques zeroed at the signal
    assert summary["syncs"] > 0 and summary["frames_in"] > summary["syncs"]


def test_second_process_on_an_slcan_pty_serves_its_faults_and_exits_0_on_sigterm() -> None:
    _second_process(signal.SIGTERM)


def test_second_process_exits_0_on_sigint() -> None:
    with spawned("--profile", "ideal", "--interface", "slcan-pty", "--nodes", "4", ready="SLCAN_PTY") as (proc, _):
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=30)
    assert proc.returncode == 0, err
    summary = json.loads(out.strip().splitlines()[-1])
    assert summary["profile"] == "ideal" and [n["node_id"] for n in summary["nodes"]] == [4]
    assert summary["nodes"][0]["nmt"] == "PRE-OPERATIONAL"


def test_both_second_process_helpers_name_a_process_that_did_not_start_and_reap_one_that_did() -> None:
    """hil.cia402_server.spawned and hil.emulator_main.spawned (one helper, hil.child): a process whose first line is
    not its ready line is an error naming it, with what it said and its stderr's end; one that started is sent
    SIGTERM at the block's end and reaped."""
    from hil import emulator_main

    server = ("--profile", "ideal", "--interface", "slcan-pty", "--nodes", "4")
    emulator = ("--scenario", "paper-multi", "--slcan-pty")
    for helper, what, ready, args in (
        (spawned, "the CiA 402 server", "SLCAN_PTY", server),
        (emulator_main.spawned, "the emulator process", "SLCAN_PTY ", emulator),
    ):
        with pytest.raises(RuntimeError) as err, helper(*args, "--no-such-option", ready=ready):
            raise AssertionError(f"{what} started with --no-such-option")
        text = str(err.value)
        assert text.startswith(f"{what} did not start (said '')"), text
        assert "unrecognized arguments: --no-such-option" in text, text
        with helper(*args, ready=ready) as (proc, line):
            assert line.startswith(ready) and proc.poll() is None, line
        assert proc.returncode == 0, what  # SIGTERM: a clean exit (its summary written), and reaped


def test_csv_the_drives_velocity_loop_brings_the_motor_to_the_target_velocity() -> None:
    server, lo, clock = _lockstep("geared")
    axis = server.axis(1)
    mode: Any = axis.drive.node.sdo[0x6060]
    mode.raw = 9  # CSV (as a master's SDO write at bring-up: 0x6060 is in no PDO here)
    _start(server, lo, clock)
    target = round(3.0 * axis.increments)  # 3 motor turns/s
    for cw in (0x06, 0x07, 0x0F):  # RPDO2: controlword, target velocity
        lo.inbox.append((0x301, struct.pack("<Hi", cw, target)))
        _run(server, clock, 0.01, sync_every=10)
    _run(server, clock, 5.0, sync_every=10)
    lo.inbox.append((0x080, b""))
    server.poll()
    sw, tq, vel = struct.unpack("<Hhi", lo.sent(0x181)[-1])
    assert sw & 0x6F == 0x27 and tq > 0  # enabled, driving against the plant's friction
    assert abs(vel - target) < 0.03 * target, (vel, target)


def test_the_benchmark_serves_two_enabled_nodes_and_reports_per_tick() -> None:
    from tools.bench_cia402_server import run

    ((name, plain, synced, share),) = run(["hoverboard"], repeats=1)
    assert name == "hoverboard" and plain > 0.0 and synced > 0.0 and share > 0.0


def test_an_nmt_reset_boots_the_node_again_and_a_garbled_frame_is_counted_not_fatal() -> None:
    server, lo, clock = _lockstep()
    _start(server, lo, clock)
    _run(server, clock, 0.25)
    assert lo.sent(0x701)[-1] == b"\x05"  # OPERATIONAL
    lo.inbox.append((0x000, b"\x81"))  # an NMT command one byte short
    lo.inbox.append((0x000, bytes([0x81, 1])))  # reset node 1
    lo.out.clear()
    _run(server, clock, 0.25)
    assert lo.sent(0x701) == [b"\x00", b"\x7f", b"\x7f"]  # boot-up, then PRE-OPERATIONAL heartbeats
    assert server.frame_errors == 1 and "0x000 81" in str(server.first_frame_error)
    assert not server.axis(1).drive.operational


def test_a_masters_sdo_write_of_0x1017_sets_the_heartbeat_period_and_0_stops_it() -> None:
    server, lo, clock = _lockstep()
    lo.out.clear()
    lo.inbox.append((0x601, bytes([0x2B, 0x17, 0x10, 0x00, 50, 0, 0, 0])))  # expedited download, 2 bytes: 50 ms
    _run(server, clock, 0.975)  # the write taken at the first tick (node time 0): beats at 50, 100, ... 950 ms
    assert lo.sent(0x581) == [bytes([0x60, 0x17, 0x10, 0x00, 0, 0, 0, 0])]  # the download confirmed
    assert len(lo.sent(0x701)) == 19
    lo.inbox.append((0x601, bytes([0x2B, 0x17, 0x10, 0x00, 0, 0, 0, 0])))
    _run(server, clock, 1.0)
    assert len(lo.sent(0x701)) == 19 and server.axis(1).heartbeat_period == 0.0
