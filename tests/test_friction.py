"""Friction in the law (issue 27 item 1, decision D83): the basis, Y2's and Y1's friction columns against literal
values, the 7-entry law against its matrix form, the configuration's errors, and a closed-loop HIL run on the
``geared`` profile (friction in its plant) where the friction terms track better and move toward the truth."""

from __future__ import annotations

import dataclasses
import math
import re
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from tests.conftest import variant
from wmr_rt.config.controller import DEFAULT_COULOMB_WIDTH, ConfigError, controller_config_from_table
from wmr_rt.config.trajectory import make_trajectory
from wmr_rt.law.adaptive import FrictionIdentificationFilter, FrictionModelBank, ModelBank, make_bank
from wmr_rt.law.controller import Controller
from wmr_rt.law.friction import COULOMB_WIDTH, FRICTION_PARAMS, FrictionBasis, friction_columns


def _table(friction: bool = True, **dyn: Any) -> dict[str, Any]:
    n = 7 if friction else 3
    return {
        "period": 0.01,
        "kinematic": {"k_x": 1.0, "k_y": 1.0, "l_x": 1.0, "l_y": 1.0},
        "dynamic": {
            "K_v": [3.0, 4.0],
            "lam": [2.0, 5.0],
            "Gamma": [1.0, 2.0, 3.0, 0.4, 0.5, 0.6, 0.7][:n],
            "alpha": 2.0,
            **({"friction": True, "coulomb_width": 10.0} if friction else {}),  # off: the defaults
            **dyn,
        },
        "switching": {"T_min": 0.01},
        "bank": {"models": [[30.0, 5.0, 1.0, 0.1, 0.2, 0.3, 0.4][:n]]},
    }


def test_the_law_holds_the_one_width_and_identify_uses_it() -> None:
    import inspect

    from wmr_rt.ident import identify
    from wmr_rt.ident.identify import identify_log

    assert COULOMB_WIDTH == DEFAULT_COULOMB_WIDTH == 0.5  # the configuration's default is the law's
    # identify's default width is the law's object, and its filter evaluates the law's basis
    assert inspect.signature(identify_log).parameters["coulomb_width"].default is COULOMB_WIDTH
    assert vars(identify)["FRICTION_PARAMS"] is FRICTION_PARAMS
    assert vars(identify)["FrictionBasis"] is FrictionBasis


def test_friction_basis_and_columns_by_hand() -> None:
    # r = 0.1, b = 0.2, w = 10 rad/s at v = 0.5 m/s, omega = 1 rad/s: q'_R = (0.5 + 0.2) / 0.1 = 7,
    # q'_L = (0.5 - 0.2) / 0.1 = 3; s_R = tanh(0.7) = 0.6043677771171636, s_L = tanh(0.3) = 0.2913126124515909.
    fb = FrictionBasis(0.1, 0.2, 10.0)
    fb.update(0.5, 1.0)
    assert fb.q_R == pytest.approx(7.0, rel=1e-15)
    assert fb.q_L == pytest.approx(3.0, rel=1e-15)
    assert fb.s_R == pytest.approx(0.6043677771171636, rel=1e-15)
    assert fb.s_L == pytest.approx(0.2913126124515909, rel=1e-15)
    # Y_f = (1/r) [[q_R, q_L, s_R, s_L], [b q_R, -b q_L, b s_R, -b s_L]]
    Yf = friction_columns(0.5, 1.0, 0.1, 0.2, 10.0)
    expected = [
        [70.0, 30.0, 6.043677771171636, 2.913126124515909],
        [14.0, -6.0, 1.2087355542343272, -0.5826252249031818],
    ]
    np.testing.assert_allclose(Yf, expected, rtol=1e-14)
    # Y_f theta_f is B_bar of the wheels' friction torques: f = [0.1, 0.2, 0.3, 0.4] gives tau_f,R = 0.1 * 7 +
    # 0.3 * 0.6043677771171636 = 0.8813103331351491, tau_f,L = 0.2 * 3 + 0.4 * 0.2913126124515909 = 0.7165250449806364
    tau_v, tau_w = Yf @ [0.1, 0.2, 0.3, 0.4]
    assert tau_v == pytest.approx((0.8813103331351491 + 0.7165250449806364) / 0.1, rel=1e-14)
    assert tau_w == pytest.approx(0.2 * (0.8813103331351491 - 0.7165250449806364) / 0.1, rel=1e-14)
    with pytest.raises(ValueError, match="coulomb_width: must be finite and > 0"):
        FrictionBasis(0.1, 0.2, 0.0)


