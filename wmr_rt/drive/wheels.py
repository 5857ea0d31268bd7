"""The two wheel drives as the control step sees them: feedback decoding and torque (or velocity) command encoding.

Feedback (Get_Encoder_Estimates, motor turns and turns/s) becomes wheel angle [rad] and speed [rad/s]:
``wheel = direction * 2 pi * motor / gear_ratio``. A wheel torque [N m] becomes the motor torque
``direction * tau / gear_ratio`` (ideal gearbox), clamped to the drive's limit (a NaN or infinite torque becomes
0 N m: the encoder is the last step before the wire) and packed as f32 into the preallocated Set_Input_Torque
payload. What the drive will actually apply (clamped, rounded to f32, mapped back
to the wheel) is kept for the identification filter (decision D14).

With ``[controller] kind = "velocity"`` (:class:`DriveIO` built with a ``velocity`` configuration) the commands are
Set_Input_Vel instead: a wheel speed [rad/s] becomes the motor speed ``direction * gear_ratio * w / (2 pi)``
[turns/s], clamped to ``[controller.velocity] vel_limit`` (non-finite: 0), with zero torque feedforward, as
odrive_ros2_control sends a velocity-only joint command. With ``kind = "hybrid"`` the same frame carries a torque
feedforward: the wheel torque [N m] mapped to the motor as a torque command is (``direction * tau / gear_ratio``),
clamped to the drive's torque limit (non-finite: 0). Drives without torque reports (0.5) have the torque their
velocity loops apply estimated from the gains, the commands sent and the encoder estimates
(:meth:`DriveIO.estimate_drive_torques`).

Everything here is per tick and allocation-free: floats, small-int ids, ``struct.unpack_from``/``pack_into``.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Callable
from functools import partial
from typing import TYPE_CHECKING, Any

from wmr_rt.config.controller import VELOCITY_LOOP_KINDS, VelocityLoopConfig, WheelConfig
from wmr_rt.drive.frame_io import FrameIO, TxSlot
from wmr_rt.drive.interface import Bringup, Drive, WheelState
from wmr_rt.drive.interface import bounded as _bounded
from wmr_rt.drive.odrive_can import (
    ENCODER_ESTIMATES,
    GET_TORQUES_06,
    INPUT_TORQUE,
    INPUT_VEL,
    PROFILES,
    AxisState,
    Cmd,
    Profile,
    Version,
    arbitration_id,
    profile,
)

if TYPE_CHECKING:
    from wmr_rt.config.robot import RobotConfig

_isfinite = math.isfinite
_unpack_enc = ENCODER_ESTIMATES.unpack_from
_pack_torque = INPUT_TORQUE.pack_into
_unpack_torque = INPUT_TORQUE.unpack_from
_pack_vel = INPUT_VEL.pack_into
_unpack_vel = INPUT_VEL.unpack_from

# on_frame results
FRAME_USED = 0
FRAME_OTHER = 1  # not a frame this module consumes (another node or command): left to the caller
FRAME_BAD_DLC = 2
FRAME_NONFINITE = 3
FRAME_OUT_OF_RANGE = 4

# |position| above this many motor turns is implausible too: f32 has no resolution left there (2^23 turns).
POSITION_LIMIT = 8388608.0

_ENC = int(Cmd.GET_ENCODER_ESTIMATES)
_TORQUES = int(Cmd.GET_TORQUES)
_unpack_torques = GET_TORQUES_06.unpack_from
_HB = int(Cmd.HEARTBEAT)
_CLOSED_LOOP = int(AxisState.CLOSED_LOOP_CONTROL)
# The first five Heartbeat bytes (error word, axis state) mean the same in 0.5 and 0.6. Unpacked byte by byte:
# every value is a small, cached int, where the u32 error word would be a new int object.
_unpack_hb = struct.Struct("<BBBBB").unpack_from


class Wheel(WheelState):
    """One wheel's drive: latest feedback in wheel units (:class:`~wmr_rt.drive.interface.WheelState`) and the
    command frame's buffer."""

    def __init__(self, cfg: WheelConfig, slot: TxSlot, vel_limit: float = 0.0) -> None:
        """``vel_limit`` [motor turns/s]: the clamp of velocity commands (velocity mode only)."""
        self.slot = slot
        super().__init__(cfg, vel_limit)


