"""Offline closed-loop simulator: the controller at its fixed period against the RK4 plant.

At each t_k = k h the controller reads the encoders (wheel angles and speeds), computes wheel torques,
and the plant integrates over [t_k, t_k + h) with those torques held (zero-order hold). The controller's
pose comes from its odometry; the true pose of Pa is recorded beside it for evaluation.
"""

from __future__ import annotations

import math
import os
import time
from array import array
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from hil.plant import DiffDrivePlant
from hil.scenario import Scenario
from wmr_rt.config.controller import VELOCITY_LOOP_KINDS, LiveTrajectoryConfig
from wmr_rt.config.loader import ConfigError
from wmr_rt.config.trajectory import make_trajectory
from wmr_rt.errors import WmrRtError
from wmr_rt.flightlog.producer import step_record
from wmr_rt.law.controller import Controller

#: Columns of the per-step record (and of ``--csv``). x, y: the TRUE position of Pa; active_model from 1;
#: theta_hat_*: the active model's estimate after the step's update; x_odo...: the controller's odometry.
# The step record (wmr_rt.flightlog.producer.step_record): plant truth + the controller's state.
COLUMNS = step_record.COLUMNS
COL = step_record.index(COLUMNS)
_CONTROLLER = step_record.ControllerFields(COLUMNS)
#: The record's columns of the true pose of Pa (x, y, phi): what the flight log's truth channel takes from it.
POSE = slice(COLUMNS.index("x"), COLUMNS.index("phi") + 1)
assert COLUMNS[POSE] == ("x", "y", "phi")
_X, _Y, _PHI = COL["x"], COL["y"], COL["phi"]

ProgressFn = Callable[[float], None]


class SimulationError(WmrRtError, RuntimeError):
    """The closed loop blew up numerically (the plant's state overflowed or left the functions' domain): the
    scenario validated, but its values make the run meaningless. The message names the scenario and the time."""


def record_steps(scenario: Scenario, duration: float | None = None) -> int:
    """The rows of a run's record (one per control period, both ends included)."""
    T = scenario.sim.duration if duration is None else duration
    return round(T / scenario.controller.period) + 1


def check_record_size(scenario: Scenario, duration: float | None = None, what: str = "") -> int:
    """Refuse (:class:`~wmr_rt.config.loader.ConfigError`, one line) a run whose preallocated record (the offline
    simulator's, or the HIL harness's of the same columns) would not fit in half this machine's memory: it would
    fail to allocate, or be killed by the kernel later. Returns the number of steps."""
    T = scenario.sim.duration if duration is None else duration
    n = record_steps(scenario, T)
    need = n * len(COLUMNS) * 8
    try:
        have = os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError):  # pragma: no cover - not a POSIX system
        have = 1 << 34
    if need > have // 2:
        label = what or scenario.source
        raise ConfigError(
            f"{label}: {T:g} s at a period of {scenario.controller.period:g} s is {n:.3g} steps, a record of "
            f"{_size(need)}, more than half this machine's memory ({_size(have)}): shorten the duration"
        )
    return n


def _size(n: float) -> str:
    for unit in ("B", "KiB", "MiB", "GiB", "TiB", "PiB"):
        if n < 1024.0 or unit == "PiB":
            return f"{n:.3g} {unit}"
        n /= 1024.0
    return f"{n:.3g} PiB"  # pragma: no cover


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


def fill_row(row: array[float], t: float, plant: DiffDrivePlant, ctrl: Controller, st: int) -> None:
    """Write one step's record (the :data:`COLUMNS`) into ``row``: the plant's true pose and the controller's fields
    (stores only: no allocation)."""
    _CONTROLLER.write(row, t, ctrl, st)
    row[_X] = plant.x
    row[_Y] = plant.y
    row[_PHI] = plant.phi


class OfflineDrives:
    """A hardware profile's drives and plant without a bus (``wmr-rt sim --profile``): the emulator's physics
    (:class:`hil.emulator.DriveEmulator`: the motor model, the encoder PLL, the plant's realism, at the profile's
    drive rate), its axes armed in torque mode from the start; the controller's wheel torques go to them as the
    robot's DriveIO would encode them (through direction and gear, clamped to the wheel's limit), and the estimates
    come back as the robot's DriveIO would decode them. What the offline run has not: the frames, their f32
    rounding and the wire's timing (the HIL has them)."""

    def __init__(self, sc: Scenario) -> None:
        from hil.emulator import DriveEmulator
        from wmr_rt.drive.odrive_can import AxisState

        self.emu = DriveEmulator(sc, lambda can_id, data: None)
        self.plant = self.emu.plant
        wheels = (sc.wheels.right, sc.wheels.left)
        self._to_motor = tuple(w.direction / w.gear_ratio for w in wheels)  # wheel N m -> motor N m
        self._to_wheel = tuple(w.direction * 2.0 * math.pi / w.gear_ratio for w in wheels)  # motor turns -> rad
        self._limits = tuple(w.torque_limit for w in wheels)
        for axis in self.emu.axes:
            axis._request_state(AxisState.CLOSED_LOOP_CONTROL)  # the saved configuration: torque, PASSTHROUGH

    def reset(self, x: float, y: float, phi: float, v: float = 0.0, omega: float = 0.0) -> None:
        """The plant at the start, the encoders on it (as DriveEmulator starts them)."""
        self.plant.reset(x, y, phi, v, omega)
        self.emu.publish_feedback()
        for axis in self.emu.axes:
            axis.init_encoder()

    def feedback(self) -> tuple[float, float, float, float]:
        """The wheels' angles [rad] and speeds [rad/s] from the drives' estimates."""
        right, left = self.emu.axes
        kr, kl = self._to_wheel
        return kr * right.pos, kl * left.pos, kr * right.vel, kl * left.vel

    def command(self, tau_right: float, tau_left: float, t_next: float) -> None:
        """Wheel torques [N m] to the drives, then the emulator's physics up to ``t_next`` [s]."""
        right, left = self.emu.axes
        kr, kl = self._to_motor
        lr, ll = self._limits
        right.input_torque = max(-lr, min(lr, kr * tau_right))
        left.input_torque = max(-ll, min(ll, kl * tau_left))
        self.emu.advance_to(t_next)


