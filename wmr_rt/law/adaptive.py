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


class IdentModel:
    """One identification model j of the bank (Section 3.3): its estimate, prediction error and cost.

    theta_hat = [m, I, m_c d] is the estimate updated by (37); e_I1, e_I2 are the entries of the
    identification error e_Ij (38) [N], [N m]; J is the cost (55) and J_int its forgetting integral.
    """

    __slots__ = ("J", "J_int", "e_I1", "e_I2", "theta_hat", "theta_hat_0")

    def __init__(self, theta_hat_0: tuple[float, ...]) -> None:
        self.theta_hat_0 = theta_hat_0  # the initial estimate [m, I, m_c d] (the bank's configuration)
        self.theta_hat = list(theta_hat_0)  # lists of floats: read and written in place, no temporaries
        self.e_I1 = 0.0
        self.e_I2 = 0.0
        self.J = 0.0
        self.J_int = 0.0

    def reset(self) -> None:
        """The initial estimate, zero error and cost."""
        th = self.theta_hat_0
        self.theta_hat[0], self.theta_hat[1], self.theta_hat[2] = th
        self.e_I1 = 0.0
        self.e_I2 = 0.0
        self.J = 0.0
        self.J_int = 0.0


class ModelBank:
    """The N adaptive identification models, their costs, and dwell-time switching. N = 1 is the single model.

    :meth:`step` runs one method per equation: the filter (29)/(36), the tracking error (18)-(21), the regressor
    Y2 (22), the identification error (38), the cost (55), the switching rule (42)-(43), the torque (39) and last
    the update law (37), so that the torque at t_k uses the active model's theta_hat(t_k). Every quantity lives in
    a preallocated attribute (the models' in :class:`IdentModel`); the methods only overwrite them.
    """

    def __init__(self, cfg: ControllerConfig) -> None:
        h = cfg.period
        self.h = h
        dyn = cfg.dynamic
        self.lam_v, self.lam_w = dyn.lam  # lambda = diag(lam) of (18)
        self.Kv_v, self.Kv_w = dyn.K_v  # K_v of (39)
        # h*Gamma, precomputed: the update is forward Euler over one period (decision D12).
        self.hGamma = tuple(h * g for g in dyn.Gamma)
        sw = cfg.switching
        (self.G1_11, self.G1_12), (_, self.G1_22) = sw.G1
        (self.G2_11, self.G2_12), (_, self.G2_22) = sw.G2
        self.same_G = sw.G1 == sw.G2  # then one quadratic form serves both terms of (55)
        self.decay = math.exp(-sw.forgetting * h)  # exp(-lambda_J h) of (55)
        self.switch_every = float(cfg.switch_every)  # T_min / h; a float countdown: an int above 256 would allocate
        proj = cfg.projection
        self.project = proj.enabled
        self.theta_min = tuple(proj.theta_min) if proj.enabled else (-math.inf,) * 3
        self.theta_max = tuple(proj.theta_max) if proj.enabled else (math.inf,) * 3
        self.initial_active = cfg.bank.initial_active - 1
        self.direct = True  # the direct term Y2^T s of (37); kind "hybrid" runs without it (decision D84)
        self.filter = IdentificationFilter(dyn.alpha, h)
        self.models = tuple(IdentModel(tuple(m)) for m in cfg.bank.models)
        self.n = len(self.models)
        self.reset()

    def reset(self) -> None:
        """Restore every estimate to its initial value, zero costs, integrals and filters."""
        for model in self.models:
            model.reset()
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
        # Y2 entries: [[a_r1, 0, Y2_13], [0, a_r2, Y2_23]]
        self.a_r1 = 0.0
        self.a_r2 = 0.0
        self.Y2_13 = 0.0
        self.Y2_23 = 0.0
        self.tau_v = 0.0  # commanded tau_bar (39) [N], [N m]
        self.tau_w = 0.0
        self.ff_v = 0.0  # its model part Y2 theta_hat_a [N], [N m]
        self.ff_w = 0.0
        self.tau_v_applied = 0.0  # torque actually applied over the coming period (set by the caller)
        self.tau_w_applied = 0.0

    @property
    def switches(self) -> int:
        """Switches since the last reset."""
        return int(self.n_switches)

    @property
    def active_model(self) -> IdentModel:
        """The active identification model."""
        return self.models[self.active]

    def step(self, v_d: float, w_d: float, v_d_dot: float, w_d_dot: float, v: float, w: float) -> None:
        """One control period at t_k: filter, errors, Y2, identification, costs, switching, torque, updates.

        Inputs: desired and measured velocities [m/s, rad/s] and the analytic v_d_dot [m/s^2, rad/s^2].
        Output: ``tau_v``, ``tau_w`` (tau_bar of the active model, (39)/(42)); the caller must set
        ``tau_v_applied``/``tau_w_applied`` to what actually reaches the wheels (after any saturation).
        """
        self.filter.update(v, w, self.tau_v_applied, self.tau_w_applied)  # (29), (36): Y1, tau_bar_f
        self.tracking_error(v_d, w_d, v, w)  # (18)-(21): e_v, int e_v, s
        self.regressor(v_d, w_d, v_d_dot, w_d_dot, w)  # (22): Y2
        self.identification_error()  # (38): e_Ij
        self.cost()  # (55): J_j
        self.switched = False
        if self.countdown <= 0.0:  # an instant t = k T_min of the switching sequence
            self.switching_rule()  # (42)-(43)
        self.countdown -= 1.0  # steps to the next instant
        self.torque()  # (39): tau_bar
        self.update_law()  # (37): theta_hat_j

    def tracking_error(self, v_d: float, w_d: float, v: float, w: float) -> None:
        r"""(18)-(21): the velocity error, its trapezoidal integral (decision D11) and the PI-filtered error s.

        .. math:: e_v = v_d - v, \quad s = e_v + \lambda \int_0^t e_v \, dt
        """
        e_v = v_d - v
        e_w = w_d - w
        if self._started:
            h2 = 0.5 * self.h
            int_v = self.int_e_v + h2 * (e_v + self.e_v)
            int_w = self.int_e_w + h2 * (e_w + self.e_w)
        else:
            int_v = int_w = 0.0
            self._started = True
        self.e_v = e_v
        self.e_w = e_w
        self.int_e_v = int_v
        self.int_e_w = int_w
        self.s_v = e_v + self.lam_v * int_v
        self.s_w = e_w + self.lam_w * int_w

    def regressor(self, v_d: float, w_d: float, v_d_dot: float, w_d_dot: float, w: float) -> None:
        r"""(22): the entries of Y2 at (v_d, v_d_dot), C_bar at the measured omega (decision D8).

        .. math:: Y_2 = \begin{bmatrix} a_{r1} & 0 & \omega v_{r2} \\ 0 & a_{r2} & -\omega v_{r1}
            \end{bmatrix}, \quad a_r = \dot v_d + \lambda e_v, \quad v_r = v_d + \lambda \int e_v \, dt
        """
        lam_v = self.lam_v
        lam_w = self.lam_w
        self.a_r1 = v_d_dot + lam_v * self.e_v
        self.a_r2 = w_d_dot + lam_w * self.e_w
        self.Y2_13 = w * (w_d + lam_w * self.int_e_w)
        self.Y2_23 = -w * (v_d + lam_v * self.int_e_v)

    def identification_error(self) -> None:
        r"""(38): each model's prediction error of the filtered torque (filter (29), Y1 of (36)).

        .. math:: e_{Ij} = \bar\tau_f - Y_1 \hat\theta_j
        """
        f = self.filter
        Y1_11 = f.y11
        Y1_13 = f.y13
        Y1_22 = f.y22
        Y1_23 = f.y23
        tau_v_f = f.tau_v_f
        tau_w_f = f.tau_w_f
        models = self.models
        n = self.n
        j = 0
        while j < n:  # not a for loop: its iterator would be an allocation per step
            model = models[j]
            th = model.theta_hat
            th_3 = th[2]
            model.e_I1 = tau_v_f - (Y1_11 * th[0] + Y1_13 * th_3)
            model.e_I2 = tau_w_f - (Y1_22 * th[1] + Y1_23 * th_3)
            j += 1

    def cost(self) -> None:
        r"""(55): each model's cost, the instantaneous term plus the forgetting integral (rectangle rule, D10).

        .. math:: J_j = e_{Ij}^T G_1 e_{Ij} + \int_0^t e^{-\lambda_J (t - \tau)} e_{Ij}^T G_2 e_{Ij} \, d\tau
        """
        decay = self.decay
        h = self.h
        G1_11 = self.G1_11
        G1_12x2 = 2.0 * self.G1_12
        G1_22 = self.G1_22
        G2_11 = self.G2_11
        G2_12x2 = 2.0 * self.G2_12
        G2_22 = self.G2_22
        same_G = self.same_G
        models = self.models
        n = self.n
        j = 0
        while j < n:
            model = models[j]
            e1 = model.e_I1
            e2 = model.e_I2
            q2 = e1 * (G2_11 * e1 + G2_12x2 * e2) + G2_22 * e2 * e2
            J_int = decay * model.J_int + h * q2
            model.J_int = J_int
            model.J = (q2 if same_G else e1 * (G1_11 * e1 + G1_12x2 * e2) + G1_22 * e2 * e2) + J_int
            j += 1

    def update_law(self) -> None:
        r"""(37): each model's estimate, forward Euler over one period (D12), with the direct term Y2^T s common to
        every model (D13); then the box projection (with a diagonal Gamma, clipping each entry is the
        Gamma-weighted projection). It runs after the torque (39), which uses theta_hat_j(t_k).

        .. math:: \hat\theta_j \leftarrow \hat\theta_j + h \Gamma (Y_1^T e_{Ij} + Y_2^T s)
        """
        f = self.filter
        hG_1, hG_2, hG_3 = self.hGamma
        s_v = self.s_v if self.direct else 0.0
        s_w = self.s_w if self.direct else 0.0
        # h Gamma Y1^T, entry by entry (the others are structurally zero), and h Gamma Y2^T s: common to all models.
        hGY1_11 = hG_1 * f.y11
        hGY1_22 = hG_2 * f.y22
        hGY1_31 = hG_3 * f.y13
        hGY1_32 = hG_3 * f.y23
        hGY2s_1 = hG_1 * (self.a_r1 * s_v)
        hGY2s_2 = hG_2 * (self.a_r2 * s_w)
        hGY2s_3 = hG_3 * (self.Y2_13 * s_v + self.Y2_23 * s_w)
        project = self.project
        lo_1, lo_2, lo_3 = self.theta_min
        hi_1, hi_2, hi_3 = self.theta_max
        models = self.models
        n = self.n
        j = 0
        while j < n:
            model = models[j]
            th = model.theta_hat
            e1 = model.e_I1
            e2 = model.e_I2
            th_1 = th[0] + (hGY1_11 * e1 + hGY2s_1)
            th_2 = th[1] + (hGY1_22 * e2 + hGY2s_2)
            th_3 = th[2] + (hGY1_31 * e1 + hGY1_32 * e2 + hGY2s_3)
            if project:
                th_1 = min(max(th_1, lo_1), hi_1)
                th_2 = min(max(th_2, lo_2), hi_2)
                th_3 = min(max(th_3, lo_3), hi_3)
            th[0] = th_1
            th[1] = th_2
            th[2] = th_3
            j += 1

    def switching_rule(self) -> None:
        r"""(42)-(43): at the instants t = k T_min of the switching sequence only, the lowest-cost model becomes
        active if its cost is strictly lower than the active one's (decision D9).

        .. math:: a \leftarrow \arg\min_j J_j(k T_{min}) \text{ if } \min_j J_j < J_a

        :meth:`step` calls it at those instants (its countdown at 0); it restarts the countdown to the next one.
        """
        self.countdown = self.switch_every
        models = self.models
        a = self.active
        best = a
        best_J = models[a].J
        n = self.n
        j = 0
        while j < n:
            J_j = models[j].J
            if J_j < best_J:
                best_J = J_j
                best = j
            j += 1
        if best != a:
            self.active = best
            self.n_switches += 1.0
            self.switched = True

    def torque(self) -> None:
        r"""(39): the active model's torque, with its estimate at t_k (the update (37) of this period comes after).

        .. math:: \bar\tau = Y_2 \hat\theta_a + K_v s
        """
        th = self.models[self.active].theta_hat
        th_3 = th[2]
        ff_v = self.a_r1 * th[0] + self.Y2_13 * th_3  # the model part Y2 theta_hat_a (kind "hybrid"'s feed-forward)
        ff_w = self.a_r2 * th[1] + self.Y2_23 * th_3
        self.ff_v = ff_v
        self.ff_w = ff_w
        self.tau_v = ff_v + self.Kv_v * self.s_v
        self.tau_w = ff_w + self.Kv_w * self.s_w
