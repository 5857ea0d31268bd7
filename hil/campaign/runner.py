"""One campaign run: a :class:`~hil.campaign.spec.RunSpec` in, one row of results out (plain data, the same
bits wherever it runs).

``lockstep`` (the default): :func:`hil.hil_run.run_lockstep`, the robot's own session (bring-up, the control loop,
its torque clamp, CAN frames) against the emulated drives, with the run's faults injected. ``offline``:
:func:`hil.simulator.simulate` with what the drives would do emulated between the controller's step and the plant's
(the robot's clamp to its wheels' limit, which the identification filter is told of; a drive's ``saturation``
limit, applied silently; a ``payload`` change of the plant): faster, and no bus.
"""

from __future__ import annotations

import math
import traceback
from typing import Any

from hil.campaign.metrics import METRIC_KEYS, TorqueLimits, run_metrics
from hil.campaign.spec import DRAWS, RunSpec
from hil.faults import FaultSpec
from hil.plant import DiffDrivePlant
from hil.profiles import get_profile
from hil.scenario import Scenario
from hil.simulator import SimulationError, simulate
from wmr_rt.config.controller import VELOCITY_LOOP_KINDS, WheelConfig
from wmr_rt.law.controller import Controller

#: The CSV's columns: the run's coordinates and seed, its draws, its metrics, how it ended.
COLUMNS: tuple[str, ...] = (
    "index",
    "scenario",
    "controller",
    "seed_index",
    "seed",
    "runner",
    "duration",
    *DRAWS,
    *METRIC_KEYS,
    "profile",
    "energy_drive",
    "drive_limit_time",
    "saturated_ticks",
    "switches",
    "t_end",
    "result",
    "stop_reason",
    "error",
)


class _OfflineDrives:
    """``simulate``'s ``on_step`` hook: between the controller's step k and the plant's step over [t_k, t_k+1),
    do what the robot's loop and the emulated drives do in lockstep. The robot clamps each command to its wheel's
    limit (counted, and the identification filter is told the applied torque, decision D14); the drive clamps the
    command to its own limit as the command arrives (a ``saturation`` fault active at t_k); a ``payload`` fault
    active at t_k+1 has changed the plant when the emulator integrates up to t_k+1."""

    def __init__(self, sc: Scenario, faults: tuple[FaultSpec, ...]) -> None:
        self.h = sc.controller.period
        self.right: WheelConfig = sc.wheels.right
        self.left: WheelConfig = sc.wheels.left
        self.to_r = self.right.direction / self.right.gear_ratio
        self.to_l = self.left.direction / self.left.gear_ratio
        self.payloads = [f for f in faults if f.kind == "payload"]
        self.saturation = [f for f in faults if f.kind == "saturation"]
        self.theta0: tuple[float, float, float] | None = None
        self.factor = 1.0
        self.saturated_ticks = 0

    @staticmethod
    def _robot_clamp(m: float, lim: float) -> tuple[float, bool]:
        if -lim <= m <= lim:
            return m, False
        if math.isfinite(m):
            return (lim if m > 0.0 else -lim), True
        return 0.0, False

    def _drive_limit(self, wheel: WheelConfig, t: float) -> float:
        lim = wheel.torque_limit
        for f in self.saturation:
            if f.node in (-1, wheel.node_id) and f.start <= t + 1e-9 < f.end:
                lim = f.limit
        return lim

    def __call__(self, k: int, ctrl: Controller, plant: DiffDrivePlant) -> None:
        t = k * self.h
        if self.theta0 is None:
            self.theta0 = plant.theta
        factor = 1.0
        t_next = t + self.h
        for f in self.payloads:
            if f.start <= t_next + 1e-9 < f.end:
                factor = f.factor
        if factor != self.factor:
            self.factor = factor
            plant.set_theta((factor * self.theta0[0], factor * self.theta0[1], factor * self.theta0[2]))
        m_r, sat_r = self._robot_clamp(ctrl.tau_right * self.to_r, self.right.torque_limit)
        m_l, sat_l = self._robot_clamp(ctrl.tau_left * self.to_l, self.left.torque_limit)
        if sat_r or sat_l:
            self.saturated_ticks += 1
        ctrl.set_applied(m_r / self.to_r, m_l / self.to_l)
        lim_r = self._drive_limit(self.right, t)
        lim_l = self._drive_limit(self.left, t)
        # What the plant gets over the coming period (simulate reads these after this hook).
        ctrl.tau_right = max(-lim_r, min(lim_r, m_r)) / self.to_r
        ctrl.tau_left = max(-lim_l, min(lim_l, m_l)) / self.to_l


