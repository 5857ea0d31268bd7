"""An emulated ODrive axis: the CAN node at the other end of the bus.

What it does, after the real firmware (0.5 and 0.6, selected by the profile):

- axis states IDLE and CLOSED_LOOP_CONTROL with their transitions (Set_Axis_State); entering closed loop needs a
  clear error word and a configured controller; a request it cannot honour leaves it IDLE with INVALID_STATE (0.5)
  or procedure result INVALID_STATE (0.6);
- errors with the real bits; Estop disarms with ESTOP_REQUESTED; Clear_Errors clears them (the axis stays IDLE);
- Set_Controller_Mode; Set_Input_Torque clamped to the configured torque limit; Set_Limits (velocity, current);
- a watchdog: with ``watchdog_timeout`` > 0, no frame addressed to the axis within the timeout disarms it to IDLE
  with WATCHDOG_TIMER_EXPIRED (every frame to the axis feeds it, as 0.5 does);
- cyclic Heartbeat and Get_Encoder_Estimates at configurable rates, answers to RTR (or empty) requests for the
  Get_* messages, and Get_Version in 0.6 only (0.5 ignores command 0x00).

It takes no wall clock: :meth:`ODriveAxis.advance` moves its time, so it runs in lockstep or in real time alike.
The plant tells it the motor position and velocity (:meth:`set_feedback`); it tells the plant the motor torque
(:attr:`torque`, zero unless armed).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

from wmr_rt.odrive_can import (
    ADC_VOLTAGE_05,
    BUS_VOLTAGE_CURRENT,
    ENCODER_ESTIMATES,
    GET_TORQUES_06,
    GET_VERSION_06,
    INPUT_TORQUE,
    SET_AXIS_STATE,
    SET_CONTROLLER_MODE,
    SET_LIMITS,
    AxisState,
    Cmd,
    ControlMode,
    ErrorReport,
    Heartbeat,
    InputMode,
    Profile,
    Version,
    arbitration_id,
    profile,
)

#: ``emit(can_id, payload)``: how the axis puts a frame on the bus.
Emit = Callable[[int, bytes], None]

PROCEDURE_SUCCESS = 0
PROCEDURE_INVALID_STATE = 13

# The hot paths (every control period: the torque command in, the encoder estimates out) compare plain ints and
# call bound pack functions: no enum attribute lookups or method objects per frame.
_SET_INPUT_TORQUE = int(Cmd.SET_INPUT_TORQUE)
_CLOSED_LOOP = AxisState.CLOSED_LOOP_CONTROL
_TORQUE_CONTROL = ControlMode.TORQUE_CONTROL
_V0_6 = Version.V0_6
_pack_encoder = ENCODER_ESTIMATES.pack
_pack_torques = GET_TORQUES_06.pack
_unpack_torque = INPUT_TORQUE.unpack_from
_isfinite = math.isfinite


@dataclass
class AxisConfig:
    """The emulated axis's configuration (what ``odrivetool`` would have set)."""

    node_id: int
    version: Version = Version.V0_6
    torque_limit: float = 200.0  # [N m] at the motor; Set_Input_Torque is clamped to it
    heartbeat_period: float = 0.1  # [s]; 0 disables
    encoder_period: float = 0.001  # [s]; 0 disables
    torques_period: float = 0.0  # [s] cyclic Get_Torques (0.6: torques_msg_rate_ms); 0 disables
    watchdog_timeout: float = 0.0  # [s]; 0 disables
    firmware: tuple[int, int, int] = (0, 6, 10)  # reported by Get_Version (0.6)
    bus_voltage: float = 24.0  # [V]


def _next_due(due: float, period: float, now: float) -> float:
    """The first instant of the cyclic schedule ``due + k * period`` after ``now`` (missed slots are skipped)."""
    due += period
    if due <= now + 1e-9:
        due += period * math.ceil((now + 1e-9 - due) / period)
        if due <= now + 1e-9:
            due += period
    return due


