"""The step record: what one control step produces, the one list from which every record of it derives.

Each field has a name (the paper's symbol where it has one), a unit, its ros2msg type and where it comes from:

- ``controller``: the control step's own state (odometry of Pa, references, errors of (18)-(20), the PI-filtered
  errors s of (21), the torques of (26)-(28), the wheel speed setpoints, the active model and its theta_hat and J of
  (55), the status);
- ``loop``: the fixed-rate loop's accounting, what its drive I/O sent beyond the controller's fields (the torque
  feed-forward) and the session's time stamp (on the robot and in lockstep, in the flight log);
- ``plant``: the true pose of Pa (simulations only: a robot has no truth).

Derived from it: :data:`COLUMNS`, the simulator's record and CSV (plant + controller, in this order);
:data:`TELEMETRY`, the scalar fields of the flight log's ``wmr_rt/msg/Telemetry`` (controller + loop; the per-model
``cost`` and ``theta_hat`` arrays follow them); and :func:`index`, every field's position in its record, so
writers store by constant index (no allocation per step). Where each controller field is read from is the law's
to say (:mod:`wmr_rt.law.record`); :class:`ControllerFields` stores them.

One schema serves every ``[controller] kind``: the torque kinds command ``tau_right``/``tau_left`` and record the
wheel speeds (17) asks for in ``w_right_d``/``w_left_d``; ``kind = "velocity"`` commands ``w_right_d``/``w_left_d``
(Set_Input_Vel) and records the torques its drives report in ``tau_*`` (0.6 Get_Torques; 0 in 0.5), while the
dynamic law's own fields (``int_e_*``, ``s_*``, ``theta_hat_*``, ``j_active``) stay at their initial values.
``kind = "hybrid"`` records as ``"velocity"`` (its drives' torques in ``tau_*``: reported, or estimated in 0.5) with
the dynamic law's fields live; its torque feed-forward (Set_Input_Vel's Input_Torque_FF, CiA 402's 0x60B2, the ASCII
``v`` line's second number) as each drive received it, clamped and rounded as encoded and mapped back to the wheel,
is the loop's ``tau_ff_right``/``tau_ff_left`` (0 in the other kinds; telemetry only: the simulator has no drives).
"""

from __future__ import annotations

import csv
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from wmr_rt.law import record as law_record

if TYPE_CHECKING:
    from wmr_rt.law.controller import Controller


@dataclass(frozen=True)
class Field:
    """One field of the step record."""

    name: str
    unit: str
    source: str  # "controller", "loop" or "plant"
    doc: str
    ros_type: str = "float64"


FIELDS: tuple[Field, ...] = (
    Field("t", "s", "controller", "loop time of the step (from the first control tick)"),
    Field("x", "m", "plant", "true x of Pa (simulations)"),
    Field("y", "m", "plant", "true y of Pa (simulations)"),
    Field("phi", "rad", "plant", "true heading (simulations)"),
    Field("x_d", "m", "controller", "reference x of Pa, h_d"),
    Field("y_d", "m", "controller", "reference y of Pa, h_d"),
    Field("v", "m/s", "controller", "linear velocity from odometry"),
    Field("omega", "rad/s", "controller", "angular velocity from odometry"),
    Field("v_d", "m/s", "controller", "kinematic law's v_d (17)"),
    Field("omega_d", "rad/s", "controller", "kinematic law's omega_d (17)"),
    Field("e_v", "m/s", "controller", "velocity error e_v = v_d - v (18)"),
    Field("e_omega", "rad/s", "controller", "velocity error e_omega (18)"),
    Field("active_model", "", "controller", "the active identification model, 1..N", "uint8"),
    Field("theta_hat_1", "kg", "controller", "active model's theta_hat: m"),
    Field("theta_hat_2", "kg m^2", "controller", "active model's theta_hat: I"),
    Field("theta_hat_3", "kg m", "controller", "active model's theta_hat: m_c d"),
    Field("tau_v", "N", "controller", "force of the dynamic law (26)"),
    Field("tau_omega", "N m", "controller", "moment of the dynamic law (26)"),
    Field("tau_right", "N m", "controller", "right wheel torque commanded (kind velocity: its drive's report)"),
    Field("tau_left", "N m", "controller", "left wheel torque commanded (kind velocity: its drive's report)"),
    Field("w_right_d", "rad/s", "controller", "right wheel speed setpoint (v_d + b omega_d) / r (sent: kind velocity)"),
    Field("w_left_d", "rad/s", "controller", "left wheel speed setpoint (v_d - b omega_d) / r (sent: kind velocity)"),
    Field("x_odo", "m", "controller", "x of Pa from odometry"),
    Field("y_odo", "m", "controller", "y of Pa from odometry"),
    Field("phi_odo", "rad", "controller", "heading from odometry"),
    Field("int_e_v", "m", "controller", "integral of e_v (21)"),
    Field("int_e_omega", "rad", "controller", "integral of e_omega (21)"),
    Field("s_v", "m/s", "controller", "PI-filtered error s_v (21)"),
    Field("s_omega", "rad/s", "controller", "PI-filtered error s_omega (21)"),
    Field("j_active", "", "controller", "the active model's identification cost J (55)"),
    Field("status", "", "controller", "the step's wmr_rt.status code", "int32"),
    Field("step_duration", "s", "loop", "time spent in the control tick"),
    Field("wake_lateness", "s", "loop", "wake time less the deadline"),
    Field(
        "feedback_age_right",
        "us",
        "loop",
        "the tick's start less the receive time of the right wheel's encoder estimate it used (NaN: no bus)",
    ),
    Field(
        "feedback_age_left",
        "us",
        "loop",
        "the tick's start less the receive time of the left wheel's encoder estimate it used (NaN: no bus)",
    ),
    Field(
        "tau_ff_right",
        "N m",
        "loop",
        "right wheel torque feed-forward its drive received (kind hybrid, D84: B_bar^-1 Y2 theta_hat_a as sent, mapped"
        " back to the wheel; 0 in the other kinds; NaN: no drive)",
    ),
    Field(
        "tau_ff_left",
        "N m",
        "loop",
        "left wheel torque feed-forward its drive received (kind hybrid, D84: B_bar^-1 Y2 theta_hat_a as sent, mapped"
        " back to the wheel; 0 in the other kinds; NaN: no drive)",
    ),
    Field("stamp", "s", "loop", "session time of the step (log time less the run's epoch)"),
)

