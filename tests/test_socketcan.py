"""SocketCAN: python-can's ``socketcan`` interface and wmr-rt's raw AF_CAN path on vcan0/vcan1.

These need a kernel with CAN. ``make test`` runs them inside a VM that has one (``python -m ci.canvm``, User-Mode
Linux or QEMU/TCG), with vcan0 and vcan1 up; elsewhere they skip with "no AF_CAN". Timing means nothing in the VM
(its sleep tails are tens of milliseconds): these are functional tests, with real-time margins set for that.
"""

from __future__ import annotations

import json
import os
import struct
import subprocess
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from hil.emulator_main import spawned
from hil.hil_run import robot_config_for, run_lockstep, run_lockstep_remote
from hil.scenario import load_scenario
from tests.rt_limits import judge_report, limits
from wmr_rt.config.robot import BusConfig
from wmr_rt.drive.frame_io import RawCanIO
from wmr_rt.drive.odrive_can import ENCODER_ESTIMATES, INPUT_TORQUE, Cmd, arbitration_id
from wmr_rt.session import run_robot
from wmr_rt.status import Status

pytestmark = pytest.mark.socketcan
ROOT = Path(__file__).resolve().parents[1]
# Under QEMU without KVM (the fallback VM route) Python runs ~10x slower and the controller and the emulator
# share one CPU: neither keeps 1 kHz there. The real-time tests then check only the functions (bring-up, loop,
# shutdown, the bus error): skipped deadlines, late feedback and a late drive watchdog are not failures there.
SLOW_VM = os.environ.get("WMR_RT_VM") == "qemu-tcg"
RT_SECONDS = 1.0 if SLOW_VM else 3.0
CAN_ERR_FLAG = 0x20000000


def _bus(channel: str = "vcan0", **kw: Any) -> Any:
    import can

    return can.Bus(interface="socketcan", channel=channel, **kw)


def test_python_can_socketcan_back_to_back() -> None:
    import can

    a, b = _bus(), _bus()
    try:
        sent = [
            can.Message(arbitration_id=0x009, data=bytes(range(8)), is_extended_id=False),
            can.Message(arbitration_id=0x00C, data=b"", is_extended_id=False),
            can.Message(arbitration_id=0x1ABCDE, data=b"\x01\x02\x03", is_extended_id=True),
            can.Message(arbitration_id=0x029, is_remote_frame=True, dlc=8, is_extended_id=False),
        ]
        for msg in sent:
            a.send(msg)
        got = [b.recv(2.0) for _ in sent]
        assert all(m is not None for m in got)
        for tx, rx in zip(sent, got, strict=True):
            assert rx is not None
            assert (rx.arbitration_id, rx.is_extended_id, rx.is_remote_frame, rx.dlc) == (
                tx.arbitration_id,
                tx.is_extended_id,
                tx.is_remote_frame,
                tx.dlc,
            )
            if not tx.is_remote_frame:
                assert bytes(rx.data) == bytes(tx.data)
            assert rx.channel == "vcan0"
        assert a.recv(0.05) is None  # no echo of its own frames (receive_own_messages is off)
        assert got[0] is not None and got[-1] is not None and got[0].timestamp <= got[-1].timestamp
    finally:
        a.shutdown()
        b.shutdown()


def test_raw_can_io_exchanges_odrive_frames_with_python_can() -> None:
    import can

    io = RawCanIO.open("vcan0")
    peer = _bus()
    try:
        slot = io.tx_slot(arbitration_id(1, Cmd.SET_INPUT_TORQUE), INPUT_TORQUE.size)
        INPUT_TORQUE.pack_into(slot.data, 0, 0.125)
        assert io.send(slot) == 0
        msg = peer.recv(2.0)
        assert msg is not None and msg.arbitration_id == 0x02E and not msg.is_extended_id  # node 1, cmd 0x0E
        assert INPUT_TORQUE.unpack(bytes(msg.data)) == (0.125,)

        seen: list[tuple[int, int, bytes, int]] = []

        def handler(node: int, cmd: int, data: Any, dlc: int) -> int:
            seen.append((node, cmd, bytes(data[:dlc]), dlc))
            return 0

        enc = ENCODER_ESTIMATES.pack(1.5, -2.25)
        peer.send(
            can.Message(arbitration_id=arbitration_id(0, Cmd.GET_ENCODER_ESTIMATES), data=enc, is_extended_id=False)
        )
        peer.send(can.Message(arbitration_id=0x1234567, data=b"\x00", is_extended_id=True))  # not ODrive: ignored
        peer.send(can.Message(arbitration_id=0x001, is_remote_frame=True, dlc=8, is_extended_id=False))  # RTR: ignored
        deadline = time.monotonic() + 2.0
        while (len(seen) < 1 or io.ignored < 2) and time.monotonic() < deadline:
            io.poll(handler)
            time.sleep(0.001)
        assert seen == [(0, int(Cmd.GET_ENCODER_ESTIMATES), enc, 8)]
        assert io.ignored == 2
    finally:
        io.close()
        peer.shutdown()


