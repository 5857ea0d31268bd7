"""Emulated CiA 402 drives served in real time on their own clock (issue 29 item 4, the CANopen family's real-time
HIL): one or two :class:`~firmware_model.cia402_node.Cia402Node` axes on the hardware profile's plant and motors.

    python -m hil.cia402_server --profile geared --channel vcan0 --interface socketcan --nodes 1 2
    python -m hil.cia402_server --profile hoverboard --interface slcan-pty --nodes 3
    python -m hil.cia402_server --profile geared --channel vcan0 --interface socketcan --nodes 1 2 \\
        --fault heartbeat-stop:node=1,start=5 --fault emcy:node=2,start=8,code=0x2310 \\
        --fault sync-loss:node=1,start=10 --fault drift:node=2,ppm=200

It prints one ready line, ``CIA402 INTERFACE CHANNEL nodes 1 2`` (``SLCAN_PTY /dev/pts/N`` with ``--interface
slcan-pty``: the adapter a master opens with python-can's ``slcan`` interface), serves until SIGTERM or SIGINT,
then zeroes the motor torques, writes a JSON summary (true pose of Pa, each node's NMT and 402 state, error code,
heartbeats, SYNCs, frames, the faults applied) to ``--summary`` or stdout and exits 0. Bad input is one line
``python -m hil.cia402_server: error: ...`` and exit status 2. A fault's ``start`` [s] counts from its node's first
NMT start (the master's bring-up), so a campaign's faults fall at the same point of every run. In-process (a
thread) it is :class:`Cia402Server` on any python-can bus (``virtual``, ``socketcan``, ``slcan``) or on an
:class:`~hil.slcan_server.SlcanPty`.

What each node does, on its own clock (:class:`NodeClock`: a drift in ppm, changed by the ``drift`` fault):

- **NMT** boot-up and PRE-OPERATIONAL at start (and again after an NMT reset), OPERATIONAL on the master's start;
- **heartbeat producer** every 0x1017 ms by the node's clock (canopen's own periodic task is replaced by it, so the
  ``heartbeat-stop`` fault silences it and drift moves it);
- **heartbeat consumer** of the master (0x1016 sub 1): the axis faults with EMCY 0x8130 when the master's
  heartbeat is older than its consumer time by the node's clock; the consumer then waits for the next heartbeat;
- **PDOs on SYNC**: at each SYNC the plant is brought to that instant, then the RPDOs of the window take effect and
  the TPDOs go out with the axis's state (:class:`~firmware_model.cia402_node.Cia402Node`); ``sync-loss`` makes
  the node ignore SYNC from its start time: its TPDOs stop;
- **EMCY** on faults (the ``emcy`` fault: its code, the axis to FAULT through FAULT REACTION ACTIVE).

The plant and motors (as :class:`hil.emulator.DriveEmulator` couples them): the scenario's true rigid body with the
profile's realism (:func:`hil.emulator.make_plant`), stepped one control period at a time with the mean rotor torque
of the drive cycles within it (the profile's drive rate) through the gearbox (ratio, efficiency). Each drive cycle
runs :class:`~firmware_model.motor.MotorModel` (current limit, current loop, bus voltage against the back-EMF,
cogging) on the torque the 402 state asks for: CST's target torque (0x6071, per mille of 0x6076, which the server
sets to the motor's torque at its current limit, ``current_lim * torque_constant``), CSV's velocity PI (the
profile's saved vel_gain and vel_integrator_gain) on target velocity 0x60FF, a quick stop's brake (the P part to
zero speed), else nothing (the bridge off). The first node drives the right wheel, the second the left (one node:
the left wheel is unpowered). 0x6064 and 0x606C are the motor's true position and speed in increments (the
profile's encoder cpr per motor turn, 8192 on ``ideal``), 0x6077 the torque the drive believes it applies
(configured torque constant times Iq) in per mille of 0x6076. The ``ideal`` profile has no motor model: the torque
asked is the torque applied, within the wheel's torque limit (0x6076's default there).

A frame a node's handler cannot take (a short NMT command, ...) is counted (``frame_errors`` in the summary) and
the nodes serve on. Not modelled: an encoder and its velocity estimate (0x606C is the true speed, quantised), CSP
(held at zero torque), a velocity or torque limit of the drive's own beyond the motor's current limit, the torque
offset 0x60B2, a dual-axis node (two nodes are two single-axis drives).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import select
import signal
import subprocess
import sys
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import FrameType
from typing import Any, Protocol

import can
import canopen

from firmware_model.cia402_node import EDS, Cia402Node
from firmware_model.motor import MotorModel
from hil.child import spawned_module
from hil.emulator import make_plant
from hil.plant import DiffDrivePlant
from hil.profiles import HardwareProfile, add_profile_argument, get_profile
from hil.scenario import Scenario, load_scenario, with_profile
from hil.slcan_server import SlcanPty
from wmr_rt.cli.outputs import OutputError, check_writable
from wmr_rt.config.controller import WheelConfig
from wmr_rt.config.loader import ConfigError
from wmr_rt.drive.cia402 import RATED_TORQUE, SYNC, Mode

PROG = "python -m hil.cia402_server"
_TWO_PI = 2.0 * math.pi
#: The fault hooks (:class:`NodeFault`).
KINDS = ("heartbeat-stop", "emcy", "sync-loss", "drift")
#: Increments per motor turn where the profile has no encoder (``ideal``).
IDEAL_INCREMENTS = 8192
#: The velocity PI's gains where the profile has no saved configuration (``ideal``): firmware 0.6's defaults.
IDEAL_VEL_GAINS = (0.16, 0.32)  # [N m/(turn/s)], [N m/turn]
#: A quick stop is done (transition 12 with option 1-3) once the motor has turned slower than this [turn/s] for
#: :data:`QUICK_STOP_STILL` [s] (not at a zero crossing: a gearbox's backlash bounces the motor through zero).
QUICK_STOP_REST = 0.02
QUICK_STOP_STILL = 0.05
#: The longest stall [s] the plant catches up on at once; beyond it the plant's time jumps (counted in
#: :attr:`Cia402Server.skipped`).
MAX_CATCH_UP = 0.5


class NodeClock:
    """A node's own clock: ``local(t) = local_0 + (t - t_0) (1 + ppm 1e-6)`` of the server's time ``t`` [s]."""

    def __init__(self, ppm: float = 0.0) -> None:
        self._t0 = 0.0
        self._local0 = 0.0
        self.ppm = 0.0
        self.rate = 1.0
        self.set_drift(ppm, 0.0)

    def local(self, t: float) -> float:
        """The node's time [s] at server time ``t``."""
        return self._local0 + (t - self._t0) * self.rate

    def set_drift(self, ppm: float, t: float) -> None:
        """From server time ``t`` on, run ``ppm`` parts per million fast (negative: slow); the clock is continuous."""
        if not (math.isfinite(ppm) and abs(ppm) < 1e5):
            raise ValueError(f"clock drift must be finite and within +-100000 ppm, got {ppm!r}")
        self._local0 = self.local(t)
        self._t0 = t
        self.ppm = ppm
        self.rate = 1.0 + ppm * 1e-6


