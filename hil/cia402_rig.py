"""Emulated CiA 402 drives on CANopen, served in lockstep on a scenario's plant (issue 29 item 2).

:class:`Cia402Drives` is one or two :class:`~firmware_model.cia402_node.Cia402Node` (two single-axis nodes, or one
dual-axis node) on their own canopen :class:`canopen.Network`, whose bus is the far end of an in-process pair
(:mod:`hil.inprocess_bus`), with the motors of a :class:`~hil.emulator.DriveEmulator` (the scenario's hardware profile:
its plant and motor models; the axes' CAN Simple side silent) behind the nodes' devices:

- :meth:`Cia402Drives.serve` (in the session's sleep): each axis's position, velocity and torque actual from its motor
  (in the drive's increments, per mille of the rated torque), then the robot's frames to the nodes (an RPDO waits for
  the SYNC, which applies it and sends the TPDOs), then each device's targets to its motor: OPERATION ENABLED in CST,
  the target torque; in CSV, the target velocity with the torque offset on the motor's velocity loop (the scenario's
  ``[controller.velocity]`` gains: the drive's own tuning); QUICK STOP ACTIVE, the velocity loop to rest (the quick
  stop ramp); any other state, no torque;
- :meth:`Cia402Drives.advance_to`: the plant and motors, each device's automatic transitions (fault reaction,
  the quick stop's end at rest), the nodes' heartbeats every 0x1017 ms on the simulated clock, and their heartbeat
  consumers of the master (0x1016).

:func:`run_cia402_lockstep` is a robot session over it in simulated time with ``[drive] protocol = "cia402"`` (the
session's sleep serves the nodes and advances the plant, as the CAN lockstep does with its emulator), and the faults a
harness injects: ``emcy_at`` (a node's over-current fault and its EMCY), ``silent_at`` (a node stops its heartbeat),
``sync_lost_at`` (a node stops answering SYNC), ``fault_at_bringup`` (a node in FAULT when bring-up starts).
:class:`Cia402LoopRig` is the tick alone (the benchmark's and the allocation probe's).
"""

from __future__ import annotations

import itertools
import json
import math
import operator
import struct
from collections.abc import Callable
from dataclasses import dataclass, replace
from functools import partial
from pathlib import Path
from typing import Any, cast

import canopen

from firmware_model.ascii_board import closed_loop
from firmware_model.cia402_node import EDS, Cia402Node
from hil.emulator import DriveEmulator
from hil.hil_run import EMULATOR_WATCHDOG, robot_config_for
from hil.inprocess_bus import inprocess_buses
from hil.scenario import Scenario
from wmr_rt.config.controller import VELOCITY_LOOP_KINDS, WheelConfig, WheelsConfig
from wmr_rt.config.robot import Cia402Config, DriveConfig, LoopConfig, RobotConfig
from wmr_rt.config.trajectory import make_trajectory
from wmr_rt.drive.bringup import Timeouts
from wmr_rt.drive.cia402 import Mode, State
from wmr_rt.drive.cia402_drive import Cia402Drive
from wmr_rt.drive.frame_io import FrameIO, PythonCanIO, RawCanIO
from wmr_rt.drive.odrive_can import ControlMode
from wmr_rt.law.controller import Controller
from wmr_rt.loop.control_loop import ControlLoop
from wmr_rt.session import SIMULATED_EPOCH_NS, Harness, RobotSession, RunReport

#: The emulated drives' units: increments per motor turn (position; per s, the velocity).
INCREMENTS = 65536.0
#: The harness's heartbeat period [ms] (under the emulated drives' watchdog, EMULATOR_WATCHDOG).
HEARTBEAT_MS = 20
#: Single-axis nodes' ids (right, left); the dual-axis node's id.
SINGLE_NODES = (1, 2)
DUAL_NODE = 1
#: The real-time runs' virtual-bus channels (one per run: a channel is process-wide).
_CHANNELS = itertools.count()
#: EMCY error code of the injected fault: over-current (CiA 402).
EMCY_OVERCURRENT = 0x2310