def test_raw_can_io_on_vcan_allocates_nothing() -> None:
    from tools.alloc_probe import run_probe

    res = run_probe(vcan="vcan0")
    assert res["raw_vcan_per_frame"] == 0


def test_lockstep_two_processes_on_vcan0_agree_with_the_virtual_bus(tmp_path: Path) -> None:
    """The emulator in its own process on vcan0, its clock driven over vcan1: the run of the virtual bus."""
    sc = load_scenario("paper-multi")
    duration = 20.0
    truth_file, summary_file = tmp_path / "truth.npy", tmp_path / "summary.json"
    args = ["--scenario", "paper-multi", "--socketcan", "vcan0", "--lockstep", "vcan1"]
    with spawned(*args, "--truth", str(truth_file), "--summary", str(summary_file), ready="LOCKSTEP") as (emu, _):
        remote = run_lockstep_remote(sc, _bus("vcan0"), _bus("vcan1"), duration=duration)
        emu.wait(timeout=30)
    assert emu.returncode == 0
    local = run_lockstep(sc, duration=duration)
    assert remote.result == local.result == "completed"
    assert remote.bringup_log == local.bringup_log and remote.shutdown_log == local.shutdown_log
    # The controller's side: the same torques, odometry and switching, bit for bit up to the order of frames.
    cols = ["tau_right", "tau_left", "x_odo", "y_odo", "phi_odo", "active_model", "j_active"]
    for c in cols:
        np.testing.assert_allclose(remote.sim.col(c), local.sim.col(c), rtol=0, atol=1e-9, err_msg=c)
    assert remote.sim.switches == local.sim.switches
    # The emulator's side: its true pose at every period is the virtual-bus run's.
    truth = np.load(truth_file)  # [t, x, y, phi] at every ADVANCE: bring-up's waits, the ticks, shutdown's
    assert remote.t0 == local.t0 > 0.0  # the same bring-up, in simulated time
    t_ticks = local.t0 + local.sim.col("t")
    ticks = truth[(truth[:, 0] > t_ticks[0] - 1e-9) & (truth[:, 0] < t_ticks[-1] + 1e-9)]
    assert len(ticks) == len(t_ticks) and np.allclose(ticks[:, 0], t_ticks, rtol=0, atol=1e-9)
    assert np.max(np.abs(ticks[:, 1] - local.sim.col("x"))) < 1e-9
    assert np.max(np.abs(ticks[:, 2] - local.sim.col("y"))) < 1e-9
    assert np.max(np.abs(ticks[:, 3] - local.sim.col("phi"))) < 1e-9
    summary = json.loads(summary_file.read_text())
    assert [a["state"] for a in summary["axes"]] == ["IDLE", "IDLE"]
    assert summary["frames_in"] == remote.frames_to_drives == local.frames_to_drives
    assert remote.frames_to_drives > 2 * 20000


