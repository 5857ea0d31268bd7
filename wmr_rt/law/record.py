"""What the control law exposes to the step record (:mod:`wmr_rt.flightlog.producer.step_record`).

The law owns these reads: plain code over the :class:`~wmr_rt.law.controller.Controller` after its ``step``, typed
(mypy checks every attribute it names) and evaluated on an activated controller by ``tests/test_law_record.py``
(every field against the law's own attribute), so a rename in the law breaks a test, not the first row written.

- :func:`pack`: the controller's state for each ``controller`` field of the step record (:data:`FIELDS`), except
  ``t`` and ``status`` (the step's own time and result, which the step record stores itself, :data:`STEP_FIELDS`);
- :func:`models_into`: the per-model arrays of the flight log's telemetry, the cost J_j (55) of every model and its
  theta_hat_j = [m, I, m_c d] (with the friction terms, D83, then [f_v,R, f_v,L, f_c,R, f_c,L]: ``bank.n_theta``
  entries per model).

Every value stored is a float (or a small int) the law already holds: no allocation when a row is stored.
"""

from __future__ import annotations

import struct
from typing import TYPE_CHECKING, Any, TypeAlias

if TYPE_CHECKING:
    from wmr_rt.law.adaptive import ModelBank
    from wmr_rt.law.controller import Controller


#: A row a record is stored into: a writable buffer of native doubles that takes index stores of floats (an
#: ``array('d')``, a memoryview cast to ``"d"``).
Row: TypeAlias = Any


#: The controller fields of the step record that are the step's own (its loop time and returned status), not the
#: law's state: the step record stores them from the step's arguments.
STEP_FIELDS: tuple[str, ...] = ("t", "status")

#: The law's fields of the step record, in the step record's order (contiguous in every layout): the order
#: :func:`pack` writes them in.
FIELDS: tuple[str, ...] = (
    "x_d",
    "y_d",
    "v",
    "omega",
    "v_d",
    "omega_d",
    "e_v",
    "e_omega",
    "active_model",
    "theta_hat_1",
    "theta_hat_2",
    "theta_hat_3",
    "tau_v",
    "tau_omega",
    "tau_right",
    "tau_left",
    "w_right_d",
    "w_left_d",
    "x_odo",
    "y_odo",
    "phi_odo",
    "int_e_v",
    "int_e_omega",
    "s_v",
    "s_omega",
    "j_active",
)


#: Values per ``pack_into`` call of :func:`pack`: CPython 3.11 calls a C function with more arguments than about 25
#: through heap-allocated storage (decision D74).
HALF = 13
_PACK_HALF = struct.Struct(f"={HALF}d").pack_into
assert len(FIELDS) == 2 * HALF


def pack(ctrl: Controller, buf: Row, offsets: tuple[int, int]) -> None:
    """The controller's state after its step, :data:`FIELDS` in order as native doubles, into the writable buffer
    ``buf`` from byte ``offsets[0]``: two ``pack_into`` calls of :data:`HALF` values, the second at ``offsets[1]``
    (both given: an offset computed per call above 256 would be an allocation). Reads of attributes the law holds."""
    ref = ctrl.ref
    kin = ctrl.kinematic
    odo = ctrl.odometry
    bank = ctrl.bank
    a = bank.active
    model = bank.models[a]
    theta_hat = model.theta_hat
    _PACK_HALF(
        buf,
        offsets[0],
        ref[0],  # x_d: h_d, the reference position of Pa
        ref[1],  # y_d
        ctrl.v,  # v: the measured body velocities (the wheel speeds through B^-1)
        ctrl.w,  # omega
        kin.v_d,  # v_d (17)
        kin.w_d,  # omega_d (17)
        ctrl.e_v,  # e_v (19)
        ctrl.e_w,  # e_omega (19)
        a + 1,  # active_model, 1..N
        theta_hat[0],  # theta_hat_1: m
        theta_hat[1],  # theta_hat_2: I
        theta_hat[2],  # theta_hat_3: m_c d
        ctrl.tau_v,  # tau_v: tau_bar applied (26), (39)
    )
    _PACK_HALF(
        buf,
        offsets[1],
        ctrl.tau_w,  # tau_omega
        ctrl.tau_right,  # tau_right
        ctrl.tau_left,  # tau_left
        ctrl.w_right_d,  # w_right_d
        ctrl.w_left_d,  # w_left_d
        odo.x,  # x_odo
        odo.y,  # y_odo
        odo.phi,  # phi_odo
        bank.int_e_v,  # int_e_v (21)
        bank.int_e_w,  # int_e_omega (21)
        bank.s_v,  # s_v (18)
        bank.s_w,  # s_omega (18)
        model.J,  # j_active: J_a (55)
    )


_PACK_THETA = struct.Struct("=3d").pack_into
_PACK_THETA_FRICTION = struct.Struct("=7d").pack_into


def models_into(bank: ModelBank, row: Row, at_J: tuple[int, ...], theta_offsets: tuple[int, ...]) -> None:
    """Store J_j (55) of every model j at ``row[at_J[j]]`` and its theta_hat_j = [m, I, m_c d] (with the friction
    terms, D83, its 7 entries) as native doubles at byte ``theta_offsets[j]`` of ``row`` (a writable buffer). The
    positions are precomputed: an int computed per step above 256 would be an allocation."""
    models = bank.models
    n = bank.n
    j = 0
    if bank.n_theta == 7:
        while j < n:
            model = models[j]
            th = model.theta_hat
            row[at_J[j]] = model.J
            _PACK_THETA_FRICTION(row, theta_offsets[j], th[0], th[1], th[2], th[3], th[4], th[5], th[6])
            j += 1
        return
    while j < n:  # not a for loop: its iterator would be an allocation per row
        model = models[j]
        theta_hat = model.theta_hat
        row[at_J[j]] = model.J
        _PACK_THETA(row, theta_offsets[j], theta_hat[0], theta_hat[1], theta_hat[2])
        j += 1