def _noop(*_a: Any) -> None:
    return None


def rated_milli(sc: Scenario) -> int:
    """The emulated drives' rated torque 0x6076 [mN m]: the wheels' torque limit is 30 000 per mille (int16 room)."""
    lim = max(sc.wheels.right.torque_limit, sc.wheels.left.torque_limit)
    return max(1, math.ceil(lim * 1000.0 / 30.0))


class _PeriodicNone:
    """What the LocalNode's heartbeat task gets on a lockstep bus: nothing periodic (the harness sends them)."""

    def stop(self) -> None:
        return None

    def modify_data(self, msg: Any) -> None:
        return None


class _NodeBus:
    """The nodes' canopen Network's bus: the far end of the in-process pair."""

    def __init__(self, bus: Any) -> None:
        self.bus = bus
        self.channel_info = "lockstep"
        self.mute: set[int] = set()  # COB-IDs the wire drops (a node that stopped its heartbeat, or its TPDOs)

    def send(self, msg: Any, timeout: float | None = None) -> None:
        if msg.arbitration_id in self.mute:
            return
        self.bus.send(msg)

    def send_periodic(self, msg: Any, period: float, *a: Any, **k: Any) -> _PeriodicNone:
        return _PeriodicNone()


class Cia402Drives:
    """The emulated CiA 402 node(s) on a scenario's motors and plant (module docstring)."""

    def __init__(self, sc: Scenario, bus: Any, dual: bool = True) -> None:
        self.scenario = sc
        self.emulator = DriveEmulator(
            sc, _noop, encoder_period=0.0, heartbeat_period=0.0, torques_period=0.0, watchdog_timeout=0.0
        )
        self.h = sc.controller.period
        self.bus = bus
        self.wire = _NodeBus(bus)
        self.network = canopen.Network(cast(Any, self.wire))  # never connect()-ed: the harness delivers its frames
        self.dual = dual
        self.rated = rated_milli(sc)
        ids = (DUAL_NODE,) if dual else SINGLE_NODES
        self.nodes = [Cia402Node(self.network, n, EDS, axes=2 if dual else 1) for n in ids]
        # (node, axis) per wheel, right then left
        self.wheel_axes = [(self.nodes[0], 0), (self.nodes[0], 1)] if dual else [(self.nodes[0], 0), (self.nodes[1], 0)]
        for node in self.nodes:
            for axis in range(len(node.devices)):
                node.node.set_data(0x6076 + 0x800 * axis, 0, struct.pack("<I", self.rated), check_writable=False)
        vel = sc.controller.velocity
        gains = (vel.vel_gain, vel.vel_integrator_gain) if vel.vel_gain > 0.0 else None
        for motor in self.emulator.axes:
            # The drive's own velocity loop tuning (CSV and the quick stop ramp): the scenario's velocity gains where
            # it has them, else the firmware's defaults (which torque mode's velocity limit also uses).
            if gains is not None:
                motor.vel_gain, motor.vel_integrator_gain = gains
            closed_loop(motor)  # the motor's power stage on; the device's state says what it gets
        self.now = 0.0
        self.next_heartbeat = 0.0
        self.silent: set[int] = set()  # node ids that stopped their heartbeat
        self.deaf_to_sync: set[int] = set()  # node ids that stopped answering SYNC
        self.frames_in = 0
        self.frames_out = 0
        self.booted = False
        # [s, the session's clock] since when no axis has been in OPERATION ENABLED (NaN: one is): the safe stop's
        # effect at the drives (the fault campaign's "zero")
        self.off_since = math.nan

    def boot(self) -> None:
        """Power-on: every node's boot-up message, PRE-OPERATIONAL."""
        for node in self.nodes:
            node.boot()
        self.booted = True

    # --- the cyclic exchange ----------------------------------------------------------------------------------

    def _publish_actual(self) -> None:
        inc = INCREMENTS
        for (node, axis), motor in zip(self.wheel_axes, self.emulator.axes, strict=True):
            act = node.actual[axis]
            act[0] = round(motor.pos * inc)
            act[1] = round(motor.vel * inc)
            act[2] = max(-32768, min(32767, round(motor.torque * 1000.0 / (self.rated / 1000.0))))

    def _apply_targets(self) -> None:
        scale = self.rated / 1e6  # per mille -> N m
        for (node, axis), motor in zip(self.wheel_axes, self.emulator.axes, strict=True):
            dev = node.devices[axis]
            if dev.enabled and dev.mode == Mode.CST:
                motor.set_controller_mode(int(ControlMode.TORQUE_CONTROL), motor.input_mode)
                motor.set_input_torque(dev.target_torque * scale)
            elif dev.enabled and dev.mode == Mode.CSV:
                motor.set_controller_mode(int(ControlMode.VELOCITY_CONTROL), motor.input_mode)
                motor.input_vel = dev.target_velocity / INCREMENTS
                motor.set_input_torque(dev.torque_offset * scale)
            elif dev.braking:
                motor.set_controller_mode(int(ControlMode.VELOCITY_CONTROL), motor.input_mode)
                motor.input_vel = 0.0
                motor.set_input_torque(0.0)
            else:
                motor.set_controller_mode(int(ControlMode.TORQUE_CONTROL), motor.input_mode)
                motor.set_input_torque(0.0)

    def _deliver(self, can_id: int, data: bytes, is_remote: bool) -> None:
        self.frames_in += 1
        if can_id == 0x080:
            for node in self.nodes:
                if node.id in self.deaf_to_sync:
                    continue
                node._on_sync(can_id, data, self.now)
            return
        self.network.notify(can_id, cast(bytearray, data), self.now)

    def serve(self) -> None:
        """The motors' state into the nodes, the robot's frames to the nodes, the devices' targets to the motors."""
        self._publish_actual()
        self.bus.drain_frames(self._deliver)
        self._apply_targets()
        if any(node.devices[axis].enabled for node, axis in self.wheel_axes):
            self.off_since = math.nan
        elif math.isnan(self.off_since):
            self.off_since = self.now

    def advance_to(self, t: float) -> None:
        """The plant and motors to ``t`` [s]; the devices' automatic transitions; heartbeats and their consumers."""
        self.emulator.advance_to(t)
        self.now = t
        for (node, axis), motor in zip(self.wheel_axes, self.emulator.axes, strict=True):
            node.devices[axis].step(speed_abs=abs(motor.vel))
        if not self.booted:
            return
        while self.next_heartbeat <= t + 1e-9:
            for node in self.nodes:
                if node.id not in self.silent and node.node.nmt.state != "INITIALISING":
                    node.heartbeat()
            self.next_heartbeat += HEARTBEAT_MS / 1000.0
        for node in self.nodes:
            node.check_master(t)

    # --- faults -----------------------------------------------------------------------------------------------

    def stop_heartbeat(self, node_id: int) -> None:
        self.silent.add(node_id)

    def stop_answering_sync(self, node_id: int) -> None:
        self.deaf_to_sync.add(node_id)

    def node(self, node_id: int) -> Cia402Node:
        return next(n for n in self.nodes if n.id == node_id)

    def states(self) -> list[str]:
        return [
            f"node {node.id} axis {axis}: {node.devices[axis].state.name}"
            for node in self.nodes
            for axis in range(len(node.devices))
        ]


