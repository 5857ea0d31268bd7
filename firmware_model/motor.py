"""The emulated drive's motor and current loop: what happens between the firmware's torque setpoint and the torque
on the rotor, after ODrive's firmware (fw-v0.5.6, ``Firmware/MotorControl``).

One :meth:`MotorModel.cycle` is one control cycle of the drive (``current_meas_period`` = 1 / 8 kHz on ODrive 3.x):

1. **Torque-mode velocity limit** (``controller.cpp``, ``limitVel`` in ``Controller::update``; on by default,
   ``enable_torque_mode_vel_limit``): in TORQUE_CONTROL the setpoint is clamped to
   ``[(-vel_limit - vel_estimate) vel_gain, (vel_limit - vel_estimate) vel_gain]``.
2. **Torque limit** (``Controller::update``: ``Tlim = min(torque_lim, max_available_torque)``) and the **current
   limit** (``Motor::effective_current_lim``, ``Motor::max_available_torque`` = ``current_lim * torque_constant``;
   ``FieldOrientedController::update``: ``iq = torque / torque_constant`` clamped to ``+-current_lim``).
   The drive converts with its *configured* torque constant; the motor answers with its *true* one (a stated
   error: ``8.27 / Kv`` is an approximation, ODrive's docs say so).
3. **The current loop** (``Motor::update_current_controller_gains``: ``p_gain = current_control_bandwidth * L``,
   ``i_gain = p_gain * R / L``: a PI that cancels the winding's pole, so the closed loop is first order at
   ``current_control_bandwidth``): Iq follows its setpoint through a first-order lag at that bandwidth, discretised
   exactly over the cycle (``1 - exp(-bandwidth * dt)``).
4. **The bus voltage** (``foc.cpp``, ``FieldOrientedController::get_alpha_beta_output``: ``mod_to_V = 2/3 vbus``,
   the modulation magnitude clamped to ``0.80 * sqrt(3)/2``): the phase voltage available is
   ``V_max = 0.80 * sqrt(3)/2 * 2/3 * vbus``. The winding needs ``vq = R iq + bemf``, ``vd = -omega_e L iq`` (Id = 0),
   with the back-EMF ``bemf = 2/3 * torque_constant * omega_mech`` (the firmware's own bEMF feed-forward term,
   ``motor.cpp``: ``vq += phase_vel * 2/3 * torque_constant / pole_pairs``). Iq is clamped to the currents that
   ``vd^2 + vq^2 <= V_max^2`` allows, so the torque available falls with speed and vanishes near the no-load speed.
5. **Cogging** (a property of the motor, not the firmware): ``-cogging_torque * sin(cogging_periods * theta_m)``
   on the rotor, whatever the current.

The rotor torque is ``torque_constant_true * iq + cogging``. Arithmetic is double precision (the firmware's is f32).
Not modelled: the d axis (Id = 0 throughout; no field weakening), current-sense noise, dead time, thermal limits,
the DC bus's own dynamics (the battery is stiff) and the current-limit margin's trip (``current_lim_margin``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

#: The space-vector modulator's usable voltage, as a fraction of vbus: 0.80 * sqrt(3)/2 (foc.cpp) times mod_to_V
#: = 2/3 vbus (foc.cpp).
MODULATION_LIMIT = 0.80 * math.sqrt(3.0) / 2.0 * (2.0 / 3.0)

_TWO_PI = 2.0 * math.pi


@dataclass(frozen=True)
class MotorConfig:
    """One axis's motor and power stage; each field as odrivetool names it where the firmware has it."""

    torque_constant: float  # [N m/A] motor.config.torque_constant: what the drive converts with
    torque_constant_true: float  # [N m/A] the motor's real one (the drive's error: true / configured - 1)
    current_lim: float  # [A] motor.config.current_lim
    phase_resistance: float  # [ohm] motor.config.phase_resistance (calibrated)
    phase_inductance: float  # [H] motor.config.phase_inductance (calibrated)
    pole_pairs: int  # motor.config.pole_pairs
    current_control_bandwidth: float  # [rad/s] motor.config.current_control_bandwidth
    vbus_voltage: float  # [V] the DC bus (a stiff supply)
    torque_lim: float = math.inf  # [N m] motor.config.torque_lim (firmware default: none)
    enable_torque_mode_vel_limit: bool = True  # controller.config.enable_torque_mode_vel_limit (firmware default)
    cogging_torque: float = 0.0  # [N m] amplitude of the cogging torque on the rotor
    cogging_periods: int = 0  # cogging cycles per mechanical revolution (lcm of slots and poles)

    def validate(self) -> None:
        """Refuse a configuration the firmware would refuse or that has no physical meaning (ValueError)."""
        for name in ("torque_constant", "torque_constant_true", "current_lim", "phase_resistance", "vbus_voltage"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"motor {name} must be finite and > 0, got {value!r}")
        if not (self.phase_inductance >= 0.0 and self.current_control_bandwidth > 0.0 and self.pole_pairs >= 1):
            raise ValueError("motor phase_inductance >= 0, current_control_bandwidth > 0 and pole_pairs >= 1")
        if not (self.cogging_torque >= 0.0 and self.cogging_periods >= 0):
            raise ValueError("motor cogging_torque and cogging_periods must be >= 0")

    @property
    def v_max(self) -> float:
        """The phase voltage the modulator can apply [V]."""
        return MODULATION_LIMIT * self.vbus_voltage

    def max_torque_at(self, vel_rev_s: float) -> float:
        """The largest true rotor torque [N m] the drive can make at a steady motor speed [turns/s] in its driving
        direction (the current limit, then the voltage left over the back-EMF), cogging aside."""
        iq_hi, _ = _iq_bounds(self, _TWO_PI * abs(vel_rev_s))
        iq = min(self.current_lim, self.torque_lim / self.torque_constant, iq_hi)
        return max(0.0, iq) * self.torque_constant_true

    @property
    def no_load_speed(self) -> float:
        """The speed [turns/s] where the back-EMF alone takes the whole voltage (no torque left)."""
        return self.v_max / ((2.0 / 3.0) * self.torque_constant_true) / _TWO_PI