@dataclass(frozen=True)
class NodeFault:
    """A fault hook for the campaign, ``start`` [s] after the node's first NMT start (OPERATIONAL, the master's
    bring-up): ``heartbeat-stop`` (the node's heartbeat
    producer goes silent), ``emcy`` (the axis faults with EMCY ``code``), ``sync-loss`` (the node ignores SYNC: its
    TPDOs stop), ``drift`` (the node's clock runs ``ppm`` off from then on)."""

    kind: str
    node: int
    start: float = 0.0
    code: int = 0x2310  # emcy: over-current (CiA 402)
    ppm: float = 0.0  # drift

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ConfigError(f"fault kind {self.kind!r}: one of {', '.join(KINDS)}")
        if not (math.isfinite(self.start) and self.start >= 0.0):
            raise ConfigError(f"fault {self.kind}: start must be a time >= 0 [s], got {self.start!r}")
        if not 1 <= self.node <= 127:
            raise ConfigError(f"fault {self.kind}: node must be a CANopen node id 1-127, got {self.node!r}")
        if self.kind == "emcy" and not 0x1000 <= self.code <= 0xFFFF:
            raise ConfigError(f"fault emcy: code must be an EMCY error code 0x1000-0xFFFF, got 0x{self.code:X}")
        if self.kind == "drift" and not (math.isfinite(self.ppm) and abs(self.ppm) < 1e5):
            raise ConfigError(f"fault drift: ppm must be finite and within +-100000, got {self.ppm!r}")


def parse_fault(text: str) -> NodeFault:
    """``KIND:key=value,...`` (keys ``node``, ``start``, ``code``, ``ppm``), e.g. ``emcy:node=1,start=2,code=0x4310``;
    a :class:`~wmr_rt.config.loader.ConfigError` names what is wrong."""
    kind, _, rest = text.partition(":")
    values: dict[str, Any] = {}
    for item in filter(None, rest.split(",")):
        key, eq, value = item.partition("=")
        key = key.strip()
        if not eq or key not in ("node", "start", "code", "ppm"):
            raise ConfigError(f"fault {text!r}: {item!r} is not one of node=, start=, code=, ppm=")
        try:
            values[key] = int(value, 0) if key in ("node", "code") else float(value)
        except ValueError:
            raise ConfigError(f"fault {text!r}: {key}={value!r} is not a number") from None
    if "node" not in values:
        raise ConfigError(f"fault {text!r}: which node (node=ID)?")
    return NodeFault(kind.strip(), **values)


# --- transports: how frames reach the server's nodes ------------------------------------------------------------