def cia402_config(
    sc: Scenario, duration: float, dual: bool = True, stale_periods: int = 5, rated_torque: float = 0.0
) -> RobotConfig:
    """A scenario's robot on ``[drive] protocol = "cia402"``: one dual-axis node (``dual``) or two single-axis
    nodes, the harness's EDS, :data:`HEARTBEAT_MS`."""
    if dual:
        c = Cia402Config(
            node=DUAL_NODE,
            axes=2,
            heartbeat_ms=HEARTBEAT_MS,
            eds=str(EDS),
            increments_per_turn=INCREMENTS,
            rated_torque=rated_torque,
        )
        wheels = sc.wheels  # node_id 0 and 1: the axes
    else:
        c = Cia402Config(
            nodes=SINGLE_NODES,
            heartbeat_ms=HEARTBEAT_MS,
            eds=str(EDS),
            increments_per_turn=INCREMENTS,
            rated_torque=rated_torque,
        )
        wheels = WheelsConfig(
            right=replace(sc.wheels.right, node_id=SINGLE_NODES[0]),
            left=replace(sc.wheels.left, node_id=SINGLE_NODES[1]),
        )
    cfg = robot_config_for(
        sc,
        loop=LoopConfig(duration=duration, command_gap=0.5 * EMULATOR_WATCHDOG),
        drive=DriveConfig(watchdog_timeout=EMULATOR_WATCHDOG, protocol="cia402", stale_periods=stale_periods, cia402=c),
    )
    return replace(cfg, wheels=wheels)