def simulate(
    scenario: Scenario,
    duration: float | None = None,
    progress: ProgressFn | None = None,
    on_step: Callable[[int, Controller, DiffDrivePlant], None] | None = None,
    log_path: str | Path | None = None,
) -> SimResult:
    """Run the closed loop for ``duration`` [s] (default: the scenario's) and return the record.

    ``progress(fraction)`` is called about every 1000 steps; ``on_step(k, controller, plant)`` (for tests)
    after every controller step, before the plant advances. A numerical blow-up (the plant's state overflows or
    leaves the domain of its functions) raises :class:`SimulationError` naming the scenario and the time.
    """
    sc = scenario
    if isinstance(sc.trajectory, LiveTrajectoryConfig):
        raise ConfigError(
            f'{sc.source}: [trajectory] kind = "live" streams from another process to a robot session: '
            "use wmr-rt demo or wmr-rt run (the offline simulator has no stream)"
        )
    if sc.controller.kind in VELOCITY_LOOP_KINDS:
        raise ConfigError(
            f'{sc.source}: [controller] kind = "{sc.controller.kind}" drives the wheels through the drives\' own'
            " velocity loops: use wmr-rt demo (the offline simulator has no drives)"
        )
    h = sc.controller.period
    T = sc.sim.duration if duration is None else duration
    n = round(T / h) + 1
    robot = sc.robot
    init = sc.initial
    drives = None if sc.profile == "ideal" else OfflineDrives(sc)
    plant: Any = DiffDrivePlant(sc.theta_true, robot.r, robot.b, robot.a) if drives is None else drives.plant
    plant.reset(init.x, init.y, init.heading, init.v, init.omega)
    ctrl = Controller(robot, sc.controller, make_trajectory(sc.trajectory))
    ctrl.activate(init.x, init.y, init.heading, plant.theta_right, plant.theta_left)
    substeps = sc.sim.plant_substeps
    recorder = None
    tele = None
    sim_t = [0.0]
    if log_path is not None:
        from hil.scenario import resolve
        from wmr_rt.flightlog.producer.telemetry import TelemetrySource
        from wmr_rt.flightlog.recorder import TRUTH_BATCH, FlightRecorder, run_metadata
        from wmr_rt.session import SIMULATED_EPOCH_NS

        tele = TelemetrySource(ctrl)
        tele.set_clock(lambda: sim_t[0], 0.0)  # simulated time: the log's times are the epoch + t
        src_file = Path(sc.source) if Path(sc.source).is_file() else resolve(sc.name)
        recorder = FlightRecorder(
            log_path, tele, channel="offline", metadata=run_metadata([src_file]), epoch_ns=SIMULATED_EPOCH_NS
        )

    data = np.empty((n, len(COLUMNS)))
    row = array("d", bytes(8 * len(COLUMNS)))
    done = [0]  # rows of data filled
    if recorder is not None:
        recorder.feed_truth(data[:, COLUMNS.index("t")], data[:, POSE], lambda: done[0])
    step = ctrl.step
    plant_step = plant.step
    r_over = 1.0 / robot.r
    b = robot.b
    t0 = time.perf_counter()
    k = 0
    try:
        for k in range(n):
            t = k * h
            if drives is not None:  # a hardware profile: the drives' encoder estimates, through their PLL
                st = step(t, *drives.feedback())
            else:  # Encoders: wheel angles and speeds from the plant's state.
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
                done[0] = k + 1  # the true pose is the row's (feed_truth: t, then x, y, phi)
                if k % TRUTH_BATCH == TRUTH_BATCH - 1:
                    recorder.send_truth()
                recorder.wait_for_space()
            if progress is not None and k % 1000 == 0:
                progress(k / n)
            if drives is not None:
                drives.command(ctrl.tau_right, ctrl.tau_left, t + h)
            else:
                plant_step(ctrl.tau_right, ctrl.tau_left, h, substeps)
    except (ArithmeticError, ValueError) as exc:  # OverflowError, a math domain error (cos of inf)
        t_fail = k * h
        if recorder is not None:
            recorder.event("error", f"offline run of {sc.name} blew up at t = {t_fail:g} s: {exc}", t_fail)
            recorder.close()
        raise SimulationError(
            f"{sc.source}: the simulation blew up numerically at t = {t_fail:.6g} s ({exc}): the scenario's "
            "values (gains, plant, trajectory, robot) are outside what the closed loop can integrate"
        ) from exc
    wall = time.perf_counter() - t0
    if recorder is not None:
        recorder.event("end", f"offline run of {sc.name}: {T:g} s", T)
        recorder.close()
    if progress is not None:
        progress(1.0)
    bank = ctrl.bank
    a = bank.active
    th = bank.models[a].theta_hat
    return SimResult(
        scenario=sc,
        data=data,
        switches=bank.switches,
        theta_hat_final=(th[0], th[1], th[2]),
        final_status=ctrl.status,
        wall_time=wall,
    )
