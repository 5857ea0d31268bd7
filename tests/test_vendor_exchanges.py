"""The emulated ODrive against clients written from the vendor's documented exchanges (tests/vendor_client.py):
discovery and addressing (Address 0x06), parameter access (RxSdo 0x04 / TxSdo 0x05), closed loop from the saved
configuration without Set_Controller_Mode (can_simple.py), velocity commands with the watchdog on, fed at 10 Hz
(can_watchdog.py), and the diagnostic Get_* messages; over python-can's ``virtual`` bus, the emulator's clock
simulated (moved by the client's waits), so nothing depends on the machine's speed. The same over SocketCAN vcan:
tests/test_socketcan.py (``-k vendor``). Frame payloads are checked against literal bytes from the vendor's
layouts and the 0.5.6 DBC.

Also the README route "standalone emulator + the robot's own config": ``python -m hil.emulator_main --scenario
paper-multi --slcan-pty`` and ``wmr-rt run`` with a copy of configs/robot.toml on that slcan adapter.
"""

from __future__ import annotations

import itertools
import json
import re
import struct
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from firmware_model.endpoints import BY_PATH, ENDPOINTS
from firmware_model.odrive_axis import DEFAULT_SERIAL_BASE
from hil.emulator import DriveEmulator, PythonCanPort
from hil.emulator_main import build_parser, prepare, spawned
from hil.scenario import load_scenario
from tests import vendor_client as vc
from tests.rt_limits import Limits, judge, machine_stalls
from wmr_rt.drive.odrive_can import Version

ROOT = Path(__file__).resolve().parents[1]
_channels = itertools.count()


class SimRig:
    """The emulator (plant + two axes) on a python-can virtual bus, its clock moved only by :meth:`pump`."""

    def __init__(self, version: Version = Version.V0_6, **kw: Any) -> None:
        import can

        channel = f"wmr-rt-vendor-{next(_channels)}"
        self.bus_emu = can.Bus(interface="virtual", channel=channel)
        self.bus_client = can.Bus(interface="virtual", channel=channel)
        self.port = PythonCanPort(self.bus_emu)
        kw.setdefault("encoder_period", 0.01)  # ODrive's default encoder_msg_rate_ms (10)
        self.emu = DriveEmulator(load_scenario("paper-multi"), self.port.emit, version=version, **kw)
        self.port.emulator = self.emu
        self.h = self.emu.h
        self.t = 0.0
        self.emu.advance_to(0.0)
        self.client = vc.VendorClient(self.bus_client, self.pump)

    def pump(self, dt: float) -> None:
        """Deliver the client's frames, then move the emulator's clock on by ``dt`` [s] one control period at a
        time (delivering frames between periods)."""
        self.port.pump()
        end = self.t + dt
        while self.t < end - 1e-12:
            self.t = min(end, self.t + self.h)
            self.emu.advance_to(self.t)
            self.port.pump()

    def close(self) -> None:
        self.bus_client.shutdown()
        self.bus_emu.shutdown()


@pytest.fixture
def rig_factory() -> Iterator[Any]:
    rigs: list[SimRig] = []

    def make(version: Version = Version.V0_6, **kw: Any) -> SimRig:
        rigs.append(SimRig(version, **kw))
        return rigs[-1]

    yield make
    for r in rigs:
        r.close()


SERIAL0, SERIAL1 = DEFAULT_SERIAL_BASE + 0, DEFAULT_SERIAL_BASE + 1


def test_discovery_answers_node_id_and_serial_number(rig_factory: Any) -> None:
    rig = rig_factory()
    c = rig.client
    c.flush()
    c.send(vc.BROADCAST, vc.ADDRESS, remote=True)  # arbitration id 0x7E6, as can_enumerate.py sends it
    replies = {m.arbitration_id: bytes(m.data) for m in c.pending() if m.arbitration_id & 0x1F == vc.ADDRESS}
    # Node id, 48-bit serial number little-endian, connection id: node 0 = 0x574D52000000, node 1 = ...01.
    assert replies == {
        0x006: b"\x00\x00\x00\x00\x52\x4d\x57\x00",
        0x026: b"\x01\x01\x00\x00\x52\x4d\x57\x00",
    }
    # An Address request to one node's own id is answered by that node alone.
    assert c.request(1, vc.ADDRESS) == b"\x01\x01\x00\x00\x52\x4d\x57\x00"


