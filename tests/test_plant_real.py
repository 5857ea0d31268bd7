"""The realistic plant (hil/plant_real.py, issue 24): physics against analytic results, not its own formulas.

Ideal equivalence with DiffDrivePlant, the reduced model's effective theta with wheel inertia, coasting to rest
under friction (energy and stopping distance), traction and slip, constant-torque acceleration against rolling
resistance, backlash crossing with no torque at the wheel, stability with stiff parameters at 1 ms and 125 us.
"""

from __future__ import annotations

import itertools
import math

import pytest

from hil.plant import DiffDrivePlant
from hil.plant_real import GRAVITY, PlantRealism, RealPlant, effective_theta

THETA = (30.0, 15.0, 7.0)  # [m, I, m_c d]: the centre of mass 7/30 m ahead of the axle
R = 0.15
B = 0.75
A = 0.3


def figure_eight(t: float) -> tuple[float, float]:
    """Wheel torques [N m] that drive a looping, figure-eight-like path (both signs of omega, v mostly forward)."""
    common = 2.0 + 1.5 * math.sin(2.0 * math.pi * 0.1 * t)
    diff = 2.5 * math.sin(2.0 * math.pi * 0.15 * t)
    return (common + diff, common - diff)


def run_pair(
    p: DiffDrivePlant, q: RealPlant, dt: float, duration: float, payload_at: float | None = None
) -> tuple[float, float]:
    """Both plants under the same torques; the largest Pa distance [m] and encoder-angle difference [rad]."""
    n = round(duration / dt)
    pos = ang = 0.0
    for k in range(n):
        t = k * dt
        if payload_at is not None and k == round(payload_at / dt):
            heavier = (THETA[0] + 10.0, THETA[1] + 4.0, THETA[2] + 1.0)
            p.set_theta(heavier)
            q.set_theta(heavier)
        tr, tl = figure_eight(t)
        p.step(tr, tl, dt)
        q.step(tr, tl, dt)
        pos = max(pos, math.hypot(q.x - p.x, q.y - p.y))
        ang = max(ang, abs(q.theta_right - p.theta_right), abs(q.theta_left - p.theta_left))
    return pos, ang


@pytest.mark.parametrize(("dt", "pos_tol", "ang_tol"), [(1.25e-4, 2e-7, 2e-6), (1e-3, 1e-5, 1e-4)])
def test_ideal_profile_matches_diffdrive_plant(dt: float, pos_tol: float, ang_tol: float) -> None:
    # Everything off, J_w = 0: the same reduced model; the step is second order (DiffDrivePlant's RK4 is
    # fourth), so the difference shrinks with dt^2 (measured 3e-8 m at 125 us, 2e-6 m at 1 ms over 10 s).
    p = DiffDrivePlant(THETA, R, B, A)
    q = RealPlant(THETA, R, B, A, PlantRealism())
    p.reset(0.5, -0.2, 0.3, 0.1, 0.05)
    q.reset(0.5, -0.2, 0.3, 0.1, 0.05)
    pos, ang = run_pair(p, q, dt, 10.0, payload_at=4.0)
    assert math.hypot(p.x - 0.5, p.y + 0.2) > 1.0  # it went somewhere
    assert pos < pos_tol
    assert ang < ang_tol
    assert abs(q.v - p.v) < 1e-5 and abs(q.omega - p.omega) < 1e-5
    assert abs(q.w_right - p.w_right) < 1e-4 and abs(q.w_left - p.w_left) < 1e-4
    assert q.slip_speed_right == pytest.approx(0.0, abs=1e-12) and not q.slipping_right


def test_wheel_inertia_gives_the_effective_theta() -> None:
    # Spin energy J_w (s_R^2 + s_L^2) / 2 = J_w (v^2 + b^2 omega^2) / r^2: m + 2 J_w / r^2 and I + 2 J_w b^2 / r^2,
    # m_c d unchanged. The reduced model with that theta follows the plant; the other candidates do not.
    re = PlantRealism(J_w=0.08, mu=math.inf)
    m_eff, i_eff, mcd = effective_theta(THETA, R, B, re)
    assert (m_eff, i_eff, mcd) == pytest.approx((THETA[0] + 0.16 / R**2, THETA[1] + 0.16 * B**2 / R**2, THETA[2]))
    dt = 1.25e-4
    errors = {}
    for name, theta in {
        "effective": (m_eff, i_eff, mcd),
        "mass only": (m_eff, THETA[1], mcd),
        "inertia only": (THETA[0], i_eff, mcd),
        "rigid": THETA,
    }.items():
        errors[name], _ = run_pair(DiffDrivePlant(theta, R, B, A), RealPlant(THETA, R, B, A, re), dt, 8.0)
    assert errors["effective"] < 1e-3  # Lie splitting of the Coriolis pair: first order here (measured 1.5e-4)
    assert min(errors["mass only"], errors["inertia only"], errors["rigid"]) > 50.0 * errors["effective"]


