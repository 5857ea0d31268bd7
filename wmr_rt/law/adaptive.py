"""Combined direct/indirect adaptive dynamic controller with multiple identification models.

Sections 3.2, 3.3 and 3.5 of Onat & Ozkan, discretised for a fixed control period h (decisions D10-D14 in
docs/decisions.md). All state lives in preallocated float attributes and lists; ``step`` only overwrites them.

Tracking error (18)-(20), with the PI gain lambda = diag(lam):

    e_v = v_d - v,   s = e_v + lambda * int(e_v) dt

Regressor of (22): Y2 theta = M_bar (v_d_dot + lambda e_v) + C_bar(v) (v_d + lambda int(e_v)); with
a_r = v_d_dot + lambda e_v and v_r = v_d + lambda int(e_v) (both 2-vectors) and C_bar at the measured v:

    Y2 = [[a_r1, 0, omega v_r2], [0, a_r2, -omega v_r1]]

Identification (36)-(38): filtering (10) by alpha/(s + alpha) removes the acceleration,

    tau_bar_f = Y1 theta,  Y1 = [[alpha (v - v_f), 0, (omega^2)_f], [0, alpha (omega - omega_f), -(omega v)_f]]

where ``x_f`` is x filtered by alpha/(s + alpha) and tau_bar_f is the applied torque filtered the same way.
Per model j: e_Ij = tau_bar_f - Y1 theta_hat_j (38); update (37) written for the estimate:

    theta_hat_j_dot = Gamma (Y1^T e_Ij + Y2^T s)

Cost (55): J_j = e_Ij^T G1 e_Ij + int_0^t exp(-lambda_J (t - tau)) e_Ij(tau)^T G2 e_Ij(tau) dtau.
Switching (42)-(43): at the instants of the switching sequence t = k T_min only, the lowest-cost model
becomes active if its cost is strictly lower than the active one's. Torque (39): tau_bar = Y2 theta_hat_a + K_v s.
"""

from __future__ import annotations

import math

from wmr_rt.config.controller import ControllerConfig


class IdentificationFilter:
    """First-order filters alpha/(s + alpha) giving Y1 and tau_bar_f (eqs. (29), (36)-(38)).

    The torque is held between steps (zero-order hold), so its filter is discretised exactly for a held
    input. Measured signals are treated as linear between samples (first-order hold). The outputs
    Y1 and tau_bar_f start at zero; that is exact when the filter of v starts at the first measured v.
    """

    def __init__(self, alpha: float, h: float) -> None:
        self.alpha = alpha
        ah = alpha * h
        beta = math.exp(-ah)
        self.beta = beta
        self.c_zoh = 1.0 - beta  # held input
        self.c_prev = (1.0 - beta - ah * beta) / ah  # first-order hold: weight of u(t_{k-1})
        self.c_now = (1.0 - beta) - self.c_prev  # first-order hold: weight of u(t_k)
        self.reset()

    def reset(self) -> None:
        """Zero the filter states; the next update initialises v_f, omega_f from the first sample."""
        self.started = False
        self.v_f = 0.0  # filtered v [m/s]
        self.w_f = 0.0  # filtered omega [rad/s]
        self.ww_f = 0.0  # filtered omega^2 [rad^2/s^2]
        self.wv_f = 0.0  # filtered omega*v [m rad/s^2]
        self.tau_v_f = 0.0  # filtered tau_v [N]
        self.tau_w_f = 0.0  # filtered tau_omega [N m]
        self.v_prev = 0.0
        self.w_prev = 0.0
        # Y1 entries (the others are structurally zero): [[y11, 0, y13], [0, y22, y23]]
        self.y11 = 0.0
        self.y13 = 0.0
        self.y22 = 0.0
        self.y23 = 0.0

    def update(self, v: float, w: float, tau_v_applied: float, tau_w_applied: float) -> None:
        """Advance to t_k with the measured v, omega at t_k and the torque applied over [t_{k-1}, t_k)."""
        if not self.started:
            self.started = True
            self.v_f = v
            self.w_f = w
            self.v_prev = v
            self.w_prev = w
        else:
            beta = self.beta
            cp = self.c_prev
            cn = self.c_now
            vp = self.v_prev
            wp = self.w_prev
            self.v_f = beta * self.v_f + cp * vp + cn * v
            self.w_f = beta * self.w_f + cp * wp + cn * w
            self.ww_f = beta * self.ww_f + cp * (wp * wp) + cn * (w * w)
            self.wv_f = beta * self.wv_f + cp * (wp * vp) + cn * (w * v)
            cz = self.c_zoh
            self.tau_v_f = beta * self.tau_v_f + cz * tau_v_applied
            self.tau_w_f = beta * self.tau_w_f + cz * tau_w_applied
            self.v_prev = v
            self.w_prev = w
        a = self.alpha
        self.y11 = a * (v - self.v_f)
        self.y13 = self.ww_f
        self.y22 = a * (w - self.w_f)
        self.y23 = -self.wv_f


