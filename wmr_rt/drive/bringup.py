"""Bring-up before the control loop, and shutdown after it, over CAN Simple.

Bring-up, for every wheel's node:
  1. wait for its Heartbeat (a missing node stops here);
  2. ask Get_Version (RTR): 0.6 answers, 0.5 ignores command 0x00; a node on the other version than the
     configured profile stops here;
  3. Clear_Errors, Set_Controller_Mode (TORQUE_CONTROL, PASSTHROUGH), Set_Input_Torque 0,
     Set_Axis_State CLOSED_LOOP_CONTROL; in velocity mode (``[controller] kind = "velocity"``): Clear_Errors,
     Set_Vel_Gains (the configured vel_gain, vel_integrator_gain), Set_Controller_Mode (VELOCITY_CONTROL,
     PASSTHROUGH), Set_Input_Vel 0 (and zero torque feedforward), Set_Axis_State CLOSED_LOOP_CONTROL;
  4. confirm with a Heartbeat sent after the request that the node is in CLOSED_LOOP_CONTROL with no error,
     and that encoder estimates arrive.
The watchdog is kept fed by the loop's commands (CAN Simple cannot configure it; that is the drive's own
configuration). Any failure raises :class:`BringupError` with a message naming the node, after putting every
node back to IDLE with zero torque: the motors are never left enabled.

Shutdown (:func:`shut_down`): zero torque (velocity mode: zero velocity) and IDLE to every node, confirmed by
heartbeat where possible.

Velocity mode's gains are written on every bring-up (in the drive's RAM, not saved to its flash); its vel_limit is
the drive's own configuration (Set_Limits would overwrite the current limit as well): it must be at least the
configuration's ``[controller.velocity] vel_limit``, which the loop clamps its commands to.

Time is injected (``clock``, ``sleep``) so lockstep simulation can run these sequences in simulated time.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Generic, Protocol, TypeVar

from wmr_rt.config.controller import VelocityLoopConfig
from wmr_rt.drive.frame_io import FrameIO
from wmr_rt.drive.interface import WheelState
from wmr_rt.drive.odrive_can import (
    GET_VERSION_06,
    INPUT_TORQUE,
    INPUT_VEL,
    SET_AXIS_STATE,
    SET_CONTROLLER_MODE,
    VEL_GAINS,
    AxisState,
    Cmd,
    ControlMode,
    Heartbeat,
    InputMode,
    Profile,
    arbitration_id,
)
from wmr_rt.errors import WmrRtError


class CanDrive(Protocol):
    """What bring-up uses of the CAN Simple drives (:class:`~wmr_rt.drive.wheels.DriveIO`, which builds the
    :class:`Bus`: a protocol here, so that this module does not import that one)."""

    @property
    def right(self) -> WheelState: ...

    @property
    def left(self) -> WheelState: ...

    @property
    def velocity(self) -> VelocityLoopConfig | None: ...

    @property
    def velocity_mode(self) -> bool: ...

    def on_frame(self, node_id: int, cmd_id: int, data: Any, dlc: int) -> int: ...

    def reset_heartbeats(self) -> None: ...


class BringupError(WmrRtError, RuntimeError):
    """Bring-up could not bring every node to closed loop; the message says which node and why."""


@dataclass
class Timeouts:
    """Bring-up waits [s]."""

    heartbeat: float = 1.0  # for the first heartbeat of each node
    version: float = 0.3  # for the Get_Version answer
    closed_loop: float = 1.0  # for the heartbeat that confirms closed loop
    shutdown: float = 0.3  # for the heartbeat that confirms IDLE (best effort)
    poll_interval: float = 0.001
    feed_interval: float = 0.01  # zero-torque (zero-velocity) frames while waiting for closed loop


D = TypeVar("D")
L = TypeVar("L")


class BringupSession(Generic[D, L]):
    """What every family's bring-up and shutdown holds (CAN Simple's :class:`Bus`, ASCII's
    :class:`~wmr_rt.drive.ascii_drive.AsciiBringup`, CiA 402's :class:`~wmr_rt.drive.cia402_bringup.Cia402Bringup`):
    the drive and its link ``io``, the session's ``clock`` and ``sleep`` (simulated in lockstep), the ``timeouts``
    (:class:`Timeouts` when given none), and the log of what it said (:meth:`say`: each line also told to
    ``on_line``, which the session prints and logs)."""

    def __init__(
        self,
        drive: D,
        io: L,
        clock: Callable[[], float],
        sleep: Callable[[float], None],
        timeouts: Timeouts | None,
        on_line: Callable[[str], None] | None,
    ) -> None:
        self.drive = drive
        self.io = io
        self.clock = clock
        self.sleep = sleep
        self.timeouts = timeouts or Timeouts()
        self.on_line = on_line
        self.log: list[str] = []

    def say(self, line: str) -> None:
        """A line of bring-up's log."""
        self.log.append(line)
        if self.on_line is not None:
            self.on_line(line)