class ODriveAxis:
    """One emulated axis on a CAN bus."""

    def __init__(self, cfg: AxisConfig, emit: Emit) -> None:
        self.cfg = cfg
        self.node_id = cfg.node_id
        self.stuck_error = 0
        self.profile: Profile = profile(cfg.version)
        self.emit = emit
        self.ids = {cmd: arbitration_id(cfg.node_id, cmd) for cmd in Cmd}
        self._id_encoder = self.ids[Cmd.GET_ENCODER_ESTIMATES]
        self._id_torques = self.ids[Cmd.GET_TORQUES]
        self.reset()

    def reset(self) -> None:
        """Power-on state: IDLE, no errors, no controller mode configured."""
        self.now = 0.0
        self.state = AxisState.IDLE
        self.error = 0
        self.disarm_reason = 0
        self.procedure_result = PROCEDURE_SUCCESS
        self.control_mode: int | None = None
        self.input_mode: int | None = None
        self.input_torque = 0.0  # last Set_Input_Torque, clamped [N m]
        self.vel_limit = math.inf
        self.current_limit = math.inf
        self.pos = 0.0  # motor position [rev]
        self.vel = 0.0  # motor velocity [rev/s]
        self.last_fed = 0.0
        self.next_heartbeat = 0.0
        self.next_encoder = 0.0
        self.next_torques = 0.0
        self.frames_in = 0
        self.silent = False  # fault injection: stop talking (a dead node)
        self.stuck_error = 0  # fault injection: error bits Clear_Errors cannot clear (a hardware fault)

    # --- plant side ---------------------------------------------------------------------------------------

    @property
    def armed(self) -> bool:
        """In closed loop, so the torque input reaches the motor."""
        return self.state == _CLOSED_LOOP

    @property
    def torque(self) -> float:
        """The motor torque being applied [N m]."""
        return self.input_torque if self.state == _CLOSED_LOOP and self.control_mode == _TORQUE_CONTROL else 0.0

    def set_feedback(self, pos_rev: float, vel_rev_s: float) -> None:
        """The motor's position [rev] and velocity [rev/s], from the plant."""
        self.pos = pos_rev
        self.vel = vel_rev_s

    # --- time ---------------------------------------------------------------------------------------------

    def advance(self, now: float) -> None:
        """Move the axis's clock to ``now`` [s]: watchdog, then cyclic messages that are due."""
        self.now = now
        cfg = self.cfg
        wd = cfg.watchdog_timeout
        if wd > 0.0 and self.state == _CLOSED_LOOP and now - self.last_fed > wd + 1e-12:
            self._disarm(self.profile.WATCHDOG_TIMER_EXPIRED)
        if self.silent:
            return
        period = cfg.encoder_period
        if period > 0.0 and now >= self.next_encoder - 1e-9:
            due = self.next_encoder + period  # _next_due's common case (the next slot is ahead), inlined
            self.next_encoder = due if due > now + 1e-9 else _next_due(self.next_encoder, period, now)
            self.emit(self._id_encoder, _pack_encoder(self.pos, self.vel))  # _send_encoder, inlined
        period = cfg.torques_period
        if period > 0.0 and now >= self.next_torques - 1e-9 and self.profile.version is _V0_6:
            self.next_torques = _next_due(self.next_torques, period, now)
            self.emit(self._id_torques, _pack_torques(self.input_torque, self.torque))
        if cfg.heartbeat_period > 0.0 and now >= self.next_heartbeat - 1e-9:
            self.next_heartbeat = _next_due(self.next_heartbeat, cfg.heartbeat_period, now)
            self.send_heartbeat()

    # --- bus side -----------------------------------------------------------------------------------------

    def on_frame(self, can_id: int, data: bytes, is_remote: bool = False) -> bool:
        """Handle a frame from the bus; returns whether it was addressed to this axis."""
        if (can_id >> 5) & 0x3F != self.node_id:
            return False
        cmd = can_id & 0x1F
        self.frames_in += 1
        self.last_fed = self.now  # every frame to the axis feeds the watchdog
        if cmd == _SET_INPUT_TORQUE:  # the hot path, first (every branch tests a different command)
            if len(data) >= 4:
                (tau,) = _unpack_torque(data)
                lim = self.cfg.torque_limit
                self.input_torque = max(-lim, min(lim, tau)) if _isfinite(tau) else self.input_torque
            return True
        request = is_remote or len(data) == 0
        if cmd == Cmd.GET_VERSION:
            if self.profile.has_get_version and request:
                self._reply_version()
        elif cmd == Cmd.ESTOP:
            self._disarm(self.profile.ESTOP_REQUESTED)
        elif cmd == Cmd.GET_ERROR:
            if request:
                rep = ErrorReport(self.error, self.disarm_reason, 0)
                self._send(Cmd.GET_ERROR, self.profile.encode_error(rep))
        elif cmd == Cmd.SET_AXIS_STATE and len(data) >= 4:
            (requested,) = SET_AXIS_STATE.unpack_from(data)
            self._request_state(requested)
        elif cmd == Cmd.GET_ENCODER_ESTIMATES:
            if request:
                self._send_encoder()
        elif cmd == Cmd.SET_CONTROLLER_MODE and len(data) >= 8:
            self.control_mode, self.input_mode = SET_CONTROLLER_MODE.unpack_from(data)
        elif cmd == Cmd.SET_LIMITS and len(data) >= 8:
            self.vel_limit, self.current_limit = SET_LIMITS.unpack_from(data)
        elif cmd == Cmd.GET_BUS_VOLTAGE_CURRENT:
            if request:
                self._send(Cmd.GET_BUS_VOLTAGE_CURRENT, BUS_VOLTAGE_CURRENT.pack(self.cfg.bus_voltage, 0.0))
        elif cmd == Cmd.CLEAR_ERRORS:
            self.error = self.stuck_error
            self.disarm_reason = self.stuck_error
            self.procedure_result = PROCEDURE_SUCCESS
        elif cmd == Cmd.GET_TORQUES and request:
            if self.profile.version is Version.V0_6:
                self._send(Cmd.GET_TORQUES, GET_TORQUES_06.pack(self.input_torque, self.torque))
            else:
                self._send(Cmd.GET_TORQUES, ADC_VOLTAGE_05.pack(0.0) + bytes(4))
        return True

    def inject_error(self, bits: int) -> None:
        """Fault injection: the axis detects a fault (``bits``, e.g. motor over-temperature) and disarms to IDLE,
        as the firmware does; the bits stay set, and Clear_Errors cannot clear them."""
        self.stuck_error |= bits
        self._disarm(bits)

    def send_heartbeat(self) -> None:
        """Send one Heartbeat now."""
        hb = Heartbeat(
            axis_error=self.error,
            axis_state=int(self.state),
            trajectory_done=True,
            procedure_result=self.procedure_result,
        )
        self._send(Cmd.HEARTBEAT, self.profile.encode_heartbeat(hb))

    # --- internals ----------------------------------------------------------------------------------------

    def _request_state(self, requested: int) -> None:
        if requested == AxisState.IDLE:
            self.state = AxisState.IDLE
            self.procedure_result = PROCEDURE_SUCCESS
            return
        ready = self.error == 0 and self.control_mode is not None and self.input_mode == InputMode.PASSTHROUGH
        if requested == AxisState.CLOSED_LOOP_CONTROL and ready:
            self.state = AxisState.CLOSED_LOOP_CONTROL
            self.procedure_result = PROCEDURE_SUCCESS
            self.last_fed = self.now  # entering closed loop feeds the watchdog
            return
        # Calibration and every other state are not emulated, and closed loop with errors is refused.
        self.error |= self.profile.INVALID_STATE
        self.procedure_result = PROCEDURE_INVALID_STATE
        self.state = AxisState.IDLE

    def _disarm(self, bits: int) -> None:
        self.error |= bits
        self.disarm_reason |= bits
        self.state = AxisState.IDLE

    def _send_encoder(self) -> None:
        self._send(Cmd.GET_ENCODER_ESTIMATES, ENCODER_ESTIMATES.pack(self.pos, self.vel))

    def _reply_version(self) -> None:
        major, minor, rev = self.cfg.firmware
        self._send(Cmd.GET_VERSION, GET_VERSION_06.pack(2, 5, 2, 0, major, minor, rev, 0))

    def _send(self, cmd: Cmd, payload: bytes) -> None:
        if not self.silent:
            self.emit(self.ids[cmd], payload)