def test_y1_friction_columns_by_hand() -> None:
    # alpha = 2, h = 0.01: beta = exp(-0.02) = 0.9801986733067553, first-order-hold weights c_prev =
    # (1 - beta - 0.02 beta) / 0.02 = 0.009867661355482046, c_now = 1 - beta - c_prev = 0.009933665337762701.
    f = FrictionIdentificationFilter(2.0, 0.01, 0.1, 0.2, 10.0)
    f.update(0.5, 1.0, 0.0, 0.0)  # q = (7, 3): the filtered basis starts at 0, as (omega^2)_f does
    assert (f.x_qR, f.x_qL, f.x_sR, f.x_sL) == (0.0, 0.0, 0.0, 0.0)
    f.update(0.2, -1.0, 0.0, 0.0)  # q_R = (0.2 - 0.2) / 0.1 = 0, q_L = (0.2 + 0.2) / 0.1 = 4; s_L = tanh(0.4)
    # x_qR = c_prev * 7 + c_now * 0 = 0.06907362948837432; x_qL = c_prev * 3 + c_now * 4 = 0.06933764541749694
    assert f.x_qR == pytest.approx(0.06907362948837432, rel=1e-13)
    assert f.x_qL == pytest.approx(0.06933764541749694, rel=1e-13)
    # x_sR = c_prev tanh(0.7) = 0.005963696558757622; x_sL = c_prev tanh(0.3) + c_now tanh(0.4) (= 0.3799489622552249)
    #      = 0.0028745742082530814 + 0.0037742858364736365 = 0.006648860044726718
    assert f.x_sR == pytest.approx(0.005963696558757622, rel=1e-13)
    assert f.x_sL == pytest.approx(0.006648860044726718, rel=1e-13)
    # the paper's entries are the base filter's, unchanged: y11 = alpha (v - v_f), v_f = beta 0.5 + c_prev 0.5 +
    # c_now 0.2 = 0.49701990039867117
    assert f.y11 == pytest.approx(2.0 * (0.2 - 0.49701990039867117), rel=1e-13)


def test_y2_friction_columns_and_torque_at_the_reference_by_hand() -> None:
    cfg = controller_config_from_table(_table(), "t.toml")
    bank = FrictionModelBank(cfg, 0.1, 0.2)
    # The first step: int e_v = 0, so v_r = v_d = (0.5, 1.0): the reference wheel speeds 7 and 3 (D83), whatever the
    # measured v, omega = (0.4, 0.5) are.
    bank.step(0.5, 1.0, 0.1, 0.2, 0.4, 0.5)
    assert bank.q_rR == pytest.approx(7.0, rel=1e-14)
    assert bank.q_rL == pytest.approx(3.0, rel=1e-14)
    assert bank.s_rR == pytest.approx(math.tanh(0.7), rel=1e-14)  # w = 10 rad/s
    assert bank.s_rL == pytest.approx(math.tanh(0.3), rel=1e-14)
    # tau_bar (39): e_v = (0.1, 0.5), s = e_v, a_r = (0.1 + 2 * 0.1, 0.2 + 5 * 0.5) = (0.3, 2.7),
    # Y2_13 = omega v_r2 = 0.5, Y2_23 = -omega v_r1 = -0.25; friction torques of the model [0.1, 0.2, 0.3, 0.4]:
    # tau_f,R = 0.8813103331351491, tau_f,L = 0.7165250449806364 (as in the basis test).
    tau_v = 0.3 * 30.0 + 0.5 * 1.0 + (0.8813103331351491 + 0.7165250449806364) / 0.1 + 3.0 * 0.1
    tau_w = 2.7 * 5.0 - 0.25 * 1.0 + 0.2 * (0.8813103331351491 - 0.7165250449806364) / 0.1 + 4.0 * 0.5
    assert bank.tau_v == pytest.approx(tau_v, rel=1e-13)  # 25.778353781157854
    assert bank.tau_w == pytest.approx(tau_w, rel=1e-13)  # 15.579570576309026
    # (37) on the first step (Y1 = 0): theta_f += h Gamma_f Y_f^T s; s_R = (0.1 + 0.2 * 0.5) / 0.1 = 2,
    # s_L = (0.1 - 0.2 * 0.5) / 0.1 = 0: f_v,R += 0.01 * 0.4 * 7 * 2, f_c,R += 0.01 * 0.6 * tanh(0.7) * 2, L unchanged
    th = bank.models[0].theta_hat
    assert th[3] == pytest.approx(0.1 + 0.056, rel=1e-13)
    assert th[4] == pytest.approx(0.2, abs=1e-16)
    assert th[5] == pytest.approx(0.3 + 0.012 * 0.6043677771171636, rel=1e-13)
    assert th[6] == pytest.approx(0.4, abs=1e-16)


