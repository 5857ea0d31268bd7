"""The robot plant with realism (issue 24): friction, rolling resistance, a caster, traction with slip, wheel spin
inertia and gearbox backlash, each on its own switch of :class:`PlantRealism` and exactly off by default.

The ideal plant (:class:`hil.plant.DiffDrivePlant`, RK4 on the reduced rolling-constraint model) stays as it is;
:class:`RealPlant` is a separate model with the same interface where it makes sense, written for stiff
stick/slip at the drive's 8 kHz cycle (dt = 125 us) and at 1 ms.

Bodies and velocities (all at wheel scale, rad or rad/s, angles of the motor side too):

    body:   v [m/s] (P0, the axle midpoint, along the heading), omega [rad/s]; rigid-body m, I, m_c d = theta
    wheel:  s_i [rad/s] spin of wheel i (i = R, L), inertia J_wh = J_w - J_motor (J_w if backlash = 0)
    motor:  u_i [rad/s] motor side reflected to the wheel (rotor * G^2), inertia J_motor, only if backlash > 0
    gap:    delta_i = theta_motor_i - theta_wheel_i in [-beta/2, beta/2]    (beta = backlash [rad at the wheel])

Equations of motion (F_i the ground's longitudinal force on wheel i, forward positive; Q_i the gear's torque
from the motor side onto the wheel):

    m v_dot     = F_R + F_L - m_c d omega^2 + F_rr,v + F_c,v                     (C_bar as printed in (9), D1)
    I omega_dot = b (F_R - F_L) + m_c d omega v + T_rr,omega + T_c,omega - T_scrub
    J_wh s_i_dot = Q_i - r F_i - T_C tanh(s_i / w_C) - c s_i                      (axle friction on the wheel)
    J_motor u_i_dot = tau_i - Q_i                                                 (backlash > 0)
    Q_i = tau_i and u_i = s_i (J_wh -> J_w)                                       (backlash = 0)

    slip velocity    sigma_i = v +- b omega - r s_i   [m/s] (the contact point's speed over the ground)
    traction         |F_i| <= mu N_i; |F_i| < mu N_i => sigma_i = 0 (stick); sigma_i != 0 => F_i = -mu N_i sgn sigma_i
    rolling resist.  F_rr,i = -C_rr N_i tanh((v +- b omega) / w_v) at the wheel (hub ground speed)
    caster           F_c = -C_rr,c N_c (v, x_c omega) / sqrt(v^2 + (x_c omega)^2 + w_v^2) at (x_c, 0) in the body
                     frame, the caster aligned with its velocity (no swivel dynamics): F_c,v = F_c,x,
                     T_c,omega = x_c F_c,y (the lateral part is carried by the wheels' lateral constraint)
    scrub            T_scrub = T_s tanh(omega / w_omega)
    normal loads     static: N_c = zeta m g, N_R = N_L = (1 - zeta) m g / 2, zeta = x_cm / x_c, x_cm = m_c d / m
                     (the wheels sit on the axle, so the whole robot's centre of mass is m_c d / m ahead of it),
                     or zeta given; g = 9.81 m/s^2; no load transfer (no centre-of-mass height)
    gear gap         |delta_i| < beta/2 => Q_i = 0; delta_i = +beta/2 => Q_i >= 0; delta_i = -beta/2 => Q_i <= 0

Time stepping (per step of h = dt / substeps, torques held; velocity level, every impulse solved implicitly):

1. The Coriolis pair of (8)-(9) as the exact-energy Cayley rotation of (sqrt(m) v, sqrt(I) omega) by
   kappa h, kappa = m_c d omega / sqrt(m I): it conserves m v^2 + I omega^2 exactly (C_bar is skew).
2. Every smoothed term (tanh friction, rolling resistance, caster, scrub) is linearly implicit: the force at the
   current velocity plus its slope times the velocity change; the slope k >= 0 enters as added inertia
   (m~ = m + h k, I~ = I + h k_omega, J~ = J + h (c + T_C sech^2(s / w_C) / w_C)), diagonal only (the small
   off-diagonal slopes are dropped), so the stiff narrow-width friction cannot ring. Free velocities
   v*, omega*, s*_i follow, without the contact impulses.
3. Contact impulses P_i = F_i h: sigma+ = sigma* + A P with
       A = [[1/m~ + b^2/I~ + r^2/J~_R, 1/m~ - b^2/I~], [1/m~ - b^2/I~, 1/m~ + b^2/I~ + r^2/J~_L]]
   (symmetric positive definite). Stick: P = -A^-1 sigma*. With a slip model, the box QP
   min 1/2 P^T A P + sigma*^T P, |P_i| <= mu N_i h, whose KKT conditions are Coulomb's law above, solved by
   enumeration: both stick, else one contact at +-bound with the other optimal (clamped) given it, checked
   against the bound contact's slip sign (unique solution: A is positive definite).
4. Backlash: each gear is free (Q = 0: wheel J~_wh, motor u+ = u + h tau / J_motor) or engaged at +-beta/2:
   motor and wheel one body J_motor + J~_wh with u+ = s+ (a perfectly inelastic impact in the step the free
   motion would pass the stop; delta is then set on the stop, the motor angle taking up the remainder, at most
   h |u - s|). The mode is found by trial in the same solve: start
   with the last step's, then free -> engaged if the motor would pass a stop, engaged -> free if the gear
   torque Q = h tau - J_motor (u+ - u) would pull (wrong sign); so a torque reversal first crosses the gap
   with no torque at the wheel (the motor side moves by beta, the wheel does not).
5. Positions with the mean velocities (trapezoid, heading at the midpoint): pose of Pa as (12), wheel and
   motor angles.

The ideal configuration (everything off, J_w = 0) is the rigid-wheel branch: wheels kinematic,
s_i = (v +- b omega) / r, F_i = tau_i / r, so the step is symplectic Euler of (8)-(9) with the Coriolis
rotation, and the trajectory matches DiffDrivePlant's RK4 to O(h^2) per unit time
(tests/test_plant_real.py). With J_w > 0 and no slip the reduced model's parameters are
effective_theta: m_eff = m + 2 J_w / r^2, I_eff = I + 2 J_w b^2 / r^2, m_c d unchanged (see
:func:`effective_theta`).

Neglected: lateral slip (the wheels' lateral constraint holds), load transfer, tyre compliance (slip velocity is
a velocity jump, no relaxation length), motor electrical dynamics and friction on the motor side, caster swivel
dynamics, gyroscopic wheel torques (carried by the normal forces), compliance of the gearbox (rigid when engaged).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Any

GRAVITY = 9.81  # [m/s^2]


@dataclass(frozen=True)
class PlantRealism:
    """The plant's realism effects, SI units; every default is off, so ``PlantRealism()`` is the ideal plant.

    Per wheel (both wheels the same): ``coulomb_torque`` T_C [N m] at the axle, smoothed as
    T_C tanh(s / ``coulomb_width``) with s the wheel's spin speed and the width [rad/s]; ``viscous`` c [N m s/rad];
    ``rolling_resistance`` C_rr [-]: a force C_rr N_i at the wheel opposing the hub's ground speed, smoothed as
    tanh(speed / ``speed_width``) [m/s]. ``mu`` [-]: traction limit mu N_i per wheel, with slip; 0 or inf: no slip
    model (rolling without slip). ``J_w`` [kg m^2]: the wheel's spin inertia including the motor rotor reflected
    through the gearbox (J_rotor G^2). ``backlash`` [rad at the wheel]: the gearbox's total free play, 0 = none;
    with backlash > 0 ``J_motor`` [kg m^2] (J_rotor G^2, a part of J_w) is the motor side, separated from the wheel
    by the gap (0 < J_motor < J_w), and is unused otherwise.

    Caster: ``caster_x`` [m] its contact's position ahead of the axle (negative: behind; 0: no caster geometry);
    ``caster_share`` the fraction of the weight m g it carries, or None: from statics, x_cm / caster_x with the
    centre of mass x_cm = m_c d / m ahead of the axle (0 if caster_x = 0); ``caster_rolling_resistance``
    C_rr,c [-], a force opposing the caster's ground velocity, smoothed with ``speed_width``; ``scrub_torque``
    T_s [N m] about the vertical axis against turning, smoothed as tanh(omega / ``scrub_width``) [rad/s].
    """

    coulomb_torque: float = 0.0  # T_C [N m] per wheel at the axle
    coulomb_width: float = 0.02  # w_C [rad/s]
    viscous: float = 0.0  # c [N m s/rad] per wheel at the axle
    rolling_resistance: float = 0.0  # C_rr [-] per wheel
    speed_width: float = 1e-3  # w_v [m/s], rolling resistance and caster
    caster_x: float = 0.0  # x_c [m], ahead of the axle
    caster_share: float | None = None  # zeta [-] of m g; None: from statics
    caster_rolling_resistance: float = 0.0  # C_rr,c [-]
    scrub_torque: float = 0.0  # T_s [N m]
    scrub_width: float = 0.02  # w_omega [rad/s]
    mu: float = 0.0  # [-]; 0 or inf: no slip model
    J_w: float = 0.0  # [kg m^2] per wheel, rotor reflected included
    J_motor: float = 0.0  # [kg m^2] motor side of J_w (used with backlash > 0)
    backlash: float = 0.0  # beta [rad at the wheel], total play

    def __post_init__(self) -> None:
        for name in (
            "coulomb_torque",
            "viscous",
            "rolling_resistance",
            "caster_rolling_resistance",
            "scrub_torque",
            "mu",
            "J_w",
            "J_motor",
            "backlash",
        ):
            value = getattr(self, name)
            if not value >= 0.0:  # NaN fails too
                raise ValueError(f"{name} must be >= 0, got {value}")
        for name in ("coulomb_width", "speed_width", "scrub_width"):
            value = getattr(self, name)
            if not (value > 0.0 and math.isfinite(value)):
                raise ValueError(f"{name} must be finite and > 0, got {value}")
        if not math.isfinite(self.caster_x):
            raise ValueError(f"caster_x must be finite, got {self.caster_x}")
        if self.caster_share is not None and not 0.0 <= self.caster_share < 1.0:
            raise ValueError(f"caster_share must be in [0, 1), got {self.caster_share}")
        if self.slip_model and self.J_w <= 0.0:
            raise ValueError("a slip model (0 < mu < inf) needs wheel inertia J_w > 0")
        if self.backlash > 0.0 and not 0.0 < self.J_motor < self.J_w:
            raise ValueError(f"backlash needs 0 < J_motor < J_w, got J_motor={self.J_motor}, J_w={self.J_w}")
        if not (math.isfinite(self.J_w) and math.isfinite(self.backlash)):
            raise ValueError("J_w and backlash must be finite")

    @property
    def slip_model(self) -> bool:
        """True if traction is limited (0 < mu < inf)."""
        return 0.0 < self.mu < math.inf

    def caster_load_share(self, theta: tuple[float, float, float]) -> float:
        """zeta, the caster's share of m g for theta = [m, I, m_c d]."""
        if self.caster_share is not None:
            return self.caster_share
        if self.caster_x == 0.0:
            return 0.0
        zeta = theta[2] / theta[0] / self.caster_x
        if not 0.0 <= zeta < 1.0:
            raise ValueError(
                f"centre of mass {theta[2] / theta[0]:.4g} m ahead of the axle with the caster at "
                f"{self.caster_x:.4g} m: caster share {zeta:.4g} not in [0, 1) (the robot would tip)"
            )
        return zeta