class _DriveTorques:
    """``run_lockstep``'s ``on_tick`` hook on a hardware profile: what the drives' motors make, sampled every
    control period, whatever the controller's kind (in velocity mode on firmware 0.5 the robot is told no torques):
    ``energy`` = sum of (tau_R^2 + tau_L^2) h of the wheel torques (rotor torque x gear ratio x efficiency) and
    ``limited``, the periods in which either drive's Iq setpoint is at its limit (its torque limit or its current
    limit, whichever binds)."""

    def __init__(self, sc: Scenario, efficiency: float) -> None:
        self.h = sc.controller.period
        self.gains = (sc.wheels.right.gear_ratio * efficiency, sc.wheels.left.gear_ratio * efficiency)
        self.energy = 0.0
        self.limited = 0
        self._limits: list[float] | None = None

    def __call__(self, t: float, emu: Any, loop: Any) -> None:
        axes = emu.axes
        if self._limits is None:
            self._limits = [
                (1.0 - 1e-6) * min(a.cfg.torque_limit, a.motor.cfg.current_lim * a.motor.kt) / a.motor.kt for a in axes
            ]
        e = 0.0
        hit = False
        for a, g, lim in zip(axes, self.gains, self._limits, strict=True):
            tau = a.rotor_torque * g
            e += tau * tau
            if abs(a.motor.iq_setpoint) >= lim:
                hit = True
        self.energy += e * self.h
        if hit:
            self.limited += 1


def execute(run: RunSpec) -> dict[str, Any]:
    """Run one campaign run and return its row (:data:`COLUMNS`). Never raises for the run's own failures: a
    numerical blow-up or an exception is the row's ``result`` and ``error`` (a campaign reports them)."""
    row: dict[str, Any] = {
        "index": run.index,
        "scenario": run.scenario,
        "controller": run.controller,
        "seed_index": run.seed_index,
        "seed": run.seed,
        "runner": run.runner,
        "duration": run.duration,
        **{k: run.draws.get(k, math.nan) for k in DRAWS},
        **dict.fromkeys(METRIC_KEYS, math.nan),
        "profile": str(run.data.get("profile", "ideal")),
        "energy_drive": math.nan,
        "drive_limit_time": math.nan,
        "saturated_ticks": math.nan,
        "switches": -1,
        "t_end": math.nan,
        "result": "",
        "stop_reason": "",
        "error": "",
    }
    try:
        sc = run.scenario_object()
        limits = TorqueLimits.of(sc.wheels.right, sc.wheels.left, run.faults)
        if run.runner == "lockstep":
            from hil.hil_run import run_lockstep

            prof = get_profile(sc.profile)
            meter = None if prof.ideal else _DriveTorques(sc, prof.gear_efficiency)
            # The robot speaks the profile's firmware's CAN Simple (the hoverboard's 0.5), as `wmr-rt demo` does.
            hil = run_lockstep(sc, duration=run.duration, faults=run.faults, version=prof.firmware, on_tick=meter)
            res = hil.sim
            if meter is not None:
                row["energy_drive"] = meter.energy
                row["drive_limit_time"] = meter.limited * sc.controller.period
            row["result"] = hil.result
            row["stop_reason"] = hil.stop_reason
            row["saturated_ticks"] = float(hil.counters.get("saturated_ticks", math.nan))
        else:
            drives = _OfflineDrives(sc, run.faults)
            try:
                res = simulate(sc, duration=run.duration, on_step=drives)
            except SimulationError as exc:
                row["result"] = "blew up"
                row["error"] = str(exc)
                return row
            row["result"] = "completed"
            row["saturated_ticks"] = float(drives.saturated_ticks)
        row["switches"] = res.switches
        row["t_end"] = float(res.data[-1, 0]) if res.data.shape[0] else math.nan
        w = run.windows
        # the record has the drives' torques (velocity loops: reported, or estimated without reports)
        reported = getattr(sc.controller, "kind", "adaptive") in VELOCITY_LOOP_KINDS
        row.update(run_metrics(res.data, sc.controller.period, limits, w.early, w.late, run.step_at, reported))
    except Exception as exc:  # a crash is a result of the campaign, reported in its row
        row["result"] = "crashed"
        row["error"] = f"{type(exc).__name__}: {exc} | " + " / ".join(
            line.strip() for line in traceback.format_exc().strip().splitlines()[-3:]
        )
    return row