@dataclass
class Cia402Run:
    """What a lockstep run over the emulated CiA 402 drives gave."""

    report: RunReport
    session: RobotSession
    drives: Cia402Drives
    plant: Any  # the true plant at the end
    frames_to_drives: int
    frames_from_drives: int
    ticks: int
    max_error: float  # [m] the largest |h_d - h| of the true plant after 5 s
    rms_error: float  # [m] its RMS after 5 s (NaN: a run shorter than that)
    states: list[str]  # each axis's CiA 402 state at the end
    frames: list[tuple[float, int, bytes]]  # the robot's frames (time, id, data) as the nodes received them
    wire_bits: float = 0.0  # with count_bits: every frame of the run both ways, in exact bits (hil.wire.frame_bits)


def run_cia402_lockstep(
    sc: Scenario,
    duration: float,
    dual: bool = True,
    log_path: str | Path | None = None,
    emcy_at: float = math.inf,
    silent_at: float = math.inf,
    sync_lost_at: float = math.inf,
    fault_at_bringup: bool = False,
    record_frames: bool = False,
    cfg: RobotConfig | None = None,
    count_bits: bool = False,
    fault_node: int = 0,
    on_tick_hook: Callable[[float, ControlLoop, Cia402Drives], None] | None = None,
) -> Cia402Run:
    """The session over the emulated node(s) in simulated time (module docstring); the faults hit ``fault_node``
    (0: the right wheel's node; a fault's EMCY on its first axis). ``on_tick_hook(t, loop, drives)`` after every
    tick (the fault campaign's)."""
    bus_robot, bus_emu = inprocess_buses()
    bits = [0.0]
    if count_bits:
        from hil.wire import frame_bits

        for bus in (bus_robot, bus_emu):

            def counting(msg: Any, timeout: float | None = None, _send: Any = bus.send) -> None:
                bits[0] += frame_bits(msg.arbitration_id, msg.data)
                _send(msg, timeout)

            bus.send = counting  # type: ignore[method-assign]
    now = [0.0]
    clock = cast(Callable[[], float], partial(operator.getitem, now, 0))
    bus_emu.stamp_with(clock)
    drives = Cia402Drives(sc, bus_emu, dual)
    target = fault_node or drives.nodes[0].id
    frames: list[tuple[float, int, bytes]] = []
    if record_frames:
        inner = drives._deliver

        def deliver(can_id: int, data: bytes, is_remote: bool) -> None:
            frames.append((now[0], can_id, data))
            inner(can_id, data, is_remote)

        drives._deliver = deliver  # type: ignore[method-assign]
    if fault_at_bringup:
        dev = drives.node(target).devices[0]
        dev.fault(EMCY_OVERCURRENT)
        dev.step()  # FAULT, resettable
    drives.boot()
    plant = drives.emulator.plant
    worst = [0.0]
    sq = [0.0, 0.0]
    ticks = [0]
    faults = {"emcy": emcy_at, "silent": silent_at, "sync": sync_lost_at}

    def sim_sleep(dt: float) -> None:
        drives.serve()
        t = now[0]
        if dt > 0.0:
            t += dt
            now[0] = t
        drives.advance_to(t)

    def on_tick(t: float, loop: ControlLoop) -> None:
        ticks[0] += 1
        if t >= faults["emcy"]:
            faults["emcy"] = math.inf
            drives.node(target).fault(EMCY_OVERCURRENT, axis=0)
        if t >= faults["silent"]:
            faults["silent"] = math.inf
            drives.stop_heartbeat(target)
        if t >= faults["sync"]:
            faults["sync"] = math.inf
            drives.stop_answering_sync(target)
        if t >= 5.0:  # after the initial transient: the true plant against the reference (the HIL tests' metric)
            ref = loop.controller.ref
            err = math.hypot(ref[0] - plant.x, ref[1] - plant.y)
            sq[0] += err * err
            sq[1] += 1.0
            worst[0] = max(worst[0], err)
        if on_tick_hook is not None:
            on_tick_hook(t, loop, drives)

    cfg = cfg or cia402_config(sc, duration, dual)
    io = PythonCanIO(bus_robot, stamps="session")
    harness = Harness(
        io=io,
        clock=clock,
        sleep=sim_sleep,
        epoch_ns=SIMULATED_EPOCH_NS,
        on_tick=on_tick,
        simulated=True,
        timeouts=Timeouts(),
        channel="virtual",
    )
    session = RobotSession(cfg, harness, log=lambda m: None, log_path=log_path)
    try:
        session.execute()
    finally:
        io.close()
        bus_robot.shutdown()
        bus_emu.shutdown()
    assert session.report is not None
    rms = math.sqrt(sq[0] / sq[1]) if sq[1] else math.nan
    return Cia402Run(
        session.report,
        session,
        drives,
        plant,
        drives.frames_in,
        drives.frames_out,
        ticks[0],
        worst[0],
        rms,
        drives.states(),
        frames,
        bits[0],
    )


