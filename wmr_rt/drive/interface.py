"""The drive interface: what the session and the control loop need from a drive family (issue 29, decision D88).

A *drive family* is one way of talking to the two wheels' motor controllers: ODrive's CAN Simple
(:class:`~wmr_rt.drive.wheels.DriveIO`), ODrive's ASCII protocol over a serial line
(:class:`~wmr_rt.drive.ascii_drive.AsciiDrive`), CiA 402 over CANopen
(:class:`~wmr_rt.drive.cia402_drive.Cia402Drive`). ``[drive] protocol``
chooses it (:func:`wmr_rt.drive.family.make_drive`). Every family gives the loop the same things:

- **feedback**, per wheel (:class:`WheelState`): position ``angle`` [rad] and speed ``speed`` [rad/s] at the wheel,
  their receive time ``rx_time`` on the session's clock and their age in ticks ``age``; the torque the drive
  applies (``applied``, what a torque command becomes after the clamp and the wire's rounding) or reports
  (``torque_target``, velocity mode);
- **error and state** per wheel: ``fault`` (the drive reports an error or is no longer in its enabled state:
  the loop stops with ``node_error``), ``axis_error``, ``axis_state``;
- a **per-tick command**: :meth:`Drive.encode` (wheel torques [N m]) or :meth:`Drive.encode_velocity` (wheel speeds
  [rad/s]; velocity mode), then :meth:`Drive.send`; :meth:`Drive.zero` is the safe command (zero torque, or zero
  velocity and feed-forward);
- the per-tick **delivery** of what arrived, :meth:`Drive.poller`'s callable, bound once: the loop's tick calls it
  with no wrapper frame in between (CAN Simple's is ``FrameIO.poll`` with the decoder bound);
- the **transport** ``io`` (:class:`Transport`): the counters and the error text the loop's report reads, the
  session's clock and the flight log's tap;
- **bring-up and safe disable**: :meth:`Drive.bringup` gives the family's :class:`Bringup`, whose ``bring_up``
  ends with both axes enabled and commanded zero (or raises :class:`~wmr_rt.drive.bringup.BringupError` naming
  the axis), and whose ``shut_down`` sends the safe command and disables them (IDLE), reporting each axis;
- the family's **watchdog**: a family feeds its drives' watchdog with every command (CAN Simple's
  Set_Input_Torque, ASCII's ``c``/``v``; CiA 402's master heartbeat every ``heartbeat_ms``, which the drives'
  heartbeat consumer watches) and during bring-up's waits (``u`` on ASCII); the loop's
  ``command_gap`` and ``stale_periods`` are checked against ``[drive] watchdog_timeout`` at configuration time.

Everything a tick touches is an attribute (no property): the loop reads both wheels every period.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections.abc import Callable
from typing import Any, ClassVar, Protocol

from wmr_rt.config.controller import VelocityLoopConfig, WheelConfig
from wmr_rt.config.robot import FAMILIES  # the values of ``[drive] protocol``: one table (re-exported)

__all__ = ["FAMILIES", "Bringup", "Drive", "Transport", "WheelState", "bounded", "estimate_velocity_loop_torque"]

_NAN = math.nan
_isfinite = math.isfinite


class Transport(Protocol):
    """What the loop and the session read of a family's link (a :class:`~wmr_rt.drive.frame_io.FrameIO`, a
    :class:`~wmr_rt.drive.ascii_drive.SerialLink`)."""

    send_errors: float
    rx_errors: float
    dropped: float
    can_wait: bool  # wait() blocks until input arrives (tick_on = "feedback", D85); else the loop sleeps instead

    def wait(self, until: float) -> bool: ...

    def wake(self) -> None: ...

    @property
    def last_error(self) -> str: ...

    @property
    def description(self) -> str: ...

    def set_clock(self, clock: Callable[[], float], simulated: bool = False) -> None: ...

    def set_tap(self, tap: Any) -> None: ...

    def own_threads(self) -> list[tuple[str, int]]: ...

    def close(self) -> None: ...


class Bringup(Protocol):
    """Bring-up and shutdown of one family's drives (not for the control loop): ``bring_up`` to both axes enabled
    with a zero command (:class:`~wmr_rt.drive.bringup.BringupError` naming the axis otherwise), ``shut_down`` to
    the safe command and IDLE, each returning its lines; ``log`` holds bring-up's; ``waiting`` is the line said
    before bring-up starts."""

    log: list[str]

    def waiting(self) -> str: ...

    def bring_up(self) -> list[str]: ...

    def shut_down(self) -> list[str]: ...


class WheelState:
    """One wheel's drive as the loop sees it, whatever the family: feedback in wheel units, state, the command."""

    def __init__(self, cfg: WheelConfig, vel_limit: float = 0.0) -> None:
        """``vel_limit`` [motor turns/s]: the clamp of velocity commands (velocity mode only)."""
        self.cfg = cfg
        self.node_id = cfg.node_id  # CAN Simple: the node id; ASCII: the axis number on the board
        self.to_wheel = cfg.direction * 2.0 * math.pi / cfg.gear_ratio  # motor turns -> wheel rad
        self.to_motor_vel = 1.0 / self.to_wheel  # wheel rad/s -> motor turns/s
        self.to_motor_torque = cfg.direction / cfg.gear_ratio  # wheel N m -> motor N m (ideal gearbox)
        self.limit = cfg.torque_limit  # [N m at the motor]
        self.vel_limit = vel_limit  # [motor turns/s]
        self.speed_limit = cfg.speed_limit  # [motor turns/s]
        self.reset()

    def reset(self) -> None:
        """Forget the feedback and the command."""
        self.angle = 0.0  # wheel angle [rad]
        self.speed = 0.0  # wheel speed [rad/s]
        self.age = 0.0  # ticks since the last feedback (float: allocation-free counting)
        self.rx_time = _NAN  # [s] the session-clock receive time of the feedback in angle/speed
        self.received = 0.0
        self.motor_torque = 0.0  # the command sent [N m at the motor]
        self.prev_motor_torque = 0.0  # the command before it
        self.torque_target = 0.0  # the drive's own reported torque setpoint [N m at the motor]
        self.applied = 0.0  # the command mapped back to the wheel [N m]
        self.motor_vel = 0.0  # velocity mode: the command sent [motor turns/s]
        self.applied_vel = 0.0  # that command mapped back to the wheel [rad/s]
        self.motor_ff = 0.0  # velocity mode: the torque feed-forward sent [N m at the motor] (kind "hybrid")
        self.applied_ff = 0.0  # that feed-forward mapped back to the wheel [N m]
        self.est_integrator = 0.0  # estimate_velocity_loop_torque: the drive's velocity integrator [N m at the motor]
        self.saturated = False
        self.nonfinite_commands = float(0)  # NaN or infinite commands replaced by 0
        self.axis_state = 0  # the drive's last reported state (ODrive: AxisState)
        self.axis_error = False  # the drive's last report had an error
        self.heartbeats = 0.0  # state reports received
        # The drive reports an error, or is not in its enabled state (closed loop): an attribute, not a property.
        self.fault = False


