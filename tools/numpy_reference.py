"""A straightforward numpy implementation of the same control law, written from the paper's matrix equations.

It is the oracle the tests compare the allocation-conscious scalar step against (same discretisation,
decisions D10-D14), and the baseline of the step-cost benchmark. It allocates freely and is not for the robot.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from wmr_rt.config.controller import ControllerConfig, RobotGeometry
from wmr_rt.law.dynamics import B_bar
from wmr_rt.law.friction import columns_of_basis, friction_columns, wheel_basis
from wmr_rt.path.trajectory import Trajectory

F = NDArray[np.float64]


class NumpyController:
    """Eqs. (12)-(43) with 2x2 and 2x3 matrices, one model per row of ``theta_hat``; with ``[controller.dynamic]
    friction`` (D83) Y1 and Y2 are 2x7, the friction columns of :mod:`wmr_rt.law.friction` appended."""

    def __init__(self, robot: RobotGeometry, cfg: ControllerConfig, trajectory: Trajectory) -> None:
        self.robot = robot
        self.cfg = cfg
        self.h = cfg.period
        self.trajectory = trajectory
        self.B_bar = B_bar(robot.r, robot.b)
        self.B_inv = np.linalg.inv(self.B_bar)
        self.K_v = np.diag(cfg.dynamic.K_v)
        self.lam = np.diag(cfg.dynamic.lam)
        self.Gamma = np.diag(cfg.dynamic.Gamma)
        self.alpha = cfg.dynamic.alpha
        self.G1 = np.array(cfg.switching.G1)
        self.G2 = np.array(cfg.switching.G2)
        self.forgetting = cfg.switching.forgetting
        self.switch_every = cfg.switch_every
        self.friction = cfg.dynamic.friction
        self.width = cfg.dynamic.coulomb_width
        self.ref = [0.0] * 6

    def activate(self, x_a: float, y_a: float, phi: float, theta_right: float, theta_left: float) -> None:
        """Initial pose of Pa and wheel angles."""
        a = self.robot.a
        self.p0 = np.array([x_a - a * math.cos(phi), y_a - a * math.sin(phi)])
        self.phi = phi
        self.wheels = np.array([theta_right, theta_left])
        self.theta_hat = np.array(self.cfg.bank.models, dtype=float)
        self.theta_now = self.theta_hat.copy()
        self.J_int = np.zeros(len(self.theta_hat))
        self.J = np.zeros(len(self.theta_hat))
        self.e_I = np.zeros((len(self.theta_hat), 2))
        self.active = self.cfg.bank.initial_active - 1
        self.switches = 0
        self.k = 0
        self.int_e = np.zeros(2)
        self.e_prev = np.zeros(2)
        self.filt: dict[str, F] = {}
        self.prev: dict[str, F] = {}
        self.tau_bar_applied = np.zeros(2)
        self.tau_bar = np.zeros(2)
        self.tau = np.zeros(2)

    def _filter(self, name: str, u: F, held: bool) -> F:
        """alpha/(s+alpha): exact for a held input (torque), first-order hold otherwise (decision D10)."""
        ah = self.alpha * self.h
        beta = math.exp(-ah)
        if name not in self.filt:
            self.filt[name] = np.zeros_like(u)
            self.prev[name] = u.copy()
            return self.filt[name]
        if held:
            y = beta * self.filt[name] + (1 - beta) * u
        else:
            c_prev = (1 - beta - ah * beta) / ah
            c_now = (1 - beta) - c_prev
            y = beta * self.filt[name] + c_prev * self.prev[name] + c_now * u
        self.filt[name] = y
        self.prev[name] = u.copy()
        return y

    def step(self, t: float, theta_right: float, theta_left: float, w_right: float, w_left: float) -> int:
        """The same period as :meth:`wmr_rt.law.controller.Controller.step`, in matrix form."""
        r, b, a, h = self.robot.r, self.robot.b, self.robot.a, self.h
        # Odometry (exact arc).
        wheels = np.array([theta_right, theta_left])
        d = wheels - self.wheels
        self.wheels = wheels
        ds, dphi = r * (d[0] + d[1]) / 2, r * (d[0] - d[1]) / (2 * b)
        chord = ds * (np.sinc(dphi / 2 / np.pi))
        self.p0 = self.p0 + chord * np.array([math.cos(self.phi + dphi / 2), math.sin(self.phi + dphi / 2)])
        self.phi += dphi
        phi = self.phi
        hpos = self.p0 + a * np.array([math.cos(phi), math.sin(phi)])
        vel = np.array([r * (w_right + w_left) / 2, r * (w_right - w_left) / (2 * b)])  # [v, omega]
        v, w = vel
        # Kinematic controller (17) and its derivative.
        ref = self.ref
        self.trajectory.eval_into(t, ref)
        hd, hd_dot, hd_ddot = np.array(ref[0:2]), np.array(ref[2:4]), np.array(ref[4:6])
        kin = self.cfg.kinematic
        kk, ll = np.array([kin.k_x, kin.k_y]), np.array([kin.l_x, kin.l_y])
        h_tilde = hd - hpos
        u = hd_dot + ll * np.tanh(kk / ll * h_tilde)
        T_inv = np.array([[math.cos(phi), math.sin(phi)], [-math.sin(phi) / a, math.cos(phi) / a]])
        T = np.array([[math.cos(phi), -a * math.sin(phi)], [math.sin(phi), a * math.cos(phi)]])
        v_d = T_inv @ u
        h_dot = T @ vel
        u_dot = hd_ddot + kk / np.cosh(kk / ll * h_tilde) ** 2 * (hd_dot - h_dot)
        T_inv_dot = w * np.array([[-math.sin(phi), math.cos(phi)], [-math.cos(phi) / a, -math.sin(phi) / a]])
        v_d_dot = T_inv_dot @ u + T_inv @ u_dot
        # (18)-(22)
        e_v = v_d - vel
        if self.k > 0:
            self.int_e = self.int_e + h / 2 * (e_v + self.e_prev)
        self.e_prev = e_v
        s = e_v + self.lam @ self.int_e
        a_r = v_d_dot + self.lam @ e_v
        v_r = v_d + self.lam @ self.int_e
        Y2 = np.array([[a_r[0], 0.0, w * v_r[1]], [0.0, a_r[1], -w * v_r[0]]])
        # Identification filter (29), (36)
        vf = self._filter("v", vel, held=False)
        if self.k == 0:
            self.filt["v"] = vel.copy()
            vf = self.filt["v"]
        wwf = self._filter("ww", np.array([w * w]), held=False)[0]
        wvf = self._filter("wv", np.array([w * v]), held=False)[0]
        tau_f = self._filter("tau", self.tau_bar_applied, held=True)
        Y1 = np.array([[self.alpha * (v - vf[0]), 0.0, wwf], [0.0, self.alpha * (w - vf[1]), -wvf]])
        if self.friction:  # D83: Y2's friction columns at the wheel speeds of v_r, Y1's the filtered measured basis
            Y2 = np.hstack([Y2, friction_columns(float(v_r[0]), float(v_r[1]), r, b, self.width)])
            xf = self._filter("friction", np.array(wheel_basis(v, w, r, b, self.width)), held=False)
            Y1 = np.hstack([Y1, columns_of_basis(list(xf), r, b)])
        # (38), (55)
        decay = math.exp(-self.forgetting * h)
        self.theta_now = self.theta_hat.copy()
        for j in range(len(self.theta_hat)):
            e_I = tau_f - Y1 @ self.theta_hat[j]
            self.e_I[j] = e_I
            self.J_int[j] = decay * self.J_int[j] + h * float(e_I @ self.G2 @ e_I)
            self.J[j] = float(e_I @ self.G1 @ e_I) + self.J_int[j]
        # (42)-(43)
        if self.k % self.switch_every == 0:
            best = int(np.argmin(self.J))
            if self.J[best] < self.J[self.active]:
                self.active = best
                self.switches += 1
        # (39)
        self.tau_bar = Y2 @ self.theta_now[self.active] + self.K_v @ s
        # (37)
        for j in range(len(self.theta_hat)):
            self.theta_hat[j] = self.theta_hat[j] + h * self.Gamma @ (Y1.T @ self.e_I[j] + Y2.T @ s)
        if self.cfg.projection.enabled:
            self.theta_hat = np.clip(self.theta_hat, self.cfg.projection.theta_min, self.cfg.projection.theta_max)
        self.tau = self.B_inv @ self.tau_bar
        self.tau_bar_applied = self.B_bar @ self.tau
        self.k += 1
        return 0

    @property
    def tau_right(self) -> float:
        """Right wheel torque [N m]."""
        return float(self.tau[0])

    @property
    def tau_left(self) -> float:
        """Left wheel torque [N m]."""
        return float(self.tau[1])
