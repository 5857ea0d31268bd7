"""Per-run metrics of a comparison campaign, from a run's record (:data:`hil.simulator.COLUMNS`).

- ``rms_h_early`` / ``peak_h_early``: RMS and peak of the true ||h~|| over 0 .. early (5 s);
- ``rms_h_late`` / ``peak_h_late``: the same from ``late`` (20 s) to the end;
- ``rms_h_step`` / ``peak_h_step``: the same from the step (a payload step's start) to the end (NaN: no step);
- ``iae2``: int (e_v^2 + e_omega^2) dt over the run; ``iae2_step``: the same after the step;
- ``energy``: int (tau_R^2 + tau_L^2) dt of the wheel torques the drives apply [N^2 m^2 s];
- ``sat_time``: time [s] with either wheel's command beyond its limit, the robot's own clamp (the wheels'
  ``torque_limit``) or a drive's lower one (a ``saturation`` fault, applied silently by the drive); with
  ``[controller] kind = "velocity"``, the time either drive's reported torque is at its limit.

The record holds the torques the controller commanded; what the drives apply is that command clamped to the
robot's limit and then to the drive's, each held for one period (zero-order hold: the energy is a sum over the
periods). The integrals of the errors are trapezoidal, as :mod:`hil.metrics`'s.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from hil.faults import FaultSpec
from hil.simulator import COL
from wmr_rt.config.controller import WheelConfig

#: (key, label, unit) of every metric, in the CSV's order.
METRICS: tuple[tuple[str, str, str], ...] = (
    ("rms_h_early", "RMS |h~| 0-early", "m"),
    ("peak_h_early", "peak |h~| 0-early", "m"),
    ("rms_h_late", "RMS |h~| late-end", "m"),
    ("peak_h_late", "peak |h~| late-end", "m"),
    ("rms_h_step", "RMS |h~| after the step", "m"),
    ("peak_h_step", "peak |h~| after the step", "m"),
    ("iae2", "int (e_v^2+e_w^2) dt", ""),
    ("iae2_step", "int (e_v^2+e_w^2) dt after the step", ""),
    ("energy", "int (tau_R^2+tau_L^2) dt", "N^2 m^2 s"),
    ("sat_time", "time in torque saturation", "s"),
)
METRIC_KEYS = tuple(k for k, _, _ in METRICS)


@dataclass(frozen=True)
class TorqueLimits:
    """What limits each wheel's torque: the robot's clamp (its wheels' ``torque_limit`` at the motor) and the
    drives' ``saturation`` faults (a lower limit at the motor over a window, per node or both)."""

    right: WheelConfig
    left: WheelConfig
    saturation: tuple[FaultSpec, ...] = ()

    @staticmethod
    def of(right: WheelConfig, left: WheelConfig, faults: Sequence[FaultSpec]) -> TorqueLimits:
        return TorqueLimits(right, left, tuple(f for f in faults if f.kind == "saturation"))

    def drive_limit(self, wheel: WheelConfig, t: NDArray[np.float64]) -> NDArray[np.float64]:
        """The drive's limit [N m at the motor] at each time ``t`` (loop time of the command's arrival)."""
        lim = np.full(t.shape, wheel.torque_limit)
        for f in self.saturation:
            if f.node in (-1, wheel.node_id):
                on = (f.start <= t + 1e-9) & (t + 1e-9 < f.end)
                lim[on] = f.limit
        return lim


def _rms_peak(e: NDArray[np.float64], mask: NDArray[np.bool_]) -> tuple[float, float]:
    if not np.any(mask):
        return (math.nan, math.nan)
    sel = e[mask]
    return (float(np.sqrt(np.mean(sel * sel))), float(np.max(sel)))


def _integral(t: NDArray[np.float64], y: NDArray[np.float64], mask: NDArray[np.bool_]) -> float:
    return float(np.trapezoid(y[mask], t[mask])) if np.count_nonzero(mask) > 1 else math.nan


def applied_torques(
    data: NDArray[np.float64], limits: TorqueLimits, reported: bool = False
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.bool_]]:
    """The wheel torques the drives apply at each row (right, left) and whether either wheel's torque was at its
    limit. The record's torques are commands (clamped here by the robot's limit and the drive's, as they are on
    their way; a non-finite command is sent as zero, decision D44), or, with ``reported`` (``[controller] kind =
    "velocity"``: the drives' own velocity loop computes the torque), the drives' reports, already within their
    limits: saturated there means at the limit (within its f32 rounding)."""
    t = data[:, COL["t"]]
    out = []
    clamped = np.zeros(t.shape, dtype=bool)
    for wheel, col in ((limits.right, "tau_right"), (limits.left, "tau_left")):
        to_motor = wheel.direction / wheel.gear_ratio
        m = data[:, COL[col]] * to_motor
        finite = np.isfinite(m)
        m = np.where(finite, m, 0.0)
        lim = np.minimum(wheel.torque_limit, limits.drive_limit(wheel, t))
        over = np.abs(m) >= lim * (1.0 - 1e-6) if reported else np.abs(m) > lim
        clamped |= over
        out.append(np.clip(m, -lim, lim) / to_motor)
    return out[0], out[1], clamped


def run_metrics(
    data: NDArray[np.float64],
    period: float,
    limits: TorqueLimits,
    early: float,
    late: float,
    step_at: float,
    reported: bool = False,
) -> dict[str, float]:
    """Every metric of :data:`METRICS` of one run's record (rows: control periods; ``reported``: its torques are
    the drives' reports, :func:`applied_torques`)."""
    nan = math.nan
    if data.shape[0] == 0:
        return dict.fromkeys(METRIC_KEYS, nan)
    t = data[:, COL["t"]]
    eh = np.hypot(data[:, COL["x_d"]] - data[:, COL["x"]], data[:, COL["y_d"]] - data[:, COL["y"]])
    ev = data[:, COL["e_v"]]
    ew = data[:, COL["e_omega"]]
    sq = ev * ev + ew * ew
    out: dict[str, float] = {}
    out["rms_h_early"], out["peak_h_early"] = _rms_peak(eh, t <= early + 1e-9)
    out["rms_h_late"], out["peak_h_late"] = _rms_peak(eh, t >= late - 1e-9)
    if math.isnan(step_at):
        out["rms_h_step"] = out["peak_h_step"] = out["iae2_step"] = nan
    else:
        after = t >= step_at - 1e-9
        out["rms_h_step"], out["peak_h_step"] = _rms_peak(eh, after)
        out["iae2_step"] = _integral(t, sq, after)
    out["iae2"] = _integral(t, sq, np.ones(t.shape, dtype=bool))
    right, left, clamped = applied_torques(data, limits, reported)
    # Each row's torque is held for the period after it; the last row's lies beyond the run.
    out["energy"] = float(np.sum(right[:-1] ** 2 + left[:-1] ** 2) * period)
    out["sat_time"] = float(np.count_nonzero(clamped) * period)  # ticks, as the loop's saturated_ticks
    return {k: out[k] for k in METRIC_KEYS}