Frame = tuple[int, bytes]


class Transport(Protocol):
    """What the server needs of a bus: send a frame, receive one (waiting up to ``timeout`` [s]), close."""

    def send(self, msg: can.Message) -> None: ...

    def recv(self, timeout: float) -> Frame | None: ...

    def close(self) -> None: ...


class CanBusTransport:
    """Any python-can bus (``virtual``, ``socketcan``, ``slcan``, ...). Standard data frames only (CANopen's)."""

    def __init__(self, bus: Any) -> None:
        self.bus = bus

    def send(self, msg: can.Message) -> None:
        self.bus.send(msg)

    def recv(self, timeout: float) -> Frame | None:
        msg = self.bus.recv(timeout)
        while msg is not None:
            if not (msg.is_extended_id or msg.is_error_frame or msg.is_remote_frame):
                return msg.arbitration_id, bytes(msg.data)
            msg = self.bus.recv(0.0)
        return None

    def close(self) -> None:
        self.bus.shutdown()


class PtyTransport:
    """An slcan (Lawicel) adapter on a pseudo-terminal (:class:`hil.slcan_server.SlcanPty`): the master opens
    :attr:`path` with python-can's ``slcan`` interface."""

    def __init__(self, pty: SlcanPty | None = None) -> None:
        self.pty = SlcanPty() if pty is None else pty
        self.path = self.pty.path
        self._frames: deque[Frame] = deque()
        self.pty.sink = self._take

    def _take(self, can_id: int, data: bytes, is_remote: bool) -> None:
        if not is_remote:
            self._frames.append((can_id, data))

    def send(self, msg: can.Message) -> None:
        self.pty.emit(msg.arbitration_id, bytes(msg.data))

    def recv(self, timeout: float) -> Frame | None:
        if not self._frames:
            self.pty.pump()
            if not self._frames and timeout > 0.0:
                select.select([self.pty.master], [], [], timeout)
                self.pty.pump()
        return self._frames.popleft() if self._frames else None

    def close(self) -> None:
        self.pty.close()


class _Sender:
    """The server network's bus as canopen sees it (``bus.send``): into the transport, counted per COB-ID; a frame
    the transport refuses (a full transmit queue) is dropped and counted, as a node's overflowing mailbox would."""

    def __init__(self, transport: Transport) -> None:
        self.transport = transport
        self.sent: dict[int, int] = {}
        self.errors = 0
        self.channel_info = "wmr-rt CiA 402 server"

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        try:
            self.transport.send(msg)
        except (can.CanError, OSError):
            self.errors += 1
            return
        cob = msg.arbitration_id
        self.sent[cob] = self.sent.get(cob, 0) + 1

    def shutdown(self) -> None:
        """canopen's Network.disconnect calls it; the server closes its transport itself."""


# --- one served axis ----------------------------------------------------------------------------------------------