class Drive(ABC):
    """Both wheels' drives of one family, as the loop and the session use them (module docstring, D88)."""

    #: The ``[drive] protocol`` value of the family.
    family: ClassVar[str]
    right: WheelState
    left: WheelState
    velocity_mode: bool  # velocity commands (``[controller] kind = "velocity"``) instead of torque
    velocity: VelocityLoopConfig | None  # the drives' velocity loop (velocity mode), else None
    torque_reports: bool = False  # the drives report the torque they apply (CAN Simple 0.6's Get_Torques)
    io: Transport

    def reset_counters(self) -> None:
        """Zero the fault counters (floats: counting allocates nothing; ``float(0)`` gives each counter its own
        object, so that even the first increment allocates nothing, see ControlLoop.activate)."""
        self.bad_dlc = float(0)  # feedback messages of the wrong length or shape
        self.nonfinite = float(0)  # feedback with NaN or Inf
        self.out_of_range = float(0)  # feedback beyond the speed or position limit
        self.extra_feedback = float(0)  # a second feedback for a wheel within one tick (duplicate, burst)
        self.drive_clamped = float(0)  # reported setpoints below both recent commands: the drive clamps
        self.other_frames = float(0)  # messages for other nodes or commands (counted, left alone)

    def age_tick(self) -> None:
        """One more tick since each wheel's last feedback."""
        self.right.age += 1.0
        self.left.age += 1.0

    @abstractmethod
    def poller(self) -> Callable[[], int]:
        """The per-tick delivery: a callable (bound once) that takes everything received since the last call
        into the wheels' feedback and state and returns how many messages it took."""

    @abstractmethod
    def encode(self, tau_right: float, tau_left: float) -> None:
        """The wheel torques [N m] into the command buffers (clamped to each drive's limit; non-finite: 0)."""

    @abstractmethod
    def encode_velocity(self, w_right: float, w_left: float, ff_right: float = 0.0, ff_left: float = 0.0) -> None:
        """Velocity mode: the wheel speeds [rad/s] and the wheel torque feed-forwards [N m] (``kind = "hybrid"``;
        0 otherwise) into the command buffers (clamped; non-finite: 0)."""

    def estimate_drive_torques(self, period: float) -> None:
        """Velocity mode, where the drives report no torque (``torque_reports`` False: CAN Simple 0.5, ASCII): each
        wheel's ``torque_target`` [N m at the motor] estimated as its drive's velocity loop computes it over the
        last ``period`` [s] (:func:`estimate_velocity_loop_torque`, sampled at the control rate: an estimate, for
        the identification filter of ``kind = "hybrid"``). Nothing in torque mode or where the drives report."""
        vel = self.velocity
        if vel is None or self.torque_reports:
            return
        kp = vel.vel_gain
        ki_h = vel.vel_integrator_gain * period
        estimate_velocity_loop_torque(self.right, kp, ki_h)
        estimate_velocity_loop_torque(self.left, kp, ki_h)

    @abstractmethod
    def send(self) -> int:
        """Transmit both commands (and the family's feedback requests); returns the number of failed sends."""

    def zero(self) -> int:
        """Encode and send the safe command: zero torque (velocity mode: zero velocity and feed-forward); returns
        the number of failed sends. The same for every family: the family's own encoders and send."""
        if self.velocity_mode:
            self.encode_velocity(0.0, 0.0)
        else:
            self.encode(0.0, 0.0)
        return self.send()

    def feedback_frames(self) -> tuple[int, ...]:
        """The data length of each CAN frame the loop expects from the drives every period (the doctor's bus load);
        () for a family not on CAN."""
        return ()

    def fault_text(self) -> str:
        """What the drives reported of a fault or a silence, in words, for the stop's reason (not for the hot
        path); "" where the family has nothing to add to the wheels' state (CAN Simple, ASCII)."""
        return ""

    @abstractmethod
    def bringup(
        self,
        clock: Callable[[], float],
        sleep: Callable[[float], None],
        timeouts: Any,
        on_line: Callable[[str], None] | None = None,
    ) -> Bringup:
        """The family's bring-up and shutdown over this drive's link, on the session's ``clock`` and ``sleep``
        with bring-up's ``timeouts`` (:class:`~wmr_rt.drive.bringup.Timeouts`); ``on_line`` is told each line."""