@dataclass
class NodeView:
    """What bring-up has heard from one node."""

    node_id: int
    name: str
    heartbeats: list[tuple[float, Heartbeat]] = field(default_factory=list)
    version: tuple[int, int, int] | None = None
    encoders: int = 0


class Bus(BringupSession[CanDrive, FrameIO]):
    """The frame traffic of bring-up and shutdown: listen, send, wait (not for the control loop)."""

    def __init__(
        self,
        io: FrameIO,
        profile: Profile,
        drive: CanDrive,
        clock: Callable[[], float] = time.monotonic,
        sleep: Callable[[float], None] = time.sleep,
        timeouts: Timeouts | None = None,
        on_line: Callable[[str], None] | None = None,
    ) -> None:
        super().__init__(drive, io, clock, sleep, timeouts, on_line)
        self.profile = profile
        self.nodes = {
            drive.right.node_id: NodeView(drive.right.node_id, "right wheel"),
            drive.left.node_id: NodeView(drive.left.node_id, "left wheel"),
        }

    # --- the drive interface's Bringup (wmr_rt.drive.interface) ---------------------------------------------

    def waiting(self) -> str:
        """The line said before bring-up: the nodes it waits for, on which bus."""
        nodes = ", ".join(f"{v.node_id} ({v.name})" for v in self.nodes.values())
        return f"waiting for the heartbeats of nodes {nodes} on {self.io.description}"

    def bring_up(self) -> list[str]:
        """:func:`bring_up` on this bus."""
        return bring_up(self)

    def shut_down(self) -> list[str]:
        """:func:`shut_down` on this bus."""
        return shut_down(self)

    def _on_frame(self, node_id: int, cmd_id: int, data: Any, dlc: int) -> int:
        self.drive.on_frame(node_id, cmd_id, data, dlc)  # keeps the wheels' feedback current
        view = self.nodes.get(node_id)
        if view is None:
            return 0
        if cmd_id == Cmd.HEARTBEAT and dlc == 8:
            view.heartbeats.append((self.clock(), self.profile.decode_heartbeat(bytes(data))))
        elif cmd_id == Cmd.GET_VERSION and dlc == 8:
            v = GET_VERSION_06.unpack_from(bytes(data))
            view.version = (v[4], v[5], v[6])
        elif cmd_id == Cmd.GET_ENCODER_ESTIMATES and dlc == 8:
            view.encoders += 1
        return 0

    def pump(self) -> None:
        """Take every frame received so far."""
        self.io.poll(self._on_frame)

    def wait(self, timeout: float, done: Callable[[], bool], feed: bool = False) -> bool:
        """Pump frames until ``done()`` or ``timeout`` seconds; returns ``done()``. With ``feed``, send zero
        torque to every node every ``feed_interval`` meanwhile (it keeps an armed drive's watchdog fed)."""
        end = self.clock() + timeout
        next_feed = self.clock()
        while True:
            self.pump()
            if done():
                return True
            now = self.clock()
            if now >= end:
                return False
            if feed and now >= next_feed:
                self.feed()
                next_feed = now + self.timeouts.feed_interval
            self.sleep(self.timeouts.poll_interval)

    @property
    def velocity_mode(self) -> bool:
        """The drives run their velocity loops (``[controller] kind = "velocity"``): commands are Set_Input_Vel."""
        return self.drive.velocity_mode

    def zero_command(self) -> tuple[Cmd, bytes]:
        """The frame that commands nothing: Set_Input_Torque 0, or in velocity mode Set_Input_Vel 0 with zero
        torque feedforward."""
        if self.velocity_mode:
            return Cmd.SET_INPUT_VEL, INPUT_VEL.pack(0.0, 0.0)
        return Cmd.SET_INPUT_TORQUE, INPUT_TORQUE.pack(0.0)

    def feed(self) -> None:
        """Zero torque (velocity mode: zero velocity) to every node (feeds the watchdogs)."""
        cmd, data = self.zero_command()
        for node_id in self.nodes:
            self.io.send_frame(arbitration_id(node_id, cmd), data)

    def send(self, node_id: int, cmd: Cmd, data: bytes = b"", remote: bool = False) -> None:
        """Send one frame; a failed send is a :class:`BringupError` with the interface's own message."""
        if self.io.send_frame(arbitration_id(node_id, cmd), data, remote=remote) != 0:
            raise BringupError(f"node {node_id}: sending {cmd.name} failed: {self.io.last_error}")

    def describe(self, hb: Heartbeat) -> str:
        """A heartbeat in words."""
        try:
            state = AxisState(hb.axis_state).name
        except ValueError:
            state = f"state {hb.axis_state}"
        return f"{state}, errors {self.profile.describe_errors(hb.axis_error)}"


def _has_heartbeat(view: NodeView) -> Callable[[], bool]:
    return lambda: bool(view.heartbeats)