def coast(q: RealPlant, dt: float, until: float) -> tuple[list[float], list[float]]:
    """No torque: kinetic energy and v after each step."""
    energy = [q.kinetic_energy()]
    speed = [q.v]
    for _ in range(round(until / dt)):
        q.step(0.0, 0.0, dt)
        energy.append(q.kinetic_energy())
        speed.append(q.v)
    return energy, speed


@pytest.mark.parametrize("wheel_inertia", [0.0, 0.05])
def test_coulomb_friction_stops_the_robot_where_the_deceleration_predicts(wheel_inertia: float) -> None:
    # Straight line, Coulomb at the axles only: each wheel's T_C acts at the ground as T_C / r, so
    # m_eff a = -2 T_C / r until rest: stopping time m_eff v0 r / (2 T_C), distance m_eff v0^2 r / (4 T_C).
    tc, v0, dt = 0.5, 1.0, 1e-3
    re = PlantRealism(coulomb_torque=tc, coulomb_width=0.01, J_w=wheel_inertia, mu=0.8 if wheel_inertia else 0.0)
    m_eff = effective_theta(THETA, R, B, re)[0]
    t_stop = m_eff * v0 * R / (2.0 * tc)
    d_stop = m_eff * v0 * v0 * R / (4.0 * tc)
    q = RealPlant(THETA, R, B, A, re)
    q.reset(0.0, 0.0, 0.0, v0, 0.0)
    energy, speed = coast(q, dt, t_stop + 1.0)
    assert all(e1 <= e0 for e0, e1 in itertools.pairwise(energy))  # monotone
    assert energy[-1] < 1e-9 * energy[0]  # at rest
    assert min(speed) > -1e-9  # friction does not reverse it
    # The smoothing's tail: within tanh's width (r w_C = 1.5 mm/s) the deceleration fades, adding about
    # r w_C * (its time constant) to the distance; both well below the tolerance.
    assert q.x == pytest.approx(d_stop, rel=2e-3)
    crossing = next(k for k, s in enumerate(speed) if s < 0.05 * v0) * dt  # 95 % of the way, still saturated
    assert crossing == pytest.approx(0.95 * t_stop, abs=2 * dt)
    assert not q.slipping_right and abs(q.slip_speed_right) < 1e-9


def test_energy_decreases_in_a_coasting_turn_with_everything_on() -> None:
    re = PlantRealism(
        coulomb_torque=0.2,
        viscous=0.01,
        rolling_resistance=0.015,
        caster_x=0.6,
        caster_rolling_resistance=0.03,
        scrub_torque=0.8,
        mu=0.7,
        J_w=0.05,
        J_motor=0.02,
        backlash=0.01,
    )
    q = RealPlant(THETA, R, B, A, re)
    q.reset(0.0, 0.0, 0.0, 1.2, 0.9)
    energy, _ = coast(q, 1.25e-4, 12.0)
    assert all(e1 <= e0 * (1.0 + 1e-12) for e0, e1 in itertools.pairwise(energy))
    assert energy[-1] < 1e-6 * energy[0]


def threshold_torque(re: PlantRealism) -> float:
    """Equal wheel torques above which the wheels slip in a straight start: rolling, the ground force per wheel
    is tau / r - J_w a / r^2 with a = 2 tau / (r m_eff), i.e. tau m / (r m_eff); its limit is mu N."""
    n_wheel = THETA[0] * GRAVITY / 2.0  # no caster here
    m_eff = effective_theta(THETA, R, B, re)[0]
    return re.mu * n_wheel * R * m_eff / THETA[0]