def test_set_node_id_by_serial_number_then_save_and_reboot(rig_factory: Any) -> None:
    rig = rig_factory()
    c = rig.client
    c.set_address(SERIAL1, 5)  # b"\x05" + serial: what can_enumerate.py's set_address_msg sends to 0x7E6
    assert c.discover() == {SERIAL0: 0, SERIAL1: 5}
    c.flush()
    rig.pump(0.25)  # heartbeats now come from node 5, none from node 1
    ids = {m.arbitration_id for m in c.pending() if m.arbitration_id & 0x1F == vc.HEARTBEAT}
    assert ids == {0x001, 0x0A1}
    assert c.read(5, vc.NODE_ID) == 5
    # Giving node 0's id to the other ODrive: the one that had it vacates it (unaddressed, 0x3F, no heartbeat).
    c.set_address(SERIAL1, 0)
    assert c.discover() == {SERIAL0: 0x3F, SERIAL1: 0}
    c.set_address(SERIAL0, 1)
    assert c.discover() == {SERIAL0: 1, SERIAL1: 0}
    # A reboot without saving powers up from the saved configuration (nodes 0 and 1 as shipped) ...
    c.send(vc.BROADCAST, vc.REBOOT, b"\x00")
    assert c.discover() == {SERIAL0: 0, SERIAL1: 1}
    # ... and Reboot with action 1 (save_configuration) keeps a new node id over the reboot.
    c.set_address(SERIAL1, 7)
    c.send(7, vc.REBOOT, b"\x01")
    c.send(7, vc.REBOOT, b"\x00")
    assert c.discover() == {SERIAL0: 0, SERIAL1: 7}


def test_parameter_access_as_the_vendor_example(rig_factory: Any) -> None:
    rig = rig_factory()
    c = rig.client
    # The example's version check: Get_Version with an empty data frame; fw 0.6.10 at bytes 4..6.
    assert c.version(0)[4:7] == (0, 6, 10)
    # Its write and read of axis0.controller.config.vel_integrator_limit (endpoint 387 = 0x0183, float).
    assert struct.pack("<BHB", vc.OPCODE_READ, 387, 0) == b"\x00\x83\x01\x00"
    c.write(0, vc.VEL_INTEGRATOR_LIMIT, 1.234)
    assert c.pending() == []  # firmware before 0.6.11 does not confirm a write
    assert c.read(0, vc.VEL_INTEGRATOR_LIMIT) == pytest.approx(1.234, rel=1e-7)
    assert rig.emu.axes[0].cfg.vel_integrator_limit == pytest.approx(1.234, rel=1e-7)
    assert c.read(1, vc.VEL_INTEGRATOR_LIMIT) == float("inf")  # the other ODrive's is its own
    assert c.read(0, vc.VBUS_VOLTAGE) == 24.0
    # TxSdo's layout: reserved, endpoint id, reserved, the value (24.0 f32 = 0x41C00000).
    c.flush()
    c.send(0, vc.RX_SDO, b"\x00\x01\x00\x00")
    assert bytes(c.await_msg(0, vc.TX_SDO).data) == b"\x00\x01\x00\x00\x00\x00\xc0\x41"
    # Writing the controller mode over SDO, a uint8 enum (velocity control = 2).
    c.write(0, vc.CONTROL_MODE, 2)
    assert c.read(0, vc.CONTROL_MODE) == 2 and rig.emu.axes[0].control_mode == 2
    # An unknown endpoint and a write to a read-only one get no answer; the value stays.
    c.send(0, vc.RX_SDO, struct.pack("<BHB", vc.OPCODE_READ, 9999, 0))
    c.write(0, vc.VBUS_VOLTAGE, 12.0)
    assert c.pending() == []
    assert c.read(0, vc.VBUS_VOLTAGE) == 24.0


def test_a_write_is_confirmed_from_firmware_0_6_11(rig_factory: Any) -> None:
    rig = rig_factory(saved={"firmware": (0, 6, 11)})
    c = rig.client
    c.flush()
    c.write(1, vc.VEL_INTEGRATOR_LIMIT, 2.5)
    msg = c.await_msg(1, vc.TX_SDO)
    assert bytes(msg.data) == b"\x00\x83\x01\x00" + struct.pack("<f", 2.5)


