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
from wmr_rt.law.friction import FrictionBasis

_tanh = math.tanh  # module globals: cheaper per step than the attributes of math
_INF = math.inf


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

    theta_hat = [m, I, m_c d] is the estimate updated by (37) (with the friction terms, D83, then [f_v,R, f_v,L, f_c,R,
    f_c,L]); e_I1, e_I2 are the entries of the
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
        theta_hat = self.theta_hat
        for i in range(len(th)):  # 3 entries, 7 with the friction terms (D83)
            theta_hat[i] = th[i]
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
        self.n_theta = len(cfg.bank.models[0])  # entries of each theta_hat_j: 3, 7 with the friction terms (D83)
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


# --- friction in the law: an extension of the paper (opt-in, decision D83, docs/law-friction.md) ------------------


class FrictionIdentificationFilter(IdentificationFilter):
    """:class:`IdentificationFilter` plus the friction columns of Y1 (36), extended (D83): the basis [q'_R, q'_L,
    s_R, s_L] of :mod:`wmr_rt.law.friction` at the measured speeds, through alpha/(s + alpha) with the same
    first-order-hold weights (friction has no derivative: filtering (10) leaves it filtered, not differentiated).

        Y1_f = (1/r) [[x_qR, x_qL, x_sR, x_sL], [b x_qR, -b x_qL, b x_sR, -b x_sL]],   x = the filtered basis

    Like (omega^2)_f and (omega v)_f, the filtered basis starts at zero on the first sample.
    """

    def __init__(self, alpha: float, h: float, r: float, b: float, width: float) -> None:
        basis = FrictionBasis(r, b, width)  # checks the width; its constants for :meth:`update`
        self.fb_b = basis.b
        self.fb_inv_r = basis.inv_r
        self.fb_inv_w = basis.inv_w
        super().__init__(alpha, h)

    def reset(self) -> None:
        """Zero the filter states, the friction columns' too."""
        IdentificationFilter.reset(self)
        self.x_qR = 0.0  # filtered q'_R, q'_L [rad/s]
        self.x_qL = 0.0
        self.x_sR = 0.0  # filtered tanh(q'_i / w)
        self.x_sL = 0.0
        self.qR_prev = 0.0
        self.qL_prev = 0.0
        self.sR_prev = 0.0
        self.sL_prev = 0.0

    def update(self, v: float, w: float, tau_v_applied: float, tau_w_applied: float) -> None:
        """:meth:`IdentificationFilter.update`, and the filtered friction basis at the measured v, omega.

        Written out in one body, the base filter's expressions and :meth:`FrictionBasis.update`'s in their order (the
        same values to the last bit, ``tests/test_friction.py``): two calls and the basis's stores cost more here
        than the arithmetic they would hold.
        """
        bw = self.fb_b * w  # FrictionBasis.update at (v, omega)
        inv_r = self.fb_inv_r
        q_R = (v + bw) * inv_r
        q_L = (v - bw) * inv_r
        inv_w = self.fb_inv_w
        s_R = _tanh(q_R * inv_w)
        s_L = _tanh(q_L * inv_w)
        if not self.started:
            self.started = True
            self.v_f = v
            self.w_f = w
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
            self.x_qR = beta * self.x_qR + cp * self.qR_prev + cn * q_R
            self.x_qL = beta * self.x_qL + cp * self.qL_prev + cn * q_L
            self.x_sR = beta * self.x_sR + cp * self.sR_prev + cn * s_R
            self.x_sL = beta * self.x_sL + cp * self.sL_prev + cn * s_L
        self.v_prev = v
        self.w_prev = w
        self.qR_prev = q_R
        self.qL_prev = q_L
        self.sR_prev = s_R
        self.sL_prev = s_L
        a = self.alpha
        self.y11 = a * (v - self.v_f)
        self.y13 = self.ww_f
        self.y22 = a * (w - self.w_f)
        self.y23 = -self.wv_f


