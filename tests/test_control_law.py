"""The control law against the paper's equations: (17), (18)-(28), (36)-(39), (55)."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest

from hil.plant import DiffDrivePlant
from hil.scenario import Scenario, load_scenario
from hil.simulator import simulate
from tests.conftest import variant
from tools.numpy_reference import NumpyController
from wmr_rt.config.controller import KinematicGains
from wmr_rt.config.trajectory import make_trajectory
from wmr_rt.law.controller import Controller
from wmr_rt.law.kinematic import KinematicController
from wmr_rt.path.trajectory import FigureEight


def test_kinematic_law_eq_17_by_hand() -> None:
    kin = KinematicController(KinematicGains(k_x=10.0, k_y=10.0, l_x=1.0, l_y=1.0), a=0.3)
    phi = -math.pi / 6
    ref = [2.5, 5.5, 0.6, 0.3, 0.0, 0.0]  # the figure-eight at t = 0
    kin.compute(2.0, 6.5, phi, 0.0, 0.0, ref)
    # (17) by hand: x~ = 2.5 - 2.0 = 0.5, y~ = 5.5 - 6.5 = -1.0; tanh(10 * 0.5) = 0.9999092042625951,
    # tanh(-10) = -0.9999999958776927; u_x = 0.6 + 0.9999092042625951 = 1.5999092042625951,
    # u_y = 0.3 - 0.9999999958776927 = -0.6999999958776927; cos(-pi/6) = sqrt(3)/2 = 0.8660254037844386,
    # sin(-pi/6) = -0.5;
    # v_d = cos phi u_x + sin phi u_y = 1.3855620146399537 + 0.3499999979388464 = 1.7355620125788 [m/s]
    # omega_d = (-sin phi u_x + cos phi u_y) / a = (0.7999546021312975 - 0.6062177790790843) / 0.3
    #         = 0.6457894101740443 [rad/s]
    assert kin.v_d == pytest.approx(1.7355620125788, rel=1e-13)
    assert kin.w_d == pytest.approx(0.6457894101740443, rel=1e-13)
    assert kin.x_tilde == pytest.approx(0.5) and kin.y_tilde == pytest.approx(-1.0)


def test_v_d_dot_is_the_time_derivative_of_v_d() -> None:
    # Along a closed-loop run, the analytic v_d_dot agrees with the central difference of the recorded v_d.
    res = simulate(load_scenario("paper-multi"), duration=3.0)
    h = res.period
    v_d, w_d = res.col("v_d"), res.col("omega_d")
    num_v = (v_d[2:] - v_d[:-2]) / (2 * h)
    num_w = (w_d[2:] - w_d[:-2]) / (2 * h)
    sc = load_scenario("paper-multi")
    kin = KinematicController(sc.controller.kinematic, sc.robot.a)
    traj = make_trajectory(sc.trajectory)
    ref = [0.0] * 6
    ana_v = np.empty(len(v_d))
    ana_w = np.empty(len(v_d))
    for k in range(len(v_d)):
        traj.eval_into(res.col("t")[k], ref)
        kin.compute(
            res.col("x_odo")[k], res.col("y_odo")[k], res.col("phi_odo")[k], res.col("v")[k], res.col("omega")[k], ref
        )
        ana_v[k], ana_w[k] = kin.v_d_dot, kin.w_d_dot
    # Skip the first 50 ms (the largest jerk); then the difference quotient is O(h^2)-accurate.
    sl = slice(50, None)
    scale_v = np.abs(ana_v[1:-1][sl]).max()
    assert np.abs(num_v[sl] - ana_v[1:-1][sl]).max() < 1e-3 * scale_v
    assert np.abs(num_w[sl] - ana_w[1:-1][sl]).max() < 1e-3 * np.abs(ana_w[1:-1][sl]).max()


def test_figure_eight_derivatives_closed_form() -> None:
    f = FigureEight(2.5, 5.5, 0.04, 7.5)
    out = [0.0] * 6
    t = 13.7
    f.eval_into(t, out)
    eps = 1e-4
    lo, hi = [0.0] * 6, [0.0] * 6
    f.eval_into(t - eps, lo)
    f.eval_into(t + eps, hi)
    for i in range(4):
        assert (hi[i] - lo[i]) / (2 * eps) == pytest.approx(out[i + 2], rel=1e-7)
    # (56): x_r = x_g + R sin(2 w_r t), y_r = y_g + R sin(w_r t), with x_g 2.5, y_g 5.5, w_r 0.04, R 7.5 at t = 13.7:
    # sin(1.096) = 0.8893858507647134, sin(0.548) = 0.5209811356491298
    assert out[0] == pytest.approx(2.5 + 7.5 * 0.8893858507647134, rel=1e-14)  # 9.17039388073535
    assert out[1] == pytest.approx(5.5 + 7.5 * 0.5209811356491298, rel=1e-14)  # 9.407358517368474


def _lockstep(sc: Scenario, ctrls: list[Any], steps: int) -> list[list[float]]:
    """Drive several controllers with the same plant (the first one's torques) and return their torques."""
    init = sc.initial
    plant = DiffDrivePlant(sc.theta_true, sc.robot.r, sc.robot.b, sc.robot.a)
    plant.reset(init.x, init.y, init.heading)
    for c in ctrls:
        c.activate(init.x, init.y, init.heading, 0.0, 0.0)
    out = []
    for k in range(steps):
        t = k * sc.controller.period
        row = []
        for c in ctrls:
            c.step(t, plant.theta_right, plant.theta_left, plant.w_right, plant.w_left)
            row += [c.tau_right, c.tau_left]
        out.append(row)
        plant.step(ctrls[0].tau_right, ctrls[0].tau_left, sc.controller.period)
    return out


@pytest.mark.parametrize("name", ["paper-single", "paper-multi"])
def test_scalar_step_equals_matrix_form(name: str) -> None:
    # The allocation-conscious scalar step computes exactly the matrix equations of the paper.
    sc = load_scenario(name)
    fast = Controller(sc.robot, sc.controller, make_trajectory(sc.trajectory))
    ref = NumpyController(sc.robot, sc.controller, make_trajectory(sc.trajectory))
    rows = np.array(_lockstep(sc, [fast, ref], 3000))
    scale = np.abs(rows[:, 2:]).max()
    np.testing.assert_allclose(rows[:, :2], rows[:, 2:], rtol=0, atol=1e-9 * scale)
    assert fast.bank.active == ref.active
    assert fast.bank.switches == ref.switches
    np.testing.assert_allclose(np.array([m.theta_hat for m in fast.bank.models]), ref.theta_hat, rtol=1e-10)


def test_filtered_identity_holds_along_a_run() -> None:
    # tau_bar_f = Y1 theta_true: the filtered plant equation (29) with the true parameters, no acceleration used.
    sc = load_scenario("paper-multi")
    m, inertia, mcd = sc.theta_true
    worst = [0.0, 0.0]
    peak = [0.0, 0.0]

    def check(k: int, ctrl: Controller, plant: DiffDrivePlant) -> None:
        f = ctrl.bank.filter
        r1 = f.tau_v_f - (f.y11 * m + f.y13 * mcd)
        r2 = f.tau_w_f - (f.y22 * inertia + f.y23 * mcd)
        worst[0] = max(worst[0], abs(r1))
        worst[1] = max(worst[1], abs(r2))
        peak[0] = max(peak[0], abs(f.tau_v_f))
        peak[1] = max(peak[1], abs(f.tau_w_f))

    simulate(sc, duration=20.0, on_step=check)
    assert peak[0] > 1.0 and peak[1] > 1.0  # the filter saw real torque
    assert worst[0] < 1e-4 * peak[0]
    assert worst[1] < 1e-4 * peak[1]


def test_known_parameters_velocity_error_decays_in_closed_form() -> None:
    # theta_hat = theta and Gamma = 0 give M_bar s_dot + C_bar s + K_v s = 0 (41). With K_v = kappa M_bar
    # (C_bar skew) the kinetic term V_s = 1/2 s^T M_bar s obeys V_s(t) = V_s(0) exp(-2 kappa t), even while
    # the robot turns on the figure-eight. The held torque adds an O(h) error: it shrinks tenfold with h.
    kappa = 8.0

    def worst_error(period: float) -> float:
        def edit(d: dict[str, Any]) -> None:
            d["controller"]["period"] = period
            d["controller"]["bank"]["models"] = [[38.0, 19.995, 10.8]]
            d["controller"]["dynamic"]["Gamma"] = [0.0, 0.0, 0.0]
            d["controller"]["dynamic"]["K_v"] = [kappa * 38.0, kappa * 19.995]

        sc = variant("paper-single", edit)
        res = simulate(sc, duration=0.5)
        m, inertia, _ = sc.theta_true
        t = res.col("t")
        V = 0.5 * (m * res.col("s_v") ** 2 + inertia * res.col("s_omega") ** 2)
        assert V[0] > 1.0
        assert np.all(res.col("theta_hat_1") == 38.0)
        return float(np.max(np.abs(V / (V[0] * np.exp(-2 * kappa * t)) - 1.0)))

    coarse = worst_error(1e-3)
    fine = worst_error(1e-4)
    assert fine < 0.01, f"V_s deviates from V_s(0) exp(-2 kappa t) by {fine:.2%} at h = 0.1 ms"
    assert fine < coarse / 7.0, (coarse, fine)


def test_known_parameters_e_v_closed_form_on_a_line() -> None:
    # On the straight line, starting on it and aligned, omega stays 0 and s_v = s_v(0) exp(-K_v t / m);
    # then e_v + lambda int e_v = s_v gives e_v(t) = s0 [e^{-lt} - b/(l-b) (e^{-bt} - e^{-lt})].
    # Run at h = 0.1 ms: the held torque's O(h) error is then below the tolerances.
    def edit(d: dict[str, Any]) -> None:
        d["controller"]["period"] = 1e-4
        d["controller"]["bank"]["models"] = [[38.0, 19.995, 10.8]]
        d["controller"]["dynamic"]["Gamma"] = [0.0, 0.0, 0.0]
        d["trajectory"] = {"kind": "line", "x0": 0.0, "y0": 0.0, "heading": 0.0, "speed": 0.5}
        d["initial"] = {"x": 0.0, "y": 0.0, "phi_deg": 0.0}

    sc = variant("paper-single", edit)
    res = simulate(sc, duration=2.0)
    t = res.col("t")
    assert np.abs(res.col("omega")).max() < 1e-12
    s0 = res.col("s_v")[0]
    beta = 10.0 / 38.0
    lam = 10.0
    np.testing.assert_allclose(res.col("s_v"), s0 * np.exp(-beta * t), rtol=2e-3, atol=1e-5)
    e_expected = s0 * (np.exp(-lam * t) - beta / (lam - beta) * (np.exp(-beta * t) - np.exp(-lam * t)))
    np.testing.assert_allclose(res.col("e_v"), e_expected, rtol=0, atol=2e-3 * s0)


def _lyapunov(res: Any, with_half: bool) -> np.ndarray:
    sc = res.scenario
    m, inertia, mcd = sc.theta_true
    g = np.array(sc.controller.dynamic.Gamma)
    s_v, s_w = res.col("s_v"), res.col("s_omega")
    # theta_hat columns hold the estimate after the step's update: the one paired with s at t_k is the
    # previous row's (and the initial estimate at k = 0).
    th = np.stack([res.col("theta_hat_1"), res.col("theta_hat_2"), res.col("theta_hat_3")], axis=1)
    th_k = np.vstack([np.array(sc.controller.bank.models[0]), th[:-1]])
    tt = np.array([m, inertia, mcd]) - th_k
    kinetic = 0.5 * (m * s_v**2 + inertia * s_w**2)
    param = (tt**2 / g).sum(axis=1)
    V: np.ndarray = kinetic + (0.5 if with_half else 1.0) * param
    return V


def test_lyapunov_function_never_increases_single_model(paper_runs: dict[str, Any]) -> None:
    # V = 1/2 s^T M_bar s + 1/2 theta~^T Gamma^-1 theta~ has V_dot = -s^T K_v s - |Y1 theta~|^2 <= 0
    # (decision D5: (23) as printed lacks the 1/2 on the parameter term).
    res = paper_runs["paper-single"]
    V = _lyapunov(res, with_half=True)
    dV = np.diff(V)
    # Up to the discretisation: allow increases of at most 1e-9 of V(0) per step.
    assert dV.max() < 1e-9 * V[0], f"V increased by {dV.max()} (V0 = {V[0]})"
    assert V[-1] < 0.5 * V[0]


def test_lyapunov_as_printed_can_increase(paper_runs: dict[str, Any]) -> None:
    # Evidence for decision D5: without the 1/2, V of (23) is not monotone along the same run.
    V = _lyapunov(paper_runs["paper-single"], with_half=False)
    assert np.diff(V).max() > 1e-6 * V[0]


def test_switching_only_on_the_sequence_and_only_to_strictly_better() -> None:
    sc = load_scenario("paper-multi")
    every = sc.controller.switch_every
    assert every == 5
    events: list[tuple[int, int, int, float, float, float]] = []
    prev = [sc.controller.bank.initial_active - 1]

    def check(k: int, ctrl: Controller, plant: DiffDrivePlant) -> None:
        bank = ctrl.bank
        J = [m.J for m in bank.models]
        if bank.active != prev[0]:
            assert bank.switched
            events.append((k, prev[0], bank.active, J[prev[0]], J[bank.active], min(J)))
            prev[0] = bank.active
        else:
            assert not bank.switched

    simulate(sc, duration=30.0, on_step=check)
    assert len(events) > 5
    for k, old, new, j_old, j_new, j_min in events:
        assert k % every == 0, f"switch at step {k}, off the switching sequence"
        assert j_new < j_old, f"switch at step {k} from {old} to {new} is not strictly better"
        assert j_new == j_min


def test_no_switch_when_costs_tie() -> None:
    # Two identical models have identical costs: the active one is never left (strictly lower only).
    def edit(d: dict[str, Any]) -> None:
        d["controller"]["bank"]["models"] = [[20.0, 7.0, 3.0], [20.0, 7.0, 3.0]]
        d["controller"]["bank"]["initial_active"] = 2

    res = simulate(variant("paper-single", edit), duration=5.0)
    assert res.switches == 0
    assert np.all(res.col("active_model") == 2)


def test_cost_eq_55_by_direct_integration() -> None:
    # J_j(t) = e^T G1 e + int exp(-l (t - tau)) e^T G2 e dtau, recomputed from the recorded errors.
    sc = load_scenario("paper-multi")
    e_hist: list[tuple[float, float]] = []
    J_hist: list[float] = []

    def grab(k: int, ctrl: Controller, plant: DiffDrivePlant) -> None:
        model = ctrl.bank.models[3]
        e_hist.append((model.e_I1, model.e_I2))
        J_hist.append(model.J)

    simulate(sc, duration=2.0, on_step=grab)
    e = np.array(e_hist)
    h = sc.controller.period
    q = (e**2).sum(axis=1)
    t = np.arange(len(q)) * h
    k = len(q) - 1
    integral = h * np.sum(np.exp(-1.0 * (t[k] - t[: k + 1])) * q[: k + 1])
    assert J_hist[k] == pytest.approx(q[k] + integral, rel=1e-9)
    assert J_hist[k] > 0


def test_projection_keeps_estimates_in_the_box() -> None:
    # A large adaptation gain drives the estimates far; with projection they stay within the box.
    def edit(enabled: bool) -> Any:
        def f(d: dict[str, Any]) -> None:
            d["controller"]["dynamic"]["Gamma"] = [400.0, 400.0, 400.0]
            d["controller"]["projection"] = {
                "enabled": enabled,
                "theta_min": [10.0, 5.0, 0.0],
                "theta_max": [60.0, 40.0, 25.0],
            }

        return f

    free = simulate(variant("paper-multi", edit(False)), duration=5.0)
    boxed = simulate(variant("paper-multi", edit(True)), duration=5.0)
    lo, hi = [10.0, 5.0, 0.0], [60.0, 40.0, 25.0]
    cols = ("theta_hat_1", "theta_hat_2", "theta_hat_3")
    assert any(free.col(c).min() < lo[i] or free.col(c).max() > hi[i] for i, c in enumerate(cols))
    for i, c in enumerate(cols):
        assert boxed.col(c).min() >= lo[i] and boxed.col(c).max() <= hi[i]


def test_odometry_tracks_the_true_pose() -> None:
    res = simulate(load_scenario("circle"), duration=20.0)
    err = np.hypot(res.col("x_odo") - res.col("x"), res.col("y_odo") - res.col("y"))
    assert err.max() < 1e-6
    assert np.abs(res.col("phi_odo") - res.col("phi")).max() < 1e-6


def test_nonfinite_measurement_stops_with_zero_torque() -> None:
    from wmr_rt.status import Status

    sc = load_scenario("paper-multi")
    ctrl = Controller(sc.robot, sc.controller, make_trajectory(sc.trajectory))
    ctrl.activate(2.0, 6.5, -math.pi / 6, 0.0, 0.0)
    assert ctrl.step(0.0, 0.0, 0.0, 0.0, 0.0) == Status.OK
    assert ctrl.tau_right != 0.0
    assert ctrl.step(0.001, 0.0, 0.0, math.nan, 0.0) == Status.NONFINITE_INPUT
    assert (ctrl.tau_right, ctrl.tau_left) == (0.0, 0.0)
    # Latched: a good measurement does not restart it.
    assert ctrl.step(0.002, 0.0, 0.0, 0.0, 0.0) == Status.NONFINITE_INPUT
    assert (ctrl.tau_right, ctrl.tau_left) == (0.0, 0.0)