def test_every_endpoint_reads_back_with_its_type(rig_factory: Any) -> None:
    rig = rig_factory()
    c = rig.client
    for ep in ENDPOINTS.values():
        value = c.read(0, (ep.id, ep.format))
        assert value is not None, ep.path
    assert BY_PATH["axis0.controller.config.vel_integrator_limit"].id == 387


def test_closed_loop_from_the_saved_configuration_as_can_simple_py(rig_factory: Any) -> None:
    """can_simple.py: "Assumes that the ODrive is already configured for velocity control": Set_Axis_State
    CLOSED_LOOP_CONTROL, wait for the heartbeat to say so, Set_Input_Vel 1.0, print the encoder estimates. No
    Set_Controller_Mode is sent."""
    rig = rig_factory(saved={"control_mode": 2})
    c = rig.client
    for node in (0, 1):
        c.set_state(node, vc.CLOSED_LOOP_CONTROL)  # b"\x08\x00\x00\x00"
        error, state, result = c.await_state(node, vc.CLOSED_LOOP_CONTROL)
        assert (error, state, result) == (0, vc.CLOSED_LOOP_CONTROL, 0)
        c.set_velocity(node, 1.0, 0.0)
    rig.pump(2.0)
    for node in (0, 1):
        _, vel = c.encoder(node)
        assert vel > 0.01, (node, vel)  # the velocity loop drives the wheel forward
    # The emulator's default saved configuration is torque control with PASSTHROUGH: closed loop at once, and
    # Set_Input_Torque is applied.
    rig2 = rig_factory()
    c2 = rig2.client
    c2.set_state(0, vc.CLOSED_LOOP_CONTROL)
    assert c2.await_state(0, vc.CLOSED_LOOP_CONTROL) == (0, vc.CLOSED_LOOP_CONTROL, 0)
    c2.send(0, vc.SET_INPUT_TORQUE, struct.pack("<f", 2.0))
    assert rig2.emu.axes[0].torque == 2.0
    # A drive saved without a controller mode refuses, procedure result INVALID_STATE (13).
    rig3 = rig_factory(saved={"control_mode": None})
    rig3.client.flush()
    rig3.client.set_state(0, vc.CLOSED_LOOP_CONTROL)
    assert rig3.client.await_state(0, vc.IDLE)[1:] == (vc.IDLE, 13)


def test_startup_closed_loop_control(rig_factory: Any) -> None:
    rig = rig_factory(saved={"startup_closed_loop_control": True})
    assert rig.client.await_state(0, vc.CLOSED_LOOP_CONTROL)[1] == vc.CLOSED_LOOP_CONTROL
    assert rig.client.read(1, (189, "?")) is True


def test_velocity_with_the_watchdog_on_fed_at_10_hz_as_can_watchdog_py(rig_factory: Any) -> None:
    """can_watchdog.py: velocity control with the watchdog enabled, Set_Input_Vel re-sent periodically; here every
    0.1 s (10 Hz) of the emulator's clock, with the watchdog enabled over SDO at 0.25 s."""
    rig = rig_factory(saved={"control_mode": 2})
    c = rig.client
    # The vendor's default: the watchdog off.
    assert c.read(0, vc.ENABLE_WATCHDOG) is False and c.read(0, vc.WATCHDOG_TIMEOUT) == 0.0
    c.write(0, vc.WATCHDOG_TIMEOUT, 0.25)
    c.write(0, vc.ENABLE_WATCHDOG, True)
    assert c.read(0, vc.ENABLE_WATCHDOG) is True
    c.set_state(0, vc.CLOSED_LOOP_CONTROL)
    c.await_state(0, vc.CLOSED_LOOP_CONTROL)
    for _ in range(30):  # 3 s at 10 Hz
        c.set_velocity(0, 0.5)
        rig.pump(0.1)
    assert rig.emu.axes[0].state.name == "CLOSED_LOOP_CONTROL" and rig.emu.axes[0].error == 0
    rig.pump(0.3)  # no more commands: the watchdog disarms the axis
    error, state, _ = c.await_state(0, vc.IDLE)
    assert state == vc.IDLE and error == 0x01000000  # WATCHDOG_TIMER_EXPIRED
    # Without the watchdog (the other axis, as shipped), a 1 Hz client stays in closed loop.
    c.set_state(1, vc.CLOSED_LOOP_CONTROL)
    for _ in range(3):
        c.set_velocity(1, 0.5)
        rig.pump(1.0)
    assert rig.emu.axes[1].state.name == "CLOSED_LOOP_CONTROL"