@pytest.mark.parametrize("interface", ["socketcan", "raw"])
def test_run_robot_in_real_time_against_the_emulator_process(interface: str, tmp_path: Path) -> None:
    """Bring-up, the loop and shutdown of the deployed program (run_robot) on vcan0, the emulator process in real
    time. The guest's one CPU runs both processes, so a stall may legitimately stop the loop: what holds whatever
    the scheduler does is that bring-up put both drives in closed loop, every tick's commands reached them, they
    end IDLE, the log holds the loop's frames, and a stop is one a measured stall explains (tests/rt_limits.py)."""
    lim = limits("tracking")
    summary_file = tmp_path / "emulator.json"
    watchdog = 30.0 if SLOW_VM else lim.watchdog  # QEMU/TCG: ~10x slower, a functional run only
    args = ["--scenario", "paper-multi", "--socketcan", "vcan0", "--watchdog", str(watchdog)]
    with spawned(*args, "--summary", str(summary_file), ready="SOCKETCAN"):
        cfg = robot_config_for(
            load_scenario("paper-multi"),
            bus=BusConfig(interface=interface, channel="vcan0"),
            loop=lim.loop_config(RT_SECONDS),
            drive=lim.drive_config(),
        )
        rep = run_robot(cfg, log=lambda m: None, log_path=tmp_path / "run.mcap")
    summary = json.loads(summary_file.read_text())
    assert rep.loop is not None
    note = f"{rep.result}; {lim.describe()}"
    if SLOW_VM and rep.status == Status.NONFINITE_OUTPUT:
        # A loop ~10x late runs a different closed loop: it may diverge, and then the NaN/Inf check stops it
        # (seen under QEMU/TCG). That is a controlled end too.
        pass
    else:
        judge_report(lim, rep, summary["max_gap"], step_median=0.0 if SLOW_VM else None)
    assert sum("CLOSED_LOOP_CONTROL" in line for line in rep.bringup) == 2, rep.bringup
    assert [a["state"] for a in summary["axes"]] == ["IDLE", "IDLE"], note
    ticks = rep.counters["ticks"]
    assert ticks > 0, note
    assert all(a["frames_in"] >= ticks for a in summary["axes"]), (summary["axes"], ticks, note)
    from wmr_rt.flightlog.reader.reader import load

    log = load(tmp_path / "run.mcap")
    assert log.finished and len(log.frames) >= 2 * ticks, note


@pytest.mark.parametrize("interface", ["socketcan", "raw"])
def test_interface_down_is_a_bus_error_and_a_safe_stop(interface: str, tmp_path: Path) -> None:
    """vcan1 taken down at the loop's 200th tick (from the loop's own hook, so no stall can move it): the next send
    fails with the kernel's own message, the loop stops with BUS_ERROR. The limits (at least 1 s of stale feedback
    and of overruns, a 2 s drive watchdog) leave no stall a way to stop the loop before that tick."""
    lim = limits("functional")
    assert lim.periods(0.001) > 200
    watchdog = 30.0 if SLOW_VM else lim.watchdog
    args = ["--scenario", "paper-multi", "--socketcan", "vcan1", "--watchdog", str(watchdog)]
    cfg = robot_config_for(
        load_scenario("paper-multi"),
        bus=BusConfig(interface=interface, channel="vcan1"),
        loop=lim.loop_config(20.0),
        drive=lim.drive_config(),
    )
    messages: list[str] = []
    downed: list[float] = []

    def take_down(t: float, loop: Any) -> None:
        if loop.ticks >= 200 and not downed:
            subprocess.run(["ip", "link", "set", "vcan1", "down"], check=True)
            downed.append(t)

    try:
        with spawned(*args, ready="SOCKETCAN"):
            rep = run_robot(cfg, log=messages.append, log_path=tmp_path / "down.mcap", on_tick=take_down)
    finally:
        subprocess.run(["ip", "link", "set", "vcan1", "up"], check=True)
    assert downed, (rep.result, messages, lim.describe())
    assert rep.status == Status.BUS_ERROR, (rep.result, messages, lim.describe())
    assert rep.counters["ticks"] == 201  # the tick after the link went down
    text = "\n".join(messages)
    assert "Network is down" in text, text  # the interface's own message (ENETDOWN)
    if interface == "raw" and "receive error" in rep.stop_reason:
        # The receiver thread may see the link go down before the tick's send fails, or after it (a race between
        # two threads): when it did, the stop says so, with the count.
        assert "receive error: [Errno 100] Network is down (1 receive error" in rep.stop_reason, rep.stop_reason
    from wmr_rt.flightlog.reader.reader import load

    log = load(tmp_path / "down.mcap")
    assert log.finished