class FrictionModelBank(ModelBank):
    """:class:`ModelBank` with per-wheel viscous and smoothed Coulomb friction in the model (an extension of the
    paper, opt-in with ``[controller.dynamic] friction = true``; decision D83, derivation in docs/law-friction.md).

    theta = [m, I, m_c d, f_v,R, f_v,L, f_c,R, f_c,L]; every equation covers the four friction entries:

    - Y2 (22) gains Y_f at the wheel speeds of the reference velocity v_r = v_d + lambda int e_v (D83):
      q_r,R = (v_r1 + b v_r2) / r, q_r,L = (v_r1 - b v_r2) / r, columns (1/r) [q_r,i, tanh(q_r,i / w)] and
      +-b times them in the tau_omega row;
    - Y1 (36) gains the filtered basis at the measured speeds (:class:`FrictionIdentificationFilter`);
    - the identification error (38), the cost (55) and the switching (42)-(43) through e_Ij;
    - the torque (39) Y2 theta_hat_a + K_v s, the update law (37) and the box projection over all 7 entries.

    With s_R = (s_v + b s_omega) / r and e_R = (e_I1 + b e_I2) / r (the wheel maps B_bar^T of s and e_Ij), and L
    with -b, the friction rows of (37) are h Gamma_k (x_k e_i + q_k s_i): x the filtered measured basis, q the
    reference one, i the column's wheel.

    :meth:`step` computes all of it in one body with one pass over the models (the friction step's cost, issue 27);
    the per-equation methods below are what :meth:`ModelBank.step` calls on this class, the reference the step is
    checked against to the last bit.
    """

    def __init__(self, cfg: ControllerConfig, r: float, b: float) -> None:
        dyn = cfg.dynamic
        if not dyn.friction:
            raise ValueError("FrictionModelBank: the configuration's [controller.dynamic] friction is off")
        self.r = r
        self.b = b
        self.inv_r = 1.0 / r
        self.b_over_r = b / r
        self.inv_w = FrictionBasis(r, b, dyn.coulomb_width).inv_w  # 1 / w, the width checked by the basis
        super().__init__(cfg)
        self.ffilter = FrictionIdentificationFilter(dyn.alpha, cfg.period, r, b, dyn.coulomb_width)
        self.filter = self.ffilter
        if not self.project:
            self.theta_min = (-math.inf,) * 7
            self.theta_max = (math.inf,) * 7
        # The constants step reads, fixed at construction: one tuple to unpack per step instead of an attribute load
        # each (the filter, its constants and the basis's; those of (18)-(22), (39), (42)-(43); of (55), 2 G_12 as
        # ModelBank.cost forms it; of (37)); (55)'s G1 and the box in their own, unpacked by the passes that use them.
        f, hG, lo, hi = self.ffilter, self.hGamma, self.theta_min, self.theta_max
        self.step_constants = (
            f, self.b, self.inv_r, self.b_over_r, self.inv_w, f.alpha, f.beta, f.c_prev, f.c_now, f.c_zoh,
            self.h, self.Kv_v, self.Kv_w, self.models, self.n, self.switch_every,
            self.decay, self.G2_11, 2.0 * self.G2_12, self.G2_22, self.same_G,
            hG[0], hG[1], hG[2], hG[3], hG[4], hG[5], hG[6], self.project,
        )  # fmt: skip
        self.G1_constants = (self.G1_11, 2.0 * self.G1_12, self.G1_22)
        self.box_constants = (
            lo[0], lo[1], lo[2], lo[3], lo[4], lo[5], lo[6], hi[0], hi[1], hi[2], hi[3], hi[4], hi[5], hi[6],
        )  # fmt: skip
        self.reset()

    def reset(self) -> None:
        """:meth:`ModelBank.reset`, and Y2's friction basis at zero."""
        ModelBank.reset(self)
        # Y2's friction basis at the reference wheel speeds (:meth:`regressor`): q_r,R, q_r,L [rad/s], tanh(q_r,i / w)
        self.q_rR = 0.0
        self.q_rL = 0.0
        self.s_rR = 0.0
        self.s_rL = 0.0

    def step(self, v_d: float, w_d: float, v_d_dot: float, w_d_dot: float, v: float, w: float) -> None:
        r""":meth:`ModelBank.step`'s equations with the same arithmetic (the same values to the last bit,
        ``tests/test_friction.py``), in one body and one pass over the models: the filter (29)/(36)
        (:meth:`FrictionIdentificationFilter.update`), the tracking error (18)-(21) (:meth:`ModelBank.tracking_error`),
        Y2 (22) (:meth:`regressor`), then per model (38) (:meth:`identification_error`), (55) (:meth:`ModelBank.cost`)
        and (37) (:meth:`update_law`), the expressions of the per-equation methods in their order. The filter's state
        and outputs are still stored on ``self.filter``, every quantity of the step on ``self`` and the models.

        The torque (39) uses the active model's theta_hat(t_k). Between the instants of the switching sequence the
        active model is fixed, so the torque comes before the pass. At an instant the rule (42)-(43) needs every cost
        first: the pass keeps the lowest cost so far (the first model to reach it) and its model's estimate before
        the update (a tuple of floats: the interpreter's free list, no allocation), the active model's estimate
        unpacked before the pass; after it the rule and the torque run. The same choice as
        :meth:`ModelBank.switching_rule`, whose scan from the active model's cost picks the first model with the
        lowest cost if that cost is strictly lower than the active one's. One model: the rule can choose no other, it
        only restarts the countdown.

        The pass is written four times, for speed (issue 27's 1.3x at N = 10): between instants or at one, with or
        without the box. Without the box each new estimate is stored as it is formed, ``th[k] = th_k + (step)``, the
        value of update_law's ``th_k += step``; between instants without the box J_j is q_G2 + J_int of (55) and,
        with G1 != G2, completed with G1's term after the pass. The constants come from tuples fixed at construction
        (:attr:`step_constants`; G1's and the box's unpacked only by the passes that use them): one unpack instead
        of an attribute load each. ``lam`` and ``direct`` are read from ``self`` each step (kind "hybrid" sets them
        after construction, D84).

        .. math:: e_{Ij} = \bar\tau_f - Y_1 \hat\theta_j, \quad J_j = e_{Ij}^T G_1 e_{Ij} + \int_0^t e^{-\lambda_J
            (t - \tau)} e_{Ij}^T G_2 e_{Ij} \, d\tau, \quad \hat\theta_j \leftarrow \hat\theta_j + h \Gamma (Y_1^T
            e_{Ij} + Y_2^T s)
        """
        (
            f, b, inv_r, b_r, inv_w, alpha, beta, cp, cn, cz, h, Kv_v, Kv_w, models, n, switch_every,
            decay, G2_11, G2_12x2, G2_22, same_G, hG_1, hG_2, hG_3, hG_4, hG_5, hG_6, hG_7, project,
        ) = self.step_constants  # fmt: skip
        # (29), (36), as FrictionIdentificationFilter.update: the basis at the measured speeds, then the filters
        bw = b * w  # FrictionBasis.update at (v, omega)
        qm_R = (v + bw) * inv_r
        qm_L = (v - bw) * inv_r
        sm_R = _tanh(qm_R * inv_w)
        sm_L = _tanh(qm_L * inv_w)
        if f.started:
            vp = f.v_prev
            wp = f.w_prev
            v_f = beta * f.v_f + cp * vp + cn * v
            w_f = beta * f.w_f + cp * wp + cn * w
            ww_f = beta * f.ww_f + cp * (wp * wp) + cn * (w * w)
            wv_f = beta * f.wv_f + cp * (wp * vp) + cn * (w * v)
            tau_v_f = beta * f.tau_v_f + cz * self.tau_v_applied
            tau_w_f = beta * f.tau_w_f + cz * self.tau_w_applied
            x_qR = beta * f.x_qR + cp * f.qR_prev + cn * qm_R
            x_qL = beta * f.x_qL + cp * f.qL_prev + cn * qm_L
            x_sR = beta * f.x_sR + cp * f.sR_prev + cn * sm_R
            x_sL = beta * f.x_sL + cp * f.sL_prev + cn * sm_L
            f.v_f = v_f
            f.w_f = w_f
            f.ww_f = ww_f
            f.wv_f = wv_f
            f.tau_v_f = tau_v_f
            f.tau_w_f = tau_w_f
            f.x_qR = x_qR
            f.x_qL = x_qL
            f.x_sR = x_sR
            f.x_sL = x_sL
        else:
            f.started = True
            f.v_f = v_f = v
            f.w_f = w_f = w
            ww_f = f.ww_f
            wv_f = f.wv_f
            tau_v_f = f.tau_v_f
            tau_w_f = f.tau_w_f
            x_qR = f.x_qR
            x_qL = f.x_qL
            x_sR = f.x_sR
            x_sL = f.x_sL
        f.v_prev = v
        f.w_prev = w
        f.qR_prev = qm_R
        f.qL_prev = qm_L
        f.sR_prev = sm_R
        f.sL_prev = sm_L
        Y1_11 = alpha * (v - v_f)
        Y1_13 = ww_f
        Y1_22 = alpha * (w - w_f)
        Y1_23 = -wv_f
        f.y11 = Y1_11
        f.y13 = Y1_13
        f.y22 = Y1_22
        f.y23 = Y1_23
        # (18)-(21), as ModelBank.tracking_error
        e_v = v_d - v
        e_w = w_d - w
        if self._started:
            h2 = 0.5 * h
            int_v = self.int_e_v + h2 * (e_v + self.e_v)
            int_w = self.int_e_w + h2 * (e_w + self.e_w)
        else:
            int_v = int_w = 0.0
            self._started = True
        self.e_v = e_v
        self.e_w = e_w
        self.int_e_v = int_v
        self.int_e_w = int_w
        lam_v = self.lam_v
        lam_w = self.lam_w
        s_v = e_v + lam_v * int_v
        s_w = e_w + lam_w * int_w
        self.s_v = s_v
        self.s_w = s_w
        # (22), as regressor: Y2's entries and the friction basis at the reference wheel speeds
        a_r1 = v_d_dot + lam_v * e_v
        a_r2 = w_d_dot + lam_w * e_w
        self.a_r1 = a_r1
        self.a_r2 = a_r2
        v_r1 = v_d + lam_v * int_v
        v_r2 = w_d + lam_w * int_w
        Y2_13 = w * v_r2
        Y2_23 = -w * v_r1
        self.Y2_13 = Y2_13
        self.Y2_23 = Y2_23
        bw = b * v_r2
        q_rR = (v_r1 + bw) * inv_r
        q_rL = (v_r1 - bw) * inv_r
        s_rR = _tanh(q_rR * inv_w)
        s_rL = _tanh(q_rL * inv_w)
        self.q_rR = q_rR
        self.q_rL = q_rL
        self.s_rR = s_rR
        self.s_rL = s_rL
        self.switched = False
        active = self.active
        # (37)'s terms common to every model, as update_law forms them (s_v, s_w as the torque has them first)
        if self.direct:
            sd_v = s_v
            sd_w = s_w
        else:  # kind "hybrid": no direct term (D84)
            sd_v = sd_w = 0.0
        hGY1_11 = hG_1 * Y1_11
        hGY1_22 = hG_2 * Y1_22
        hGY1_31 = hG_3 * Y1_13
        hGY1_32 = hG_3 * Y1_23
        hGY2s_1 = hG_1 * (a_r1 * sd_v)
        hGY2s_2 = hG_2 * (a_r2 * sd_w)
        hGY2s_3 = hG_3 * (Y2_13 * sd_v + Y2_23 * sd_w)
        sv_r = inv_r * sd_v
        sw_r = b_r * sd_w
        s_R = sv_r + sw_r
        s_L = sv_r - sw_r
        hGY2s_4 = hG_4 * (q_rR * s_R)
        hGY2s_5 = hG_5 * (q_rL * s_L)
        hGY2s_6 = hG_6 * (s_rR * s_R)
        hGY2s_7 = hG_7 * (s_rL * s_L)
        hGx_4 = hG_4 * x_qR
        hGx_5 = hG_5 * x_qL
        hGx_6 = hG_6 * x_sR
        hGx_7 = hG_7 * x_sL
        if self.countdown > 0.0 or n == 1:
            if self.countdown <= 0.0:  # (42)-(43) with one model: there is nothing to choose
                self.countdown = switch_every
            # (39), as torque_of, with theta_hat_a(t_k)
            th_1, th_2, th_3, th_4, th_5, th_6, th_7 = models[active].theta_hat
            t_R = q_rR * th_4 + s_rR * th_6
            t_L = q_rL * th_5 + s_rL * th_7
            ff_v = a_r1 * th_1 + Y2_13 * th_3 + inv_r * (t_R + t_L)
            ff_w = a_r2 * th_2 + Y2_23 * th_3 + b_r * (t_R - t_L)
            self.ff_v = ff_v
            self.ff_w = ff_w
            self.tau_v = ff_v + Kv_v * s_v
            self.tau_w = ff_w + Kv_w * s_w
            self.countdown -= 1.0
            j = 0
            if not project:
                # The pass, (38), (55) and (37), each new estimate stored as it is formed (th_k + its step is the
                # th_k += of update_law). J_j with G1 = G2; otherwise it is completed after the pass.
                while j < n:  # not a for loop: its iterator would be an allocation per step
                    model = models[j]
                    th = model.theta_hat
                    th_1, th_2, th_3, th_4, th_5, th_6, th_7 = th
                    # (38)
                    f_R = x_qR * th_4 + x_sR * th_6
                    f_L = x_qL * th_5 + x_sL * th_7
                    e1 = tau_v_f - (Y1_11 * th_1 + Y1_13 * th_3 + inv_r * (f_R + f_L))
                    e2 = tau_w_f - (Y1_22 * th_2 + Y1_23 * th_3 + b_r * (f_R - f_L))
                    model.e_I1 = e1
                    model.e_I2 = e2
                    # (55)
                    q2 = e1 * (G2_11 * e1 + G2_12x2 * e2) + G2_22 * e2 * e2
                    J_int = decay * model.J_int + h * q2
                    model.J_int = J_int
                    model.J = q2 + J_int
                    # (37)
                    e1_r = inv_r * e1
                    e2_r = b_r * e2
                    e_R = e1_r + e2_r
                    e_L = e1_r - e2_r
                    th[0] = th_1 + (hGY1_11 * e1 + hGY2s_1)
                    th[1] = th_2 + (hGY1_22 * e2 + hGY2s_2)
                    th[2] = th_3 + (hGY1_31 * e1 + hGY1_32 * e2 + hGY2s_3)
                    th[3] = th_4 + (hGx_4 * e_R + hGY2s_4)
                    th[4] = th_5 + (hGx_5 * e_L + hGY2s_5)
                    th[5] = th_6 + (hGx_6 * e_R + hGY2s_6)
                    th[6] = th_7 + (hGx_7 * e_L + hGY2s_7)
                    j += 1
                if not same_G:  # (55)'s first term with its own G1, as ModelBank.cost has it
                    G1_11, G1_12x2, G1_22 = self.G1_constants
                    j = 0
                    while j < n:
                        model = models[j]
                        e1 = model.e_I1
                        e2 = model.e_I2
                        model.J = e1 * (G1_11 * e1 + G1_12x2 * e2) + G1_22 * e2 * e2 + model.J_int
                        j += 1
                return
            G1_11, G1_12x2, G1_22 = self.G1_constants
            lo_1, lo_2, lo_3, lo_4, lo_5, lo_6, lo_7, hi_1, hi_2, hi_3, hi_4, hi_5, hi_6, hi_7 = self.box_constants
            while j < n:  # the pass with the box
                model = models[j]
                th = model.theta_hat
                th_1, th_2, th_3, th_4, th_5, th_6, th_7 = th
                # (38)
                f_R = x_qR * th_4 + x_sR * th_6
                f_L = x_qL * th_5 + x_sL * th_7
                e1 = tau_v_f - (Y1_11 * th_1 + Y1_13 * th_3 + inv_r * (f_R + f_L))
                e2 = tau_w_f - (Y1_22 * th_2 + Y1_23 * th_3 + b_r * (f_R - f_L))
                model.e_I1 = e1
                model.e_I2 = e2
                # (55)
                q2 = e1 * (G2_11 * e1 + G2_12x2 * e2) + G2_22 * e2 * e2
                J_int = decay * model.J_int + h * q2
                model.J_int = J_int
                model.J = (q2 if same_G else e1 * (G1_11 * e1 + G1_12x2 * e2) + G1_22 * e2 * e2) + J_int
                # (37), then the box as update_law clips it
                e1_r = inv_r * e1
                e2_r = b_r * e2
                e_R = e1_r + e2_r
                e_L = e1_r - e2_r
                th_1 += hGY1_11 * e1 + hGY2s_1
                th_2 += hGY1_22 * e2 + hGY2s_2
                th_3 += hGY1_31 * e1 + hGY1_32 * e2 + hGY2s_3
                th_4 += hGx_4 * e_R + hGY2s_4
                th_5 += hGx_5 * e_L + hGY2s_5
                th_6 += hGx_6 * e_R + hGY2s_6
                th_7 += hGx_7 * e_L + hGY2s_7
                if th_1 < lo_1:
                    th_1 = lo_1
                elif th_1 > hi_1:
                    th_1 = hi_1
                if th_2 < lo_2:
                    th_2 = lo_2
                elif th_2 > hi_2:
                    th_2 = hi_2
                if th_3 < lo_3:
                    th_3 = lo_3
                elif th_3 > hi_3:
                    th_3 = hi_3
                if th_4 < lo_4:
                    th_4 = lo_4
                elif th_4 > hi_4:
                    th_4 = hi_4
                if th_5 < lo_5:
                    th_5 = lo_5
                elif th_5 > hi_5:
                    th_5 = hi_5
                if th_6 < lo_6:
                    th_6 = lo_6
                elif th_6 > hi_6:
                    th_6 = hi_6
                if th_7 < lo_7:
                    th_7 = lo_7
                elif th_7 > hi_7:
                    th_7 = hi_7
                th[0] = th_1
                th[1] = th_2
                th[2] = th_3
                th[3] = th_4
                th[4] = th_5
                th[5] = th_6
                th[6] = th_7
                j += 1
            return
        # An instant t = k T_min of the switching sequence with models to choose from: the pass keeps the active
        # model's theta_hat(t_k) (unpacked before it) and the lowest cost so far with its model's theta_hat(t_k) (a
        # tuple: a float tuple of the interpreter's free list, no allocation), for (42)-(43) and (39) after it.
        a_1, a_2, a_3, a_4, a_5, a_6, a_7 = models[active].theta_hat
        theta_low = (a_1, a_2, a_3, a_4, a_5, a_6, a_7)
        J_low = _INF
        low = active
        G1_11, G1_12x2, G1_22 = self.G1_constants
        j = 0
        if not project:
            while j < n:
                model = models[j]
                th = model.theta_hat
                th_1, th_2, th_3, th_4, th_5, th_6, th_7 = th
                # (38)
                f_R = x_qR * th_4 + x_sR * th_6
                f_L = x_qL * th_5 + x_sL * th_7
                e1 = tau_v_f - (Y1_11 * th_1 + Y1_13 * th_3 + inv_r * (f_R + f_L))
                e2 = tau_w_f - (Y1_22 * th_2 + Y1_23 * th_3 + b_r * (f_R - f_L))
                model.e_I1 = e1
                model.e_I2 = e2
                # (55)
                q2 = e1 * (G2_11 * e1 + G2_12x2 * e2) + G2_22 * e2 * e2
                J_int = decay * model.J_int + h * q2
                model.J_int = J_int
                J_j = (q2 if same_G else e1 * (G1_11 * e1 + G1_12x2 * e2) + G1_22 * e2 * e2) + J_int
                model.J = J_j
                if J_j < J_low:  # (42): the first model with the lowest cost so far
                    J_low = J_j
                    low = j
                    theta_low = (th_1, th_2, th_3, th_4, th_5, th_6, th_7)
                # (37), each new estimate stored as it is formed (th_k + its step: update_law's th_k +=)
                e1_r = inv_r * e1
                e2_r = b_r * e2
                e_R = e1_r + e2_r
                e_L = e1_r - e2_r
                th[0] = th_1 + (hGY1_11 * e1 + hGY2s_1)
                th[1] = th_2 + (hGY1_22 * e2 + hGY2s_2)
                th[2] = th_3 + (hGY1_31 * e1 + hGY1_32 * e2 + hGY2s_3)
                th[3] = th_4 + (hGx_4 * e_R + hGY2s_4)
                th[4] = th_5 + (hGx_5 * e_L + hGY2s_5)
                th[5] = th_6 + (hGx_6 * e_R + hGY2s_6)
                th[6] = th_7 + (hGx_7 * e_L + hGY2s_7)
                j += 1
        else:
            lo_1, lo_2, lo_3, lo_4, lo_5, lo_6, lo_7, hi_1, hi_2, hi_3, hi_4, hi_5, hi_6, hi_7 = self.box_constants
            while j < n:
                model = models[j]
                th = model.theta_hat
                th_1, th_2, th_3, th_4, th_5, th_6, th_7 = th
                # (38)
                f_R = x_qR * th_4 + x_sR * th_6
                f_L = x_qL * th_5 + x_sL * th_7
                e1 = tau_v_f - (Y1_11 * th_1 + Y1_13 * th_3 + inv_r * (f_R + f_L))
                e2 = tau_w_f - (Y1_22 * th_2 + Y1_23 * th_3 + b_r * (f_R - f_L))
                model.e_I1 = e1
                model.e_I2 = e2
                # (55)
                q2 = e1 * (G2_11 * e1 + G2_12x2 * e2) + G2_22 * e2 * e2
                J_int = decay * model.J_int + h * q2
                model.J_int = J_int
                J_j = (q2 if same_G else e1 * (G1_11 * e1 + G1_12x2 * e2) + G1_22 * e2 * e2) + J_int
                model.J = J_j
                if J_j < J_low:  # (42): the first model with the lowest cost so far
                    J_low = J_j
                    low = j
                    theta_low = (th_1, th_2, th_3, th_4, th_5, th_6, th_7)
                # (37)
                e1_r = inv_r * e1
                e2_r = b_r * e2
                e_R = e1_r + e2_r
                e_L = e1_r - e2_r
                th_1 += hGY1_11 * e1 + hGY2s_1
                th_2 += hGY1_22 * e2 + hGY2s_2
                th_3 += hGY1_31 * e1 + hGY1_32 * e2 + hGY2s_3
                th_4 += hGx_4 * e_R + hGY2s_4
                th_5 += hGx_5 * e_L + hGY2s_5
                th_6 += hGx_6 * e_R + hGY2s_6
                th_7 += hGx_7 * e_L + hGY2s_7
                if th_1 < lo_1:
                    th_1 = lo_1
                elif th_1 > hi_1:
                    th_1 = hi_1
                if th_2 < lo_2:
                    th_2 = lo_2
                elif th_2 > hi_2:
                    th_2 = hi_2
                if th_3 < lo_3:
                    th_3 = lo_3
                elif th_3 > hi_3:
                    th_3 = hi_3
                if th_4 < lo_4:
                    th_4 = lo_4
                elif th_4 > hi_4:
                    th_4 = hi_4
                if th_5 < lo_5:
                    th_5 = lo_5
                elif th_5 > hi_5:
                    th_5 = hi_5
                if th_6 < lo_6:
                    th_6 = lo_6
                elif th_6 > hi_6:
                    th_6 = hi_6
                if th_7 < lo_7:
                    th_7 = lo_7
                elif th_7 > hi_7:
                    th_7 = hi_7
                th[0] = th_1
                th[1] = th_2
                th[2] = th_3
                th[3] = th_4
                th[4] = th_5
                th[5] = th_6
                th[6] = th_7
                j += 1
        # (42)-(43), then (39) as torque_of with the chosen model's theta_hat(t_k)
        self.countdown = switch_every - 1.0  # the next instant of the sequence, less this step
        if J_low < models[active].J:  # (43): strictly lower than the active model's cost
            self.active = low
            self.n_switches += 1.0
            self.switched = True
            a_1, a_2, a_3, a_4, a_5, a_6, a_7 = theta_low
        t_R = q_rR * a_4 + s_rR * a_6
        t_L = q_rL * a_5 + s_rL * a_7
        ff_v = a_r1 * a_1 + Y2_13 * a_3 + inv_r * (t_R + t_L)
        ff_w = a_r2 * a_2 + Y2_23 * a_3 + b_r * (t_R - t_L)
        self.ff_v = ff_v
        self.ff_w = ff_w
        self.tau_v = ff_v + Kv_v * s_v
        self.tau_w = ff_w + Kv_w * s_w

    def regressor(self, v_d: float, w_d: float, v_d_dot: float, w_d_dot: float, w: float) -> None:
        r"""(22), extended (D83): :meth:`ModelBank.regressor`'s entries, and the friction basis at the wheel speeds
        of v_r = v_d + lambda int e_v.

        .. math:: Y_2 = \begin{bmatrix} a_{r1} & 0 & \omega v_{r2} & q_{rR}/r & q_{rL}/r & s_{rR}/r & s_{rL}/r \\
            0 & a_{r2} & -\omega v_{r1} & b q_{rR}/r & -b q_{rL}/r & b s_{rR}/r & -b s_{rL}/r \end{bmatrix}
        """
        lam_v = self.lam_v
        lam_w = self.lam_w
        self.a_r1 = v_d_dot + lam_v * self.e_v
        self.a_r2 = w_d_dot + lam_w * self.e_w
        v_r1 = v_d + lam_v * self.int_e_v
        v_r2 = w_d + lam_w * self.int_e_w
        self.Y2_13 = w * v_r2
        self.Y2_23 = -w * v_r1
        # FrictionBasis.update at (v_r1, v_r2), written out (its expressions in its order: the same values)
        bw = self.b * v_r2
        inv_r = self.inv_r
        q_R = (v_r1 + bw) * inv_r
        q_L = (v_r1 - bw) * inv_r
        inv_w = self.inv_w
        self.q_rR = q_R
        self.q_rL = q_L
        self.s_rR = _tanh(q_R * inv_w)
        self.s_rL = _tanh(q_L * inv_w)

    def identification_error(self) -> None:
        r"""(38), extended: e_Ij = tau_bar_f - Y1 theta_hat_j with Y1's friction columns (the filtered basis).

        .. math:: e_{Ij} = \bar\tau_f - Y_1 \hat\theta_j - Y_{1f} \hat\theta_{fj}
        """
        f = self.ffilter
        Y1_11 = f.y11
        Y1_13 = f.y13
        Y1_22 = f.y22
        Y1_23 = f.y23
        x_qR = f.x_qR
        x_qL = f.x_qL
        x_sR = f.x_sR
        x_sL = f.x_sL
        inv_r = self.inv_r
        b_r = self.b_over_r
        tau_v_f = f.tau_v_f
        tau_w_f = f.tau_w_f
        models = self.models
        n = self.n
        j = 0
        while j < n:
            model = models[j]
            th_1, th_2, th_3, th_4, th_5, th_6, th_7 = model.theta_hat  # one unpack: cheaper than 7 subscripts
            f_R = x_qR * th_4 + x_sR * th_6  # the filtered friction torque of each wheel [N m]
            f_L = x_qL * th_5 + x_sL * th_7
            model.e_I1 = tau_v_f - (Y1_11 * th_1 + Y1_13 * th_3 + inv_r * (f_R + f_L))
            model.e_I2 = tau_w_f - (Y1_22 * th_2 + Y1_23 * th_3 + b_r * (f_R - f_L))
            j += 1

    def update_law(self) -> None:
        r"""(37), extended: all 7 entries of each estimate, forward Euler (D12), then the box projection.

        .. math:: \hat\theta_j \leftarrow \hat\theta_j + h \Gamma (Y_1^T e_{Ij} + Y_2^T s)
        """
        f = self.ffilter
        hG_1, hG_2, hG_3, hG_4, hG_5, hG_6, hG_7 = self.hGamma
        s_v = self.s_v if self.direct else 0.0  # kind "hybrid": no direct term (D84)
        s_w = self.s_w if self.direct else 0.0
        inv_r = self.inv_r
        b_r = self.b_over_r
        hGY1_11 = hG_1 * f.y11
        hGY1_22 = hG_2 * f.y22
        hGY1_31 = hG_3 * f.y13
        hGY1_32 = hG_3 * f.y23
        hGY2s_1 = hG_1 * (self.a_r1 * s_v)
        hGY2s_2 = hG_2 * (self.a_r2 * s_w)
        hGY2s_3 = hG_3 * (self.Y2_13 * s_v + self.Y2_23 * s_w)
        # The friction rows: h Gamma_k x_k times the wheel's identification error (per model), and the direct term
        # h Gamma_k q_k s_i (common to all models) with s_R, s_L = B_bar^T s.
        sv_r = inv_r * s_v
        sw_r = b_r * s_w
        s_R = sv_r + sw_r
        s_L = sv_r - sw_r
        hGY2s_4 = hG_4 * (self.q_rR * s_R)
        hGY2s_5 = hG_5 * (self.q_rL * s_L)
        hGY2s_6 = hG_6 * (self.s_rR * s_R)
        hGY2s_7 = hG_7 * (self.s_rL * s_L)
        hGx_4 = hG_4 * f.x_qR
        hGx_5 = hG_5 * f.x_qL
        hGx_6 = hG_6 * f.x_sR
        hGx_7 = hG_7 * f.x_sL
        project = self.project
        lo_1, lo_2, lo_3, lo_4, lo_5, lo_6, lo_7 = self.theta_min
        hi_1, hi_2, hi_3, hi_4, hi_5, hi_6, hi_7 = self.theta_max
        models = self.models
        n = self.n
        j = 0
        while j < n:
            model = models[j]
            th = model.theta_hat
            e1 = model.e_I1
            e2 = model.e_I2
            e1_r = inv_r * e1
            e2_r = b_r * e2
            e_R = e1_r + e2_r
            e_L = e1_r - e2_r
            th_1, th_2, th_3, th_4, th_5, th_6, th_7 = th
            th_1 += hGY1_11 * e1 + hGY2s_1
            th_2 += hGY1_22 * e2 + hGY2s_2
            th_3 += hGY1_31 * e1 + hGY1_32 * e2 + hGY2s_3
            th_4 += hGx_4 * e_R + hGY2s_4
            th_5 += hGx_5 * e_L + hGY2s_5
            th_6 += hGx_6 * e_R + hGY2s_6
            th_7 += hGx_7 * e_L + hGY2s_7
            if project:  # the clip min(max(x, lo), hi) as comparisons: builtin calls cost more (same values)
                if th_1 < lo_1:
                    th_1 = lo_1
                elif th_1 > hi_1:
                    th_1 = hi_1
                if th_2 < lo_2:
                    th_2 = lo_2
                elif th_2 > hi_2:
                    th_2 = hi_2
                if th_3 < lo_3:
                    th_3 = lo_3
                elif th_3 > hi_3:
                    th_3 = hi_3
                if th_4 < lo_4:
                    th_4 = lo_4
                elif th_4 > hi_4:
                    th_4 = hi_4
                if th_5 < lo_5:
                    th_5 = lo_5
                elif th_5 > hi_5:
                    th_5 = hi_5
                if th_6 < lo_6:
                    th_6 = lo_6
                elif th_6 > hi_6:
                    th_6 = hi_6
                if th_7 < lo_7:
                    th_7 = lo_7
                elif th_7 > hi_7:
                    th_7 = hi_7
            th[0] = th_1
            th[1] = th_2
            th[2] = th_3
            th[3] = th_4
            th[4] = th_5
            th[5] = th_6
            th[6] = th_7
            j += 1

    def torque(self) -> None:
        r"""(39), extended: the active model's torque with its friction estimate at the reference wheel speeds.

        .. math:: \bar\tau = Y_2 \hat\theta_a + K_v s
        """
        self.torque_of(self.models[self.active].theta_hat)

    def torque_of(self, th: list[float]) -> None:
        """(39) of :meth:`torque` with the estimate ``th`` (the active model's theta_hat(t_k))."""
        th_3 = th[2]
        t_R = self.q_rR * th[3] + self.s_rR * th[5]  # each wheel's friction torque the model expects [N m]
        t_L = self.q_rL * th[4] + self.s_rL * th[6]
        ff_v = self.a_r1 * th[0] + self.Y2_13 * th_3 + self.inv_r * (t_R + t_L)  # Y2 theta_hat_a (hybrid's ff)
        ff_w = self.a_r2 * th[1] + self.Y2_23 * th_3 + self.b_over_r * (t_R - t_L)
        self.ff_v = ff_v
        self.ff_w = ff_w
        self.tau_v = ff_v + self.Kv_v * self.s_v
        self.tau_w = ff_w + self.Kv_w * self.s_w


def make_bank(cfg: ControllerConfig, r: float, b: float) -> ModelBank:
    """The bank the configuration asks for: the paper's :class:`ModelBank`, or with ``[controller.dynamic]
    friction`` the :class:`FrictionModelBank` of the wheel radius ``r`` and half-track ``b`` [m]."""
    if cfg.dynamic.friction:
        return FrictionModelBank(cfg, r, b)
    return ModelBank(cfg)