#: The simulator's record and its CSV columns.
COLUMNS: tuple[str, ...] = tuple(f.name for f in FIELDS if f.source in ("plant", "controller"))
#: The flight log's telemetry scalars (then ``cost[N]`` and ``theta_hat[n_theta N]``: 3 or, with the friction terms,
#: 7 per model, named by :func:`wmr_rt.law.dynamics.theta_names`).
TELEMETRY: tuple[str, ...] = tuple(f.name for f in FIELDS if f.source in ("controller", "loop"))
#: Fields stored as integers (the CSV writes them without a decimal point).
INTEGER_FIELDS: frozenset[str] = frozenset(f.name for f in FIELDS if f.ros_type != "float64")
BY_NAME: dict[str, Field] = {f.name: f for f in FIELDS}


def index(names: tuple[str, ...]) -> dict[str, int]:
    """Each name's position in ``names`` (a record's layout)."""
    return {name: i for i, name in enumerate(names)}


def write_csv(path: Path, rows: Iterable[Sequence[float]], columns: Sequence[str] = COLUMNS) -> int:
    """The step records ``rows`` (each in ``columns`` order: default :data:`COLUMNS`, or :data:`TELEMETRY`) as CSV
    with a header; integers without a decimal point, floats exactly (``repr``). The simulator's ``--csv`` and
    ``wmr-rt log export`` write this one format. Returns the number of rows written."""
    ints = {i for i, name in enumerate(columns) if name in INTEGER_FIELDS}
    n = 0
    with path.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(columns)
        for row in rows:
            w.writerow([int(x) if i in ints else repr(float(x)) for i, x in enumerate(row)])
            n += 1
    return n


#: The step record's controller fields: each is the law's (:data:`wmr_rt.law.record.FIELDS`, stored by
#: :func:`wmr_rt.law.record.pack`, which the law owns) or the step's own loop time ``t`` or status
#: (:data:`wmr_rt.law.record.STEP_FIELDS`).
CONTROLLER_FIELDS: tuple[str, ...] = tuple(f.name for f in FIELDS if f.source == "controller")
assert set(law_record.FIELDS) | set(law_record.STEP_FIELDS) == set(CONTROLLER_FIELDS), (
    "every controller field has one read"
)
assert not set(law_record.FIELDS) & set(law_record.STEP_FIELDS)


class ControllerFields:
    """Stores the controller's fields of a step into a row laid out as ``names`` (the simulator's record, the
    flight log's telemetry), the law's by its :func:`wmr_rt.law.record.pack`; with ``n_models``,
    the per-model arrays follow from index ``models_at`` (default: just after ``names``): J_j of each model, then
    theta_hat_j of each, ``n_theta`` entries ([m, I, m_c d]; 7 with the friction terms, D83:
    :func:`wmr_rt.law.record.models_into`). Constant indexes, stores only: no allocation
    per step. A row is a writable buffer of native doubles that takes index stores of floats: an ``array('d')``, a
    memoryview of doubles."""

    def __init__(self, names: Sequence[str], n_models: int = 0, models_at: int | None = None, n_theta: int = 3) -> None:
        at = index(tuple(names))
        missing = [n for n in CONTROLLER_FIELDS if n not in at]
        if missing:
            raise ValueError(f"the layout has no place for the controller fields {missing}")
        first = at[law_record.FIELDS[0]]
        if [at[n] for n in law_record.FIELDS] != list(range(first, first + len(law_record.FIELDS))):
            raise ValueError(f"the layout must hold the law's fields {law_record.FIELDS} in this order, together")
        self._offsets = (8 * first, 8 * (first + law_record.HALF))  # byte offsets of law_record.pack
        self._t_at = at["t"]
        self._status_at = at["status"]
        self.n_models = n_models
        base = len(names) if models_at is None else models_at
        self._at_J = tuple(range(base, base + n_models))
        self._theta_offsets = tuple(8 * (base + n_models + n_theta * j) for j in range(n_models))

    def write(self, row: law_record.Row, t: float, ctrl: Controller, status: int) -> None:
        """The step at loop time ``t`` [s] with status ``status`` into ``row``."""
        law_record.pack(ctrl, row, self._offsets)
        row[self._t_at] = t
        row[self._status_at] = status
        if self.n_models:
            law_record.models_into(ctrl.bank, row, self._at_J, self._theta_offsets)