class Cia402LoopRig:
    """The tick alone over the in-process pair: the nodes started and enabled by hand (what bring-up does over
    SDO), the loop activated; :meth:`serve` before each tick answers the last tick's SYNC and runs the plant to
    ``t``."""

    def __init__(self, sc: Scenario, dual: bool = True) -> None:
        self.scenario = sc
        self.h = sc.controller.period
        # one block of ring slots: every (slot, frame length) pair the tick uses is met within the warm-up
        self.bus_robot, self.bus_emu = inprocess_buses(blocks=1)
        self.drives = Cia402Drives(sc, self.bus_emu, dual)
        self.io = PythonCanIO(self.bus_robot, stamps="poll")
        self.controller = Controller(sc.robot, sc.controller, make_trajectory(sc.trajectory))
        kind = sc.controller.kind
        cfg = cia402_config(sc, 0.0, dual)
        wheels: tuple[WheelConfig, WheelConfig] = (cfg.wheels.right, cfg.wheels.left)
        self.drive = Cia402Drive(
            self.io,
            wheels[0],
            wheels[1],
            cfg.drive.cia402.node_ids(),
            kind=kind,
            velocity=sc.controller.velocity if kind in VELOCITY_LOOP_KINDS else None,
            rated_torque=self.drives.rated / 1000.0,
            increments_per_turn=INCREMENTS,
            heartbeat_every=max(1, round(HEARTBEAT_MS / 1000.0 / self.h)),
            consumer_ticks=1e9,
        )
        self.loop = ControlLoop(self.controller, self.drive)
        mode = Mode.CSV if kind in VELOCITY_LOOP_KINDS else Mode.CST
        for node in self.drives.nodes:
            node.start()  # OPERATIONAL with the EDS's mappings: remapped below as bring-up would
        for node, axis in self.drives.wheel_axes:
            dev = node.devices[axis]
            dev.mode = int(mode)
            for cw in (0x06, 0x07, 0x0F):
                dev.write_controlword(cw)
            assert dev.state is State.OPERATION_ENABLED
        self._remap()
        if self.drive.velocity_mode:
            self.drive.encode_velocity(0.0, 0.0)
        else:
            self.drive.encode(0.0, 0.0)
        self.drive.send()
        self.drives.serve()
        self.drive.poll()
        init = sc.initial
        self.loop.activate(init.x, init.y, init.heading)

    def _remap(self) -> None:
        """The robot's PDO layouts written into the nodes' dictionaries (bring-up's SDO work, done locally)."""
        from wmr_rt.drive.cia402 import feedback_layout, pdo_cobs, state_layout

        for node in self.drives.nodes:
            ln = node.node
            for comm in (0x1400, 0x1401, 0x1800, 0x1801, 0x1802, 0x1803):  # every PDO off, then the used ones on
                cob = int(struct.unpack("<I", ln.get_data(comm, 1))[0])
                ln.set_data(comm, 1, struct.pack("<I", 0x80000000 | cob), check_writable=False)
        for w in (self.drive.right, self.drive.left):
            ln = next(n for n in self.drives.nodes if n.id == w.node).node
            rx, fb, st = pdo_cobs(w.node, w.axis)
            for comm, mapping, cob, layout in (
                (0x1400 + w.axis, 0x1600 + w.axis, rx, w.rpdo),
                (0x1800 + 2 * w.axis, 0x1A00 + 2 * w.axis, fb, feedback_layout(w.axis)),
                (0x1801 + 2 * w.axis, 0x1A01 + 2 * w.axis, st, state_layout(w.axis)),
            ):
                ln.set_data(mapping, 0, bytes([len(layout.entries)]), check_writable=False)
                for i, e in enumerate(layout.entries, start=1):
                    bits = {"int8": 8, "uint8": 8, "int16": 16, "uint16": 16, "int32": 32, "uint32": 32}[e.type]
                    word = (e.index << 16) | (e.subindex << 8) | bits
                    ln.set_data(mapping, i, struct.pack("<I", word), check_writable=False)
                ln.set_data(comm, 1, struct.pack("<I", cob), check_writable=False)
        for node in self.drives.nodes:
            node._load_pdos()

    def serve(self, t: float) -> None:
        self.drives.serve()
        self.drives.advance_to(t)

    def close(self) -> None:
        self.io.close()
        self.bus_robot.shutdown()
        self.bus_emu.shutdown()


