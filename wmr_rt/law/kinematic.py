"""Kinematic controller (12)-(17) for the point Pa, with the analytic derivative of its output.

Kinematics of Pa (12)-(14): h_dot = T(phi) [v, omega]^T, T = [[cos phi, -a sin phi], [sin phi, a cos phi]].

Law (17), with h_tilde = h_d - h and saturation constants l_x, l_y (printed I_x, I_y; decision D4):

    u = h_d_dot + [l_x tanh(k_x x_tilde / l_x), l_y tanh(k_y y_tilde / l_y)]^T
    [v_d, omega_d]^T = T^{-1}(phi) u,   T^{-1} = [[cos phi, sin phi], [-sin phi / a, cos phi / a]]   (15)

Its time derivative, needed by Y2 of (22), is computed analytically from the measured v, omega and the
reference's second derivative, never by differencing (decision D7):

    u_dot = h_d_ddot + diag(k_x sech^2(k_x x_tilde / l_x), k_y sech^2(k_y y_tilde / l_y)) (h_d_dot - h_dot)
    v_d_dot     = a omega omega_d + cos phi u_dot_x + sin phi u_dot_y
    omega_d_dot = (-omega v_d - sin phi u_dot_x + cos phi u_dot_y) / a

Units: positions [m], velocities [m/s], omega [rad/s], gains k [1/s], l [m/s].
"""

from __future__ import annotations

import math

from wmr_rt.config.controller import KinematicGains


class KinematicController:
    """Eq. (17) and its derivative. Outputs are attributes overwritten by :meth:`compute`."""

    def __init__(self, gains: KinematicGains, a: float) -> None:
        self.k_x = gains.k_x
        self.k_y = gains.k_y
        self.l_x = gains.l_x
        self.l_y = gains.l_y
        self.kl_x = gains.k_x / gains.l_x
        self.kl_y = gains.k_y / gains.l_y
        self.a = a
        self.inv_a = 1.0 / a
        self.x_tilde = 0.0  # h_tilde [m]
        self.y_tilde = 0.0
        self.v_d = 0.0  # reference velocities (17) [m/s], [rad/s]
        self.w_d = 0.0
        self.v_d_dot = 0.0  # their time derivatives [m/s^2], [rad/s^2]
        self.w_d_dot = 0.0

    def compute(self, x: float, y: float, phi: float, v: float, w: float, ref: list[float]) -> None:
        """Pose of Pa (x, y [m], phi [rad]), measured (v, omega), reference [x_d, y_d, x_d', y_d', x_d'', y_d'']."""
        c = math.cos(phi)
        s = math.sin(phi)
        a = self.a
        x_t = ref[0] - x
        y_t = ref[1] - y
        tx = math.tanh(self.kl_x * x_t)
        ty = math.tanh(self.kl_y * y_t)
        xd_dot = ref[2]
        yd_dot = ref[3]
        u_x = xd_dot + self.l_x * tx
        u_y = yd_dot + self.l_y * ty
        v_d = c * u_x + s * u_y
        w_d = (-s * u_x + c * u_y) * self.inv_a
        # h_dot from (13) with the measured velocities; sech^2 = 1 - tanh^2.
        x_dot = c * v - a * s * w
        y_dot = s * v + a * c * w
        ux_dot = ref[4] + self.k_x * (1.0 - tx * tx) * (xd_dot - x_dot)
        uy_dot = ref[5] + self.k_y * (1.0 - ty * ty) * (yd_dot - y_dot)
        self.x_tilde = x_t
        self.y_tilde = y_t
        self.v_d = v_d
        self.w_d = w_d
        self.v_d_dot = a * w * w_d + c * ux_dot + s * uy_dot
        self.w_d_dot = (-w * v_d - s * ux_dot + c * uy_dot) * self.inv_a
