"""Offline closed-loop simulator: the controller at its fixed period against the RK4 plant.

At each t_k = k h the controller reads the encoders (wheel angles and speeds), computes wheel torques,
and the plant integrates over [t_k, t_k + h) with those torques held (zero-order hold). The controller's
pose comes from its odometry; the true pose of Pa is recorded beside it for evaluation.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from hil.plant import DiffDrivePlant
from hil.scenario import Scenario
from wmr_rt.controller import Controller
from wmr_rt.trajectory import make_trajectory

#: Columns of the per-step record (and of ``--csv``). x, y: the TRUE position of Pa; active_model from 1;
#: theta_hat_*: the active model's estimate after the step's update; x_odo...: the controller's odometry.
COLUMNS: tuple[str, ...] = (
    "t",
    "x",
    "y",
    "phi",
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
    "x_odo",
    "y_odo",
    "phi_odo",
    "int_e_v",
    "int_e_omega",
    "s_v",
    "s_omega",
    "J_active",
    "status",
)
COL = {name: i for i, name in enumerate(COLUMNS)}

ProgressFn = Callable[[float], None]


@dataclass
class SimResult:
    """The record of one closed-loop run."""

    scenario: Scenario
    data: NDArray[np.float64]  # shape (steps, len(COLUMNS))
    switches: int
    theta_hat_final: tuple[float, float, float]
    final_status: int
    wall_time: float  # [s]

    def col(self, name: str) -> NDArray[np.float64]:
        """One column of the record by name."""
        return self.data[:, COL[name]]

    @property
    def period(self) -> float:
        """The control period h [s]."""
        return self.scenario.controller.period


def fill_row(row: list[float], t: float, plant: DiffDrivePlant, ctrl: Controller, st: int) -> None:
    """Write one step's record (the :data:`COLUMNS`) into ``row`` (list stores only: no allocation)."""
    kin = ctrl.kinematic
    bank = ctrl.bank
    odo = ctrl.odometry
    ref = ctrl.ref
    a = bank.active
    row[0] = t
    row[1] = plant.x
    row[2] = plant.y
    row[3] = plant.phi
    row[4] = ref[0]
    row[5] = ref[1]
    row[6] = ctrl.v
    row[7] = ctrl.w
    row[8] = kin.v_d
    row[9] = kin.w_d
    row[10] = bank.e_v
    row[11] = bank.e_w
    row[12] = a + 1
    row[13] = bank.th1[a]
    row[14] = bank.th2[a]
    row[15] = bank.th3[a]
    row[16] = ctrl.tau_v
    row[17] = ctrl.tau_w
    row[18] = ctrl.tau_right
    row[19] = ctrl.tau_left
    row[20] = odo.x
    row[21] = odo.y
    row[22] = odo.phi
    row[23] = bank.int_e_v
    row[24] = bank.int_e_w
    row[25] = bank.s_v
    row[26] = bank.s_w
    row[27] = bank.J[a]
    row[28] = st


def simulate(
    scenario: Scenario,
    duration: float | None = None,
    progress: ProgressFn | None = None,
    on_step: Callable[[int, Controller, DiffDrivePlant], None] | None = None,
    log_path: str | Path | None = None,
) -> SimResult:
    """Run the closed loop for ``duration`` [s] (default: the scenario's) and return the record.

    ``progress(fraction)`` is called about every 1000 steps; ``on_step(k, controller, plant)`` (for tests)
    after every controller step, before the plant advances.
    """
    sc = scenario
    h = sc.controller.period
    T = sc.sim.duration if duration is None else duration
    n = round(T / h) + 1
    robot = sc.robot
    init = sc.initial
    plant = DiffDrivePlant(sc.theta_true, robot.r, robot.b, robot.a)
    plant.reset(init.x, init.y, init.heading, init.v, init.omega)
    ctrl = Controller(robot, sc.controller, make_trajectory(sc.trajectory))
    ctrl.activate(init.x, init.y, init.heading, plant.theta_right, plant.theta_left)
    substeps = sc.sim.plant_substeps
    recorder = None
    tele = None
    sim_t = [0.0]
    if log_path is not None:
        from hil.scenario import resolve
        from wmr_rt.flight_recorder import FlightRecorder, run_metadata
        from wmr_rt.session import SIMULATED_EPOCH_NS
        from wmr_rt.telemetry import TelemetrySource

        tele = TelemetrySource(ctrl)
        tele.set_clock(lambda: sim_t[0], 0.0)  # simulated time: the log's times are the epoch + t
        src_file = Path(sc.source) if Path(sc.source).is_file() else resolve(sc.name)
        recorder = FlightRecorder(
            log_path, tele, channel="offline", metadata=run_metadata([src_file]), epoch_ns=SIMULATED_EPOCH_NS
        )

    data = np.empty((n, len(COLUMNS)))
    row = [0.0] * len(COLUMNS)
    step = ctrl.step
    plant_step = plant.step
    r_over = 1.0 / robot.r
    b = robot.b
    t0 = time.perf_counter()
    for k in range(n):
        t = k * h
        # Encoders: wheel angles and speeds from the plant's state.
        v_p = plant.v
        w_p = plant.omega
        st = step(t, plant.theta_right, plant.theta_left, (v_p + b * w_p) * r_over, (v_p - b * w_p) * r_over)
        fill_row(row, t, plant, ctrl, st)
        data[k] = row
        if on_step is not None:
            on_step(k, ctrl, plant)
        if recorder is not None and tele is not None:
            sim_t[0] = t
            tele.record_step(t, st, 0.0, 0.0)
            recorder.truth(t, plant.x, plant.y, plant.phi)
            recorder.wait_for_space()
        if progress is not None and k % 1000 == 0:
            progress(k / n)
        plant_step(ctrl.tau_right, ctrl.tau_left, h, substeps)
    wall = time.perf_counter() - t0
    if recorder is not None:
        recorder.event("end", f"offline run of {sc.name}: {T:g} s", T)
        recorder.close()
    if progress is not None:
        progress(1.0)
    bank = ctrl.bank
    a = bank.active
    th1, th2, th3 = bank.th1, bank.th2, bank.th3
    return SimResult(
        scenario=sc,
        data=data,
        switches=bank.switches,
        theta_hat_final=(th1[a], th2[a], th3[a]),
        final_status=ctrl.status,
        wall_time=wall,
    )