class ServedAxis:
    """One node (:class:`~firmware_model.cia402_node.Cia402Node`), the motor it drives and its wheel, its clock and
    heartbeat producer."""

    def __init__(
        self,
        drive: Cia402Node,
        wheel: WheelConfig,
        prof: HardwareProfile,
        cycle: float,
        increments_per_turn: float,
    ) -> None:
        self.drive = drive
        self.id = drive.id
        self.clock = NodeClock()
        self.k_turns = wheel.direction * wheel.gear_ratio / _TWO_PI  # wheel rad -> motor turns
        self.k_wheel = wheel.direction * wheel.gear_ratio * prof.gear_efficiency  # motor N m -> wheel N m
        self.motor = None if prof.motor is None else MotorModel(prof.motor, cycle)
        if prof.motor is not None:
            self.kt = prof.motor.torque_constant
            self.torque_max = min(prof.motor.current_lim * prof.motor.torque_constant, prof.motor.torque_lim)
        else:
            self.kt = 1.0
            self.torque_max = wheel.torque_limit
        gains = IDEAL_VEL_GAINS if prof.saved is None else (prof.saved.vel_gain, prof.saved.vel_integrator_gain)
        self.vel_gain, self.vel_integrator_gain = gains
        self.cycle = cycle
        self.increments = float(increments_per_turn)
        self.integrator = 0.0  # CSV's velocity integrator [N m]
        self.rated = 1.0  # 0x6076 [N m] (kept as written: _on_write)
        self.pos = 0.0  # the motor's true position [turns] and speed [turn/s]
        self.vel = 0.0
        self.torque_reported = 0.0  # [N m] what the drive believes it applies (configured Kt * Iq)
        # heartbeat producer, on the node's clock
        self.heartbeat_period = 0.0  # [s] 0x1017 (0: off)
        self.next_heartbeat = math.inf  # [s, node time]
        self.heartbeat_silenced = False
        self.heartbeats = 0
        self.sync_lost = False
        self.booted = False
        self.consumer_faults = 0  # heartbeat consumer timeouts
        self.operational_at: float | None = None  # server time of the first NMT start (the faults count from it)
        self._now_local = 0.0
        self._still_since: float | None = None  # server time since which the motor has been at rest
        nmt = drive.node.nmt
        # canopen's NmtSlave starts a python-can periodic task for the heartbeat (at boot and on a write of 0x1017);
        # here the node's own clock produces it instead (the instance's methods replace the class's).
        nmt.__dict__["start_heartbeat"] = self.start_heartbeat
        nmt.__dict__["stop_heartbeat"] = self.stop_heartbeat
        drive.node.add_write_callback(self._on_write)

    # --- heartbeat producer (replacing canopen's NmtSlave periodic task) ---------------------------------------

    def start_heartbeat(self, heartbeat_time_ms: int) -> None:
        """NmtSlave's: produce the heartbeat every ``heartbeat_time_ms`` [ms] of the node's clock (0: off)."""
        self.heartbeat_period = heartbeat_time_ms / 1000.0
        self.next_heartbeat = self._now_local + self.heartbeat_period if heartbeat_time_ms > 0 else math.inf

    def stop_heartbeat(self) -> None:
        """NmtSlave's: no heartbeat."""
        self.heartbeat_period = 0.0
        self.next_heartbeat = math.inf

    def _on_write(self, index: int, subindex: int, od: Any, data: bytes) -> None:
        if index == RATED_TORQUE:
            rated = od.decode_raw(data) / 1000.0
            if rated > 0.0:
                self.rated = rated

    # --- the drive's cycle --------------------------------------------------------------------------------------

    def drive_cycle(self) -> float:
        """One drive cycle: the torque the 402 state and mode ask for, through the motor model; returns the rotor
        torque [N m]."""
        dev = self.drive.device
        armed = True
        if dev.enabled:
            mode = dev.mode
            if mode == Mode.CST:
                cmd = dev.target_torque * self.rated / 1000.0
            elif mode == Mode.CSV:
                err = dev.target_velocity / self.increments - self.vel
                cmd = self.vel_gain * err + self.integrator
                if -self.torque_max < cmd < self.torque_max:  # anti-windup: integrate only unsaturated
                    self.integrator += self.vel_integrator_gain * self.cycle * err
            else:
                cmd = 0.0  # a mode this drive does not run (CSP): held at zero torque
        elif dev.braking:
            cmd = -self.vel_gain * self.vel
            self.integrator = 0.0
        else:
            cmd = 0.0
            armed = False
            self.integrator = 0.0
        if cmd > self.torque_max:
            cmd = self.torque_max
        elif cmd < -self.torque_max:
            cmd = -self.torque_max
        motor = self.motor
        if motor is None:
            tau = cmd if armed else 0.0
            self.torque_reported = tau
            return tau
        tau = motor.cycle(cmd, armed, self.vel, self.pos)
        self.torque_reported = self.kt * motor.iq_measured
        return tau

    def set_feedback(self, theta_wheel: float, w_wheel: float) -> None:
        """The plant's motor-side wheel angle [rad] and speed [rad/s] to the motor and to 0x6064, 0x606C, 0x6077."""
        self.pos = self.k_turns * theta_wheel
        self.vel = self.k_turns * w_wheel
        drive = self.drive
        counts = math.floor(self.pos * self.increments)
        drive.position = ((counts + 0x80000000) & 0xFFFFFFFF) - 0x80000000  # int32, wrapping as an encoder count
        v = round(self.vel * self.increments)
        drive.velocity = max(-0x80000000, min(0x7FFFFFFF, v))
        tq = round(1000.0 * self.torque_reported / self.rated)
        drive.torque_actual = max(-0x8000, min(0x7FFF, tq))

    def zero_torque(self) -> None:
        """Shutdown: the bridge off, no current."""
        if self.motor is not None:
            self.motor.reset()
        self.torque_reported = 0.0
        self.integrator = 0.0

    # --- the node's clock: heartbeat producer and consumer, the automatic transitions --------------------------

    def tick(self, t: float) -> None:
        """Server time ``t`` [s]: the device's automatic transitions, the heartbeat producer and consumer."""
        drive = self.drive
        local = self._now_local = self.clock.local(t)
        speed = abs(self.vel)
        if speed >= QUICK_STOP_REST:
            self._still_since = None
        elif self._still_since is None:
            self._still_since = t
        at_rest = self._still_since is not None and t - self._still_since >= QUICK_STOP_STILL
        drive.device.step(speed_abs=speed if at_rest else max(speed, QUICK_STOP_REST), rest=QUICK_STOP_REST)
        if self.booted and drive.node.nmt.state == "INITIALISING":  # an NMT reset: boot again
            drive.boot()
        if local >= self.next_heartbeat:
            if not self.heartbeat_silenced:
                drive.heartbeat()
                self.heartbeats += 1
            p = self.heartbeat_period
            nxt = self.next_heartbeat + p
            self.next_heartbeat = nxt if nxt > local else local + p  # after a stall: no burst
        at = drive.master_heartbeat_at  # server time of the master's last heartbeat
        if at is not None and not drive.check_master(at + self.clock.rate * (t - at)):
            drive.master_heartbeat_at = None  # CiA 301: the consumer waits for the next heartbeat
            self.consumer_faults += 1