def test_friction_bank_with_zero_friction_is_the_paper_bank() -> None:
    # Friction estimates 0 and Gamma_f = 0: the extended law computes the paper's torques and estimates.
    cfg7 = controller_config_from_table(
        {**_table(), "bank": {"models": [[30.0, 5.0, 1.0, 0, 0, 0, 0], [20.0, 3.0, 0.5, 0, 0, 0, 0]]}}, "t.toml"
    )
    cfg7 = dataclasses.replace(cfg7, dynamic=dataclasses.replace(cfg7.dynamic, Gamma=(1.0, 2.0, 3.0, 0, 0, 0, 0)))
    cfg3 = controller_config_from_table(
        {**_table(False), "bank": {"models": [[30.0, 5.0, 1.0], [20.0, 3.0, 0.5]]}}, "t.toml"
    )
    a, b = make_bank(cfg7, 0.1, 0.2), make_bank(cfg3, 0.1, 0.2)
    assert type(a) is FrictionModelBank and type(b) is ModelBank
    for k in range(200):
        t = 0.01 * k
        args = (0.5 + 0.1 * math.sin(t), math.cos(t), 0.1 * math.cos(t), -math.sin(t), 0.4, 0.3 * math.sin(2 * t))
        for bank in (a, b):
            bank.step(*args)
            bank.tau_v_applied, bank.tau_w_applied = bank.tau_v, bank.tau_w
        assert a.tau_v == pytest.approx(b.tau_v, rel=1e-12)
        assert a.tau_w == pytest.approx(b.tau_w, rel=1e-12)
        assert a.active == b.active
    for ma, mb in zip(a.models, b.models, strict=True):
        np.testing.assert_allclose(ma.theta_hat[:3], mb.theta_hat, rtol=1e-12)
        assert ma.theta_hat[3:] == [0.0, 0.0, 0.0, 0.0]
        assert pytest.approx(mb.J, rel=1e-10) == ma.J


def _paper_with_friction(data: dict[str, Any]) -> None:
    ctl = data["controller"]
    ctl["dynamic"]["friction"] = True
    ctl["dynamic"]["Gamma"] = [*ctl["dynamic"]["Gamma"], 0.5, 0.6, 3.0, 4.0]
    ctl["bank"]["models"] = [[*m, 0.2, 0.1, 1.0, 2.0] for m in ctl["bank"]["models"]]
    proj = ctl.setdefault("projection", {})
    proj.update(
        enabled=True,
        theta_min=[1.0, 1.0, -100.0, 0.0, 0.0, 0.0, 0.0],
        theta_max=[1e3, 1e3, 100.0, 0.3, 0.3, 3.0, 2.5],
    )


def _paper_with_friction_no_box(data: dict[str, Any]) -> None:
    _paper_with_friction(data)
    data["controller"]["projection"] = {"enabled": False}


@pytest.mark.parametrize("box", [True, False])
@pytest.mark.parametrize("name", ["paper-single", "paper-multi"])
def test_friction_step_equals_matrix_form(name: str, box: bool) -> None:
    # The scalar 7-entry step against the 2x7 matrix equations of tools.numpy_reference: Y2 (22), Y1 (36), e_I
    # (38), J (55), switching (42)-(43), tau_bar (39), the update (37) and the box projection (or none, as the
    # paper's scenarios run), over 3000 steps.
    from tests.test_control_law import _lockstep
    from tools.numpy_reference import NumpyController

    sc = variant(name, _paper_with_friction if box else _paper_with_friction_no_box)
    assert sc.controller.projection.enabled is box
    fast = Controller(sc.robot, sc.controller, make_trajectory(sc.trajectory))
    ref = NumpyController(sc.robot, sc.controller, make_trajectory(sc.trajectory))
    assert isinstance(fast.bank, FrictionModelBank)
    rows = np.array(_lockstep(sc, [fast, ref], 3000))
    scale = np.abs(rows[:, 2:]).max()
    np.testing.assert_allclose(rows[:, :2], rows[:, 2:], rtol=0, atol=1e-9 * scale)
    assert fast.bank.active == ref.active and fast.bank.switches == ref.switches
    theta = np.array([m.theta_hat for m in fast.bank.models])
    np.testing.assert_allclose(theta, ref.theta_hat, rtol=1e-9, atol=1e-12)
    assert theta.shape[1] == 7
    # The friction entries moved, and the box held them (the upper Coulomb bound 2.5 is below model 1's start 2.0 +
    # what the run adds): the run exercised them.
    assert np.any(np.abs(theta[:, 3:] - [0.2, 0.1, 1.0, 2.0]) > 1e-3)
    if box:
        assert np.all(theta[:, 3:] >= 0.0) and np.all(theta[:, 3:] <= [0.3, 0.3, 3.0, 2.5])
    else:  # no box: an estimate leaves where the box would have held it
        assert np.any(theta[:, 3:] < 0.0) or np.any(theta[:, 3:] > [0.3, 0.3, 3.0, 2.5])
    if name == "paper-multi":
        assert fast.bank.switches > 0  # the switching instants' path ran with a switch