def test_get_iq_temperature_powers_and_bus_voltage_current(rig_factory: Any) -> None:
    rig = rig_factory()
    c = rig.client
    # Idle: no current, no power; the ambient 25 deg C (f32 0x41C80000) on both thermistors.
    assert c.request(0, vc.GET_IQ) == bytes(8)
    assert c.request(0, vc.GET_TEMPERATURE) == b"\x00\x00\xc8\x41\x00\x00\xc8\x41"
    assert c.request(0, vc.GET_POWERS) == bytes(8)
    assert c.request(0, vc.GET_BUS_VOLTAGE_CURRENT) == b"\x00\x00\xc0\x41" + bytes(4)
    # 2 N m in closed loop: Iq = 2 / 0.04 N m/A = 50 A (setpoint and measured); the power is torque x speed.
    c.set_state(0, vc.CLOSED_LOOP_CONTROL)
    c.await_state(0, vc.CLOSED_LOOP_CONTROL)
    c.send(0, vc.SET_INPUT_TORQUE, struct.pack("<f", 2.0))
    rig.pump(0.5)
    assert struct.unpack("<ff", c.request(0, vc.GET_IQ)) == (50.0, 50.0)
    axis = rig.emu.axes[0]
    elec, mech = struct.unpack("<ff", c.request(0, vc.GET_POWERS))
    assert mech > 0.0 and mech == pytest.approx(2.0 * axis.vel * 2 * 3.141592653589793, rel=1e-5) and elec == mech
    vbus, ibus = struct.unpack("<ff", c.request(0, vc.GET_BUS_VOLTAGE_CURRENT))
    assert vbus == 24.0 and ibus == pytest.approx(elec / 24.0, rel=1e-5)
    # A motor model's readings replace the derived ones.
    axis.iq_measured, axis.motor_temperature = 49.0, 61.5
    assert struct.unpack("<ff", c.request(0, vc.GET_IQ)) == (50.0, 49.0)
    assert struct.unpack("<ff", c.request(0, vc.GET_TEMPERATURE)) == (25.0, 61.5)


def test_0_5_keeps_its_own_ids(rig_factory: Any) -> None:
    """0.5.6 has no Address, RxSdo, Get_Temperature or Get_Powers: its 0x06 is Set_Axis_Node_ID (u32), 0x04/0x05
    the encoder and sensorless errors, 0x15 the sensorless estimates, 0x1D the controller error (the 0.5.6 DBC)."""
    cantools = pytest.importorskip("cantools")
    db = cantools.database.load_file(str(ROOT / "tests" / "data" / "odrive-cansimple-0.5.6.dbc"))
    rig = rig_factory(Version.V0_5)
    c = rig.client
    assert c.discover() == {}
    c.send(0, vc.RX_SDO, struct.pack("<BHB", vc.OPCODE_READ, 1, 0))
    assert c.pending() == []  # 0.5's 0x04 handler answers an RTR or an empty frame only
    enc_error = db.decode_message("Axis0_Get_Encoder_Error", c.request(0, 0x04), decode_choices=False)
    assert enc_error == {"Encoder_Error": 0}
    decoded = db.decode_message("Axis0_Get_Iq", c.request(0, vc.GET_IQ))
    assert decoded == {"Iq_Setpoint": 0.0, "Iq_Measured": 0.0}
    vb = db.decode_message("Axis0_Get_Bus_Voltage_Current", c.request(0, vc.GET_BUS_VOLTAGE_CURRENT))
    assert vb == {"Bus_Voltage": 24.0, "Bus_Current": 0.0}
    c.flush()
    c.send(0, vc.GET_TEMPERATURE, remote=True)
    c.send(0, vc.GET_POWERS, remote=True)
    assert c.pending() == []
    # Set_Axis_Node_ID, encoded with the DBC: node 0 becomes node 6.
    c.send(0, vc.ADDRESS, db.encode_message("Axis0_Set_Axis_Node_ID", {"Axis_Node_ID": 6}))
    assert rig.emu.axes[0].node_id == 6
    assert c.request(6, vc.GET_IQ) == bytes(8)