class DriveIO(Drive):
    """Both wheels over one :class:`~wmr_rt.drive.frame_io.FrameIO`: the CAN Simple family of the drive interface
    (:class:`~wmr_rt.drive.interface.Drive`)."""

    family = "cansimple"
    right: Wheel
    left: Wheel
    io: FrameIO

    def __init__(
        self,
        io: FrameIO,
        right: WheelConfig,
        left: WheelConfig,
        torque_reports: bool = False,
        velocity: VelocityLoopConfig | None = None,
        protocol: Profile = PROFILES[Version.V0_6],
    ) -> None:
        """``torque_reports``: decode Get_Torques (0.6 only: in 0.5 the same id is Get_ADC_Voltage). ``velocity``:
        velocity mode (``[controller] kind = "velocity"``): the command frames are Set_Input_Vel, clamped to its
        ``vel_limit``; bring-up writes its gains. ``protocol``: the CAN Simple version's codecs bring-up and
        shutdown speak (:class:`~wmr_rt.drive.bringup.Bus`). :meth:`from_config` sets all three from a config."""
        if right.node_id == left.node_id:
            raise ValueError(f"right and left wheels share node id {right.node_id}")
        self.io = io
        self.protocol = protocol
        self.torque_reports = torque_reports
        self.velocity = velocity
        self.velocity_mode = velocity is not None
        if velocity is not None:
            cmd, size, lim = Cmd.SET_INPUT_VEL, INPUT_VEL.size, velocity.vel_limit
        else:
            cmd, size, lim = Cmd.SET_INPUT_TORQUE, INPUT_TORQUE.size, 0.0
        self.right = Wheel(right, io.tx_slot(arbitration_id(right.node_id, cmd), size), lim)
        self.left = Wheel(left, io.tx_slot(arbitration_id(left.node_id, cmd), size), lim)
        self.reset_counters()

    @classmethod
    def from_config(cls, io: FrameIO, cfg: RobotConfig) -> DriveIO:
        """The drive I/O a robot configuration states, over ``io``: its wheels, the CAN Simple version (``[drive]
        version``, or a version in ``protocol``: its codecs, and Get_Torques decoded where the version has it) and
        the commands of ``[controller] kind`` (Set_Input_Torque, or Set_Input_Vel for ``"velocity"`` and
        ``"hybrid"``). The family itself is chosen by :func:`wmr_rt.drive.family.make_drive`."""
        proto = profile(Version(cfg.drive.can_version))
        c = cfg.controller
        return cls(
            io,
            cfg.wheels.right,
            cfg.wheels.left,
            torque_reports=proto.has_torque_reports,
            velocity=c.velocity if c.kind in VELOCITY_LOOP_KINDS else None,  # Set_Input_Vel
            protocol=proto,
        )

    def on_frame(self, node_id: int, cmd_id: int, data: Any, dlc: int) -> int:
        """Consume either wheel's encoder estimates and heartbeats; anything else is ``FRAME_OTHER`` (counted in
        ``other_frames``). The control loop's frame handler itself: no wrapper call per frame."""
        if node_id == self.right.node_id:
            w = self.right
        elif node_id == self.left.node_id:
            w = self.left
        else:
            self.other_frames += 1.0
            return FRAME_OTHER
        if cmd_id == _HB:
            if dlc < 5:
                self.bad_dlc += 1.0
                return FRAME_BAD_DLC
            e0, e1, e2, e3, state = _unpack_hb(data)
            w.axis_error = error = (e0 | e1 | e2 | e3) != 0
            w.axis_state = state
            w.heartbeats += 1.0
            w.fault = error or state != _CLOSED_LOOP
            return FRAME_USED
        if cmd_id == _TORQUES and self.torque_reports:
            if dlc != 8:
                self.bad_dlc += 1.0
                return FRAME_BAD_DLC
            target, _estimate = _unpack_torques(data)
            if not _isfinite(target):
                self.nonfinite += 1.0
                return FRAME_NONFINITE
            w.torque_target = target
            # A drive clamping below what it is sent: its setpoint under both of the last two commands (the
            # report may lag one command), by more than 1 % + 1 mN m (f32 rounding and that lag's slack).
            a = abs(target) * 1.01 + 1e-3
            if a < abs(w.motor_torque) and a < abs(w.prev_motor_torque):
                self.drive_clamped += 1.0
            return FRAME_USED
        if cmd_id != _ENC:
            self.other_frames += 1.0
            return FRAME_OTHER
        if dlc != 8:
            self.bad_dlc += 1.0
            return FRAME_BAD_DLC
        pos, vel = _unpack_enc(data)
        if not (_isfinite(pos) and _isfinite(vel)):
            self.nonfinite += 1.0
            return FRAME_NONFINITE
        if abs(vel) > w.speed_limit or abs(pos) > POSITION_LIMIT:
            self.out_of_range += 1.0
            return FRAME_OUT_OF_RANGE
        if w.age == 0.0:
            # The last to arrive wins: with reordering that can be the older one (CAN Simple has no timestamps).
            self.extra_feedback += 1.0
        k = w.to_wheel
        w.angle = k * pos
        w.speed = k * vel
        w.rx_time = self.io.rx_time  # when it was received (FrameIO.rx_time: valid during this call)
        w.age = 0.0
        w.received += 1.0
        return FRAME_USED

    def reset_heartbeats(self) -> None:
        """Forget what the heartbeats said (before the loop starts, once bring-up has confirmed closed loop)."""
        for w in (self.right, self.left):
            w.axis_state = 0
            w.axis_error = False
            w.heartbeats = 0.0
            w.fault = False

    def feedback_frames(self) -> tuple[int, ...]:
        """One Get_Encoder_Estimates (8 bytes) per wheel each period."""
        return (8, 8)

    def poller(self) -> Callable[[], int]:
        """``FrameIO.poll`` with :meth:`on_frame` bound (a partial: the tick calls the I/O layer directly)."""
        return partial(self.io.poll, self.on_frame)

    def bringup(
        self,
        clock: Callable[[], float],
        sleep: Callable[[float], None],
        timeouts: Any,
        on_line: Callable[[str], None] | None = None,
    ) -> Bringup:
        """CAN Simple's bring-up and shutdown (:class:`~wmr_rt.drive.bringup.Bus`) over this drive's bus."""
        from wmr_rt.drive.bringup import Bus

        return Bus(self.io, self.protocol, self, clock=clock, sleep=sleep, timeouts=timeouts, on_line=on_line)

    def encode(self, tau_right: float, tau_left: float) -> None:
        """Pack the wheel torques [N m] into the two command payloads (clamped to each drive's limit; a NaN or
        infinite torque is sent as 0 N m, see :meth:`_encode`)."""
        self._encode(self.right, tau_right)
        self._encode(self.left, tau_left)

    @staticmethod
    def _encode(w: Wheel, tau: float) -> None:
        """The last step before the wire: a finite torque beyond the drive's limit is clamped to it (``saturated``);
        a non-finite one (NaN, +-inf) becomes 0 N m and is counted in ``nonfinite_commands``. A NaN would pass
        any min/max clamp (every comparison with it is false) and reach the drive; an infinity is no torque
        anyone asked for either, so it stops the wheel rather than driving it at its limit (decision D44)."""
        m = _bounded(w, tau * w.to_motor_torque, w.limit)
        data = w.slot.data
        _pack_torque(data, 0, m)
        m32 = _unpack_torque(data)[0]  # what the drive will decode
        w.prev_motor_torque = w.motor_torque
        w.motor_torque = m32
        w.applied = m32 / w.to_motor_torque

    def encode_velocity(self, w_right: float, w_left: float, ff_right: float = 0.0, ff_left: float = 0.0) -> None:
        """Velocity mode: pack the wheel speeds [rad/s] into the two Set_Input_Vel payloads (motor turns/s, clamped
        to ``vel_limit``; non-finite: 0) with the wheel torque feedforwards [N m] (``kind = "hybrid"``; 0 for
        ``"velocity"``) mapped to the motor as :meth:`encode` maps a torque and clamped to the torque limit."""
        self._encode_velocity(self.right, w_right, ff_right)
        self._encode_velocity(self.left, w_left, ff_left)

    @staticmethod
    def _encode_velocity(w: Wheel, speed: float, ff: float) -> None:
        """As :meth:`_encode` for a speed: beyond ``vel_limit``, clamped (``saturated``); NaN or infinite, 0 turns/s
        (counted in ``nonfinite_commands``); the feedforward likewise against the torque limit (either clamped:
        ``saturated``)."""
        f = _bounded(w, ff * w.to_motor_torque, w.limit)
        ff_sat = w.saturated
        m = _bounded(w, speed * w.to_motor_vel, w.vel_limit)
        if ff_sat:
            w.saturated = True
        data = w.slot.data
        _pack_vel(data, 0, m, f)
        m32, f32 = _unpack_vel(data)  # what the drive will decode
        w.motor_vel = m32
        w.applied_vel = m32 * w.to_wheel
        w.motor_ff = f32
        w.applied_ff = f32 / w.to_motor_torque

    def send(self) -> int:
        """Transmit both commands; returns the number of failed sends (0 normally)."""
        io = self.io
        return io.send(self.right.slot) + io.send(self.left.slot)