def _bank_state(bank: ModelBank) -> list[Any]:
    """Everything a step of the bank writes: its torques, errors, Y2, switching state, every model's theta_hat,
    e_Ij and cost, and the identification filter's outputs."""
    f = bank.filter
    return [
        *(bank.tau_v, bank.tau_w, bank.ff_v, bank.ff_w, bank.e_v, bank.e_w, bank.int_e_v, bank.int_e_w),
        *(bank.s_v, bank.s_w, bank.a_r1, bank.a_r2, bank.Y2_13, bank.Y2_23, bank.active, bank.n_switches),
        *(bank.switched, bank.countdown, f.y11, f.y13, f.y22, f.y23, f.tau_v_f, f.tau_w_f),
        *[(m.e_I1, m.e_I2, m.J, m.J_int, *m.theta_hat) for m in bank.models],
    ]


@pytest.mark.parametrize("kind", ["adaptive", "hybrid"])
@pytest.mark.parametrize("box", [True, False])
@pytest.mark.parametrize("name", ["paper-single", "paper-multi"])
def test_friction_step_is_its_per_equation_methods_bit_for_bit(name: str, box: bool, kind: str) -> None:
    # FrictionModelBank.step computes (18)-(22) in its own body and (38), (55), (42)-(43), (39), (37) in one pass
    # over the models (issue 27: the friction step's cost); ModelBank.step on the same bank calls the methods one
    # per equation. The two agree to the last bit at every step of a 3000-step closed-loop run, the switching
    # instants (every 5th step) and their switches included, with and without the box, and in the hybrid kind's
    # setting (lambda = 0, no direct term, D84).
    from tools.bench_step import closed_loop
    from wmr_rt.law import controller

    sc = variant(name, _paper_with_friction if box else _paper_with_friction_no_box)
    feed, _ = closed_loop(controller, sc, 3000)  # the bank's inputs from the friction law's own closed loop
    fused, per_eq = (make_bank(sc.controller, sc.robot.r, sc.robot.b) for _ in range(2))
    assert isinstance(fused, FrictionModelBank) and isinstance(per_eq, FrictionModelBank)
    for bank in (fused, per_eq):
        if kind == "hybrid":
            bank.lam_v = bank.lam_w = 0.0
            bank.direct = False
    switched_steps = _replay_bit_for_bit(feed, fused, per_eq)
    assert fused.switches == switched_steps
    if name == "paper-multi" and kind == "adaptive":
        assert switched_steps > 0  # a switch happened at an instant, through the one pass's choice
    # the friction estimates moved: the friction rows ran
    assert any(m.theta_hat[3:] != [0.2, 0.1, 1.0, 2.0] for m in fused.models)


def _replay_bit_for_bit(feed: Any, fused: FrictionModelBank, per_eq: ModelBank) -> int:
    """Feed both banks the closed loop's inputs, the fused step and the per-equation methods, their states equal
    after every step; the number of steps that switched."""
    switched_steps = 0
    for v_d, w_d, v_d_dot, w_d_dot, v, w, tva, twa in feed:
        for bank in (fused, per_eq):
            bank.tau_v_applied = tva
            bank.tau_w_applied = twa
        fused.step(v_d, w_d, v_d_dot, w_d_dot, v, w)
        ModelBank.step(per_eq, v_d, w_d, v_d_dot, w_d_dot, v, w)
        assert _bank_state(fused) == _bank_state(per_eq)
        switched_steps += fused.switched
    return switched_steps


@pytest.mark.parametrize("box", [True, False])
def test_friction_step_with_its_own_G1_is_its_per_equation_methods_bit_for_bit(box: bool) -> None:
    # With G1 != G2 the cost (55)'s first term has its own form: the pass without a box completes J_j after the
    # pass (between the switching instants), the other passes in it. Both, bit for bit, over a closed-loop run of
    # paper-multi (N = 10, switching instants every 5th step) with and without the box.
    from tools.bench_step import closed_loop
    from wmr_rt.law import controller

    def own_G1(data: dict[str, Any]) -> None:
        (_paper_with_friction if box else _paper_with_friction_no_box)(data)
        data["controller"]["switching"]["G1"] = [[2.0, 0.3], [0.3, 0.5]]

    sc = variant("paper-multi", own_G1)
    assert sc.controller.switching.G1 != sc.controller.switching.G2
    feed, _ = closed_loop(controller, sc, 1500)
    fused, per_eq = (make_bank(sc.controller, sc.robot.r, sc.robot.b) for _ in range(2))
    assert isinstance(fused, FrictionModelBank) and not fused.same_G and fused.project is box
    switched_steps = _replay_bit_for_bit(feed, fused, per_eq)
    assert switched_steps > 0
    # J_j is G1's form of e_Ij plus the integral of G2's (G2 = I): (55) with its own G1, not G2's form twice
    for m in fused.models:
        e1, e2 = m.e_I1, m.e_I2
        assert e1 * (2.0 * e1 + 2.0 * 0.3 * e2) + 0.5 * e2 * e2 + m.J_int == m.J
        assert e1 * e1 + e2 * e2 + m.J_int != m.J


