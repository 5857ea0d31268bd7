"""The robot's dynamics in the pseudo-velocities v = [v, omega]^T, eqs. (7)-(11), and the actuator map.

    M_bar v_dot + C_bar(v) v = tau_bar = B_bar tau                                   (7), (8)

    M_bar = [[m, 0], [0, I]],   C_bar(v) = [[0, m_c d omega], [-m_c d omega, 0]]        (9)

    m = m_c + 2 m_w,   I = I_c + 2 I_m + m_c d^2 + 2 m_w b^2

    M_bar v_dot + C_bar(v) v = Y(v, v_dot) theta,   theta = [m, I, m_c d]^T         (10), (11)

    Y(v, v_dot) = [[v_dot, 0, omega^2], [0, omega_dot, -omega v]]

C_bar is used exactly as printed in (9), in the plant and the controller alike (decision D1).

Actuator map, with 2b the wheel separation and r the wheel radius (B_bar = S^T B):

    tau_bar = [tau_v, tau_omega]^T = B_bar [tau_right, tau_left]^T,  B_bar = (1/r) [[1, 1], [b, -b]]

Wheel speeds [rad/s] <-> body velocities: v = r (w_R + w_L) / 2,  omega = r (w_R - w_L) / (2 b).

Units: m [kg], I [kg m^2], m_c d [kg m], v [m/s], omega [rad/s], tau_v [N], tau_omega [N m], wheel torques [N m].
The array functions here are the readable reference; the control step inlines the same algebra on floats.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from wmr_rt.config.loader import quantity
from wmr_rt.law.friction import FRICTION_PARAMS

FloatArray = NDArray[np.float64]

#: The names of theta's entries in (11), in order: what a log, a label or a report calls them (the friction
#: extension's follow them, :data:`wmr_rt.law.friction.FRICTION_PARAMS`; all of them: :func:`theta_names`).
THETA_PARAMS = ("m", "I", "m_c d")
#: Their units.
THETA_UNITS = ("kg", "kg m^2", "kg m")


def theta_names(n_theta: int) -> tuple[str, ...]:
    """The names of the ``n_theta`` entries of each model's theta: the paper's 3 of (11), or with the friction terms
    (D83) those and [f_v,R, f_v,L, f_c,R, f_c,L]; ValueError for any other count."""
    names = {len(THETA_PARAMS): THETA_PARAMS, len(THETA_PARAMS) + len(FRICTION_PARAMS): THETA_PARAMS + FRICTION_PARAMS}
    if n_theta not in names:
        raise ValueError(f"theta has {' or '.join(map(str, names))} entries (D83), not {n_theta}")
    return names[n_theta]


@dataclass(frozen=True)
class PhysicalParams:
    """Table 1's physical parameters of the robot (the plant's truth; unknown to the controller)."""

    m_c: float = field(metadata=quantity("kg", 0.01, 1e4))  # platform without wheels and rotors
    m_w: float = field(metadata=quantity("kg", 0.0, 1e3))  # each wheel plus its rotor
    I_c: float = field(metadata=quantity("kg m^2", 1e-4, 1e4))  # platform about the vertical axis at Pc
    I_w: float = field(metadata=quantity("kg m^2", 0.0, 1e3))  # wheel about its axle (unused by (9))
    I_m: float = field(metadata=quantity("kg m^2", 0.0, 1e3))  # wheel about a diameter
    d: float = field(metadata=quantity("m", -10.0, 10.0))  # distance P0 -> Pc (centre of mass of the platform)


def theta_from_physical(p: PhysicalParams, b: float) -> tuple[float, float, float]:
    """theta = [m, I, m_c d] of (11) from Table 1's parameters; ``b`` is half the wheel separation [m]."""
    m = p.m_c + 2.0 * p.m_w
    inertia = p.I_c + 2.0 * p.I_m + p.m_c * p.d * p.d + 2.0 * p.m_w * b * b
    return (m, inertia, p.m_c * p.d)


def M_bar(theta: FloatArray) -> FloatArray:
    """M_bar of (9) [kg, kg m^2]."""
    return np.array([[theta[0], 0.0], [0.0, theta[1]]])


def C_bar(theta: FloatArray, v: FloatArray) -> FloatArray:
    """C_bar(v) of (9), exactly as printed (decision D1); v = [v, omega]."""
    c = theta[2] * v[1]
    return np.array([[0.0, c], [-c, 0.0]])


def regressor_Y(v: FloatArray, v_dot: FloatArray) -> FloatArray:
    """Y(v, v_dot) of (10): Y theta = M_bar v_dot + C_bar(v) v. Shape (2, 3)."""
    return np.array([[v_dot[0], 0.0, v[1] * v[1]], [0.0, v_dot[1], -v[1] * v[0]]])


def B_bar(r: float, b: float) -> FloatArray:
    """B_bar = S^T B, mapping wheel torques [tau_right, tau_left] to tau_bar = [tau_v, tau_omega]."""
    return np.array([[1.0 / r, 1.0 / r], [b / r, -b / r]])


def wheel_torques_from_tau_bar(tau_v: float, tau_omega: float, r: float, b: float) -> tuple[float, float]:
    """Inverse of B_bar: (tau_right, tau_left) [N m] from (tau_v [N], tau_omega [N m])."""
    half_r = 0.5 * r
    return (half_r * (tau_v + tau_omega / b), half_r * (tau_v - tau_omega / b))


def tau_bar_from_wheel_torques(tau_right: float, tau_left: float, r: float, b: float) -> tuple[float, float]:
    """B_bar tau: (tau_v [N], tau_omega [N m]) from the wheel torques [N m]."""
    return ((tau_right + tau_left) / r, b * (tau_right - tau_left) / r)


def body_from_wheel_speeds(w_right: float, w_left: float, r: float, b: float) -> tuple[float, float]:
    """(v [m/s], omega [rad/s]) from wheel speeds [rad/s]."""
    return (0.5 * r * (w_right + w_left), 0.5 * r * (w_right - w_left) / b)


def wheel_speeds_from_body(v: float, omega: float, r: float, b: float) -> tuple[float, float]:
    """Wheel speeds (w_right, w_left) [rad/s] from (v [m/s], omega [rad/s])."""
    return ((v + b * omega) / r, (v - b * omega) / r)