def bounded(w: WheelState, m: float, lim: float) -> float:
    """A command ``m`` at the motor within +-``lim``: beyond it, clamped (``w.saturated``); NaN or infinite, 0 (counted
    in ``w.nonfinite_commands``). The one clamp of every command that leaves for a drive (decision D44)."""
    w.saturated = False
    if -lim <= m <= lim:  # false beyond the limit, and for NaN whatever it is compared with
        return m
    if _isfinite(m):
        w.saturated = True
        return lim if m > 0.0 else -lim
    w.nonfinite_commands += 1.0
    return 0.0


def estimate_velocity_loop_torque(w: WheelState, kp: float, ki_h: float) -> None:
    """One wheel of a family's ``estimate_drive_torques`` (drives in velocity mode that report no torque): the
    torque its velocity loop computes, ``ff + kp * v_err + integrator`` at the motor (``v_err`` the setpoint sent
    less the latest speed [motor turns/s]), clamped to the torque limit, into ``w.torque_target``; the integrator
    advances by ``ki_h * v_err`` (``ki_h`` = vel_integrator_gain * period) and holds while clamped. A function,
    not a loop over the wheels: no tuple per tick."""
    err = w.motor_vel - w.speed * w.to_motor_vel
    integ = w.est_integrator
    tau = w.motor_ff + kp * err + integ
    lim = w.limit
    if tau > lim:
        tau = lim * 1.0  # a float of its own: bound to ``lim`` itself, the old one's free would show in the probe
    elif tau < -lim:
        tau = -lim
    else:
        w.est_integrator = integ + ki_h * err
    w.torque_target = tau
