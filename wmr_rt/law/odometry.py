"""Wheel odometry: the controller's pose of Pa from wheel-angle increments (never from the plant's truth).

Per period, with wheel-angle increments d_R, d_L [rad]:

    ds = r (d_R + d_L) / 2,   dphi = r (d_R - d_L) / (2 b)

P0 moves along a circular arc of length ds (exact for constant curvature within the period):

    chord = ds * sin(dphi/2) / (dphi/2),   x0 += chord cos(phi + dphi/2),   y0 += chord sin(phi + dphi/2)

and Pa = P0 + a [cos phi, sin phi]. Units: m, rad.

Time-aligned odometry (``[controller.odometry] align``, decision D91, an extension of the paper): each drive samples
its wheel on its own clock, so the two angles of one tick are of different instants and the heading r (theta_R -
theta_L) / 2b combines them. :func:`wheel_angle_at` brings each to one instant first.
"""

from __future__ import annotations

import math

from wmr_rt.config.controller import RobotGeometry

_isfinite = math.isfinite


def wheel_angle_at(theta: float, omega: float, t_rx: float, t_ref: float, max_age: float) -> float:
    """A wheel's angle [rad] brought from its feedback's receive time ``t_rx`` to the instant ``t_ref`` [s, the same
    clock] with its speed estimate ``omega`` [rad/s] (decision D91):

        theta(t_ref) = theta + omega * clip(t_ref - t_rx, -max_age, +max_age)

    ``max_age`` [s] bounds the extrapolation (an age beyond it extrapolates by ``max_age``: a wheel whose feedback is
    older than that is a stale one, which the loop stops on). A NaN ``t_rx`` or ``t_ref`` (no receive time, no
    clock) gives ``theta`` unchanged. Allocation-free (floats only)."""
    age = t_ref - t_rx
    if not _isfinite(age):
        return theta
    if age > max_age:
        age = max_age
    elif age < -max_age:
        age = -max_age
    return theta + omega * age


class Odometry:
    """Dead-reckoning of P0 and Pa from the two wheel angles."""

    def __init__(self, robot: RobotGeometry) -> None:
        self.r = robot.r
        self.b = robot.b
        self.a = robot.a
        self.half_r = 0.5 * robot.r
        self.half_r_over_b = 0.5 * robot.r / robot.b
        self.reset(0.0, 0.0, 0.0, 0.0, 0.0)

    def reset(self, x_a: float, y_a: float, phi: float, theta_right: float, theta_left: float) -> None:
        """Start from the pose of Pa (x_a, y_a [m], phi [rad]) and the current wheel angles [rad]."""
        self.phi = phi
        self.x0 = x_a - self.a * math.cos(phi)
        self.y0 = y_a - self.a * math.sin(phi)
        self.x = x_a  # Pa [m]
        self.y = y_a
        self.last_right = theta_right
        self.last_left = theta_left

    def update(self, theta_right: float, theta_left: float) -> None:
        """Integrate the increments since the previous call."""
        d_r = theta_right - self.last_right
        d_l = theta_left - self.last_left
        self.last_right = theta_right
        self.last_left = theta_left
        ds = self.half_r * (d_r + d_l)
        dphi = self.half_r_over_b * (d_r - d_l)
        half = 0.5 * dphi
        # sin(x)/x, with its Taylor series where the quotient loses precision.
        k = 1.0 - half * half / 6.0 if abs(half) < 1e-4 else math.sin(half) / half
        heading = self.phi + half
        self.x0 += ds * k * math.cos(heading)
        self.y0 += ds * k * math.sin(heading)
        phi = self.phi + dphi
        self.phi = phi
        self.x = self.x0 + self.a * math.cos(phi)
        self.y = self.y0 + self.a * math.sin(phi)