# --- the server -----------------------------------------------------------------------------------------------------


class Cia402Server:
    """One or two emulated CiA 402 nodes on the profile's plant, served in real time in their own thread
    (:meth:`start`, :meth:`stop`) over a transport (:class:`CanBusTransport` on any python-can bus, or
    :class:`PtyTransport`). The fault hooks (:meth:`stop_heartbeat`, :meth:`emcy`, :meth:`lose_sync`,
    :meth:`set_drift`) act at once; a :class:`NodeFault` acts at a time after the node's NMT start."""

    def __init__(
        self,
        transport: Transport,
        nodes: Sequence[int] = (1, 2),
        profile: str | None = None,
        scenario: Scenario | str | None = None,
        eds: str | Path = EDS,
        faults: Sequence[NodeFault] = (),
        rated_torque: float | None = None,
        increments_per_turn: float | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        """``profile``: a hardware profile's name (None: the scenario's); ``scenario``: a scenario or its name
        (None: the profile's matching one, ``paper-multi`` for ``ideal``). ``rated_torque`` [N m] sets 0x6076
        (None: the motor's torque at its current limit; ``ideal``: the wheel's torque limit);
        ``increments_per_turn`` (None: the profile's encoder cpr, 8192 on ``ideal``)."""
        ids = tuple(int(n) for n in nodes)
        if not 1 <= len(ids) <= 2 or len(set(ids)) != len(ids) or not all(1 <= n <= 127 for n in ids):
            raise ConfigError(f"nodes: one or two distinct CANopen node ids 1-127, got {list(nodes)}")
        for f in faults:
            if f.node not in ids:
                raise ConfigError(f"fault {f.kind}: node {f.node} is not served (nodes {list(ids)})")
        if scenario is None or isinstance(scenario, str):
            name = scenario or (get_profile(profile).scenario if profile is not None else "paper-multi")
            sc = load_scenario(name)
        else:
            sc = scenario
        sc = with_profile(sc, profile)
        self.scenario = sc
        self.profile = prof = get_profile(sc.profile)
        self.h = h = sc.controller.period
        rate = prof.drive_rate if prof.motor is not None else 1.0 / h
        cycles = h * rate
        if not (round(cycles) >= 1 and abs(cycles - round(cycles)) <= 1e-6 * cycles):
            raise ConfigError(f"profile {prof.name}: drive rate {rate:g} Hz is not a whole multiple of {1 / h:g} Hz")
        self.cycles = round(cycles)
        robot = sc.robot
        self.plant: Any = (
            make_plant(sc, prof) if not prof.ideal else DiffDrivePlant(sc.theta_true, robot.r, robot.b, robot.a)
        )
        init = sc.initial
        self.plant.reset(init.x, init.y, init.heading, init.v, init.omega)
        self.substeps = sc.sim.plant_substeps if prof.ideal else 1
        self.transport = transport
        self.sender = _Sender(transport)
        self.network = canopen.Network(self.sender)  # type: ignore[arg-type]  # canopen calls only its send()
        if increments_per_turn is None:
            increments_per_turn = IDEAL_INCREMENTS if prof.encoder is None else prof.encoder.cpr
        if not (math.isfinite(increments_per_turn) and increments_per_turn > 0):
            raise ConfigError(f"increments per turn must be > 0, got {increments_per_turn!r}")
        wheels = (sc.wheels.right, sc.wheels.left)
        self.axes: list[ServedAxis] = []
        for node_id, wheel in zip(ids, wheels, strict=False):
            drive = Cia402Node(self.network, node_id, eds)
            axis = ServedAxis(drive, wheel, prof, h / self.cycles, increments_per_turn)
            rated = axis.torque_max if rated_torque is None else rated_torque
            if not (math.isfinite(rated) and 0.0 < rated < 4294967.0):
                raise ConfigError(f"rated torque must be > 0 N m, got {rated!r}")
            entry: Any = drive.node.sdo[RATED_TORQUE]
            entry.raw = round(1000.0 * rated)  # 0x6076 [mN m], through _on_write
            self.axes.append(axis)
        self._by_id = {a.id: a for a in self.axes}
        self.faults = sorted(faults, key=lambda f: f.start)
        self.applied: list[dict[str, Any]] = []  # the faults applied: kind, node, time
        self._clock = clock
        self._t0 = clock()
        self.now = 0.0  # server time [s]
        self.t_plant = 0.0
        self.skipped = 0.0  # [s] plant time jumped over after stalls beyond MAX_CATCH_UP
        self.frames_in = 0
        self.frame_errors = 0  # frames a node's handler could not take (counted, the node serves on)
        self.first_frame_error: str | None = None
        self.syncs = 0
        self.max_gap = 0.0  # the longest time between two ticks [s]
        self._lock = threading.RLock()
        self._stop = threading.Event()
        self.thread: threading.Thread | None = None
        self.error: BaseException | None = None
        with self._lock:
            for axis in self.axes:
                axis.set_feedback(self._theta(axis), self._w(axis))
                axis.drive.boot()
                axis.booted = True

    # --- the plant ----------------------------------------------------------------------------------------------

    def _theta(self, axis: ServedAxis) -> float:
        return float(self.plant.theta_right if axis is self.axes[0] else self.plant.theta_left)

    def _w(self, axis: ServedAxis) -> float:
        return float(self.plant.w_right if axis is self.axes[0] else self.plant.w_left)

    def _advance(self, t: float) -> None:
        """The plant and motors in control periods up to server time ``t``."""
        h = self.h
        if t - self.t_plant > MAX_CATCH_UP:
            jump = math.floor((t - self.t_plant - MAX_CATCH_UP) / h) * h
            self.t_plant += jump
            self.skipped += jump
        axes = self.axes
        right = axes[0]
        left = axes[1] if len(axes) > 1 else None
        p = self.plant
        cycles = self.cycles
        while self.t_plant + h <= t + 1e-9:
            sum_r = 0.0
            sum_l = 0.0
            for _ in range(cycles):
                sum_r += right.drive_cycle()
                if left is not None:
                    sum_l += left.drive_cycle()
            tau_l = 0.0 if left is None else sum_l / cycles * left.k_wheel
            p.step(sum_r / cycles * right.k_wheel, tau_l, h, self.substeps)
            self.t_plant += h
            right.set_feedback(p.theta_right, p.w_right)
            if left is not None:
                left.set_feedback(p.theta_left, p.w_left)

    def wheel_speeds(self) -> tuple[float, float]:
        """The plant's (motor-side) wheel speeds now [rad/s], right and left."""
        with self._lock:
            return float(self.plant.w_right), float(self.plant.w_left)

    # --- the bus ------------------------------------------------------------------------------------------------

    def _on_frame(self, can_id: int, data: bytes, t: float) -> None:
        self.frames_in += 1
        if can_id == SYNC:
            self.syncs += 1
            self._advance(t)  # the TPDOs carry the state at the SYNC
        try:
            self.network.notify(can_id, bytearray(data), t)
        except Exception as exc:  # a frame the nodes cannot parse (a short NMT command, ...): a node lives on
            self.frame_errors += 1
            if self.first_frame_error is None:
                self.first_frame_error = f"0x{can_id:03X} {data.hex()}: {exc!r}"

    def _tick(self, t: float) -> None:
        self.now = t
        self._advance(t)
        for axis in self.axes:
            axis.tick(t)
            if axis.operational_at is None and axis.drive.operational:
                axis.operational_at = t
        if self.faults:
            due = [f for f in self.faults if self._due(f, t)]
            for f in due:
                self.faults.remove(f)
                self._apply(f, t)

    def _due(self, f: NodeFault, t: float) -> bool:
        since = self._by_id[f.node].operational_at
        return since is not None and t >= since + f.start

    def poll(self, timeout: float = 0.0) -> None:
        """One pass of the server: every frame received (waiting up to ``timeout`` [s] for the first), then the
        nodes' clocks at the current time (for a caller that runs the server itself; :meth:`start` loops on it)."""
        frame = self.transport.recv(timeout)
        with self._lock:
            while frame is not None:
                self._on_frame(frame[0], frame[1], self._clock() - self._t0)
                frame = self.transport.recv(0.0)
            self._tick(self._clock() - self._t0)

    def _run(self) -> None:
        h = self.h
        clock = self._clock
        t0 = self._t0
        next_tick = clock() - t0
        last = next_tick
        try:
            while not self._stop.is_set():
                now = clock() - t0
                frame = self.transport.recv(max(0.0, next_tick - now))
                if frame is not None:
                    with self._lock:
                        while frame is not None:
                            self._on_frame(frame[0], frame[1], clock() - t0)
                            frame = self.transport.recv(0.0)
                now = clock() - t0
                if now >= next_tick:
                    with self._lock:
                        self._tick(now)
                    self.max_gap = max(self.max_gap, now - last)
                    last = now
                    next_tick += h
                    if next_tick < now:
                        next_tick = now + h  # after a stall: no burst of ticks (the plant catches up itself)
        except BaseException as exc:  # reported by stop()
            self.error = exc

    def start(self) -> None:
        """Serve in a thread of its own (daemon), on the wall clock."""
        self.thread = threading.Thread(target=self._run, name="wmr-rt-cia402-server", daemon=True)
        self.thread.start()

    def stop(self) -> None:
        """Stop serving: the thread ends, the motors' torques go to zero, the transport closes. Re-raises what the
        thread died of."""
        self._stop.set()
        if self.thread is not None:
            self.thread.join(timeout=10.0)
        with self._lock:
            for axis in self.axes:
                axis.zero_torque()
        self.transport.close()
        if self.error is not None:
            raise RuntimeError(f"CiA 402 server thread failed: {self.error!r}") from self.error

    def __enter__(self) -> Cia402Server:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # --- fault hooks ----------------------------------------------------------------------------------------------

    def axis(self, node: int) -> ServedAxis:
        """The served axis of node ``node``; a ConfigError if not served."""
        try:
            return self._by_id[node]
        except KeyError:
            raise ConfigError(f"node {node} is not served (nodes {list(self._by_id)})") from None

    def _apply(self, f: NodeFault, t: float) -> None:
        axis = self.axis(f.node)
        if f.kind == "heartbeat-stop":
            axis.heartbeat_silenced = True
        elif f.kind == "emcy":
            axis.drive.fault(f.code)
        elif f.kind == "sync-loss":
            if not axis.sync_lost:
                self.network.unsubscribe(SYNC, axis.drive._on_sync)
                axis.sync_lost = True
        else:
            axis.clock.set_drift(f.ppm, t)
        self.applied.append({"kind": f.kind, "node": f.node, "time": t})

    def inject(self, fault: NodeFault) -> None:
        """Apply ``fault`` now (its start ignored)."""
        with self._lock:
            self.axis(fault.node)
            self._apply(fault, self._clock() - self._t0)

    def stop_heartbeat(self, node: int) -> int:
        """The node's heartbeat producer goes silent; returns the heartbeats it sent (none follow)."""
        self.inject(NodeFault("heartbeat-stop", node))
        return self.axis(node).heartbeats

    def emcy(self, node: int, code: int) -> None:
        """The axis faults: EMCY ``code`` on the bus, FAULT REACTION ACTIVE, then FAULT at the next tick."""
        self.inject(NodeFault("emcy", node, code=code))

    def lose_sync(self, node: int) -> int:
        """The node ignores SYNC from now on; returns the TPDOs it has sent (none follow)."""
        self.inject(NodeFault("sync-loss", node))
        return self.tpdos_sent(node)

    def set_drift(self, node: int, ppm: float) -> None:
        """The node's clock runs ``ppm`` off from now on."""
        self.inject(NodeFault("drift", node, ppm=ppm))

    def tpdos_sent(self, node: int) -> int:
        """TPDO1 and TPDO2 frames node ``node`` has sent."""
        with self._lock:
            sent = self.sender.sent
            return sent.get(0x180 + node, 0) + sent.get(0x280 + node, 0)

    # --- summary ----------------------------------------------------------------------------------------------------

    def summary(self) -> dict[str, Any]:
        """What the run did (JSON-ready): the true pose of Pa, each node's state, counts, the faults applied."""
        with self._lock:
            p = self.plant
            return {
                "profile": self.profile.name,
                "true_pose": [p.x, p.y, p.phi],
                "time": self.now,
                "plant_time": self.t_plant,
                "skipped": self.skipped,
                "max_gap": self.max_gap,
                "frames_in": self.frames_in,
                "frames_out": sum(self.sender.sent.values()),
                "send_errors": self.sender.errors,
                "frame_errors": self.frame_errors,
                "first_frame_error": self.first_frame_error,
                "syncs": self.syncs,
                "nodes": [
                    {
                        "node_id": a.id,
                        "nmt": a.drive.node.nmt.state,
                        "state": a.drive.device.state.name,
                        "error_code": a.drive.device.error_code,
                        "heartbeats": a.heartbeats,
                        "tpdos": self.tpdos_sent(a.id),
                        "emcy": list(a.drive.emcy_sent),
                        "consumer_faults": a.consumer_faults,
                        "drift_ppm": a.clock.ppm,
                        "motor_velocity": a.vel,
                        "torque": a.torque_reported,
                    }
                    for a in self.axes
                ],
                "faults": list(self.applied),
            }


# --- a second process ---------------------------------------------------------------------------------------------


def spawned(*args: str, ready: str = "") -> contextlib.AbstractContextManager[tuple[subprocess.Popen[str], str]]:
    """``python -m hil.cia402_server ARGS`` as a child process (:func:`hil.child.spawned_module`), once it has printed
    its ready line (``CIA402 ...`` or ``SLCAN_PTY /dev/pts/N``; ``ready``: its expected start): yields the process
    and that line; at exit it is sent SIGTERM (SIGKILL after 10 s) and reaped."""
    return spawned_module("hil.cia402_server", *args, ready=ready, what="the CiA 402 server")


class _HelpFormatter(argparse.RawDescriptionHelpFormatter, argparse.ArgumentDefaultsHelpFormatter):
    """The module's docstring as written, and every option's default in its help."""


def _node_id(text: str) -> int:
    try:
        value = int(text, 0)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a node id: {text!r}") from None
    if not 1 <= value <= 127:
        raise argparse.ArgumentTypeError(f"a CANopen node id is 1-127, got {value}")
    return value


def build_parser() -> argparse.ArgumentParser:
    """The server's argument parser."""
    ap = argparse.ArgumentParser(prog=PROG, description=__doc__, formatter_class=_HelpFormatter)
    add_profile_argument(ap)
    ap.add_argument("--scenario", default=None, help="a shipped scenario or a TOML file (None: the profile's own)")
    ap.add_argument(
        "--interface",
        default="socketcan",
        help="a python-can interface (socketcan, slcan, ...), or slcan-pty: present an slcan adapter on a "
        "pseudo-terminal (printed as SLCAN_PTY /dev/pts/N)",
    )
    ap.add_argument("--channel", default=None, help="the interface's channel (vcan0; not with slcan-pty)")
    ap.add_argument("--bitrate", type=int, default=None, help="the bus's bit rate, where the interface takes one")
    ap.add_argument(
        "--nodes", type=_node_id, nargs="+", default=[1, 2], help="node ids: the first drives the right wheel"
    )
    ap.add_argument("--eds", default=str(EDS), help="the nodes' EDS")
    ap.add_argument(
        "--fault",
        action="append",
        default=[],
        metavar="KIND:node=ID[,start=S,code=C,ppm=P]",
        help="a fault hook S [s] after the node's NMT start (repeatable): " + ", ".join(KINDS),
    )
    ap.add_argument("--rated-torque", type=float, default=None, help="0x6076 [N m] (None: the motor's at current_lim)")
    ap.add_argument(
        "--increments-per-turn", type=float, default=None, help="position units per motor turn (None: encoder cpr)"
    )
    ap.add_argument("--summary", default=None, help="write the JSON summary here at exit (None: stdout)")
    ap.add_argument("--check", action="store_true", help="validate the arguments, then exit")
    return ap


def _transport(args: argparse.Namespace) -> tuple[Transport, str]:
    if args.interface == "slcan-pty":
        try:
            pty = PtyTransport()
        except OSError as exc:
            raise OutputError(f"cannot open a pseudo-terminal: {exc}") from None
        return pty, f"SLCAN_PTY {pty.path}"
    kw: dict[str, Any] = {"interface": args.interface, "channel": args.channel}
    if args.bitrate is not None:
        kw["bitrate"] = args.bitrate
    try:
        bus = can.Bus(**kw)
    except (OSError, can.CanError, ValueError, ImportError) as exc:
        raise OutputError(f"cannot open {args.interface} channel {args.channel!r}: {exc}") from None
    return CanBusTransport(bus), f"CIA402 {args.interface} {args.channel}"


def main(argv: Sequence[str] | None = None) -> int:
    """Serve until SIGTERM or SIGINT (exit 0); bad input: one line on stderr and exit status 2."""
    ap = build_parser()
    args = ap.parse_args(argv)
    if args.interface == "slcan-pty" and args.channel:
        ap.error("--interface slcan-pty takes no --channel (the pty is made here)")
    if args.interface != "slcan-pty" and not args.channel:
        ap.error(f"--interface {args.interface} needs --channel")
    stop = threading.Event()

    def on_signal(signum: int, frame: FrameType | None) -> None:
        stop.set()

    previous = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGTERM, signal.SIGINT)}
    try:
        faults = [parse_fault(text) for text in args.fault]
        if args.summary:
            check_writable(args.summary, "--summary file")
        if args.check:
            Cia402Server(_NoTransport(), args.nodes, args.profile, args.scenario, args.eds, faults)
            return 0
        transport, ready = _transport(args)
        try:
            server = Cia402Server(
                transport,
                args.nodes,
                args.profile,
                args.scenario,
                args.eds,
                faults,
                args.rated_torque,
                args.increments_per_turn,
            )
        except BaseException:
            transport.close()
            raise
        print(f"{ready} nodes {' '.join(str(n) for n in args.nodes)}", flush=True)
        server.start()
        while not stop.is_set() and server.thread is not None and server.thread.is_alive():
            stop.wait(0.05)
        server.stop()
        text = json.dumps(server.summary())
        if args.summary:
            try:
                Path(args.summary).write_text(text)
            except OSError as exc:
                raise OutputError(f"--summary file {args.summary}: cannot be written ({exc.strerror or exc})") from None
        else:
            print(text, flush=True)
        return 0
    except (ConfigError, OutputError) as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr, flush=True)
        return 2
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


class _NoTransport:
    """``--check``: nodes built, nothing sent."""

    def send(self, msg: can.Message) -> None:
        pass

    def recv(self, timeout: float) -> Frame | None:
        return None

    def close(self) -> None:
        pass


if __name__ == "__main__":
    sys.exit(main())