@dataclass
class Cia402RealtimeRun:
    """A real-time run of :func:`run_cia402_realtime`: the report, the server's summary
    (:meth:`~hil.cia402_server.Cia402Server.summary`: its longest gap, SYNCs, each node's state) and, with the server
    in-process, the tracking over the run: RMS and worst ||h_d - h|| after 5 s, h the plant's (the server thread's
    latest); NaN with the server in its own process."""

    report: RunReport
    summary: dict[str, Any]
    ticks: int
    rms: float
    worst: float


def run_cia402_realtime(
    sc: Scenario,
    duration: float,
    stale_periods: int = 5,
    watchdog_timeout: float = EMULATOR_WATCHDOG,
    consumer_ms: int = 0,
    max_consecutive_overruns: int = 50,
    timeouts: Timeouts | None = None,
    log_path: str | Path | None = None,
    interface: str = "virtual",
) -> Cia402RealtimeRun:
    """The scenario's robot on ``[drive] protocol = "cia402"`` (two single-axis nodes) in REAL TIME against
    :class:`~hil.cia402_server.Cia402Server` on its own clock: the robot's bring-up (NMT, SDO, PDO mapping, the 402
    state machine), its PDOs and SYNC per tick on the system's clock, the nodes' heartbeats and the master's heartbeat
    consumed both ways. ``watchdog_timeout``: the drives' consumer of the master's heartbeat; ``consumer_ms``: the
    robot's of the drives' (0: three heartbeats). ``interface``: ``"virtual"`` (python-can's in-process bus, the
    server in a thread), ``"socketcan"`` or ``"raw"`` (vcan0, the server in its own process as on a bench, so that
    it does not share the robot's interpreter; the robot through python-can's socketcan, or through its own raw
    AF_CAN socket, what it uses on a robot)."""
    import signal

    import can

    from hil.cia402_server import CanBusTransport, Cia402Server, spawned

    cfg = cia402_config(sc, duration, dual=False, stale_periods=stale_periods)
    cfg = replace(
        cfg,
        drive=replace(
            cfg.drive, watchdog_timeout=watchdog_timeout, cia402=replace(cfg.drive.cia402, consumer_ms=consumer_ms)
        ),
        loop=replace(cfg.loop, max_consecutive_overruns=max_consecutive_overruns, command_gap=0.5 * watchdog_timeout),
    )
    sq = [0.0, 0.0, 0.0]  # sum of squares, count, worst
    ticks = [0]

    def session_over(io: FrameIO, plant: Any) -> RobotSession:
        def on_tick(t: float, loop: ControlLoop) -> None:
            ticks[0] += 1
            if t >= 5.0 and plant is not None:
                ref = loop.controller.ref
                err = math.hypot(ref[0] - plant.x, ref[1] - plant.y)
                sq[0] += err * err
                sq[1] += 1.0
                sq[2] = max(sq[2], err)

        harness = Harness(io=io, on_tick=on_tick, timeouts=timeouts or Timeouts(), channel=interface)
        return RobotSession(cfg, harness, log=lambda m: None, log_path=log_path)

    if interface == "virtual":
        channel = f"cia402-rt-{next(_CHANNELS)}"
        bus_emu = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
        bus_robot = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
        io: FrameIO = PythonCanIO(bus_robot)
        try:
            server = Cia402Server(
                CanBusTransport(bus_emu), nodes=SINGLE_NODES, scenario=sc, increments_per_turn=INCREMENTS
            )
            session = session_over(io, server.plant)
            server.start()
            try:
                session.execute()
            finally:
                server.stop()  # re-raises what the server thread died of, after the session's shutdown
            summary = server.summary()
        finally:
            io.close()
            bus_robot.shutdown()
            bus_emu.shutdown()
    else:
        args = ["--scenario", sc.name, "--interface", "socketcan", "--channel", "vcan0"]
        args += ["--nodes", *(str(n) for n in SINGLE_NODES), "--increments-per-turn", str(INCREMENTS)]
        with spawned(*args, ready="CIA402 socketcan vcan0") as (proc, _line):
            bus = can.Bus(interface="socketcan", channel="vcan0") if interface == "socketcan" else None
            io = PythonCanIO(bus) if bus is not None else RawCanIO.open("vcan0")
            try:
                session = session_over(io, None)
                session.execute()
            finally:
                io.close()
                if bus is not None:
                    bus.shutdown()
            proc.send_signal(signal.SIGTERM)
            out, err = proc.communicate(timeout=30)
        if proc.returncode != 0:
            raise RuntimeError(f"the CiA 402 server process exited {proc.returncode}: {err.strip()[-500:]}")
        summary = json.loads(out.strip().splitlines()[-1])
    assert session.report is not None
    rms = math.sqrt(sq[0] / sq[1]) if sq[1] else math.nan
    return Cia402RealtimeRun(session.report, summary, ticks[0], rms, sq[2])