def bring_up(bus: Bus) -> list[str]:
    """Bring every node to closed loop in torque mode (velocity mode with a velocity-mode drive). Returns a log;
    raises :class:`BringupError`."""
    p = bus.profile
    t = bus.timeouts
    vel = bus.drive.velocity
    if vel is not None:
        mode = ControlMode.VELOCITY_CONTROL
        mode_name = f"velocity mode (vel_gain {vel.vel_gain:g}, vel_integrator_gain {vel.vel_integrator_gain:g})"
    else:
        mode, mode_name = ControlMode.TORQUE_CONTROL, "torque mode"
    zero_cmd, zero_data = bus.zero_command()
    try:
        for view in bus.nodes.values():
            if not bus.wait(t.heartbeat, _has_heartbeat(view)):
                raise BringupError(
                    f"node {view.node_id} ({view.name}): no heartbeat within {t.heartbeat:g} s on "
                    f"{bus.io.description}: is it powered, on this bus, with this node id?"
                )
        for view in bus.nodes.values():
            bus.send(view.node_id, Cmd.GET_VERSION, remote=True)
        bus.wait(t.version, lambda: all(v.version is not None for v in bus.nodes.values()))
        for view in bus.nodes.values():
            if p.has_get_version and view.version is None:
                raise BringupError(
                    f"node {view.node_id} ({view.name}) does not answer Get_Version: it runs CAN Simple 0.5 "
                    f"firmware, but the config asks for {p.version.value} (set [drive] version = '0.5')"
                )
            if not p.has_get_version and view.version is not None:
                fw = ".".join(map(str, view.version))
                raise BringupError(
                    f"node {view.node_id} ({view.name}) answers Get_Version (firmware {fw}): it runs CAN Simple "
                    f"0.6, but the config asks for 0.5 (set [drive] version = '0.6')"
                )
            bus.say(f"node {view.node_id} ({view.name}): heartbeat ok, protocol {p.version.value}")
        bus.pump()  # heartbeats already queued predate the requests below
        start = bus.clock()
        for view in bus.nodes.values():
            bus.send(view.node_id, Cmd.CLEAR_ERRORS, p.clear_errors_payload())
            if vel is not None:  # the gains before the mode: the loop never runs with the previous ones
                bus.send(view.node_id, Cmd.SET_VEL_GAINS, VEL_GAINS.pack(vel.vel_gain, vel.vel_integrator_gain))
            bus.send(view.node_id, Cmd.SET_CONTROLLER_MODE, SET_CONTROLLER_MODE.pack(mode, InputMode.PASSTHROUGH))
            bus.send(view.node_id, zero_cmd, zero_data)
            bus.send(view.node_id, Cmd.SET_AXIS_STATE, SET_AXIS_STATE.pack(AxisState.CLOSED_LOOP_CONTROL))

        def confirmed(v: NodeView) -> bool:
            after = [hb for ts, hb in v.heartbeats if ts > start]
            return bool(after) and (after[-1].axis_state == AxisState.CLOSED_LOOP_CONTROL or after[-1].axis_error != 0)

        # Keep the drives' watchdogs fed with zero commands while waiting (and until the loop's first command).
        bus.wait(t.closed_loop, lambda: all(confirmed(v) for v in bus.nodes.values()), feed=True)
        for view in bus.nodes.values():
            after = [hb for ts, hb in view.heartbeats if ts > start]
            if not after:
                raise BringupError(f"node {view.node_id} ({view.name}): no heartbeat after the closed-loop request")
            hb = after[-1]
            if hb.axis_state != AxisState.CLOSED_LOOP_CONTROL or hb.axis_error != 0:
                raise BringupError(
                    f"node {view.node_id} ({view.name}) did not enter CLOSED_LOOP_CONTROL: {bus.describe(hb)}"
                )
            if view.encoders == 0:
                raise BringupError(f"node {view.node_id} ({view.name}): no Get_Encoder_Estimates received")
            bus.say(f"node {view.node_id} ({view.name}): CLOSED_LOOP_CONTROL, {mode_name}, no errors")
    except BaseException:
        shut_down(bus)
        raise
    bus.drive.reset_heartbeats()
    return bus.log


def shut_down(bus: Bus) -> list[str]:
    """Zero torque (velocity mode: zero velocity and feedforward) and IDLE to every node; confirm by heartbeat where
    possible. Never raises for the bus."""
    out: list[str] = []
    start = bus.clock()
    zero = bus.zero_command()
    for view in bus.nodes.values():
        for cmd, data in (zero, (Cmd.SET_AXIS_STATE, SET_AXIS_STATE.pack(AxisState.IDLE))):
            if bus.io.send_frame(arbitration_id(view.node_id, cmd), data) != 0:
                out.append(f"node {view.node_id}: sending {cmd.name} failed: {bus.io.last_error}")

    def idle(v: NodeView) -> bool:
        return any(ts > start and hb.axis_state == AxisState.IDLE for ts, hb in v.heartbeats)

    try:
        bus.wait(bus.timeouts.shutdown, lambda: all(idle(v) for v in bus.nodes.values()))
    except Exception as exc:  # a dead bus must not stop the shutdown from finishing
        out.append(f"shutdown: {exc}")
    for view in bus.nodes.values():
        out.append(f"node {view.node_id} ({view.name}): {'IDLE' if idle(view) else 'IDLE requested, not confirmed'}")
    bus.log.extend(out)
    return out