def effective_theta(
    theta: tuple[float, float, float], r: float, b: float, realism: PlantRealism
) -> tuple[float, float, float]:
    """The reduced model's theta = [m_eff, I_eff, m_c d] of this plant while the wheels roll without slip.

    With s_R,L = (v +- b omega) / r the wheels' spin energy is J_w (s_R^2 + s_L^2) / 2 = J_w (v^2 + b^2 omega^2) / r^2
    (the cross terms cancel), so m_eff = m + 2 J_w / r^2 and I_eff = I + 2 J_w b^2 / r^2; the spin adds nothing to
    the Coriolis pair (its angular momentum is along the axle: the gyroscopic torque is about the heading axis,
    carried by the normal loads), so m_c d is unchanged. With backlash, J_w is the whole (motor + wheel) inertia
    that moves together once the gap is closed.
    """
    m, inertia, mcd = theta
    jw = realism.J_w
    return (m + 2.0 * jw / (r * r), inertia + 2.0 * jw * b * b / (r * r), mcd)


class RealPlant:
    """Differential-drive robot with realism; the DiffDrivePlant interface where it makes sense.

    ``theta`` = [m, I, m_c d] of the rigid body (the paper's, wheel masses included, wheel spin excluded);
    see :func:`effective_theta` for the reduced model's. Truth: ``x``, ``y`` (Pa), ``phi``, ``v``, ``omega``.
    Encoders (motor side, wheel scale): ``theta_right``, ``theta_left`` [rad], ``w_right``, ``w_left`` [rad/s].
    The wheels themselves: ``wheel_angle_right/left`` [rad], ``wheel_speed_right/left`` [rad/s]; slip:
    ``slip_speed_right/left`` [m/s] (v +- b omega - r s), ``slipping_right/left`` (at the traction limit in the
    last step); logs: ``force_right/left`` [N] the ground's longitudinal force on each wheel, ``gear_torque_right
    /left`` [N m] the torque the gearbox passes to the wheel, ``normal_right/left/caster`` [N] the normal loads.
    """

    def __init__(
        self,
        theta: tuple[float, float, float],
        r: float,
        b: float,
        a: float,
        realism: PlantRealism | None = None,
    ) -> None:
        if not (r > 0.0 and b > 0.0):
            raise ValueError(f"wheel radius and half track must be > 0, got r={r}, b={b}")
        self.realism = PlantRealism() if realism is None else realism
        self.r = r
        self.b = b
        self.a = a
        self._realism0 = self.realism  # as built: set_friction_factor scales from it
        self.friction_factor = 1.0
        self.set_theta(theta)
        self.reset(0.0, 0.0, 0.0)

    def set_friction_factor(self, factor: float) -> None:
        """Multiply the plant's friction as built by ``factor`` (a floor change; 1: as built): the axle's Coulomb
        torque T_C and viscous c, the wheels' and the caster's rolling resistance C_rr and C_rr,c, and the scrub
        torque T_s. The smoothing widths, the traction limit mu and the inertias are unchanged."""
        if not (factor > 0.0 and math.isfinite(factor)):
            raise ValueError(f"friction factor must be finite and > 0, got {factor}")
        re0 = self._realism0
        self.realism = replace(
            re0,
            coulomb_torque=factor * re0.coulomb_torque,
            viscous=factor * re0.viscous,
            rolling_resistance=factor * re0.rolling_resistance,
            caster_rolling_resistance=factor * re0.caster_rolling_resistance,
            scrub_torque=factor * re0.scrub_torque,
        )
        self.friction_factor = factor
        self._kh = math.nan  # the step's constants are computed again

    def set_theta(self, theta: tuple[float, float, float]) -> None:
        """Change the true rigid-body parameters (a payload step); the normal loads follow."""
        m, inertia, mcd = theta
        if not (m > 0.0 and inertia > 0.0):
            raise ValueError(f"plant mass and inertia must be > 0, got m={m}, I={inertia}")
        re = self.realism
        zeta = re.caster_load_share((m, inertia, mcd))
        self.theta = (m, inertia, mcd)
        self.m = m
        self.inertia = inertia
        self.mcd = mcd
        weight = m * GRAVITY
        self.normal_caster = zeta * weight
        self.normal_right = self.normal_left = 0.5 * (weight - self.normal_caster)
        self._kh = math.nan  # the step's constants are computed again
        self._k: tuple[Any, ...] = ()

    def reset(self, x: float, y: float, phi: float, v: float = 0.0, omega: float = 0.0) -> None:
        """Place Pa at (x, y) [m] with heading phi [rad] and body velocities (v, omega), the wheels rolling without
        slip, angles zero, the gears' gaps centred."""
        self.x = x
        self.y = y
        self.phi = phi
        self.v = v
        self.omega = omega
        s_r = (v + self.b * omega) / self.r
        s_l = (v - self.b * omega) / self.r
        self.wheel_angle_right = 0.0
        self.wheel_angle_left = 0.0
        self.wheel_speed_right = s_r
        self.wheel_speed_left = s_l
        self.theta_right = 0.0
        self.theta_left = 0.0
        self.w_right = s_r
        self.w_left = s_l
        self.gap_right = 0.0  # delta = motor angle - wheel angle [rad]
        self.gap_left = 0.0
        self.mode_right = 0  # gear: 0 free, +1 / -1 engaged at +-backlash/2 (no backlash: always engaged)
        self.mode_left = 0
        self.slip_speed_right = 0.0
        self.slip_speed_left = 0.0
        self.slipping_right = False
        self.slipping_left = False
        self.force_right = 0.0
        self.force_left = 0.0
        self.gear_torque_right = 0.0
        self.gear_torque_left = 0.0

    def kinetic_energy(self) -> float:
        """Body translation and rotation plus the wheels' and motor sides' spin [J]."""
        re = self.realism
        e = 0.5 * (self.m * self.v * self.v + self.inertia * self.omega * self.omega)
        if re.J_w > 0.0:
            jm = re.J_motor if re.backlash > 0.0 else 0.0
            jwh = re.J_w - jm
            e += 0.5 * jwh * (self.wheel_speed_right**2 + self.wheel_speed_left**2)
            e += 0.5 * jm * (self.w_right**2 + self.w_left**2)
        return e

    def _prepare(self, h: float) -> None:
        """The step's constants for a step of h [s] (kept until h, theta or the loads change)."""
        re = self.realism
        m = self.m
        inertia = self.inertia
        mcd = self.mcd
        jm = re.J_motor if re.backlash > 0.0 else 0.0
        self._kh = h
        self._k = (
            m,
            inertia,
            mcd,
            self.r,
            self.b,
            self.a,
            self.b * self.b,
            self.r * self.r,
            mcd * h / m,  # Coriolis: cv, cw, ca (see step)
            mcd * h / inertia,
            0.25 * mcd * mcd * h * h / (m * inertia),
            re.coulomb_torque,
            1.0 / re.coulomb_width,
            re.viscous,
            re.coulomb_torque > 0.0 or re.viscous > 0.0,
            re.rolling_resistance * self.normal_right,  # both wheels carry the same load
            1.0 / re.speed_width,
            re.speed_width * re.speed_width,
            re.caster_x,
            re.caster_rolling_resistance * self.normal_caster,
            re.scrub_torque,
            1.0 / re.scrub_width,
            re.rolling_resistance > 0.0 or re.caster_rolling_resistance > 0.0 or re.scrub_torque > 0.0,
            re.J_w,
            re.slip_model,
            re.mu * self.normal_right * h,
            re.mu * self.normal_left * h,
            0.5 * re.backlash,
            re.backlash > 0.0,
            jm,
            re.J_w - jm,
        )

    def step(self, tau_right: float, tau_left: float, dt: float, substeps: int = 1) -> None:
        """Advance by dt [s] with the wheel-side gearbox torques [N m] held, in ``substeps`` steps."""
        h = dt / substeps
        if h != self._kh:
            self._prepare(h)
        (
            m,
            inertia,
            mcd,
            r,
            b,
            a,
            b2,
            r2,
            cv,
            cw,
            ca,
            tc,
            inv_wc,
            visc,
            wheel_fric,
            crr_n,
            inv_wv,
            wv2,
            xc,
            cc_n,
            ts,
            inv_ws,
            body_fric,
            jw,
            slip_model,
            lim_r,
            lim_l,
            beta2,
            backlash,
            jm,
            jwh,
        ) = self._k
        cos = math.cos
        sin = math.sin
        tanh = math.tanh
        sqrt = math.sqrt
        x = self.x
        y = self.y
        phi = self.phi
        v = self.v
        w = self.omega
        s_r = self.wheel_speed_right
        s_l = self.wheel_speed_left
        u_r = self.w_right
        u_l = self.w_left
        th_r = self.wheel_angle_right
        th_l = self.wheel_angle_left
        d_r = self.gap_right
        d_l = self.gap_left
        mode_r = self.mode_right
        mode_l = self.mode_left
        f_r = f_l = 0.0
        q_r = tau_right
        q_l = tau_left
        slip_r = slip_l = False
        um_r = um_l = 0.0
        k = 0
        while k < substeps:  # a while loop: no iterator object per call
            k += 1
            v0 = v
            w0 = w
            s0_r = s_r
            s0_l = s_l
            # 2. Body-side smoothed forces, linearly implicit (diagonal slopes as added inertia).
            m_t = m
            i_t = inertia
            fv = 0.0
            fw = 0.0
            if body_fric:
                if crr_n > 0.0:
                    t1 = tanh((v + b * w) * inv_wv)
                    t2 = tanh((v - b * w) * inv_wv)
                    kk = crr_n * inv_wv * (2.0 - t1 * t1 - t2 * t2) * h
                    fv -= crr_n * (t1 + t2)
                    fw -= crr_n * b * (t1 - t2)
                    m_t += kk
                    i_t += b2 * kk
                if cc_n > 0.0:
                    cy = xc * w
                    n2 = v * v + cy * cy + wv2
                    g = cc_n / sqrt(n2)
                    fv -= g * v
                    fw -= g * xc * cy
                    g *= h / n2  # the Jacobian's diagonal: c N (1 - u u^T / n^2) / n
                    m_t += g * (n2 - v * v)
                    i_t += g * xc * xc * (n2 - cy * cy)
                if ts > 0.0:
                    t1 = tanh(w * inv_ws)
                    fw -= ts * t1
                    i_t += ts * inv_ws * (1.0 - t1 * t1) * h
            if jw == 0.0:
                # Rigid massless wheels rolling without slip (the ideal branch): F_i = (tau_i - friction) / r.
                fr = tau_right
                fl = tau_left
                if wheel_fric:
                    s1 = (v + b * w) / r
                    s2 = (v - b * w) / r
                    t1 = tanh(s1 * inv_wc)
                    t2 = tanh(s2 * inv_wc)
                    fr -= tc * t1 + visc * s1
                    fl -= tc * t2 + visc * s2
                    kk = (2.0 * visc + tc * inv_wc * (2.0 - t1 * t1 - t2 * t2)) * h / r2
                    m_t += kk
                    i_t += b2 * kk
                fr /= r
                fl /= r
                av = (fv + fr + fl) / m_t
                aw = (fw + b * (fr - fl)) / i_t
                if mcd != 0.0:
                    # Implicit midpoint in the Coriolis pair (C_bar as printed, D1), its rate at the predicted
                    # midpoint omega: exact energy for the pair, second order overall.
                    wb = w + 0.5 * (h * aw + cw * w * v)
                    al2 = ca * wb * wb
                    den = 1.0 / (1.0 + al2)
                    hv = cv * wb
                    hw = cw * wb
                    v, w = (
                        ((1.0 - al2) * v - hv * w + h * (av - 0.5 * hv * aw)) * den,
                        ((1.0 - al2) * w + hw * v + h * (aw + 0.5 * hw * av)) * den,
                    )
                else:
                    v += h * av
                    w += h * aw
                s_r = (v + b * w) / r
                s_l = (v - b * w) / r
                u_r = s_r
                u_l = s_l
                f_r = fr
                f_l = fl
                q_r = tau_right
                q_l = tau_left
            else:
                # 1. Coriolis pair, C_bar as printed (D1): the exact-energy Cayley rotation, then the rest.
                if mcd != 0.0:
                    al2 = ca * w * w
                    den = 1.0 / (1.0 + al2)
                    v, w = ((1.0 - al2) * v - cv * w * w) * den, (cw * w * v + (1.0 - al2) * w) * den
                v_f = v + h * fv / m_t  # free body velocities
                w_f = w + h * fw / i_t
                # Axle friction, linearly implicit: J~ = J + h (c + T_C sech^2 / w_C), e the explicit torque.
                dr = visc
                dl = visc
                e_r = 0.0
                e_l = 0.0
                if wheel_fric:
                    t1 = tanh(s_r * inv_wc)
                    t2 = tanh(s_l * inv_wc)
                    e_r = tc * t1 + visc * s_r
                    e_l = tc * t2 + visc * s_l
                    dr += tc * inv_wc * (1.0 - t1 * t1)
                    dl += tc * inv_wc * (1.0 - t2 * t2)
                jwr = jwh + h * dr  # the wheel side alone, with its implicit friction
                jwl = jwh + h * dl
                inv_m = 1.0 / m_t
                inv_i = b2 / i_t
                a_off = inv_m - inv_i
                a_diag = inv_m + inv_i
                sig_v_r = v_f + b * w_f
                sig_v_l = v_f - b * w_f
                if backlash:
                    um_r = u_r + h * tau_right / jm  # the motor sides, free
                    um_l = u_l + h * tau_left / jm
                trial = 0
                while True:
                    # Each wheel's effective inertia and free speed in its gear mode.
                    if not backlash:
                        j_r = jwr
                        j_l = jwl
                        sf_r = s_r + h * (tau_right - e_r) / jwr
                        sf_l = s_l + h * (tau_left - e_l) / jwl
                    else:
                        if mode_r == 0:
                            j_r = jwr
                            sf_r = s_r - h * e_r / jwr
                        else:
                            j_r = jm + jwr
                            sf_r = (jm * u_r + jwr * s_r + h * (tau_right - e_r)) / j_r
                        if mode_l == 0:
                            j_l = jwl
                            sf_l = s_l - h * e_l / jwl
                        else:
                            j_l = jm + jwl
                            sf_l = (jm * u_l + jwl * s_l + h * (tau_left - e_l)) / j_l
                    # 3. Contact impulses: sigma+ = sigma* + A P = 0 (stick), or the box QP (slip).
                    a11 = a_diag + r2 / j_r
                    a22 = a_diag + r2 / j_l
                    g1 = sig_v_r - r * sf_r
                    g2 = sig_v_l - r * sf_l
                    inv_det = 1.0 / (a11 * a22 - a_off * a_off)
                    p1 = (a_off * g2 - a22 * g1) * inv_det
                    p2 = (a_off * g1 - a11 * g2) * inv_det
                    slip_r = slip_l = False
                    if slip_model and (p1 > lim_r or p1 < -lim_r or p2 > lim_l or p2 < -lim_l):
                        # One contact at its bound (first the sign of its stick impulse), the other optimal given
                        # it; accepted when the bound contact slips against its force (KKT).
                        c = 0
                        while c < 4:
                            if not c & 1:  # contact 1 at its bound
                                q1 = lim_r if (p1 >= 0.0) == (c == 0) else -lim_r
                                q2 = -(g2 + a_off * q1) / a22
                                clamp = q2 > lim_l or q2 < -lim_l
                                if clamp:
                                    q2 = lim_l if q2 > 0.0 else -lim_l
                                if (g1 + a11 * q1 + a_off * q2) * q1 <= 0.0:
                                    p1 = q1
                                    p2 = q2
                                    slip_r = True
                                    slip_l = clamp
                                    break
                            else:
                                q2 = lim_l if (p2 >= 0.0) == (c == 1) else -lim_l
                                q1 = -(g1 + a_off * q2) / a11
                                clamp = q1 > lim_r or q1 < -lim_r
                                if clamp:
                                    q1 = lim_r if q1 > 0.0 else -lim_r
                                if (g2 + a22 * q2 + a_off * q1) * q2 <= 0.0:
                                    p1 = q1
                                    p2 = q2
                                    slip_l = True
                                    slip_r = clamp
                                    break
                            c += 1
                        else:  # not reached for a positive definite A; numerical edge: both clamped
                            p1 = min(max(p1, -lim_r), lim_r)
                            p2 = min(max(p2, -lim_l), lim_l)
                            slip_r = slip_l = True
                    sn_r = sf_r - r * p1 / j_r
                    sn_l = sf_l - r * p2 / j_l
                    if not backlash:
                        break
                    # 4. Gear modes: check and switch (at most a few trials; the last one stands).
                    again = False
                    if mode_r == 0:
                        dn = d_r + h * (um_r - sn_r)
                        if dn > beta2 or dn < -beta2:
                            mode_r = 1 if dn > 0.0 else -1
                            again = True
                    else:
                        qq = jm * (um_r - sn_r)  # = h tau - J_motor (u+ - u): the gear's impulse
                        if qq * mode_r < 0.0:
                            mode_r = 0
                            again = True
                    if mode_l == 0:
                        dn = d_l + h * (um_l - sn_l)
                        if dn > beta2 or dn < -beta2:
                            mode_l = 1 if dn > 0.0 else -1
                            again = True
                    else:
                        qq = jm * (um_l - sn_l)
                        if qq * mode_l < 0.0:
                            mode_l = 0
                            again = True
                    trial += 1
                    if not again or trial > 4:
                        break
                v = v_f + (p1 + p2) * inv_m
                w = w_f + b * (p1 - p2) / i_t
                f_r = p1 / h
                f_l = p2 / h
                s_r = sn_r
                s_l = sn_l
                if backlash:
                    if mode_r == 0:
                        u_r = um_r
                        d_r += h * (um_r - sn_r)
                        q_r = 0.0
                    else:
                        u_r = sn_r
                        d_r = beta2 if mode_r > 0 else -beta2
                        q_r = jm * (um_r - u_r) / h  # the gear's torque on the wheel
                    if mode_l == 0:
                        u_l = um_l
                        d_l += h * (um_l - sn_l)
                        q_l = 0.0
                    else:
                        u_l = sn_l
                        d_l = beta2 if mode_l > 0 else -beta2
                        q_l = jm * (um_l - u_l) / h
                else:
                    u_r = s_r
                    u_l = s_l
            # 5. Positions with the mean velocities.
            vm = 0.5 * (v0 + v)
            wm = 0.5 * (w0 + w)
            pm = phi + 0.5 * h * wm
            c0 = cos(pm)
            s0 = sin(pm)
            x += h * (vm * c0 - a * wm * s0)
            y += h * (vm * s0 + a * wm * c0)
            phi += h * wm
            th_r += 0.5 * h * (s0_r + s_r)
            th_l += 0.5 * h * (s0_l + s_l)
        self.x = x
        self.y = y
        self.phi = phi
        self.v = v
        self.omega = w
        self.wheel_angle_right = th_r
        self.wheel_angle_left = th_l
        self.wheel_speed_right = s_r
        self.wheel_speed_left = s_l
        self.theta_right = th_r + d_r
        self.theta_left = th_l + d_l
        self.w_right = u_r
        self.w_left = u_l
        self.gap_right = d_r
        self.gap_left = d_l
        self.mode_right = mode_r
        self.mode_left = mode_l
        self.slip_speed_right = v + b * w - r * s_r
        self.slip_speed_left = v - b * w - r * s_l
        self.slipping_right = slip_r
        self.slipping_left = slip_l
        self.force_right = f_r
        self.force_left = f_l
        self.gear_torque_right = q_r
        self.gear_torque_left = q_l
