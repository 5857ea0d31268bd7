"""The step record: what one control step produces, the one list from which every record of it derives.

Each field has a name (the paper's symbol where it has one), a unit, its ros2msg type and where it comes from:

- ``controller``: the control step's own state (odometry of Pa, references, errors of (18)-(20), the PI-filtered
  errors s of (21), the torques of (26)-(28), the wheel speed setpoints, the active model and its theta_hat and J of
  (55), the status);
- ``loop``: the fixed-rate loop's accounting and the session's time stamp (on the robot, in the flight log);
- ``plant``: the true pose of Pa (simulations only: a robot has no truth).

Derived from it: :data:`COLUMNS`, the simulator's record and CSV (plant + controller, in this order);
:data:`TELEMETRY`, the scalar fields of the flight log's ``wmr_rt/msg/Telemetry`` (controller + loop; the per-model
``cost`` and ``theta_hat`` arrays follow them); and :data:`INDEX`, every field's position in its record, so
writers store by constant index (no allocation per step).

One schema serves every ``[controller] kind``: the torque kinds command ``tau_right``/``tau_left`` and record the
wheel speeds (17) asks for in ``w_right_d``/``w_left_d``; ``kind = "velocity"`` commands ``w_right_d``/``w_left_d``
(Set_Input_Vel) and records the torques its drives report in ``tau_*`` (0.6 Get_Torques; 0 in 0.5), while the
dynamic law's own fields (``int_e_*``, ``s_*``, ``theta_hat_*``, ``j_active``) stay at their initial values.
"""

from __future__ import annotations

import csv
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from wmr_rt.controller import Controller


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
    Field("stamp", "s", "loop", "session time of the step (log time less the run's epoch)"),
)

#: The simulator's record and its CSV columns.
COLUMNS: tuple[str, ...] = tuple(f.name for f in FIELDS if f.source in ("plant", "controller"))
#: The flight log's telemetry scalars (then ``cost[N]`` and ``theta_hat[3N]``).
TELEMETRY: tuple[str, ...] = tuple(f.name for f in FIELDS if f.source in ("controller", "loop"))
#: Fields stored as integers (the CSV writes them without a decimal point).
INTEGER_FIELDS: frozenset[str] = frozenset(f.name for f in FIELDS if f.ros_type != "float64")
BY_NAME: dict[str, Field] = {f.name: f for f in FIELDS}


def index(names: tuple[str, ...]) -> dict[str, int]:
    """Each name's position in ``names`` (a record's layout)."""
    return {name: i for i, name in enumerate(names)}


def write_csv(path: Path, rows: Iterable[Sequence[float]]) -> int:
    """The step records ``rows`` (each in :data:`COLUMNS` order) as CSV with a header; integers without a decimal
    point, floats exactly (``repr``). The simulator's ``--csv`` and ``wmr-rt log export`` write this one format.
    Returns the number of rows written."""
    ints = {i for i, name in enumerate(COLUMNS) if name in INTEGER_FIELDS}
    path.parent.mkdir(parents=True, exist_ok=True)
    n = 0
    with path.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(COLUMNS)
        for row in rows:
            w.writerow([int(x) if i in ints else repr(float(x)) for i, x in enumerate(row)])
            n += 1
    return n


class ControllerFields:
    """Stores the controller's fields of a step into a row laid out as ``names`` (the simulator's record, the
    flight log's telemetry): the one place where the step record is read off the controller. Constant indexes,
    stores only: no allocation per step."""

    def __init__(self, names: Sequence[str]) -> None:
        at = index(tuple(names))
        self.t, self.x_d, self.y_d, self.v, self.omega = at["t"], at["x_d"], at["y_d"], at["v"], at["omega"]
        self.v_d, self.omega_d, self.e_v, self.e_omega = at["v_d"], at["omega_d"], at["e_v"], at["e_omega"]
        self.active, self.th1, self.th2, self.th3 = (
            at["active_model"],
            at["theta_hat_1"],
            at["theta_hat_2"],
            at["theta_hat_3"],
        )
        self.tau_v, self.tau_omega, self.tau_r, self.tau_l = (
            at["tau_v"],
            at["tau_omega"],
            at["tau_right"],
            at["tau_left"],
        )
        self.w_r, self.w_l = at["w_right_d"], at["w_left_d"]
        self.x_odo, self.y_odo, self.phi_odo = at["x_odo"], at["y_odo"], at["phi_odo"]
        self.int_e_v, self.int_e_omega, self.s_v, self.s_omega = (
            at["int_e_v"],
            at["int_e_omega"],
            at["s_v"],
            at["s_omega"],
        )
        self.j_active, self.status = at["j_active"], at["status"]

    def write(self, row: Any, t: float, ctrl: Controller, status: int) -> None:
        """The step at loop time ``t`` [s] with status ``status`` into ``row``."""
        kin = ctrl.kinematic
        bank = ctrl.bank
        odo = ctrl.odometry
        ref = ctrl.ref
        a = bank.active
        row[self.t] = t
        row[self.x_d] = ref[0]
        row[self.y_d] = ref[1]
        row[self.v] = ctrl.v
        row[self.omega] = ctrl.w
        row[self.v_d] = kin.v_d
        row[self.omega_d] = kin.w_d
        row[self.e_v] = ctrl.e_v
        row[self.e_omega] = ctrl.e_w
        row[self.active] = a + 1
        row[self.th1] = bank.th1[a]
        row[self.th2] = bank.th2[a]
        row[self.th3] = bank.th3[a]
        row[self.tau_v] = ctrl.tau_v
        row[self.tau_omega] = ctrl.tau_w
        row[self.tau_r] = ctrl.tau_right
        row[self.tau_l] = ctrl.tau_left
        row[self.w_r] = ctrl.w_right_d
        row[self.w_l] = ctrl.w_left_d
        row[self.x_odo] = odo.x
        row[self.y_odo] = odo.y
        row[self.phi_odo] = odo.phi
        row[self.int_e_v] = bank.int_e_v
        row[self.int_e_omega] = bank.int_e_w
        row[self.s_v] = bank.s_v
        row[self.s_omega] = bank.s_w
        row[self.j_active] = bank.J[a]
        row[self.status] = status