def _iq_bounds(cfg: MotorConfig, omega: float) -> tuple[float, float]:
    """The q-axis currents [A] the voltage allows at mechanical speed ``omega`` [rad/s]: the roots of
    ``(R iq + e)^2 + (omega_e L iq)^2 = V_max^2``, ``e = 2/3 Kt_true omega``; (0, 0) when even iq = 0 is out of reach
    (the back-EMF exceeds the bus: the drive cannot hold the current at zero either; it is taken as zero)."""
    r = cfg.phase_resistance
    e = (2.0 / 3.0) * cfg.torque_constant_true * omega
    wl = omega * cfg.pole_pairs * cfg.phase_inductance
    a = r * r + wl * wl
    v = cfg.v_max
    disc = r * r * e * e - a * (e * e - v * v)
    if disc <= 0.0:
        return 0.0, 0.0
    root = math.sqrt(disc)
    return (-r * e + root) / a, (-r * e - root) / a


class MotorModel:
    """One axis's motor state: Iq and the rotor torque, advanced one drive cycle at a time (:meth:`cycle`)."""

    __slots__ = (
        "alpha",
        "cfg",
        "cog",
        "cog_n",
        "current_lim",
        "iq_measured",
        "iq_setpoint",
        "ke",
        "kt",
        "kt_true",
        "l_pp",
        "r",
        "r2",
        "torque_lim",
        "v2",
        "vel_limit_on",
        "vel_limited",
        "voltage_limited",
    )

    def __init__(self, cfg: MotorConfig, dt: float) -> None:
        cfg.validate()
        self.cfg = cfg
        self.alpha = 1.0 - math.exp(-cfg.current_control_bandwidth * dt)  # the lag's exact step over one cycle
        self.kt = cfg.torque_constant
        self.kt_true = cfg.torque_constant_true
        self.r = cfg.phase_resistance
        self.l_pp = cfg.phase_inductance * cfg.pole_pairs  # omega_e L = omega_mech * pole_pairs * L
        self.v2 = cfg.v_max * cfg.v_max
        self.cog = cfg.cogging_torque
        self.cog_n = float(cfg.cogging_periods) * _TWO_PI  # per motor turn
        # The same numbers as cfg's and the products cycle() forms, once (ODriveAxis.drive_cycle reads these).
        self.ke = 0.6666666666666666 * self.kt_true  # back-EMF per rad/s: (2/3 kt_true) omega, as cycle() groups it
        self.r2 = self.r * self.r
        self.current_lim = cfg.current_lim
        self.torque_lim = cfg.torque_lim
        self.vel_limit_on = cfg.enable_torque_mode_vel_limit
        self.reset()

    def reset(self) -> None:
        """Power-on: no current."""
        self.iq_setpoint = 0.0  # [A] after the current limit (Get_Iq's Iq_Setpoint)
        self.iq_measured = 0.0  # [A] what flows (Get_Iq's Iq_Measured)
        self.voltage_limited = 0.0  # cycles in which the bus voltage bound the current (a float counter)
        self.vel_limited = 0.0  # cycles in which the torque-mode velocity limit bound the setpoint

    def cycle(self, torque: float, armed: bool, vel_rev_s: float, pos_rev: float) -> float:
        """One drive cycle: the firmware's torque setpoint ``torque`` [N m] (after its own torque limit) to Iq, with
        the current limit, the current loop's lag and the voltage bound at the motor's true speed ``vel_rev_s``
        [turns/s]; returns the rotor torque [N m] (cogging at the true position ``pos_rev`` included). Disarmed: the
        bridge is off, no current (only cogging acts)."""
        if armed:
            lim = self.cfg.current_lim
            sp = torque / self.kt
            if sp > lim:
                sp = lim
            elif sp < -lim:
                sp = -lim
            iq = self.iq_measured + self.alpha * (sp - self.iq_measured)
            # The voltage bound: (R iq + e)^2 + (omega_e L iq)^2 <= V_max^2 (see _iq_bounds), inlined.
            omega = _TWO_PI * vel_rev_s
            r = self.r
            e = 0.6666666666666666 * self.kt_true * omega
            wl = omega * self.l_pp
            a = r * r + wl * wl
            disc = r * r * e * e - a * (e * e - self.v2)
            if disc > 0.0:
                root = math.sqrt(disc)
                hi = (root - r * e) / a
                lo = (-root - r * e) / a
            else:
                hi = lo = 0.0
            if iq > hi:
                iq = hi
                self.voltage_limited += 1.0
            elif iq < lo:
                iq = lo
                self.voltage_limited += 1.0
            self.iq_setpoint = sp
            self.iq_measured = iq
        else:
            self.iq_setpoint = 0.0
            self.iq_measured = iq = 0.0
        tau = self.kt_true * iq
        if self.cog != 0.0:
            tau -= self.cog * math.sin(self.cog_n * pos_rev)
        return tau

    def limit_torque_mode_vel(self, torque: float, vel_limit: float, vel_estimate: float, vel_gain: float) -> float:
        """``limitVel`` of controller.cpp (torque mode with ``enable_torque_mode_vel_limit``): the setpoint clamped
        to ``[(-vel_limit - vel_estimate) vel_gain, (vel_limit - vel_estimate) vel_gain]``; then ``torque_lim``."""
        if self.cfg.enable_torque_mode_vel_limit and vel_limit < math.inf:
            t_max = (vel_limit - vel_estimate) * vel_gain
            t_min = (-vel_limit - vel_estimate) * vel_gain
            if torque > t_max:
                torque = t_max
                self.vel_limited += 1.0
            elif torque < t_min:
                torque = t_min
                self.vel_limited += 1.0
        tlim = self.cfg.torque_lim
        if torque > tlim:
            return tlim
        if torque < -tlim:
            return -tlim
        return torque

    @property
    def copper_loss(self) -> float:
        """The winding's loss [W]: ``3/2 R iq^2`` (amplitude-invariant dq, Id = 0); the electrical power is the
        mechanical power plus it (``3/2 vq iq`` with ``vq = R iq + bemf``)."""
        return 1.5 * self.r * self.iq_measured * self.iq_measured

    def mechanical_power(self, vel_rev_s: float) -> float:
        """Torque times speed [W] of the current's torque."""
        return self.kt_true * self.iq_measured * _TWO_PI * vel_rev_s
