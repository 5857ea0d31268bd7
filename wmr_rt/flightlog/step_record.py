"""The step record: what one control step produces, the one list from which every record of it derives.

Each field has a name (the paper's symbol where it has one), a unit, its ros2msg type and where it comes from:

- ``controller``: the control step's own state (odometry of Pa, references, errors of (18)-(20), the PI-filtered
  errors s of (21), the torques of (26)-(28), the wheel speed setpoints, the active model and its theta_hat and J of
  (55), the status);
- ``loop``: the fixed-rate loop's accounting and the session's time stamp (on the robot, in the flight log);
- ``plant``: the true pose of Pa (simulations only: a robot has no truth).

Derived from it: :data:`COLUMNS`, the simulator's record and CSV (plant + controller, in this order);
:data:`TELEMETRY`, the scalar fields of the flight log's ``wmr_rt/msg/Telemetry`` (controller + loop; the per-model
``cost`` and ``theta_hat`` arrays follow them); and :func:`index`, every field's position in its record, so
writers store by constant index (no allocation per step).

One schema serves every ``[controller] kind``: the torque kinds command ``tau_right``/``tau_left`` and record the
wheel speeds (17) asks for in ``w_right_d``/``w_left_d``; ``kind = "velocity"`` commands ``w_right_d``/``w_left_d``
(Set_Input_Vel) and records the torques its drives report in ``tau_*`` (0.6 Get_Torques; 0 in 0.5), while the
dynamic law's own fields (``int_e_*``, ``s_*``, ``theta_hat_*``, ``j_active``) stay at their initial values.
"""

from __future__ import annotations

import csv
import struct
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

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
    n = 0
    with path.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(COLUMNS)
        for row in rows:
            w.writerow([int(x) if i in ints else repr(float(x)) for i, x in enumerate(row)])
            n += 1
    return n


#: Where each controller field of a step is read from: an expression over the step's ``t`` [s], ``status`` and
#: controller ``ctrl``, with ``kin``, ``bank``, ``odo``, ``ref`` and ``a`` (the active model's index) bound as in
#: :data:`_PROLOGUE`. The one place the step record is read off the controller: :class:`ControllerFields` compiles
#: its stores (and the flight log's packer) from it.
READS: dict[str, str] = {
    "t": "t",
    "x_d": "ref[0]",
    "y_d": "ref[1]",
    "v": "ctrl.v",
    "omega": "ctrl.w",
    "v_d": "kin.v_d",
    "omega_d": "kin.w_d",
    "e_v": "ctrl.e_v",
    "e_omega": "ctrl.e_w",
    "active_model": "a + 1",
    "theta_hat_1": "bank.models[a].theta_hat[0]",
    "theta_hat_2": "bank.models[a].theta_hat[1]",
    "theta_hat_3": "bank.models[a].theta_hat[2]",
    "tau_v": "ctrl.tau_v",
    "tau_omega": "ctrl.tau_w",
    "tau_right": "ctrl.tau_right",
    "tau_left": "ctrl.tau_left",
    "w_right_d": "ctrl.w_right_d",
    "w_left_d": "ctrl.w_left_d",
    "x_odo": "odo.x",
    "y_odo": "odo.y",
    "phi_odo": "odo.phi",
    "int_e_v": "bank.int_e_v",
    "int_e_omega": "bank.int_e_w",
    "s_v": "bank.s_v",
    "s_omega": "bank.s_w",
    "j_active": "bank.models[a].J",
    "status": "status",
}
_PROLOGUE = (
    "    kin = ctrl.kinematic\n    bank = ctrl.bank\n    odo = ctrl.odometry\n    ref = ctrl.ref\n    a = bank.active\n"
)
assert set(READS) == {f.name for f in FIELDS if f.source == "controller"}, "every controller field has one read"


def _compile(name: str, source: str, namespace: dict[str, Any]) -> Any:
    """The function ``name`` defined by ``source`` (generated here from :data:`READS`, never from input)."""
    exec(compile(source, f"<wmr_rt.flightlog.step_record {name}>", "exec"), namespace)
    return namespace[name]


class ControllerFields:
    """Stores the controller's fields of a step into a row laid out as ``names`` (the simulator's record, the
    flight log's telemetry). Constant indexes, stores only: no allocation per step. :meth:`write` is compiled
    once per layout from :data:`READS` (one store per field, as a hand-written function would do it)."""

    def __init__(self, names: Sequence[str]) -> None:
        at = index(tuple(names))
        missing = [n for n in READS if n not in at]
        if missing:
            raise ValueError(f"the layout has no place for the controller fields {missing}")
        body = "".join(f"    row[{at[n]}] = {expr}\n" for n, expr in READS.items())
        self.write: Callable[[Any, float, Controller, int], None] = _compile(
            "write", "def write(row, t, ctrl, status):\n" + _PROLOGUE + body, {}
        )
        self.write.__doc__ = "The step at loop time ``t`` [s] with status ``status`` into ``row``."

    @staticmethod
    def packer(names: Sequence[str], args: Sequence[str], tail: Sequence[str]) -> Callable[..., None]:
        """A function ``pack(buf, t, ctrl, status, *args)`` that writes one record of native doubles into the bytes
        ``buf`` (from its start) with a few ``struct.pack_into`` calls instead of a store per value: the
        fields ``names`` in order (each a controller field of :data:`READS` or one of ``args``), then the
        expressions ``tail`` (over the same names, e.g. ``bank.models[0].J``). The flight log's telemetry row.

        At most :data:`PACK_CHUNK` values per call: CPython 3.11 calls a C function with more arguments than that
        through heap-allocated storage (measured: 6 to 9 allocations per call from 30 arguments on, none at 25)."""
        exprs = []
        for n in names:
            if n in args:
                exprs.append(n)
            elif n in READS:
                exprs.append(READS[n])
            else:
                raise ValueError(f"{n!r} is neither a controller field nor an argument")
        values = [*exprs, *tail]
        namespace: dict[str, Any] = {}
        calls = []
        for start in range(0, len(values), PACK_CHUNK):
            chunk = values[start : start + PACK_CHUNK]
            name = f"_pack_{start}"
            namespace[name] = struct.Struct(f"={len(chunk)}d").pack_into
            # A constant offset: an int computed per call above 256 would be an allocation.
            calls.append(f"    {name}(buf, {8 * start}, {', '.join(chunk)})\n")
        params = ", ".join(["buf", "t", "ctrl", "status", *args])
        fn: Callable[..., None] = _compile("pack", f"def pack({params}):\n{_PROLOGUE}{''.join(calls)}", namespace)
        return fn


#: Values per ``pack_into`` call of :meth:`ControllerFields.packer`.
PACK_CHUNK = 24