def test_switching_choice_of_the_one_pass_is_the_rule() -> None:
    # (42)-(43) in the one pass at an instant: the first model with the lowest cost, if strictly lower than the
    # active one's; ties and a NaN cost as ModelBank.switching_rule has them. Costs are set through each model's
    # forgetting integral with Y1 = 0 (e_I = tau_bar_f = 0 on the first step): J_j = decay * J_int_j.
    cfg = controller_config_from_table(
        {**_table(), "bank": {"models": [[30.0, 5.0, 1.0, 0.1, 0.2, 0.3, 0.4]] * 4}}, "t.toml"
    )
    for J_ints, active, expected in [
        ([5.0, 2.0, 2.0, 3.0], 0, 1),  # the first of two equal lowest costs
        ([5.0, 2.0, 2.0, 3.0], 2, 2),  # the lowest equals the active one's: no switch
        ([1.0, 2.0, math.nan, 0.5], 1, 3),  # a NaN cost is never chosen
        ([1.0, 2.0, 0.5, 0.7], 3, 2),
        ([3.0, 1.0, 2.0, 2.0], 1, 1),  # the active model has the lowest cost
        ([3.0, 1.0, 2.0, 2.0], 2, 1),
        ([1.0, 0.5, 0.7, 0.9], 0, 1),  # the lowest after the active
        ([math.inf, math.inf, math.inf, math.inf], 2, 2),
    ]:
        fused, per_eq = FrictionModelBank(cfg, 0.1, 0.2), FrictionModelBank(cfg, 0.1, 0.2)
        for bank in (fused, per_eq):
            bank.active = active
            for m, J_int in zip(bank.models, J_ints, strict=True):
                m.J_int = J_int
        fused.step(0.5, 1.0, 0.1, 0.2, 0.4, 0.5)
        ModelBank.step(per_eq, 0.5, 1.0, 0.1, 0.2, 0.4, 0.5)
        assert fused.active == per_eq.active == expected, (J_ints, active)
        assert fused.switched is per_eq.switched is (expected != active)
        assert (fused.tau_v, fused.tau_w) == (per_eq.tau_v, per_eq.tau_w)
        assert [m.theta_hat for m in fused.models] == [m.theta_hat for m in per_eq.models]