def test_torque_beyond_traction_slips_and_below_rolls() -> None:
    re = PlantRealism(mu=0.5, J_w=0.05)
    n_wheel = THETA[0] * GRAVITY / 2.0
    dt, t_end = 1.25e-4, 1.0
    steps = round(t_end / dt)
    # Below: rolls, the encoder angle is the ground distance over r, acceleration 2 tau / (r m_eff).
    tau = 0.9 * threshold_torque(re)
    q = RealPlant(THETA, R, B, A, re)
    for _ in range(steps):
        q.step(tau, tau, dt)
        assert not (q.slipping_right or q.slipping_left)
    assert abs(q.slip_speed_right) < 1e-9 and abs(q.slip_speed_left) < 1e-9
    assert q.v == pytest.approx(2.0 * tau / R / effective_theta(THETA, R, B, re)[0] * t_end, rel=1e-9)
    assert q.theta_right * R == pytest.approx(q.x, rel=1e-9)
    # Beyond mu N r: the ground gives mu N per wheel, the body accelerates at 2 mu N / m (wheel spin decoupled),
    # the wheels spin up at (tau - r mu N) / J_w, and the encoder runs ahead of the ground distance.
    tau = 1.5 * re.mu * n_wheel * R
    q = RealPlant(THETA, R, B, A, re)
    for _ in range(steps):
        q.step(tau, tau, dt)
        assert q.slipping_right and q.slipping_left
    assert q.force_right == pytest.approx(re.mu * n_wheel, rel=1e-12)
    assert q.v == pytest.approx(2.0 * re.mu * n_wheel / THETA[0] * t_end, rel=1e-9)
    assert q.w_right == pytest.approx((tau - R * re.mu * n_wheel) / re.J_w * t_end, rel=1e-9)
    assert q.slip_speed_right < -1.0 and q.slip_speed_right == pytest.approx(q.slip_speed_left)
    assert q.theta_right * R > 1.5 * (q.x)
    # Back below the limit: the wheel spins down onto the ground speed and rolls again.
    for _ in range(steps):
        q.step(0.0, 0.0, dt)
    assert not q.slipping_right and abs(q.slip_speed_right) < 1e-9


def test_one_wheel_slipping_turns_the_robot() -> None:
    re = PlantRealism(mu=0.5, J_w=0.05)
    q = RealPlant(THETA, R, B, A, re)
    tau_hi = 2.0 * threshold_torque(re)
    for _ in range(4000):
        q.step(tau_hi, 0.0, 1.25e-4)
    assert q.slipping_right and not q.slipping_left
    assert q.omega > 0.0 and abs(q.slip_speed_left) < 1e-9


def test_constant_torque_against_rolling_resistance_matches_the_analytic_acceleration() -> None:
    # m_eff a = 2 tau / r - 2 C_rr N_w - C_rr,c N_c, with the static loads: N_c x_c = m g x_cm, 2 N_w + N_c = m g.
    xc = 0.6
    re = PlantRealism(
        rolling_resistance=0.02, caster_x=xc, caster_rolling_resistance=0.05, speed_width=1e-6, J_w=0.04, mu=0.9
    )
    q = RealPlant(THETA, R, B, A, re)
    weight = THETA[0] * GRAVITY
    n_c = weight * (THETA[2] / THETA[0]) / xc
    n_w = 0.5 * (weight - n_c)
    assert q.normal_caster == pytest.approx(n_c) and q.normal_right == pytest.approx(n_w) == q.normal_left
    tau, v0, dt, t_end = 3.0, 0.5, 1e-3, 2.0
    accel = (2.0 * tau / R - 2.0 * 0.02 * n_w - 0.05 * n_c) / effective_theta(THETA, R, B, re)[0]
    q.reset(0.0, 0.0, 0.0, v0, 0.0)
    for _ in range(round(t_end / dt)):
        q.step(tau, tau, dt)
    assert q.v == pytest.approx(v0 + accel * t_end, rel=1e-9)
    assert q.x == pytest.approx(v0 * t_end + 0.5 * accel * t_end**2, rel=1e-9)
    assert q.omega == pytest.approx(0.0, abs=1e-12)