def test_every_emulator_default_shows_in_help() -> None:
    text = " ".join(build_parser().format_help().split())  # unwrapped
    for action in build_parser()._actions:
        if action.option_strings and action.dest != "help":
            assert action.help, action.dest
    assert "(default: 0.1)" in text and "(default: torque)" in text and "(default: 0.01)" in text
    assert "enable_watchdog = False" in text and "2 ms with --slcan-pty" in text
    plain = prepare(["--slcan-pty"])
    assert plain.watchdog == 0.0 and plain.version is Version.V0_6 and plain.encoder_period is None
    robot = prepare(["--slcan-pty", "--robot", str(ROOT / "configs" / "robot.toml")])
    # configs/robot.toml: watchdog 0.1 s, stale limit 5 periods of 1 ms -> an estimate every 2 ms.
    assert robot.watchdog == 0.1 and robot.encoder_period == pytest.approx(0.002)
    assert prepare(["--slcan-pty", "--robot", str(ROOT / "configs" / "robot.toml"), "--watchdog", "0"]).watchdog == 0


def _loop_figures(out: str) -> tuple[float, float]:
    gap = re.search(r"longest gap between ticks ([0-9.]+) ms", out)
    median = re.search(r"step duration \[us\]\s+median\s+([0-9.]+)", out)
    return (float(gap.group(1)) * 1e-3 if gap else 0.0), (float(median.group(1)) * 1e-6 if median else 1.0)


def test_readme_route_standalone_emulator_and_the_robots_own_config(tmp_path: Path) -> None:
    """The README's route, as a user takes it: the emulator as its own process with its defaults only, and
    ``wmr-rt run`` with a copy of configs/robot.toml whose [bus] is that slcan adapter (its own limits: stale
    feedback after 5 ms, the watchdog 0.1 s). It completes; a stop is accepted only where a stall the run measured
    explains it (tests/rt_limits.py)."""
    summary_file = tmp_path / "emulator.json"
    with spawned("--scenario", "paper-multi", "--slcan-pty", "--summary", str(summary_file), ready="SLCAN_PTY ") as (
        _,
        line,
    ):
        text = (ROOT / "configs" / "robot.toml").read_text()
        text = text.replace('interface = "socketcan"', 'interface = "slcan"')
        text = text.replace('"can0"', json.dumps(line.split()[1]))
        text = re.sub(r"^sleep_after_open = [^#\n]*", "sleep_after_open = 0.0 ", text, flags=re.M)
        cfg = tmp_path / "robot.toml"
        cfg.write_text(text)
        cmd = [sys.executable, "-m", "wmr_rt.cli", "run", "--config", str(cfg), "--duration", "2", "--log", "none"]
        done = subprocess.run(cmd, capture_output=True, text=True, timeout=120, cwd=tmp_path, check=False)
    emulator = json.loads(summary_file.read_text())
    note = f"exit {done.returncode}: {done.stdout[-1500:]} {done.stderr[-1500:]}; emulator {emulator}"
    assert [a["state"] for a in emulator["axes"]] == ["IDLE", "IDLE"], note  # the shutdown reached the drives
    if done.returncode == 0:
        assert re.search(r"^run: completed after 2\.\d\d s", done.stdout, re.M), note
        return
    # robot.toml's own limits: a 5 ms stale limit and 10 overruns; judged as the real-time tests judge theirs.
    stop = re.search(r"safe stop: ([a-z_]+)", done.stdout + done.stderr)
    assert done.returncode == 3 and stop is not None, note
    from wmr_rt.status import Status

    code = Status[stop.group(1).upper()]
    gap, median = _loop_figures(done.stdout)
    lim = Limits(tolerance=0.005, stalls=machine_stalls(), purpose="configs/robot.toml")
    judge(
        lim,
        code=code,
        reason=stop.group(0),
        period=0.001,
        loop_gap=gap,
        peer_gap=emulator["max_gap"],
        step_median=median,
    )
