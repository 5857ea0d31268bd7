"""An emulated ODrive axis: the CAN node at the other end of the bus.

What it does, after the real firmware (0.5 and 0.6, selected by the profile):

- axis states IDLE and CLOSED_LOOP_CONTROL with their transitions (Set_Axis_State); entering closed loop needs a
  clear error word and a configured controller; a request it cannot honour leaves it IDLE with INVALID_STATE (0.5)
  or procedure result INVALID_STATE (0.6);
- errors with the real bits; Estop disarms with ESTOP_REQUESTED; Clear_Errors clears them (the axis stays IDLE);
- Set_Controller_Mode; Set_Input_Torque clamped to the configured torque limit; Set_Limits (velocity, current);
- velocity control (VELOCITY_CONTROL with PASSTHROUGH input): Set_Input_Vel (velocity and torque feedforward),
  Set_Vel_Gains, and the firmware's velocity PI (``Controller::update`` of 0.5.6, see :meth:`ODriveAxis.control_update`)
  run at the drive's own loop rate (``AxisConfig.loop_rate``, 8 kHz on ODrive 3.x) by whoever integrates the plant
  (:meth:`hil.emulator.DriveEmulator.advance_to`), with the overspeed check that disarms the axis;
- a watchdog: with ``watchdog_timeout`` > 0, no frame addressed to the axis within the timeout disarms it to IDLE
  with WATCHDOG_TIMER_EXPIRED (every frame to the axis feeds it, as 0.5 does);
- cyclic Heartbeat and Get_Encoder_Estimates at configurable rates, answers to RTR (or empty) requests for the
  Get_* messages, and Get_Version in 0.6 only (0.5 ignores command 0x00).

- optionally (``AxisConfig.encoder_cpr`` > 0) an incremental encoder of that many counts per motor turn and the
  firmware's PLL estimator on it (``Encoder::update`` of 0.5.6, see :meth:`ODriveAxis.encoder_update`), run at the
  loop rate: the velocity PI and the overspeed check then use the PLL's ``vel_estimate``, and Get_Encoder_Estimates
  carries its ``pos_estimate`` and ``vel_estimate``, as on a real ODrive.

It takes no wall clock: :meth:`ODriveAxis.advance` moves its time, so it runs in lockstep or in real time alike.
The plant tells it the motor's true position and velocity (:meth:`set_feedback`); it tells the plant the motor
torque (:attr:`torque`, zero unless armed): the torque input in TORQUE_CONTROL, the velocity PI's output in
VELOCITY_CONTROL. The axis's estimates (:attr:`ODriveAxis.pos`, :attr:`ODriveAxis.vel`: what the PI uses and the
encoder frames carry) are, with ``encoder_cpr = 0`` (the default, the ideal encoder), the plant's exact values of
the last :meth:`set_feedback`; with an encoder model, the PLL's of the last :meth:`ODriveAxis.encoder_update`.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Callable
from dataclasses import dataclass, replace

from firmware_model import endpoints
from firmware_model.motor import MotorConfig, MotorModel
from wmr_rt.drive.odrive_can import (
    ADC_VOLTAGE_05,
    BROADCAST_NODE_ID,
    BUS_VOLTAGE_CURRENT,
    ENCODER_ESTIMATES,
    GET_IQ,
    GET_POWERS_06,
    GET_TEMPERATURE_06,
    GET_TORQUES_06,
    GET_VERSION_06,
    INPUT_TORQUE,
    INPUT_VEL,
    REBOOT_ACTION_REBOOT,
    REBOOT_ACTION_SAVE,
    SDO_READ,
    SDO_WRITE,
    SET_AXIS_NODE_ID_05,
    SET_AXIS_STATE,
    SET_CONTROLLER_MODE,
    SET_LIMITS,
    VEL_GAINS,
    AxisState,
    Cmd,
    ControlMode,
    ErrorReport,
    Heartbeat,
    InputMode,
    Profile,
    Version,
    arbitration_id,
    decode_address,
    decode_sdo,
    encode_address,
    encode_sdo,
    profile,
)

#: ``emit(can_id, payload)``: how the axis puts a frame on the bus.
Emit = Callable[[int, bytes], None]

PROCEDURE_SUCCESS = 0
PROCEDURE_INVALID_STATE = 13

# The hot paths (every control period: the torque command in, the encoder estimates out) compare plain ints and
# call bound pack functions: no enum attribute lookups or method objects per frame.
_SET_INPUT_TORQUE = int(Cmd.SET_INPUT_TORQUE)
_SET_INPUT_VEL = int(Cmd.SET_INPUT_VEL)
_CLOSED_LOOP = AxisState.CLOSED_LOOP_CONTROL
_TORQUE_CONTROL = ControlMode.TORQUE_CONTROL
_VELOCITY_CONTROL = ControlMode.VELOCITY_CONTROL
_V0_6 = Version.V0_6
_pack_encoder = ENCODER_ESTIMATES.pack
_pack_torques = GET_TORQUES_06.pack
_unpack_torque = INPUT_TORQUE.unpack_from
_unpack_vel = INPUT_VEL.unpack_from
_isfinite = math.isfinite
_floor = math.floor
_sqrt = math.sqrt
_sin = math.sin
_INF = math.inf

#: The controller's update rate of ODrive 3.x [Hz]: 168 MHz / (2 * 3500 * (2 + 1)) (board v3 main.h, board.h).
ODRIVE3_LOOP_RATE = 8000.0

#: ODrive's default incremental encoder resolution [counts/turn] (encoder.config.cpr: CUI AMT102, 2048 PPR x 4).
ODRIVE_DEFAULT_CPR = 8192

#: ODrive's default encoder PLL bandwidth [rad/s] (encoder.config.bandwidth, 0.5.6 encoder.hpp).
DEFAULT_PLL_BANDWIDTH = 1000.0

#: ODrive's default torque constant [N m/A] (motor.config.torque_constant = 0.04, 0.5.6 motor.hpp; "8.27 / Kv").
DEFAULT_TORQUE_CONSTANT = 0.04

#: The emulated ODrives' serial numbers when the configuration names none: this base plus the node id (48 bits, as
#: the Address message carries them; the prefix spells "WMR" in ASCII, so they are not mistaken for real ones).
DEFAULT_SERIAL_BASE = 0x574D_5200_0000

#: The firmware's anti-windup: while the PI's torque is clamped, ``vel_integrator_torque_ *= 0.99f`` every cycle
#: (controller.cpp, 0.5.6); 0.99 rounded to f32, as the firmware multiplies by it.
ANTI_WINDUP_DECAY: float = struct.unpack("<f", struct.pack("<f", 0.99))[0]


@dataclass
class AxisConfig:
    """The emulated axis's configuration (what ``odrivetool`` would have set)."""

    node_id: int
    version: Version = Version.V0_6
    torque_limit: float = 200.0  # [N m] at the motor; Set_Input_Torque is clamped to it
    heartbeat_period: float = 0.1  # [s]; 0 disables
    encoder_period: float = 0.001  # [s]; 0 disables
    torques_period: float = 0.0  # [s] cyclic Get_Torques (0.6: torques_msg_rate_ms); 0 disables
    # [s] axis.config.watchdog_timeout (the vendor's default 0); with enable_watchdog None (the default), the
    # watchdog is on when this is > 0, so a harness that states a timeout gets it
    watchdog_timeout: float = 0.0
    # axis.config.enable_watchdog (the vendor's default False); None: on when watchdog_timeout > 0
    enable_watchdog: bool | None = None
    # The saved configuration the drive powers up from (what odrivetool set and save_configuration() kept): a
    # drive configured for torque control with PASSTHROUGH input, as the vendor's guides set it up. None: no mode
    # configured (closed loop is then refused, as before a Set_Controller_Mode).
    control_mode: int | None = int(ControlMode.TORQUE_CONTROL)  # controller.config.control_mode
    input_mode: int | None = int(InputMode.PASSTHROUGH)  # controller.config.input_mode
    startup_closed_loop_control: bool = False  # axis.config.startup_closed_loop_control: closed loop at power-up
    serial_number: int = 0  # 48 bits (the Address message); 0: DEFAULT_SERIAL_BASE + node_id
    torque_constant: float = DEFAULT_TORQUE_CONSTANT  # [N m/A] Get_Iq's currents = torque / this
    ambient_temperature: float = 25.0  # [deg C] Get_Temperature's FET and motor readings without a thermal model
    firmware: tuple[int, int, int] = (0, 6, 10)  # reported by Get_Version (0.6)
    bus_voltage: float = 24.0  # [V]
    # Velocity control (the firmware's controller.config; Set_Vel_Gains and Set_Limits change them at run time).
    vel_gain: float = 1.0 / 6.0  # [N m/(rev/s)]; the 0.5 firmware's default
    vel_integrator_gain: float = 2.0 / 6.0  # [N m/rev]; the 0.5 firmware's default
    # [rev/s] the velocity setpoint's clamp (the firmware's default is 2; here none, as torque mode emulates none)
    vel_limit: float = math.inf
    vel_limit_tolerance: float = 1.2  # overspeed error beyond this times vel_limit (inf disables)
    vel_integrator_limit: float = math.inf  # [N m] the integrator's clamp (the firmware's default: none)
    loop_rate: float = ODRIVE3_LOOP_RATE  # [Hz] the controller's update rate (current_meas_hz)
    # The encoder model (ODriveAxis.encoder_update): counts per motor turn, 0 for the ideal encoder (the plant's
    # exact position and velocity are the estimates); ODrive's default encoder.config.cpr is 8192 (CUI AMT102).
    encoder_cpr: int = 0
    pll_bandwidth: float = DEFAULT_PLL_BANDWIDTH  # [rad/s] encoder.config.bandwidth (the PLL's)
    # The motor and current loop (firmware_model.motor; a hardware profile's): None for the ideal drive, whose
    # torque is its setpoint. With one, :meth:`ODriveAxis.drive_cycle` is the torque path, cycle by cycle.
    motor: MotorConfig | None = None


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
        #: the saved configuration (the drive's flash): what reset() powers up from; Reboot's save action keeps
        #: the live configuration (:attr:`cfg`, a copy: parameter writes and faults change that one) in it
        self.saved = cfg
        self.cfg = cfg
        self.node_id = cfg.node_id
        self.serial_number = cfg.serial_number or (DEFAULT_SERIAL_BASE + cfg.node_id)
        self.stuck_error = 0
        self.profile: Profile = profile(cfg.version)
        self.emit = emit
        self.ids = {cmd: arbitration_id(cfg.node_id, cmd) for cmd in Cmd}
        self._id_encoder = self.ids[Cmd.GET_ENCODER_ESTIMATES]
        self._id_torques = self.ids[Cmd.GET_TORQUES]
        cpr = cfg.encoder_cpr
        if isinstance(cpr, bool) or not isinstance(cpr, int) or cpr < 0:
            raise ValueError(f"encoder_cpr must be a whole number of counts >= 0 (0: ideal), got {cpr!r}")
        #: counts per motor turn of the encoder model; 0: the ideal encoder (no model)
        self.cpr: int = cpr
        # Encoder::update_pll_gains (0.5.6): pll_kp = 2 bandwidth, pll_ki = 0.25 pll_kp^2 (critically damped).
        self.pll_kp = 2.0 * cfg.pll_bandwidth
        self.pll_ki = 0.25 * self.pll_kp * self.pll_kp
        if cpr and not (self.pll_kp / cfg.loop_rate < 1.0 and cfg.pll_bandwidth > 0.0):
            # The firmware refuses it too (ERROR_UNSTABLE_GAIN: current_meas_period * pll_kp must be < 1).
            raise ValueError(
                f"pll_bandwidth {cfg.pll_bandwidth:g} rad/s is unstable at the loop rate {cfg.loop_rate:g} Hz: "
                f"it must be in (0, {0.5 * cfg.loop_rate:g}) (the firmware's ERROR_UNSTABLE_GAIN)"
            )
        # |vel_estimate_counts| below this snaps to 0 (the firmware's "align delta-sigma on zero")
        self._pll_snap = 0.5 * self.pll_ki / cfg.loop_rate
        #: the motor model (a hardware profile's), or None: the ideal drive
        self.motor: MotorModel | None = None if cfg.motor is None else MotorModel(cfg.motor, 1.0 / cfg.loop_rate)
        self.reset()

    def reset(self) -> None:
        """Power-on state from the saved configuration (:attr:`saved`): IDLE, no errors, the saved controller and
        input mode, node id and watchdog; then closed loop at once if ``startup_closed_loop_control``."""
        self._load_saved()
        self.now = 0.0
        self.state = AxisState.IDLE
        self.error = 0
        self.disarm_reason = 0
        self.procedure_result = PROCEDURE_SUCCESS
        self.control_mode: int | None = self.saved.control_mode
        self.input_mode: int | None = self.saved.input_mode
        # Read by Get_Iq, Get_Temperature, Get_Powers and the endpoints; None: derived from the torque (iq, powers)
        # or the ambient temperature (a motor or thermal model sets them instead).
        self.iq_setpoint: float | None = None  # [A]
        self.iq_measured: float | None = None  # [A]
        self.fet_temperature: float | None = None  # [deg C]
        self.motor_temperature: float | None = None  # [deg C]
        self.electrical_power: float | None = None  # [W]
        self.mechanical_power: float | None = None  # [W]
        self.input_torque = 0.0  # last Set_Input_Torque (or Set_Input_Vel's feedforward), clamped [N m]
        self.input_vel = 0.0  # last Set_Input_Vel [rev/s]
        cfg = self.cfg
        self.vel_gain = cfg.vel_gain  # [N m/(rev/s)]
        self.vel_integrator_gain = cfg.vel_integrator_gain  # [N m/rev]
        self.vel_limit = cfg.vel_limit
        self.current_limit = math.inf
        self.period = 1.0 / cfg.loop_rate  # current_meas_period [s]
        self._pll_dkp = self.period * self.pll_kp  # the PLL's per-cycle gains (drive_cycle)
        self._pll_dki = self.period * self.pll_ki
        self.vel_setpoint: float = 0.0  # the velocity PI's state (_reset_controller)
        self.vel_integrator_torque: float = 0.0
        self.torque_output: float = 0.0
        self.pos = 0.0  # the axis's motor position estimate [rev] (the plant's exact one without an encoder model)
        self.vel = 0.0  # the axis's motor velocity estimate [rev/s] (likewise)
        self.motor_pos = 0.0  # the motor's true position [rev] (set_feedback)
        self.motor_vel = 0.0  # the motor's true velocity [rev/s]
        self.shadow_count = 0  # the encoder model's count (floor of the true position in counts)
        self.pos_estimate_counts = 0.0  # the PLL's state [counts], [counts/s]
        self.vel_estimate_counts = 0.0
        self.last_fed = 0.0
        self.next_heartbeat = 0.0
        self.next_encoder = 0.0
        self.next_torques = 0.0
        self.frames_in = 0
        self.silent = False  # fault injection: stop talking (a dead node)
        self.stuck_error = 0  # fault injection: error bits Clear_Errors cannot clear (a hardware fault)
        self.torque_setpoint = 0.0  # with a motor model: the controller's setpoint of the last drive_cycle [N m]
        self.rotor_torque = 0.0  # with a motor model: the torque on the rotor of the last drive_cycle [N m]
        if self.motor is not None:
            self.motor.reset()
        if self.saved.startup_closed_loop_control:
            self._request_state(AxisState.CLOSED_LOOP_CONTROL)  # axis.config.startup_closed_loop_control

    def _load_saved(self) -> None:
        """The saved configuration into the live one (a copy, so a parameter write changes the live one only)."""
        saved = self.saved
        self.cfg = replace(saved)
        self.watchdog_setting = saved.watchdog_timeout  # axis.config.watchdog_timeout [s]
        enabled = saved.enable_watchdog
        self.watchdog_enabled = saved.watchdog_timeout > 0.0 if enabled is None else enabled
        self.configure_watchdog()
        self.set_node_id(saved.node_id)

    def configure_watchdog(self, timeout: float | None = None, enabled: bool | None = None) -> None:
        """``axis.config.watchdog_timeout`` [s] and ``enable_watchdog``: the watchdog runs (``cfg.watchdog_timeout``,
        what :meth:`advance` checks) when enabled with a timeout > 0."""
        if timeout is not None and math.isfinite(timeout) and timeout >= 0.0:
            self.watchdog_setting = timeout
        if enabled is not None:
            self.watchdog_enabled = enabled
        self.cfg.watchdog_timeout = self.watchdog_setting if self.watchdog_enabled else 0.0
        self.last_fed = getattr(self, "now", 0.0)

    def set_node_id(self, node_id: int) -> None:
        """``axis.config.can.node_id``: the axis answers on and sends from this node id from now on (0x3F, 0.6's
        broadcast id: unaddressed). Out of range: ignored."""
        if not 0 <= node_id <= BROADCAST_NODE_ID:
            return
        self.node_id = node_id
        self.cfg.node_id = node_id
        self.ids = {cmd: arbitration_id(node_id, cmd) for cmd in Cmd}
        self._id_encoder = self.ids[Cmd.GET_ENCODER_ESTIMATES]
        self._id_torques = self.ids[Cmd.GET_TORQUES]

    # --- the readings a motor model may set (Get_Iq, Get_Temperature, Get_Powers, Get_Bus_Voltage_Current) ------

    def iq(self) -> tuple[float, float]:
        """(Iq_Setpoint, Iq_Measured) [A]: the attributes a motor model sets, else the torque target and the
        applied torque over the configured torque constant (zero when disarmed)."""
        motor = self.motor
        if motor is not None:  # the motor model's own currents
            return motor.iq_setpoint, motor.iq_measured
        kt = self.cfg.torque_constant
        sp = self.iq_setpoint
        meas = self.iq_measured
        if sp is None:
            sp = (self.torque_target if self.state == _CLOSED_LOOP else 0.0) / kt
        if meas is None:
            meas = self.torque / kt
        return sp, meas

    def temperatures(self) -> tuple[float, float]:
        """(FET, motor) temperature [deg C]: the attributes a thermal model sets, else the ambient temperature."""
        amb = self.cfg.ambient_temperature
        fet = self.fet_temperature
        mot = self.motor_temperature
        return (amb if fet is None else fet), (amb if mot is None else mot)

    def powers(self) -> tuple[float, float]:
        """(electrical, mechanical) power [W]: the attributes a motor model sets, else the mechanical power
        torque x speed (``2 pi vel`` rad/s) and a lossless drive's electrical power equal to it."""
        motor = self.motor
        if motor is not None:  # the rotor's torque at its true speed, and the copper loss on top
            rotor = motor.mechanical_power(self.motor_vel)
            return rotor + motor.copper_loss, rotor
        mech = self.mechanical_power
        if mech is None:
            mech = self.torque * self.vel * 2.0 * math.pi
        elec = self.electrical_power
        return (mech if elec is None else elec), mech

    @property
    def bus_voltage(self) -> float:
        """The DC bus voltage [V] (vbus_voltage)."""
        return self.cfg.bus_voltage

    @property
    def bus_current(self) -> float:
        """The DC bus current [A] (ibus): the electrical power over the bus voltage."""
        v = self.cfg.bus_voltage
        return self.powers()[0] / v if v > 0.0 else 0.0

    # --- plant side ---------------------------------------------------------------------------------------

    @property
    def armed(self) -> bool:
        """In closed loop, so the torque input reaches the motor."""
        return self.state == _CLOSED_LOOP

    @property
    def torque(self) -> float:
        """The motor torque being applied [N m]: the torque input in TORQUE_CONTROL, the velocity PI's output in
        VELOCITY_CONTROL, zero unless armed."""
        if self.motor is not None:  # the firmware's torque estimate: configured Kt times the measured Iq
            return self.motor.kt * self.motor.iq_measured
        if self.state != _CLOSED_LOOP:
            return 0.0
        mode = self.control_mode
        if mode == _TORQUE_CONTROL:
            return self.input_torque
        return self.torque_output if mode == _VELOCITY_CONTROL else 0.0

    @property
    def velocity_mode(self) -> bool:
        """Armed in VELOCITY_CONTROL: the torque follows the velocity feedback, cycle by cycle (control_update)."""
        return self.state == _CLOSED_LOOP and self.control_mode == _VELOCITY_CONTROL

    @property
    def torque_target(self) -> float:
        """The torque setpoint the controller hands the motor [N m] (0.6 Get_Torques' Torque_Target): the PI's output
        in VELOCITY_CONTROL, the torque input otherwise."""
        if self.motor is not None:
            return self.torque_setpoint
        return self.torque_output if self.control_mode == _VELOCITY_CONTROL else self.input_torque

    def drive_cycle(self) -> float:
        """One control cycle of a drive with a motor model (``AxisConfig.motor``), in the firmware's order
        (``Axis::control_loop_cb`` of fw-v0.5.6): the encoder (:meth:`encoder_update` on the motor position of the
        last :meth:`set_feedback`), the controller (``Controller::update``: VELOCITY_CONTROL the velocity PI of
        :meth:`control_update`; TORQUE_CONTROL the torque input through ``limitVel``, the torque-mode velocity limit,
        on the PLL's estimate: :meth:`~firmware_model.motor.MotorModel.limit_torque_mode_vel`), then the motor
        (:meth:`firmware_model.motor.MotorModel.cycle`: current limit, the current loop, the bus voltage against the
        back-EMF of the true speed, cogging). Returns the rotor torque [N m] until the next cycle (also
        :attr:`rotor_torque`). The three are inlined here (the same arithmetic: tests/test_motor_model.py runs both)
        because the emulator runs this for both drives every cycle."""
        # The motor's constants come from its frozen MotorConfig and the PLL's products from the gains (the same
        # floats: ``dt * kp * delta`` is ``(dt * kp) * delta``), read once each; one read of every state attribute.
        motor = self.motor
        assert motor is not None
        cpr = self.cpr
        if cpr:  # encoder_update, inlined
            count = _floor(self.motor_pos * cpr)
            self.shadow_count = count
            vel = self.vel_estimate_counts
            pos = self.pos_estimate_counts + self.period * vel
            delta = count - _floor(pos)
            pos += self._pll_dkp * delta
            vel += self._pll_dki * delta
            if abs(vel) < self._pll_snap:
                vel = 0.0
            self.pos_estimate_counts = pos
            self.vel_estimate_counts = vel
            self.pos = pos / cpr
            v_est = self.vel = vel / cpr
        else:
            v_est = self.vel
        armed = self.state == _CLOSED_LOOP
        if armed:
            mode = self.control_mode
            if mode == _TORQUE_CONTROL:
                torque = self.input_torque
                lim = self.vel_limit
                if motor.vel_limit_on and lim < _INF:  # limitVel
                    gain = self.vel_gain
                    t_max = (lim - v_est) * gain
                    t_min = (-lim - v_est) * gain
                    if torque > t_max:
                        torque = t_max
                        motor.vel_limited += 1.0
                    elif torque < t_min:
                        torque = t_min
                        motor.vel_limited += 1.0
                tlim = motor.torque_lim
                if torque > tlim:
                    torque = tlim
                elif torque < -tlim:
                    torque = -tlim
            elif mode == _VELOCITY_CONTROL:
                self.control_update()
                armed = self.state == _CLOSED_LOOP  # overspeed may have disarmed it
                torque = self.torque_output if armed else 0.0
            else:
                torque = 0.0
        else:
            torque = 0.0
        self.torque_setpoint = torque
        if armed:  # MotorModel.cycle, inlined
            ilim = motor.current_lim
            sp = torque / motor.kt
            if sp > ilim:
                sp = ilim
            elif sp < -ilim:
                sp = -ilim
            iq = motor.iq_measured
            iq += motor.alpha * (sp - iq)
            omega = 6.283185307179586 * self.motor_vel
            r = motor.r
            r2 = motor.r2
            e = motor.ke * omega
            wl = omega * motor.l_pp
            a = r2 + wl * wl
            disc = r2 * e * e - a * (e * e - motor.v2)
            if disc > 0.0:
                root = _sqrt(disc)
                hi = (root - r * e) / a
                lo = (-root - r * e) / a
            else:
                hi = lo = 0.0
            if iq > hi:
                iq = hi
                motor.voltage_limited += 1.0
            elif iq < lo:
                iq = lo
                motor.voltage_limited += 1.0
            motor.iq_setpoint = sp
            motor.iq_measured = iq
            tau = motor.kt_true * iq
        else:
            motor.iq_setpoint = 0.0
            motor.iq_measured = 0.0
            tau = 0.0
        cog = motor.cog
        if cog != 0.0:
            tau -= cog * _sin(motor.cog_n * self.motor_pos)
        self.rotor_torque = tau
        return tau

    def next_due(self) -> float:
        """The axis's own time [s] of its next cyclic message (encoder estimates, torques, heartbeat): whoever
        integrates it calls :meth:`advance` at or after it (and at least once a control period, for the
        watchdog)."""
        cfg = self.cfg
        due = math.inf
        if cfg.encoder_period > 0.0:
            due = self.next_encoder
        if cfg.torques_period > 0.0 and self.profile.version is _V0_6 and self.next_torques < due:
            due = self.next_torques
        if cfg.heartbeat_period > 0.0 and self.next_heartbeat < due:
            due = self.next_heartbeat
        return due

    def control_update(self) -> None:
        """One cycle of the firmware's controller in VELOCITY_CONTROL with PASSTHROUGH input (``Controller::update``,
        ODrive firmware 0.5.6 controller.cpp), from the axis's velocity estimate (:attr:`vel`: the last
        :meth:`set_feedback`'s exact one, or with an encoder model the PLL's of the last :meth:`encoder_update`):

        - ``vel_setpoint = input_vel`` clamped to +-vel_limit (``enable_vel_limit``);
        - overspeed: ``|vel_estimate| > vel_limit_tolerance * vel_limit`` disarms the axis (0.5 CONTROLLER_FAILED,
          0.6 VELOCITY_LIMIT_VIOLATION);
        - ``torque = torque_ff + vel_gain * v_err + vel_integrator_torque``, ``v_err = vel_setpoint - vel_estimate``,
          clamped to +-torque_limit;
        - then the integrator: clamped torque: ``*= 0.99f`` (:data:`ANTI_WINDUP_DECAY`), else ``+= vel_integrator_gain
          * current_meas_period * v_err``; then clamped to +-vel_integrator_limit.

        The output (:attr:`torque_output`) is what :attr:`torque` applies until the next cycle. Arithmetic is in
        double precision (the firmware's is f32). Does nothing unless armed in VELOCITY_CONTROL."""
        if self.state != _CLOSED_LOOP or self.control_mode != _VELOCITY_CONTROL:
            return
        lim = self.vel_limit
        vel_sp = self.input_vel  # PASSTHROUGH
        if vel_sp > lim:
            vel_sp = lim
        elif vel_sp < -lim:
            vel_sp = -lim
        vel = self.vel
        cfg = self.cfg
        if abs(vel) > cfg.vel_limit_tolerance * lim:
            self._disarm(self.profile.OVERSPEED)
            return
        v_err = vel_sp - vel
        torque = self.input_torque + self.vel_gain * v_err + self.vel_integrator_torque
        tlim = cfg.torque_limit
        limited = False
        if torque > tlim:
            limited = True
            torque = tlim
        if torque < -tlim:
            limited = True
            torque = -tlim
        integ = self.vel_integrator_torque
        if limited:
            integ *= ANTI_WINDUP_DECAY
        else:
            integ += self.vel_integrator_gain * self.period * v_err
        ilim = cfg.vel_integrator_limit
        if integ > ilim:
            integ = ilim
        elif integ < -ilim:
            integ = -ilim
        self.vel_integrator_torque = integ
        self.vel_setpoint = vel_sp
        self.torque_output = torque

    def set_feedback(self, pos_rev: float, vel_rev_s: float) -> None:
        """The motor's true position [rev] and velocity [rev/s], from the plant. Without an encoder model they are
        the axis's estimates at once; with one, the estimates change only in :meth:`encoder_update`."""
        self.motor_pos = pos_rev
        self.motor_vel = vel_rev_s
        if not self.cpr:
            self.pos = pos_rev
            self.vel = vel_rev_s

    @property
    def encoder_pos(self) -> float:
        """The encoder model's measured position [rev]: its count over the CPR (a multiple of 1 / cpr); the true
        position without an encoder model."""
        return self.shadow_count / self.cpr if self.cpr else self.motor_pos

    def init_encoder(self) -> None:
        """Start the encoder model on the motor of the last :meth:`set_feedback`, as if the PLL had been tracking it:
        the count is the position's (``Encoder::set_linear_count``: ``pos_estimate_counts_`` = the count), the
        velocity estimate the true velocity. Nothing without an encoder model."""
        cpr = self.cpr
        if not cpr:
            return
        count = math.floor(self.motor_pos * cpr)
        self.shadow_count = count
        self.pos_estimate_counts = float(count)
        self.vel_estimate_counts = self.motor_vel * cpr
        self.pos = self.pos_estimate_counts / cpr
        self.vel = self.vel_estimate_counts / cpr

    def encoder_update(self) -> None:
        """One cycle of the firmware's encoder on the motor of the last :meth:`set_feedback` (``Encoder::update``,
        ODrive firmware 0.5.6 encoder.cpp, incremental mode), every ``current_meas_period`` = 1 / loop_rate:

        - the count: ``shadow_count = floor(pos * cpr)`` (an incremental encoder's edges; the position quantised);
        - the PLL, in counts: ``pos_estimate += dt * vel_estimate``; ``delta = shadow_count -
          floor(pos_estimate)`` (the discrete phase detector: the estimate through the same encoder model);
          ``pos_estimate += dt * pll_kp * delta``; ``vel_estimate += dt * pll_ki * delta``; then ``|vel_estimate| <
          0.5 * dt * pll_ki`` snaps it to 0 (the firmware's anti-jitter at standstill); ``pll_kp = 2 bandwidth``,
          ``pll_ki = 0.25 pll_kp^2``;
        - the outputs ``pos_estimate`` and ``vel_estimate`` [rev, rev/s] = the counts over cpr (:attr:`pos`,
          :attr:`vel`): what the velocity PI uses and Get_Encoder_Estimates carries.

        The firmware feeds the velocity integrator with the circular pair's phase detector (``count_in_cpr_`` against
        ``pos_cpr_counts_``): the same number as the linear one's here (both pairs advance alike, and no wrap is
        crossed within a cycle). Arithmetic is in double precision (the firmware's is f32, whose ``pos_estimate``
        loses resolution as the count grows). Nothing without an encoder model."""
        cpr = self.cpr
        if not cpr:
            return
        count = math.floor(self.motor_pos * cpr)
        self.shadow_count = count
        dt = self.period
        vel = self.vel_estimate_counts
        pos = self.pos_estimate_counts + dt * vel
        delta = count - math.floor(pos)
        pos += dt * self.pll_kp * delta
        vel += dt * self.pll_ki * delta
        if abs(vel) < self._pll_snap:
            vel = 0.0
        self.pos_estimate_counts = pos
        self.vel_estimate_counts = vel
        self.pos = pos / cpr
        self.vel = vel / cpr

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
            self.emit(self._id_torques, _pack_torques(self.torque_target, self.torque))
        if cfg.heartbeat_period > 0.0 and now >= self.next_heartbeat - 1e-9:
            self.next_heartbeat = _next_due(self.next_heartbeat, cfg.heartbeat_period, now)
            self.send_heartbeat()

    # --- bus side -----------------------------------------------------------------------------------------

    def on_frame(self, can_id: int, data: bytes | bytearray, is_remote: bool = False) -> bool:
        """Handle a frame from the bus; returns whether it was addressed to this axis."""
        if (can_id >> 5) & 0x3F != self.node_id:
            if (can_id >> 5) & 0x3F == BROADCAST_NODE_ID:
                return self._on_broadcast(can_id & 0x1F, data, is_remote)
            return False
        cmd = can_id & 0x1F
        self.frames_in += 1
        self.last_fed = self.now  # every frame to the axis feeds the watchdog
        if cmd == _SET_INPUT_TORQUE:  # the hot path, first (every branch tests a different command)
            if len(data) >= 4:
                (tau,) = _unpack_torque(data)
                if _isfinite(tau):  # a non-finite torque is ignored
                    lim = self.cfg.torque_limit
                    # max(-lim, min(lim, tau)), as comparisons (no builtin calls; the same result)
                    if not tau < lim:
                        tau = lim
                    self.input_torque = tau if tau > -lim else -lim
            return True
        if cmd == _SET_INPUT_VEL:  # velocity mode's hot path: input_vel and the torque feedforward (input_torque)
            if len(data) >= 8:
                vel, ff = _unpack_vel(data)
                if _isfinite(vel):
                    self.input_vel = vel
                if _isfinite(ff):
                    lim = self.cfg.torque_limit
                    self.input_torque = max(-lim, min(lim, ff))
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
            self.set_controller_mode(*SET_CONTROLLER_MODE.unpack_from(data))
        elif cmd == Cmd.SET_VEL_GAINS and len(data) >= 8:
            self.vel_gain, self.vel_integrator_gain = VEL_GAINS.unpack_from(data)
        elif cmd == Cmd.SET_LIMITS and len(data) >= 8:
            self.vel_limit, self.current_limit = SET_LIMITS.unpack_from(data)
        elif cmd == Cmd.GET_BUS_VOLTAGE_CURRENT:
            if request:
                self._send(Cmd.GET_BUS_VOLTAGE_CURRENT, BUS_VOLTAGE_CURRENT.pack(self.bus_voltage, self.bus_current))
        elif cmd == Cmd.CLEAR_ERRORS:
            self.error = self.stuck_error
            self.disarm_reason = self.stuck_error
            self.procedure_result = PROCEDURE_SUCCESS
        elif cmd == Cmd.GET_TORQUES and request:
            if self.profile.version is Version.V0_6:
                self._send(Cmd.GET_TORQUES, GET_TORQUES_06.pack(self.torque_target, self.torque))
            else:
                self._send(Cmd.GET_TORQUES, ADC_VOLTAGE_05.pack(0.0) + bytes(4))
        else:
            self._on_other(cmd, data, request)
        return True

    def _on_other(self, cmd: int, data: bytes | bytearray, request: bool) -> None:
        """The commands no control loop sends (discovery, parameter access, the diagnostic Get_* messages, Reboot):
        after every other branch of :meth:`on_frame`."""
        v06 = self.profile.version is _V0_6
        if cmd == Cmd.GET_IQ:
            if request:
                self._send(Cmd.GET_IQ, GET_IQ.pack(*self.iq()))
        elif cmd == Cmd.RX_SDO:
            if v06:
                if len(data) >= 4:
                    self._on_sdo(data)
            elif request:  # 0.5: Get_Encoder_Error (no encoder error is emulated)
                self._send(Cmd.RX_SDO, bytes(8))
        elif cmd == Cmd.TX_SDO:
            if not v06 and request:  # 0.5: Get_Sensorless_Error (no sensorless estimator is emulated)
                self._send(Cmd.TX_SDO, bytes(8))
        elif cmd == Cmd.ADDRESS:
            if not v06:  # 0.5: Set_Axis_Node_ID
                if len(data) >= 4:
                    self.set_node_id(SET_AXIS_NODE_ID_05.unpack_from(data)[0])
            else:
                self._on_address(data, request)
        elif cmd == Cmd.GET_TEMPERATURE:
            if v06 and request:  # 0.5: Get_Sensorless_Estimates, not emulated
                self._send(Cmd.GET_TEMPERATURE, GET_TEMPERATURE_06.pack(*self.temperatures()))
        elif cmd == Cmd.GET_POWERS:
            if v06 and request:  # 0.5: Get_Controller_Error, not emulated
                self._send(Cmd.GET_POWERS, GET_POWERS_06.pack(*self.powers()))
        elif cmd == Cmd.REBOOT:
            action = data[0] if v06 and len(data) >= 1 else REBOOT_ACTION_REBOOT
            self._reboot(action)

    def _on_broadcast(self, cmd: int, data: bytes | bytearray, is_remote: bool) -> bool:
        """0.6: a frame to the broadcast node id 0x3F (every ODrive takes it): Address (discovery and addressing),
        Reboot, Clear_Errors (ODrive's can_enumerate.py sends these three to 0x3F)."""
        if self.profile.version is not _V0_6:
            return False
        if cmd == Cmd.ADDRESS:
            self._on_address(data, is_remote or len(data) == 0)
        elif cmd == Cmd.REBOOT:
            self._reboot(data[0] if len(data) >= 1 else REBOOT_ACTION_REBOOT)
        elif cmd == Cmd.CLEAR_ERRORS:
            self.error = self.stuck_error
            self.disarm_reason = self.stuck_error
            self.procedure_result = PROCEDURE_SUCCESS
        else:
            return False
        return True

    def _on_address(self, data: bytes | bytearray, request: bool) -> None:
        """0.6 Address: a request (RTR or empty) is answered with this ODrive's node id and serial number; a data
        frame (node id + serial number) gives the ODrive with that serial number that node id, and an ODrive that
        has the node id already vacates it (unaddressed, 0x3F), as ODrive's can_enumerate.py describes."""
        if request:
            self._send(Cmd.ADDRESS, encode_address(self.node_id, self.serial_number))
            return
        try:
            node_id, serial = decode_address(data)
        except ValueError:
            return
        if serial == self.serial_number:
            self.set_node_id(node_id)
        elif node_id == self.node_id and node_id != BROADCAST_NODE_ID:
            self.set_node_id(BROADCAST_NODE_ID)

    def _on_sdo(self, data: bytes | bytearray) -> None:
        """0.6 RxSdo: read or write one endpoint of :mod:`firmware_model.endpoints`. A read is answered with TxSdo
        (the value at byte 4, 4 bytes); a write is applied and, from firmware 0.6.11 on, confirmed with TxSdo
        carrying the new value (the vendor example: "On firmware 0.6.11 or newer, the ODrive sends a confirmation
        for write requests"). An unknown endpoint, a bad opcode or a short value gets no answer."""
        opcode, endpoint_id, raw = decode_sdo(data)
        ep = endpoints.ENDPOINTS.get(endpoint_id)
        if ep is None:
            return
        if opcode == SDO_WRITE:
            if not ep.writable:
                return
            try:
                value = ep.unpack(raw)
            except (ValueError, struct.error):
                return
            if isinstance(value, float) and not math.isfinite(value):
                return
            endpoints.WRITE[ep.path](self, value)
            if self.cfg.firmware < (0, 6, 11):
                return
        elif opcode != SDO_READ:
            return
        value = endpoints.READ[ep.path](self)
        self._send(Cmd.TX_SDO, encode_sdo(0, endpoint_id, ep.pack(value)))

    def _reboot(self, action: int) -> None:
        """Reboot (0x16): 0 reboots, 1 saves the live configuration (save_configuration(), which reboots on 0.6),
        then the drive powers up from the saved configuration at the same instant; 2 (erase) is not emulated."""
        if action == REBOOT_ACTION_SAVE:
            wd, on = self.watchdog_setting, self.watchdog_enabled
            self.saved = replace(self.cfg, watchdog_timeout=wd, enable_watchdog=on)
            self.saved.control_mode = self.control_mode
            self.saved.input_mode = self.input_mode
        elif action != REBOOT_ACTION_REBOOT:
            return
        now, frames, silent, stuck = self.now, self.frames_in, self.silent, self.stuck_error
        self.reset()
        self.now = self.last_fed = self.next_heartbeat = self.next_encoder = self.next_torques = now
        self.frames_in, self.silent, self.stuck_error = frames, silent, stuck
        self.error = self.disarm_reason = stuck

    def set_controller_mode(self, control_mode: int | None, input_mode: int | None) -> None:
        """Set_Controller_Mode (and the controller.config endpoints)."""
        self.control_mode, self.input_mode = control_mode, input_mode
        if self.control_mode != _VELOCITY_CONTROL:
            self.vel_integrator_torque = 0.0  # the firmware resets it every cycle below velocity control

    def set_input_torque(self, tau: float) -> None:
        """controller.input_torque (parameter access), clamped as Set_Input_Torque is."""
        lim = self.cfg.torque_limit
        self.input_torque = max(-lim, min(lim, tau))

    def request_state(self, requested: int) -> None:
        """axis0.requested_state (parameter access): as Set_Axis_State."""
        self._request_state(requested)

    def inject_error(self, bits: int) -> None:
        """Fault injection: the axis detects a fault (``bits``, e.g. motor over-temperature) and disarms to IDLE,
        as the firmware does; the bits stay set, and Clear_Errors cannot clear them."""
        self.stuck_error |= bits
        self._disarm(bits)

    def send_heartbeat(self) -> None:
        """Send one Heartbeat now (0.6: none while unaddressed, node id 0x3F, as since firmware 0.6.9)."""
        if self.node_id == BROADCAST_NODE_ID and self.profile.version is _V0_6:
            return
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
            if self.state != AxisState.CLOSED_LOOP_CONTROL:
                self._reset_controller()  # Motor::arm resets the controller's setpoints and integrator
            self.state = AxisState.CLOSED_LOOP_CONTROL
            self.procedure_result = PROCEDURE_SUCCESS
            self.last_fed = self.now  # entering closed loop feeds the watchdog
            return
        # Calibration and every other state are not emulated, and closed loop with errors is refused.
        self.error |= self.profile.INVALID_STATE
        self.procedure_result = PROCEDURE_INVALID_STATE
        self.state = AxisState.IDLE

    def _reset_controller(self) -> None:
        """``Controller::reset`` (called when the motor arms): setpoints and integrator zero; the inputs stay."""
        self.vel_setpoint = 0.0  # [rev/s] the clamped setpoint of the last cycle
        self.vel_integrator_torque = 0.0  # [N m]
        self.torque_output = 0.0  # [N m] the velocity PI's output of the last cycle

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
