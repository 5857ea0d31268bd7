"""What the law exposes to the step record (wmr_rt.law.record): every field, stored on an activated controller that
has run, equals the law's own attribute it names; the per-model arrays of the telemetry likewise. A rename in the law
fails here (AttributeError in the law's pack, or the value check), not at the first row a run writes."""

from __future__ import annotations

import math
from array import array
from collections.abc import Callable

import pytest

from hil.plant import DiffDrivePlant
from hil.scenario import load_scenario
from wmr_rt.config.trajectory import make_trajectory
from wmr_rt.flightlog.producer import step_record
from wmr_rt.flightlog.producer.telemetry import SCALARS, TelemetrySource
from wmr_rt.law import record
from wmr_rt.law.controller import Controller

# The law's attribute behind each field, written out independently of wmr_rt.law.record.
EXPECTED: dict[str, Callable[[Controller], float]] = {
    "x_d": lambda c: c.ref[0],
    "y_d": lambda c: c.ref[1],
    "v": lambda c: c.v,
    "omega": lambda c: c.w,
    "v_d": lambda c: c.kinematic.v_d,
    "omega_d": lambda c: c.kinematic.w_d,
    "e_v": lambda c: c.e_v,
    "e_omega": lambda c: c.e_w,
    "active_model": lambda c: c.bank.active + 1,
    "theta_hat_1": lambda c: c.bank.active_model.theta_hat[0],
    "theta_hat_2": lambda c: c.bank.active_model.theta_hat[1],
    "theta_hat_3": lambda c: c.bank.active_model.theta_hat[2],
    "tau_v": lambda c: c.tau_v,
    "tau_omega": lambda c: c.tau_w,
    "tau_right": lambda c: c.tau_right,
    "tau_left": lambda c: c.tau_left,
    "w_right_d": lambda c: c.w_right_d,
    "w_left_d": lambda c: c.w_left_d,
    "x_odo": lambda c: c.odometry.x,
    "y_odo": lambda c: c.odometry.y,
    "phi_odo": lambda c: c.odometry.phi,
    "int_e_v": lambda c: c.bank.int_e_v,
    "int_e_omega": lambda c: c.bank.int_e_w,
    "s_v": lambda c: c.bank.s_v,
    "s_omega": lambda c: c.bank.s_w,
    "j_active": lambda c: c.bank.active_model.J,
}


def _run(name: str, steps: int) -> Controller:
    """An activated controller after ``steps`` closed-loop steps of scenario ``name`` (every field non-trivial)."""
    sc = load_scenario(name)
    r, init, h = sc.robot, sc.initial, sc.controller.period
    plant = DiffDrivePlant(sc.theta_true, r.r, r.b, r.a)
    plant.reset(init.x, init.y, init.heading)
    ctrl = Controller(r, sc.controller, make_trajectory(sc.trajectory))
    ctrl.activate(init.x, init.y, init.heading, 0.0, 0.0)
    for k in range(steps):
        st = ctrl.step(k * h, plant.theta_right, plant.theta_left, plant.w_right, plant.w_left)
        assert st == 0
        plant.step(ctrl.tau_right, ctrl.tau_left, h)
    return ctrl


@pytest.fixture(scope="module")
def ctrl() -> Controller:
    c = _run("paper-multi", 1500)
    assert c.bank.switches > 0 and c.bank.active != 0  # the active model is not the first: its index is exercised
    return c


def test_the_law_exposes_every_controller_field() -> None:
    assert set(record.FIELDS) | set(record.STEP_FIELDS) == set(step_record.CONTROLLER_FIELDS)
    assert set(EXPECTED) == set(record.FIELDS)
    # The law's fields in the step record's order (pack writes them in this order, contiguous).
    assert list(record.FIELDS) == [n for n in step_record.CONTROLLER_FIELDS if n not in record.STEP_FIELDS]


@pytest.mark.parametrize("layout", ["COLUMNS", "TELEMETRY"])
def test_every_field_reads_the_law(ctrl: Controller, layout: str) -> None:
    names = getattr(step_record, layout)
    row = array("d", [math.nan] * len(names))
    step_record.ControllerFields(names).write(row, 12.5, ctrl, 7)
    at = step_record.index(names)
    assert row[at["t"]] == 12.5
    assert row[at["status"]] == 7
    for name, expected in EXPECTED.items():
        value = expected(ctrl)
        assert value != 0.0 or name in ("active_model",), f"{name} is 0 after 1.5 s: the check could not fail"
        assert row[at[name]] == value, name
    # Nothing else was written.
    others = [n for n in names if n not in step_record.CONTROLLER_FIELDS]
    assert all(math.isnan(row[at[n]]) for n in others)


def test_distinct_values_catch_a_swapped_store(ctrl: Controller) -> None:
    # Every field's value differs from every other's, so a store in the wrong place cannot pass the check above.
    values = [EXPECTED[n](ctrl) for n in record.FIELDS]
    assert len(set(values)) == len(values)


def test_telemetry_row_holds_every_models_cost_and_estimate(ctrl: Controller) -> None:
    src = TelemetrySource(ctrl, capacity=4, shared=False)
    src.record_step(12.5, 0, 2e-5, 1e-5, 100.0, 200.0)
    row = src.ring.rows[0]
    n = ctrl.bank.n
    assert n == 10
    at = step_record.index(SCALARS)
    for name, expected in EXPECTED.items():
        assert row[at[name]] == expected(ctrl), name
    assert [row[at[f]] for f in ("step_duration", "wake_lateness", "feedback_age_right", "feedback_age_left")] == [
        2e-5,
        1e-5,
        100.0,
        200.0,
    ]
    base = len(SCALARS)
    assert list(row[base : base + n]) == [m.J for m in ctrl.bank.models]
    assert list(row[base + n : base + 4 * n]) == [x for m in ctrl.bank.models for x in m.theta_hat]
    assert len(set(row[base : base + 4 * n])) == 4 * n  # all distinct: a misplaced value would show


def test_a_layout_without_the_laws_fields_together_is_refused() -> None:
    names = list(step_record.COLUMNS)
    i = names.index("v")
    names[i], names[i + 1] = names[i + 1], names[i]
    with pytest.raises(ValueError, match="in this order, together"):
        step_record.ControllerFields(names)
    with pytest.raises(ValueError, match="no place for the controller fields"):
        step_record.ControllerFields([n for n in step_record.COLUMNS if n != "s_v"])