def test_inlined_friction_basis_is_friction_basis_bit_for_bit() -> None:
    # The filter (36) and the regressor (22) evaluate the basis of wmr_rt.law.friction in their own bodies (a call
    # per step less): the same values, to the last bit, as FrictionBasis.update and the first-order-hold filter of
    # IdentificationFilter's weights over it.
    from wmr_rt.law.adaptive import IdentificationFilter

    r, b, width, alpha, h = 0.0825, 0.1725, 0.5, 2.0, 0.001
    filt, base, fb = (
        FrictionIdentificationFilter(alpha, h, r, b, width),
        IdentificationFilter(alpha, h),
        FrictionBasis(r, b, width),
    )
    cfg = controller_config_from_table(
        {**_table(), "period": h, "dynamic": {**_table()["dynamic"], "coulomb_width": width}}, "t.toml"
    )
    bank = FrictionModelBank(cfg, r, b)
    rng = np.random.default_rng(27)
    x = [0.0] * 4
    prev: tuple[float, ...] | None = None
    for _ in range(2000):
        v, w, tv, tw, v_d, w_d = (float(z) for z in rng.normal(0.0, [0.5, 1.5, 3.0, 1.0, 0.5, 1.5]))
        filt.update(v, w, tv, tw)
        base.update(v, w, tv, tw)
        fb.update(v, w)
        now = (fb.q_R, fb.q_L, fb.s_R, fb.s_L)
        if prev is not None:
            x = [base.beta * x[i] + base.c_prev * prev[i] + base.c_now * now[i] for i in range(4)]
        prev = now
        assert (filt.x_qR, filt.x_qL, filt.x_sR, filt.x_sL) == tuple(x)
        assert (filt.y11, filt.y13, filt.y22, filt.y23, filt.tau_v_f, filt.tau_w_f) == (
            base.y11,
            base.y13,
            base.y22,
            base.y23,
            base.tau_v_f,
            base.tau_w_f,
        )
        bank.step(v_d, w_d, 0.1, -0.2, v, w)
        fb.update(v_d + bank.lam_v * bank.int_e_v, w_d + bank.lam_w * bank.int_e_w)  # v_r of (22)
        assert (bank.q_rR, bank.q_rL, bank.s_rR, bank.s_rL) == (fb.q_R, fb.q_L, fb.s_R, fb.s_L)


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (
            {"dynamic": {"Gamma": [1.0, 1.0, 1.0]}},
            "t.toml: [controller.dynamic] Gamma: expected 7 entries (friction = true: [m, I, m_c d, f_v,R, f_v,L,"
            " f_c,R, f_c,L]), got 3",
        ),
        (
            {"dynamic": {"friction": False}},
            "t.toml: [controller.dynamic] Gamma: expected 3 entries ([m, I, m_c d]), got 7",
        ),
        (
            {"bank": {"models": [[30.0, 5.0, 1.0]]}},
            "t.toml: [controller] bank.models: [controller.dynamic] has friction = true: [m, I, m_c d, f_v,R, f_v,L,"
            " f_c,R, f_c,L], so every model needs 7 entries, got 3",
        ),
        (
            {"bank": {"models": [[30.0, 5.0, 1.0, 0, 0, 0, 0], [30.0, 5.0, 1.0]]}},
            "t.toml: [controller.bank] models[1]: expected 3 entries [m, I, m_c d], or 7 with [controller.dynamic]"
            " friction = true",
        ),
        (
            {"bank": {"models": [[30.0, 5.0, 1.0, 0, -0.1, 0, 0]]}},
            "t.toml: [controller.bank] models: model 1 entry 4 (f_v,L): must be in [0, 10000] N m s/rad, got -0.1",
        ),
        (
            {"projection": {"enabled": True, "theta_min": [1.0, 1.0, 0.0], "theta_max": [99.0, 99.0, 9.0]}},
            "t.toml: [controller] projection.theta_min: [controller.dynamic] has friction = true",
        ),
        (
            {"projection": {"enabled": True, "theta_min": [1.0, 1.0, 0.0, 0, 0, 0, 0], "theta_max": [99.0, 99.0]}},
            "t.toml: [controller.projection] theta_max: projection is enabled, so 3 bounds [m, I, m_c*d] are needed,"
            " or 7 with [controller.dynamic] friction = true (then f_v,R, f_v,L, f_c,R, f_c,L), got 2",
        ),
        (
            {
                "projection": {
                    "enabled": True,
                    "theta_min": [1.0, 1.0, 0.0, 0, 0, 0, 0],
                    "theta_max": [99.0, 99.0, 9.0, 1, 1, 1, 0.2],
                }
            },
            "t.toml: [controller] bank.models: model 1 (30.0, 5.0, 1.0, 0.1, 0.2, 0.3, 0.4) lies outside the",
        ),
        ({"dynamic": {"coulomb_width": 0.0}}, "t.toml: [controller.dynamic] coulomb_width: must be in (0, 1000]"),
    ],
)
def test_friction_config_errors_name_the_key(edit: dict[str, Any], message: str) -> None:
    table = _table()
    for sub, keys in edit.items():
        table[sub] = {**table.get(sub, {}), **keys}
    with pytest.raises(ConfigError, match=re.escape(message)):
        controller_config_from_table(table, "t.toml")


def test_fixed_kind_with_friction_needs_seven_zeros() -> None:
    table = {**_table(), "kind": "fixed"}
    with pytest.raises(
        ConfigError,
        match=re.escape(
            't.toml: [controller] kind: "fixed" is the law without adaptation:'
            " it needs [controller.dynamic] Gamma = [0, 0, 0, 0, 0, 0, 0]"
        ),
    ):
        controller_config_from_table(table, "t.toml")
    table["dynamic"] = {**table["dynamic"], "Gamma": [0.0] * 7}
    assert controller_config_from_table(table, "t.toml").kind == "fixed"


def test_friction_config_defaults_off_and_loads_on() -> None:
    off = controller_config_from_table(_table(False), "t.toml")
    assert off.dynamic.friction is False and off.dynamic.n_theta == 3 and off.dynamic.coulomb_width == 0.5
    on = controller_config_from_table(_table(), "t.toml")
    assert on.dynamic.n_theta == 7 and on.dynamic.coulomb_width == 10.0
    with pytest.raises(ValueError, match="friction is off"):
        FrictionModelBank(off, 0.1, 0.2)