class ModelBank:
    """The N adaptive identification models, their costs, and dwell-time switching. N = 1 is the single model."""

    def __init__(self, cfg: ControllerConfig) -> None:
        h = cfg.period
        self.h = h
        dyn = cfg.dynamic
        self.n = len(cfg.bank.models)
        self.lam_v, self.lam_w = dyn.lam
        self.Kv_v, self.Kv_w = dyn.K_v
        # h*Gamma, precomputed: the update is forward Euler over one period (decision D12).
        self.hg1 = h * dyn.Gamma[0]
        self.hg2 = h * dyn.Gamma[1]
        self.hg3 = h * dyn.Gamma[2]
        sw = cfg.switching
        (self.g1_11, self.g1_12), (_, self.g1_22) = sw.G1
        (self.g2_11, self.g2_12), (_, self.g2_22) = sw.G2
        self.same_g = sw.G1 == sw.G2  # then one quadratic form serves both terms of (55)
        self.decay = math.exp(-sw.forgetting * h)  # exp(-lambda_J h) of (55)
        self.switch_every = float(cfg.switch_every)  # float countdown: an int above 256 would allocate
        proj = cfg.projection
        self.project = proj.enabled
        self.lo = tuple(proj.theta_min) if proj.enabled else (-math.inf,) * 3
        self.hi = tuple(proj.theta_max) if proj.enabled else (math.inf,) * 3
        self.initial_models = tuple(tuple(m) for m in cfg.bank.models)
        self.initial_active = cfg.bank.initial_active - 1
        self.filter = IdentificationFilter(dyn.alpha, h)
        n = self.n
        # Per-model state, preallocated once (lists of floats: read and written in place, no temporaries).
        self.th1 = [0.0] * n  # theta_hat_j[0] = m estimate [kg]
        self.th2 = [0.0] * n  # theta_hat_j[1] = I estimate [kg m^2]
        self.th3 = [0.0] * n  # theta_hat_j[2] = m_c d estimate [kg m]
        self.e1 = [0.0] * n  # e_Ij[0]: filtered tau_v prediction error [N]
        self.e2 = [0.0] * n  # e_Ij[1]: filtered tau_omega prediction error [N m]
        self.J = [0.0] * n  # cost (55)
        self.J_int = [0.0] * n  # the forgetting integral of (55)
        self.th1_now = [0.0] * n  # theta_hat_j(t_k), the estimates this step's torque used
        self.th2_now = [0.0] * n
        self.th3_now = [0.0] * n
        self.reset()

    def reset(self) -> None:
        """Restore every estimate to its initial value, zero costs, integrals and filters."""
        for j, th in enumerate(self.initial_models):
            self.th1[j], self.th2[j], self.th3[j] = th
            self.th1_now[j], self.th2_now[j], self.th3_now[j] = th
            self.e1[j] = self.e2[j] = self.J[j] = self.J_int[j] = 0.0
        self.active = self.initial_active  # index into the bank, from 0
        self.n_switches = 0.0  # float: an int counter above 256 would allocate on every switch
        self.switched = False  # True on a step where the active model changed
        self.countdown = 0.0  # steps to the next instant of the switching sequence; 0 means "now"
        self.filter.reset()
        self._started = False  # the first step starts the integral of e_v at zero
        self.e_v = 0.0  # velocity errors (19) [m/s], [rad/s]
        self.e_w = 0.0
        self.int_e_v = 0.0  # int e_v dt [m], [rad]
        self.int_e_w = 0.0
        self.s_v = 0.0  # PI-filtered error (18)
        self.s_w = 0.0
        # Y2 entries: [[a_r1, 0, y2_13], [0, a_r2, y2_23]]
        self.a_r1 = 0.0
        self.a_r2 = 0.0
        self.y2_13 = 0.0
        self.y2_23 = 0.0
        self.tau_v = 0.0  # commanded tau_bar (39) [N], [N m]
        self.tau_w = 0.0
        self.tau_v_applied = 0.0  # torque actually applied over the coming period (set by the caller)
        self.tau_w_applied = 0.0

    @property
    def switches(self) -> int:
        """Switches since the last reset."""
        return int(self.n_switches)

    def step(self, v_d: float, w_d: float, v_d_dot: float, w_d_dot: float, v: float, w: float) -> None:
        """One control period at t_k: errors, Y2, identification, costs, switching, torque, updates.

        Inputs: desired and measured velocities [m/s, rad/s] and the analytic v_d_dot [m/s^2, rad/s^2].
        Output: ``tau_v``, ``tau_w`` (tau_bar of the active model, (39)/(42)); the caller must set
        ``tau_v_applied``/``tau_w_applied`` to what actually reaches the wheels (after any saturation).
        """
        f = self.filter
        f.update(v, w, self.tau_v_applied, self.tau_w_applied)
        y11 = f.y11
        y13 = f.y13
        y22 = f.y22
        y23 = f.y23
        tf_v = f.tau_v_f
        tf_w = f.tau_w_f

        # (19), (18): trapezoidal integral of e_v (decision D11).
        e_v = v_d - v
        e_w = w_d - w
        h2 = 0.5 * self.h
        int_v = self.int_e_v + h2 * (e_v + self.e_v) if self._started else 0.0
        int_w = self.int_e_w + h2 * (e_w + self.e_w) if self._started else 0.0
        self._started = True
        lam_v = self.lam_v
        lam_w = self.lam_w
        s_v = e_v + lam_v * int_v
        s_w = e_w + lam_w * int_w
        # (22): Y2 at (v_d, v_d_dot), C_bar at the measured omega (decision D8).
        a_r1 = v_d_dot + lam_v * e_v
        a_r2 = w_d_dot + lam_w * e_w
        y2_13 = w * (w_d + lam_w * int_w)
        y2_23 = -w * (v_d + lam_v * int_v)

        # Direct term of (37), common to every model (decision D13): Y2^T s.
        d1 = a_r1 * s_v
        d2 = a_r2 * s_w
        d3 = y2_13 * s_v + y2_23 * s_w

        # One pass over the bank: (38) prediction error, (55) cost, and the (37) update, all at t_k.
        # The estimates used by this step's torque are kept in th*_now before they are overwritten.
        th1 = self.th1
        th2 = self.th2
        th3 = self.th3
        now1 = self.th1_now
        now2 = self.th2_now
        now3 = self.th3_now
        E1 = self.e1
        E2 = self.e2
        J = self.J
        J_int = self.J_int
        decay = self.decay
        h = self.h
        g1_11 = self.g1_11
        g1_12x2 = 2.0 * self.g1_12
        g1_22 = self.g1_22
        g2_11 = self.g2_11
        g2_12x2 = 2.0 * self.g2_12
        g2_22 = self.g2_22
        same_g = self.same_g
        # (37) per model: theta_hat_j += h Gamma (Y1^T e_Ij + Y2^T s); the products of h Gamma with the
        # entries of Y1 and with the direct term are common to all models, so they are formed once here.
        hg1 = self.hg1
        hg2 = self.hg2
        hg3 = self.hg3
        k11 = hg1 * y11
        k22 = hg2 * y22
        k31 = hg3 * y13
        k32 = hg3 * y23
        c1 = hg1 * d1
        c2 = hg2 * d2
        c3 = hg3 * d3
        project = self.project
        lo1, lo2, lo3 = self.lo
        hi1, hi2, hi3 = self.hi
        n = self.n
        j = 0
        while j < n:
            t1 = th1[j]
            t2 = th2[j]
            t3 = th3[j]
            e1 = tf_v - (y11 * t1 + y13 * t3)
            e2 = tf_w - (y22 * t2 + y23 * t3)
            E1[j] = e1
            E2[j] = e2
            q2 = e1 * (g2_11 * e1 + g2_12x2 * e2) + g2_22 * e2 * e2
            ji = decay * J_int[j] + h * q2
            J_int[j] = ji
            J[j] = (q2 if same_g else e1 * (g1_11 * e1 + g1_12x2 * e2) + g1_22 * e2 * e2) + ji
            now1[j] = t1
            now2[j] = t2
            now3[j] = t3
            # (37), forward Euler (decision D12).
            t1 += k11 * e1 + c1
            t2 += k22 * e2 + c2
            t3 += k31 * e1 + k32 * e2 + c3
            if project:
                # Box projection: with a diagonal Gamma, clipping each entry is the Gamma-weighted projection.
                t1 = min(max(t1, lo1), hi1)
                t2 = min(max(t2, lo2), hi2)
                t3 = min(max(t3, lo3), hi3)
            th1[j] = t1
            th2[j] = t2
            th3[j] = t3
            j += 1

        # (42)-(43): switch only at t = k T_min, to the lowest cost if strictly lower (decision D9).
        a = self.active
        self.switched = False
        if self.countdown <= 0.0:
            self.countdown = self.switch_every
            best = a
            best_J = J[a]
            j = 0
            while j < n:
                if J[j] < best_J:
                    best_J = J[j]
                    best = j
                j += 1
            if best != a:
                a = best
                self.active = a
                self.n_switches += 1.0
                self.switched = True
        self.countdown -= 1.0

        # (39): the active model's torque, with its estimate at t_k (before this period's update).
        self.tau_v = a_r1 * now1[a] + y2_13 * now3[a] + self.Kv_v * s_v
        self.tau_w = a_r2 * now2[a] + y2_23 * now3[a] + self.Kv_w * s_w

        self.e_v = e_v
        self.e_w = e_w
        self.int_e_v = int_v
        self.int_e_w = int_w
        self.s_v = s_v
        self.s_w = s_w
        self.a_r1 = a_r1
        self.a_r2 = a_r2
        self.y2_13 = y2_13
        self.y2_23 = y2_23