def test_backlash_passes_no_torque_while_the_motor_crosses_the_gap() -> None:
    # At rest, gap centred: the motor side (J_motor) alone accelerates at tau / J_motor across beta / 2 while the
    # wheel and the robot stay still; engaged, they go; on the reversal the motor crosses the whole beta with
    # no torque at the wheel (which coasts: no friction here), then engages the other flank.
    beta, jm, jw, tau, dt = 0.02, 0.01, 0.05, 0.5, 1.25e-4
    re = PlantRealism(J_w=jw, J_motor=jm, backlash=beta)
    q = RealPlant(THETA, R, B, A, re)
    t_half = math.sqrt(2.0 * jm * (beta / 2.0) / tau)
    k = 0
    while q.gear_torque_right == 0.0:
        q.step(tau, tau, dt)
        k += 1
        if q.gear_torque_right == 0.0:
            assert q.wheel_angle_right == 0.0 and q.v == 0.0 and q.x == 0.0
        assert k < 10_000
    assert k * dt == pytest.approx(t_half, abs=1.5 * dt)
    assert q.theta_right - q.wheel_angle_right == pytest.approx(beta / 2.0, abs=1e-12)
    for _ in range(4000):
        q.step(tau, tau, dt)
    v_before = q.v
    s_before = q.wheel_speed_right
    enc_before = q.theta_right - q.wheel_angle_right
    t_cross = math.sqrt(2.0 * jm * beta / tau)  # from +beta/2 to -beta/2, starting at the wheel's speed

    def momentum(p: RealPlant) -> float:  # generalized momentum along v: body + wheels + motor sides
        return p.m * p.v + 2.0 * ((jw - jm) * p.wheel_speed_right + jm * p.w_right) / R

    k = 0
    while True:
        p_before = momentum(q)
        q.step(-tau, -tau, dt)
        k += 1
        if q.gear_torque_right != 0.0:
            break
        assert q.wheel_speed_right == pytest.approx(s_before, rel=1e-12)  # no torque reached the wheel
        assert q.v == pytest.approx(v_before, rel=1e-12)
        assert k < 10_000
    assert enc_before - (q.theta_right - q.wheel_angle_right) == pytest.approx(beta, abs=1e-12)
    assert k * dt == pytest.approx(t_cross, abs=1.5 * dt)
    assert q.gear_torque_right < 0.0 and q.gear_torque_left < 0.0
    assert q.w_right == pytest.approx(q.wheel_speed_right, rel=1e-12)  # no rebound
    # The impact is internal: over its step the momentum changes by the motors' impulse alone.
    assert momentum(q) - p_before == pytest.approx(-2.0 * tau * dt / R, rel=1e-9)
    # The inelastic impact keeps the momentum of the engaged system (body + wheel + motor), and from then on the
    # robot decelerates at 2 tau / (r m_eff).
    v1 = q.v
    for _ in range(1000):
        q.step(-tau, -tau, dt)
    assert q.v - v1 == pytest.approx(-2.0 * tau / R / effective_theta(THETA, R, B, re)[0] * 1000 * dt, rel=1e-9)


@pytest.mark.parametrize("dt", [1e-3, 1.25e-4])
def test_stiff_parameters_stay_stable(dt: float) -> None:
    # Small inertias, narrow smoothing, low traction and a square-wave torque well beyond it: the solve stays
    # bounded and passive (the kinetic energy never exceeds what the motors put in), the wheels stick again.
    re = PlantRealism(
        coulomb_torque=1.0,
        coulomb_width=1e-4,
        viscous=0.05,
        rolling_resistance=0.03,
        speed_width=1e-5,
        caster_x=0.6,
        caster_rolling_resistance=0.05,
        scrub_torque=3.0,
        scrub_width=1e-4,
        mu=0.3,
        J_w=2e-4,
        J_motor=1e-4,
        backlash=0.03,
    )
    q = RealPlant(THETA, R, B, A, re)
    work = 0.0
    max_slip = 0.0
    seen_slip = False
    n = round(4.0 / dt)
    for k in range(n):
        t = k * dt
        on = t < 3.0
        sign = 1.0 if math.sin(2.0 * math.pi * 2.0 * t) >= 0.0 else -1.0
        tr = 25.0 * sign if on else 0.0
        tl = -15.0 * sign if on else 0.0
        before_r = q.theta_right
        before_l = q.theta_left
        q.step(tr, tl, dt)
        work += tr * (q.theta_right - before_r) + tl * (q.theta_left - before_l)
        seen_slip = seen_slip or q.slipping_right
        max_slip = max(max_slip, abs(q.slip_speed_right), abs(q.slip_speed_left))
        energy = q.kinetic_energy()
        assert math.isfinite(energy)
        assert energy <= work * 1.001 + 1e-9
    assert seen_slip
    # The slip speed is bounded by the motor's torque over the wheel's inertia for a half period of the wave.
    assert max_slip < 25.0 / re.J_w * 0.25 * R
    assert not (q.slipping_right or q.slipping_left)  # at rest again, rolling
    assert abs(q.v) < 1e-3 and abs(q.omega) < 1e-3


def test_invalid_realism_is_refused() -> None:
    with pytest.raises(ValueError, match="J_w > 0"):
        PlantRealism(mu=0.5)
    with pytest.raises(ValueError, match="J_motor"):
        PlantRealism(J_w=0.05, backlash=0.01)
    with pytest.raises(ValueError, match=">= 0"):
        PlantRealism(coulomb_torque=-1.0)
    with pytest.raises(ValueError, match="coulomb_width"):
        PlantRealism(coulomb_width=0.0)
    with pytest.raises(ValueError, match="tip"):
        RealPlant(THETA, R, B, A, PlantRealism(caster_x=-0.5))  # centre of mass ahead, caster behind
    assert PlantRealism(mu=math.inf).slip_model is False
    assert PlantRealism(mu=0.0).slip_model is False