def test_geared_friction_on_tracks_better_and_estimates_move_toward_the_truth() -> None:
    # The geared profile's plant has axle Coulomb and viscous friction, rolling and caster drag: the paper's law
    # can only chase them (its theta_hat runs to the projection's bounds), the friction terms model them.
    from tools.friction_hil import compare

    r = compare("geared", duration=30.0, settle=10.0)
    off, on, truth = r["off"], r["on"], r["truth"]
    print(
        f"geared 30 s: RMS ||h~|| after 10 s friction off {off['rms_h_late']:.4e} m, on {on['rms_h_late']:.4e} m;"
        f" f_hat {on['theta_hat'][3:]}, friction torque error {r['friction_torque_error']:.3f}"
    )
    assert off["final_status"] == 0 and on["final_status"] == 0
    # Measured (python -m tools.friction_hil --profile geared --duration 30): off 1.41e-1 m, on 8.9e-3 m after 10 s.
    # Asserted: at least 3x better, and better over the whole run too.
    assert on["rms_h_late"] < off["rms_h_late"] / 3.0
    assert on["rms_h"] < off["rms_h"]
    # The friction estimates start at 0 (relative error 1 in the friction torque they predict at the wheel speeds
    # driven after 10 s); measured 0.30 at the end. Asserted: below 0.6, every entry physical (>= 0).
    assert r["friction_torque_error"] < 0.6
    assert all(x >= 0.0 for x in on["theta_hat"][3:])
    assert sum(on["theta_hat"][5:]) > 0.2 * truth["f_c"]  # the Coulomb terms carry a real part of it


# --- banks from the robot's parameters with friction ranges (hil/bank.py, wmr-rt bank) -----------------------------

GEARED_SPEC = "configs/bank-geared.toml"


def _geared_spec_data(**friction: Any) -> dict[str, Any]:
    from wmr_rt.config.loader import read_toml

    data = read_toml(GEARED_SPEC)
    data["friction"] = {"viscous": [0.0, 0.05], "coulomb": [0.1, 0.8], **friction}
    data["bank"] = {"models": 4}
    return data


def test_bank_line_covers_the_stated_friction_ranges() -> None:
    from hil import bank

    spec = bank.robot_spec_from_dict(_geared_spec_data(), "fr.toml")
    models = bank.make_bank(spec, "line", 4)
    # The paper's line from the all-low to the all-high corner, the friction entries with it: f_v 0 -> 0.05,
    # f_c 0.1 -> 0.8 in thirds (the first three entries are the bank without friction's).
    assert [m[3:] for m in models] == [
        (0.0, 0.0, 0.1, 0.1),
        (0.017, 0.017, 0.333, 0.333),
        (0.033, 0.033, 0.567, 0.567),
        (0.05, 0.05, 0.8, 0.8),
    ]
    plain = bank.robot_spec_from_dict({k: v for k, v in _geared_spec_data().items() if k != "friction"}, "p.toml")
    assert [m[:3] for m in models] == bank.make_bank(plain, "line", 4)
    assert spec.n_theta == 7 and spec.theta_nominal[3:] == (0.025, 0.025, 0.45, 0.45)
    # cover spreads in all 7 entries: the covering radius is measured there, and the corners' friction is reached
    cover = bank.make_bank(spec, "cover", 6)
    assert all(len(m) == 7 for m in cover)
    assert bank.coverage(spec, cover) < bank.coverage(spec, [cover[0]])
    grid = bank.make_bank(spec, "grid", 32)  # 2 nodes on each of the 5 uncertain quantities
    assert bank.grid_counts(spec, 32) == [2, 2, 2, 2, 2]
    assert sorted({m[5] for m in grid}) == [0.275, 0.625]  # the Coulomb nodes at 1/4 and 3/4 of [0.1, 0.8]


def test_bank_output_turns_the_friction_law_on_and_validates(tmp_path: Path) -> None:
    from hil import bank
    from hil.cli.bank import apply_friction_options, output_doc, validate_doc
    from wmr_rt.config.loader import read_toml

    spec = bank.robot_spec_from_dict({k: v for k, v in _geared_spec_data().items() if k != "friction"}, "p.toml")
    spec = apply_friction_options(spec, [0.0, 0.02], [0.2, 0.6])  # the options --viscous 0 0.02 --coulomb 0.2 0.6
    assert spec.friction is not None and spec.friction.coulomb == (0.2, 0.6)
    models = bank.make_bank(spec, "line", 3)
    doc = output_doc(read_toml("configs/geared.toml"), spec, models, "line")
    dyn = doc["controller"]["dynamic"]
    assert dyn["friction"] is True and dyn["coulomb_width"] == 0.5
    assert dyn["Gamma"] == [2.0, 2.0, 2.0, 0.05, 0.05, 2.0, 2.0]
    proj = doc["controller"]["projection"]
    assert proj["theta_min"][3:] == [0.0] * 4 and proj["theta_max"][3:] == [0.04, 0.04, 1.2, 1.2]
    validate_doc(doc, "out.toml")  # loads as wmr-rt run would: friction = true with 7-entry models, Gamma, box


