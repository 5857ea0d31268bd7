"""Eqs. (7)-(11) and the actuator map."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from hil.plant import DiffDrivePlant
from wmr_rt.law.dynamics import (
    B_bar,
    C_bar,
    M_bar,
    PhysicalParams,
    body_from_wheel_speeds,
    regressor_Y,
    tau_bar_from_wheel_torques,
    theta_from_physical,
    wheel_speeds_from_body,
    wheel_torques_from_tau_bar,
)

finite = st.floats(min_value=-50.0, max_value=50.0, allow_nan=False)
positive = st.floats(min_value=0.05, max_value=100.0, allow_nan=False)

PAPER = PhysicalParams(m_c=36.0, m_w=1.0, I_c=15.625, I_w=0.005, I_m=0.0025, d=0.3)


def test_theta_from_table_1() -> None:
    # m = m_c + 2 m_w; I = I_c + 2 I_m + m_c d^2 + 2 m_w b^2; m_c d  (11), decision D3: 19.995 not 19.95.
    assert theta_from_physical(PAPER, 0.75) == pytest.approx((38.0, 19.995, 10.8), abs=1e-12)


@given(positive, positive, finite, finite, finite, finite, finite)
def test_regressor_reproduces_dynamics(
    m: float, inertia: float, mcd: float, v: float, w: float, vd: float, wd: float
) -> None:
    theta = np.array([m, inertia, mcd])
    vel = np.array([v, w])
    acc = np.array([vd, wd])
    lhs = M_bar(theta) @ acc + C_bar(theta, vel) @ vel
    rhs = regressor_Y(vel, acc) @ theta
    np.testing.assert_allclose(rhs, lhs, rtol=1e-12, atol=1e-9)


@given(positive, finite, finite)
def test_c_bar_is_skew_symmetric(mcd: float, v: float, w: float) -> None:
    # M_bar is constant, so M_bar_dot - 2 C_bar = -2 C_bar must be skew-symmetric (used after (27)).
    c = C_bar(np.array([1.0, 1.0, mcd]), np.array([v, w]))
    np.testing.assert_allclose(c, -c.T)


@given(finite, finite, positive, positive)
def test_b_bar_round_trip(tau_r: float, tau_l: float, r: float, b: float) -> None:
    tv, tw = tau_bar_from_wheel_torques(tau_r, tau_l, r, b)
    np.testing.assert_allclose(B_bar(r, b) @ [tau_r, tau_l], [tv, tw], rtol=1e-12, atol=1e-9)
    back = wheel_torques_from_tau_bar(tv, tw, r, b)
    np.testing.assert_allclose(back, (tau_r, tau_l), rtol=1e-9, atol=1e-9)


@given(finite, finite, positive, positive)
def test_wheel_speed_round_trip(v: float, w: float, r: float, b: float) -> None:
    wr, wl = wheel_speeds_from_body(v, w, r, b)
    np.testing.assert_allclose(body_from_wheel_speeds(wr, wl, r, b), (v, w), rtol=1e-9, atol=1e-9)


def test_plant_derivative_matches_eq_8() -> None:
    # One tiny RK4 step from a moving state: the velocity change equals M_bar^{-1}(tau_bar - C_bar v) dt.
    theta = theta_from_physical(PAPER, 0.75)
    plant = DiffDrivePlant(theta, 0.15, 0.75, 0.3)
    plant.reset(1.0, 2.0, 0.4, v=0.7, omega=-0.3)
    tau_r, tau_l, dt = 2.0, -1.0, 1e-6
    plant.step(tau_r, tau_l, dt)
    # By hand, theta = (m, I, m_c d) = (38, 19.995, 10.8) (Table 1, D3): tau_v = (tau_r + tau_l) / r = 1 / 0.15
    # = 6.666667 N, tau_omega = b (tau_r - tau_l) / r = 0.75 * 3 / 0.15 = 15 N m; C_bar as printed (D1),
    # [[0, m_c d omega], [-m_c d omega, 0]]:
    #   m v_dot + m_c d omega^2 = tau_v:        v_dot = (6.666667 - 10.8 * 0.09) / 38 = 0.14985964912280703
    #   I omega_dot - m_c d omega v = tau_omega: omega_dot = (15 - 10.8 * 0.3 * 0.7) / 19.995 = 0.6367591897974493
    acc = [0.14985964912280703, 0.6367591897974493]
    np.testing.assert_allclose([(plant.v - 0.7) / dt, (plant.omega + 0.3) / dt], acc, rtol=1e-5)


def test_plant_straight_line_closed_form() -> None:
    # omega = 0 and equal torques: v(t) = tau_v t / m, x(t) = x0 + tau_v t^2 / (2 m) cos(phi), wheels follow.
    theta = theta_from_physical(PAPER, 0.75)
    plant = DiffDrivePlant(theta, 0.15, 0.75, 0.3)
    plant.reset(0.0, 0.0, 0.5)
    for _ in range(1000):
        plant.step(1.5, 1.5, 1e-3)
    tau_v = 3.0 / 0.15
    assert plant.v == pytest.approx(tau_v / 38.0, rel=1e-12)
    assert plant.x == pytest.approx(0.5 * tau_v / 38.0 * np.cos(0.5), rel=1e-9)
    assert plant.omega == 0.0
    assert plant.theta_right == pytest.approx(0.5 * tau_v / 38.0 / 0.15, rel=1e-9)


def test_rk4_is_fourth_order() -> None:
    # Halving the sub-step divides the error of a turning, accelerating run by about 16.
    theta = theta_from_physical(PAPER, 0.75)

    def run(substeps: int) -> np.ndarray:
        p = DiffDrivePlant(theta, 0.15, 0.75, 0.3)
        p.reset(0.0, 0.0, 0.0, v=1.0, omega=2.0)
        for _ in range(10):
            p.step(20.0, -5.0, 0.1, substeps)
        return np.array([p.x, p.y, p.phi, p.v, p.omega])

    ref = run(512)
    e1 = np.abs(run(4) - ref).max()
    e2 = np.abs(run(8) - ref).max()
    assert 12.0 < e1 / e2 < 20.0