def test_error_frames_are_counted_and_ignored() -> None:
    """An error frame (CAN_ERR_FLAG) from the bus reaches neither the drive decoder nor the controller."""
    import socket

    io = RawCanIO.open("vcan0")
    err_filter = getattr(socket, "CAN_RAW_ERR_FILTER", 2)  # linux/can/raw.h
    io.sock.setsockopt(socket.SOL_CAN_RAW, err_filter, struct.pack("=I", 0x1FFFFFFF))  # deliver every error class
    tx = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
    try:
        tx.bind(("vcan0",))
        tx.send(struct.pack("=IB3x8s", CAN_ERR_FLAG | 0x040, 8, bytes(8)))  # CAN_ERR_BUSOFF
        calls: list[int] = []

        def handler(node: int, cmd: int, data: Any, dlc: int) -> int:
            calls.append(node)
            return 0

        deadline = time.monotonic() + 2.0
        while io.ignored < 1 and time.monotonic() < deadline:
            io.poll(handler)
            time.sleep(0.001)
        assert io.ignored == 1 and calls == []
    finally:
        tx.close()
        io.close()


def _receiver(io: RawCanIO) -> Any:
    return io._thread


def test_raw_can_io_close_is_bounded_on_vcan() -> None:
    """A raw CAN socket has no shutdown(): close() must still end the receiver blocked in recv, promptly."""
    io = RawCanIO.open("vcan0")
    io.poll(lambda *f: 0)  # the receiver runs, blocked on a silent bus
    rx = _receiver(io)
    assert rx is not None and rx.is_alive()
    time.sleep(0.05)
    t0 = time.monotonic()
    io.close()
    took = time.monotonic() - t0
    assert not rx.is_alive(), "the receiver thread outlived close()"
    assert took < 2.0, f"close() took {took:.3f} s"  # its receive timeout is 0.1 s: a margin for a busy machine


def test_raw_receiver_survives_the_interface_going_down() -> None:
    """vcan1 down (ENETDOWN on the receiver) and up again: the error is counted and named, feedback resumes."""
    import can

    io = RawCanIO.open("vcan1")
    peer = _bus("vcan1")
    got: list[bytes] = []

    def handler(node: int, cmd: int, data: Any, dlc: int) -> int:
        got.append(bytes(data[:dlc]))
        return 0

    def exchange(payload: bytes) -> bool:
        peer.send(can.Message(arbitration_id=0x009, data=payload, is_extended_id=False))
        deadline = time.monotonic() + 2.0
        while payload not in got and time.monotonic() < deadline:
            io.poll(handler)
            time.sleep(0.001)
        return payload in got

    try:
        assert exchange(b"\x01" * 8)
        subprocess.run(["ip", "link", "set", "vcan1", "down"], check=True)
        deadline = time.monotonic() + 2.0
        while io.rx_errors < 1 and time.monotonic() < deadline:
            time.sleep(0.005)
        assert io.rx_errors == 1, io.last_error
        assert io.last_error == "receive error: [Errno 100] Network is down (1 receive error, none received since)"
        subprocess.run(["ip", "link", "set", "vcan1", "up"], check=True)
        peer.shutdown()  # its socket holds the ENETDOWN too (its next send would fail with it): a fresh one
        peer = _bus("vcan1")
        assert exchange(b"\x02" * 8), (io.rx_errors, io.last_error)
        assert io.last_error.endswith("(1 receive error, 1 frames received since)")
        rx = _receiver(io)
        assert rx is not None and rx.is_alive()
    finally:
        subprocess.run(["ip", "link", "set", "vcan1", "up"], check=True)
        io.close()
        peer.shutdown()