def test_bank_main_writes_a_friction_bank(tmp_path: Path) -> None:
    import tomllib

    from wmr_rt.cli.main import main

    out = tmp_path / "out.toml"
    rc = main(
        [
            *("bank", "--robot", GEARED_SPEC, "--base", "configs/geared.toml", "--models", "3", "-o", str(out)),
            *("--viscous", "0", "0.04", "--coulomb", "0.1", "0.5"),
        ]
    )
    assert rc == 0
    doc = tomllib.loads(out.read_text())
    assert doc["controller"]["bank"]["models"][2][3:] == [0.04, 0.04, 0.5, 0.5]
    assert "friction.coulomb in [0.1, 0.5] N m" in out.read_text()


@pytest.mark.parametrize(
    ("friction", "message"),
    [
        ({"coulomb": [0.8, 0.1]}, "fr.toml: [friction] coulomb: the range [lo, hi] needs lo <= hi, got [0.8, 0.1]"),
        ({"viscous": [-0.1, 0.1]}, "fr.toml: [friction] viscous: must be in [0, 10000] N m s/rad at the wheel"),
        ({"max": [0.01, 2.0]}, "fr.toml: [friction] max: entry 0 (viscous) 0.01 is below the range's 0.05"),
        ({"gamma": [1.0]}, "fr.toml: [friction] gamma: expected 2 entries, got 1"),
        ({"coulomb_width": 0.0}, "fr.toml: [friction] coulomb_width: must be in (0, 1000]"),
        ({"stiction": 1.0}, "fr.toml: [friction] unknown key 'stiction'"),
    ],
)
def test_bank_friction_errors_name_the_key(friction: dict[str, Any], message: str) -> None:
    from hil import bank

    with pytest.raises(ConfigError, match=re.escape(message)):
        bank.robot_spec_from_dict(_geared_spec_data(**friction), "fr.toml")


def test_bank_single_must_match_the_friction_terms() -> None:
    from hil import bank

    data = _geared_spec_data()
    data["bank"] = {"models": 4, "single": [29.0, 1.1, 1.0]}
    spec = bank.robot_spec_from_dict(data, "fr.toml")
    with pytest.raises(ConfigError, match=re.escape("fr.toml: [bank] single: 3 entries, but the bank's models have 7")):
        _ = spec.single
    data["bank"] = {"models": 4, "single": [29.0, 1.1, 1.0, 0.0, 0.0, -1.0, 0.0]}
    with pytest.raises(ConfigError, match=re.escape("single: entry 5 (f_c,R): must be in [0, 10000] N m")):
        bank.robot_spec_from_dict(data, "fr.toml")


# --- the flight log: theta_hat of 7 recorded, old logs still read ---------------------------------------------------


def test_flight_log_records_the_friction_estimates(tmp_path: Path) -> None:
    from hil.simulator import simulate
    from wmr_rt.flightlog.reader.reader import active_theta, load

    sc = variant("paper-multi", _paper_with_friction)
    path = tmp_path / "fr.mcap"
    finals: list[list[list[float]]] = []

    def keep(k: int, ctrl: Controller, plant: Any) -> None:
        finals[:] = [[[*m.theta_hat] for m in ctrl.bank.models]]

    res = simulate(sc, duration=2.0, log_path=path, on_step=keep)
    log = load(path)
    n = len(sc.controller.bank.models)
    assert log.finished and log.telemetry["t"].size == len(res.data)
    assert log.theta_hat.shape == (len(res.data), 7 * n)
    assert log.metadata["wmr_rt.models"] == {"n_models": str(n), "n_theta": "7"}
    # the last row holds every model's 7 estimates as the bank held them after the last step, bit for bit
    np.testing.assert_array_equal(log.theta_hat[-1].reshape(n, 7), np.array(finals[0]))
    assert np.any(log.theta_hat[-1].reshape(n, 7)[:, 3:] != [0.2, 0.1, 1.0, 2.0])  # the friction entries moved
    th = active_theta(log)
    assert th.shape == (len(res.data), 7)
    np.testing.assert_array_equal(th[:, :3], np.column_stack([res.col(f"theta_hat_{i}") for i in (1, 2, 3)]))


def test_flight_log_without_friction_keeps_three_per_model(tmp_path: Path) -> None:
    from hil.scenario import load_scenario
    from hil.simulator import simulate
    from wmr_rt.flightlog.reader.reader import active_theta, load

    path = tmp_path / "plain.mcap"
    res = simulate(load_scenario("paper-multi"), duration=1.0, log_path=path)
    log = load(path)
    assert log.theta_hat.shape == (len(res.data), 30)
    assert log.metadata["wmr_rt.models"] == {"n_models": "10"}  # as before the extension: no n_theta key
    assert active_theta(log).shape == (len(res.data), 3)
