"""Wheel odometry: the controller's pose of Pa from wheel-angle increments (never from the plant's truth).

Per period, with wheel-angle increments d_R, d_L [rad]:

    ds = r (d_R + d_L) / 2,   dphi = r (d_R - d_L) / (2 b)

P0 moves along a circular arc of length ds (exact for constant curvature within the period):

    chord = ds * sin(dphi/2) / (dphi/2),   x0 += chord cos(phi + dphi/2),   y0 += chord sin(phi + dphi/2)

and Pa = P0 + a [cos phi, sin phi]. Units: m, rad.
"""

from __future__ import annotations

import math

from wmr_rt.config.controller import RobotGeometry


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