def test_raw_receiver_gets_the_real_time_policy() -> None:
    """As root in the VM the policy really applies: SCHED_FIFO one above the loop, the loop's CPU."""
    from wmr_rt.loop import rt_setup

    io = RawCanIO.open("vcan0")
    req = rt_setup.RtRequest(realtime=True, priority=10, cpu=0, mlock=False, dma_latency=False, freeze_gc=False)
    try:
        threads = io.own_threads()
        ((name, tid),) = threads
        rep = rt_setup.apply(req, threads)
        try:
            assert f"{name} (thread {tid}): SCHED_FIFO priority 11" in rep.applied, (rep.applied, rep.warnings)
            assert os.sched_getscheduler(tid) == os.SCHED_FIFO
            assert os.sched_getparam(tid).sched_priority == 11
            assert os.sched_getaffinity(tid) == {0}
            assert os.sched_getscheduler(0) == os.SCHED_FIFO  # the calling (control) thread, at 10
        finally:
            rt_setup.restore(rep)
        assert os.sched_getscheduler(tid) == os.SCHED_OTHER
        assert os.sched_getscheduler(0) == os.SCHED_OTHER
    finally:
        io.close()


# --- the vendor's documented exchanges against the emulator process (tests/vendor_client.py) ------------------


def _vendor_emulator(*extra: str) -> Any:
    return spawned("--scenario", "paper-multi", "--socketcan", "vcan0", *extra, ready="SOCKETCAN ")


def test_vendor_discovery_addressing_and_parameter_access_over_vcan() -> None:
    from firmware_model.odrive_axis import DEFAULT_SERIAL_BASE
    from tests import vendor_client as vc

    with _vendor_emulator(), _bus() as bus:
        c = vc.VendorClient(bus, timeout=30.0)
        assert c.version(0)[4:7] == (0, 6, 10)
        found: dict[int, int] = {}
        for _ in range(20):  # can_enumerate.py repeats its request; the answers come as the process runs
            c.send(vc.BROADCAST, vc.ADDRESS, remote=True)
            msg = c.await_msg(None, vc.ADDRESS)
            found[int.from_bytes(bytes(msg.data[1:7]), "little")] = msg.data[0]
            if len(found) == 2:
                break
        assert found == {DEFAULT_SERIAL_BASE: 0, DEFAULT_SERIAL_BASE + 1: 1}
        c.set_address(DEFAULT_SERIAL_BASE + 1, 5)
        assert c.read(5, vc.NODE_ID) == 5
        c.write(5, vc.VEL_INTEGRATOR_LIMIT, 1.234)
        assert c.read(5, vc.VEL_INTEGRATOR_LIMIT) == pytest.approx(1.234, rel=1e-7)
        assert c.read(0, vc.VBUS_VOLTAGE) == 24.0
        assert struct.unpack("<ff", c.request(0, vc.GET_TEMPERATURE)) == (25.0, 25.0)
        assert c.request(0, vc.GET_IQ) == bytes(8) and c.request(0, vc.GET_POWERS) == bytes(8)


def test_vendor_closed_loop_from_saved_config_and_watchdog_fed_at_10_hz_over_vcan() -> None:
    """can_simple.py and can_watchdog.py against drives saved for velocity control, with their watchdog enabled
    over SDO: no Set_Controller_Mode, Set_Input_Vel re-sent at 10 Hz. The watchdog's timeout is the functional
    real-time limit's (a stall of the VM is not a failure); the feeding is at 10 Hz of the wall clock."""
    from tests import vendor_client as vc

    lim = limits("functional")
    with _vendor_emulator("--control-mode", "velocity"), _bus() as bus:
        c = vc.VendorClient(bus, timeout=30.0)
        assert c.read(0, vc.ENABLE_WATCHDOG) is False  # the vendor's default
        c.write(0, vc.WATCHDOG_TIMEOUT, lim.watchdog)
        c.write(0, vc.ENABLE_WATCHDOG, True)
        assert c.read(0, vc.ENABLE_WATCHDOG) is True
        c.flush()
        c.set_state(0, vc.CLOSED_LOOP_CONTROL)
        assert c.await_state(0, vc.CLOSED_LOOP_CONTROL) == (0, vc.CLOSED_LOOP_CONTROL, 0)
        for _ in range(20):
            c.set_velocity(0, 1.0)
            time.sleep(0.1)
        error, state, _ = c.await_state(0, vc.CLOSED_LOOP_CONTROL)
        assert (error, state) == (0, vc.CLOSED_LOOP_CONTROL), lim.describe()
        assert c.encoder(0)[1] > 0.0
        c.set_state(0, vc.IDLE)
        assert c.await_state(0, vc.IDLE)[1] == vc.IDLE
