"""The complete control law of Fig. 2: odometry -> kinematic controller (17) -> adaptive multi-model
dynamic controller (18)-(43) -> wheel torques through B_bar^{-1}.

``[controller] kind`` selects what drives the wheels: ``"adaptive"`` (the above), ``"fixed"`` (the same law with
Gamma = 0 and one model: configuration only, checked by the config), ``"velocity"`` (the baseline of ros2_control's
diff_drive_controller with odrive_ros2_control: the same kinematic law (17), its (v_d, omega_d) turned into wheel
speed setpoints w_R = (v_d + b omega_d) / r, w_L = (v_d - b omega_d) / r for the drives' own velocity loops; no
dynamic law runs, and the torques recorded are the ones the drives report, :meth:`Controller.set_drive_torques`),
``"hybrid"`` (the same wheel speed setpoints, with the multi-model bank running as in ``"adaptive"``, its updates
(37) without the direct term, and the model part of (39), B_bar^{-1} Y2 theta_hat_a at lambda = 0, as the drives'
torque feed-forward ``tau_ff_right``/``tau_ff_left``; K_v s is left out, the drives' PI closes the loop, decision
D84; the identification filter sees the torques the drives report, :meth:`Controller.set_drive_torques`).

Lifecycle (after ros2_control's controllers): construct (configure: every buffer allocated once),
:meth:`Controller.activate` (initial pose and encoder reading), then :meth:`Controller.step` once per
fixed period. ``step`` raises nothing for expected faults: it returns a :mod:`wmr_rt.status` code, and on a
fault commands zero torque and latches until the next ``activate``.
"""

from __future__ import annotations

import math

from wmr_rt.config.controller import VELOCITY_LOOP_KINDS, ControllerConfig, RobotGeometry
from wmr_rt.law.adaptive import make_bank
from wmr_rt.law.kinematic import KinematicController
from wmr_rt.law.odometry import Odometry
from wmr_rt.path.trajectory import Trajectory
from wmr_rt.status import Status

#: :attr:`Status.OK` as a module global for the per-step path: an IntEnum member looked up on its class costs about
#: 70 ns on CPython 3.11, a global about 20 (the same member under a private name, not a second code).
_OK = Status.OK

_isfinite = math.isfinite


class Controller:
    """Trajectory-tracking controller for a differential-drive robot (one fixed-period ``step``)."""

    def __init__(self, robot: RobotGeometry, cfg: ControllerConfig, trajectory: Trajectory) -> None:
        self.robot = robot
        self.cfg = cfg
        self.period = cfg.period
        self.trajectory = trajectory
        self.r = robot.r
        self.b = robot.b
        self.half_r = 0.5 * robot.r
        self.half_r_over_b = 0.5 * robot.r / robot.b
        self.inv_r = 1.0 / robot.r
        self.b_over_r = robot.b / robot.r
        self.inv_b = 1.0 / robot.b
        self.odometry = Odometry(robot)
        self.kinematic = KinematicController(cfg.kinematic, robot.a)
        self.bank = make_bank(cfg, robot.r, robot.b)  # with [controller.dynamic] friction: D83
        if cfg.kind == "hybrid":
            # Decision D84: the drives' velocity PI is the error loop, so the bank runs at lambda = 0, Y2 at the
            # reference (a_r = v_d_dot, v_r = v_d: the inverse model along it; an integral of e_v the host's torque
            # never acts on would only wind up), and its update (37) without the direct term Y2^T s (whose
            # convergence needs K_v s in the torque): the models identify from the drives' torques alone.
            # ([controller.dynamic] lam and K_v are unused by the kind.)
            self.bank.lam_v = self.bank.lam_w = 0.0
            self.bank.direct = False
        # Wheel speed setpoints for the drives' velocity loops ("velocity", "hybrid"); "velocity" runs no dynamic law.
        self.velocity_kind = cfg.kind in VELOCITY_LOOP_KINDS
        self.hybrid = cfg.kind == "hybrid"  # the bank's Y2 theta_hat_a as the drives' torque feed-forward (D84)
        self.baseline = cfg.kind == "velocity"
        self.ref = [0.0] * 6  # h_d, h_d_dot, h_d_ddot at the current step
        self.status: int = Status.NOT_ACTIVE
        self._zero_outputs()
        # Velocity errors (19) [m/s], [rad/s]: v_d - v, omega_d - omega of the last step (a stop keeps them).
        self.e_v = 0.0
        self.e_w = 0.0

    def _zero_outputs(self) -> None:
        self.v = 0.0  # measured body velocities [m/s], [rad/s]
        self.w = 0.0
        self.tau_right = 0.0  # wheel torque commands [N m]
        self.tau_left = 0.0
        self.tau_v = 0.0  # applied tau_bar [N], [N m]
        self.tau_w = 0.0
        self.w_right_d = 0.0  # wheel speed setpoints from (17)'s v_d, omega_d [rad/s] (sent with kind = "velocity")
        self.w_left_d = 0.0
        # kind = "hybrid": the torque feed-forward B_bar^{-1} Y2 theta_hat_a [N m] (sent with the speed setpoints)
        self.tau_ff_right = 0.0
        self.tau_ff_left = 0.0

    def activate(self, x_a: float, y_a: float, phi: float, theta_right: float, theta_left: float) -> None:
        """Reset all state: pose of Pa [m, m, rad] and the current wheel angles [rad]."""
        self.odometry.reset(x_a, y_a, phi, theta_right, theta_left)
        self.bank.reset()
        self._zero_outputs()
        self.e_v = 0.0
        self.e_w = 0.0
        self.status = Status.OK

    def safe_stop(self, code: int = Status.SAFE_STOP) -> None:
        """Command zero torque and latch ``code`` (a caller-detected fault: stale feedback, bus error...)."""
        self._zero_outputs()
        self.bank.tau_v_applied = 0.0
        self.bank.tau_w_applied = 0.0
        if self.status in (Status.OK, Status.NOT_ACTIVE):
            self.status = code  # latched: a later stop keeps the first cause

    def _tau_bar_of_wheels(self, tau_right: float, tau_left: float) -> None:
        """B_bar of the wheel torques [N m] into ``tau_v`` [N], ``tau_w`` [N m]: the map (7)-(8) from the wheels to
        tau_bar, tau_v = (tau_R + tau_L) / r, tau_omega = b (tau_R - tau_L) / r."""
        self.tau_v = self.inv_r * (tau_right + tau_left)
        self.tau_w = self.b_over_r * (tau_right - tau_left)

    def set_applied(self, tau_right: float, tau_left: float) -> None:
        """The wheel torques [N m] the drives will really apply over the coming period (after their limits and
        the f32 rounding of the frame); the identification filter uses these (decision D14)."""
        self._tau_bar_of_wheels(tau_right, tau_left)
        bank = self.bank
        bank.tau_v_applied = self.tau_v
        bank.tau_w_applied = self.tau_w

    def set_drive_torques(self, tau_right: float, tau_left: float) -> None:
        """``kind = "velocity"`` and ``"hybrid"``: the wheel torques [N m] the drives' velocity loops report applying
        (0.6 Get_Torques' Torque_Target mapped to the wheel, feed-forward included; without reports, the drive I/O's
        estimate, :meth:`~wmr_rt.drive.wheels.DriveIO.estimate_drive_torques`): recorded as the step's torques, as
        the torque kinds record their commands. With ``"hybrid"`` the identification filter (29)/(36) sees them
        too, as it sees the applied torques of the torque kinds (D14, D84)."""
        self.tau_right = tau_right
        self.tau_left = tau_left
        self._tau_bar_of_wheels(tau_right, tau_left)
        if self.hybrid:
            bank = self.bank
            bank.tau_v_applied = self.tau_v
            bank.tau_w_applied = self.tau_w

    def step(self, t: float, theta_right: float, theta_left: float, w_right: float, w_left: float) -> int:
        """One control period at time t [s] from wheel angles [rad] and wheel speeds [rad/s].

        Writes ``tau_right``/``tau_left`` [N m] (held by the caller until the next step), or with ``kind =
        "velocity"`` only ``w_right_d``/``w_left_d`` [rad/s], with ``"hybrid"`` those and the feed-forward
        ``tau_ff_right``/``tau_ff_left`` [N m], and returns a status.
        """
        if self.status != _OK:
            return self.status
        if not (_isfinite(theta_right) and _isfinite(theta_left) and _isfinite(w_right) and _isfinite(w_left)):
            self.safe_stop(Status.NONFINITE_INPUT)
            return self.status
        odo = self.odometry
        odo.update(theta_right, theta_left)
        v = self.half_r * (w_right + w_left)
        w = self.half_r_over_b * (w_right - w_left)
        self.v = v
        self.w = w
        ref = self.ref
        self.trajectory.eval_into(t, ref)
        kin = self.kinematic
        kin.compute(odo.x, odo.y, odo.phi, v, w, ref)
        v_d = kin.v_d
        w_d = kin.w_d
        # The wheel speeds (v_d, omega_d) ask for: B^{-1} of the kinematics, w = (v +- b omega) / r.
        bw_d = self.b * w_d
        w_right_d = (v_d + bw_d) * self.inv_r
        w_left_d = (v_d - bw_d) * self.inv_r
        self.w_right_d = w_right_d
        self.w_left_d = w_left_d
        if self.baseline:
            self.e_v = v_d - v
            self.e_w = w_d - w
            if not (_isfinite(w_right_d) and _isfinite(w_left_d)):
                self.safe_stop(Status.NONFINITE_OUTPUT)
                return self.status
            return _OK
        bank = self.bank
        bank.step(v_d, w_d, kin.v_d_dot, kin.w_d_dot, v, w)
        self.e_v = bank.e_v
        self.e_w = bank.e_w
        if self.hybrid:
            # The model part of (39), Y2 theta_hat_a (decision D84: no K_v s), through B_bar^{-1} as below.
            ff_v = bank.ff_v
            ff_w_b = bank.ff_w * self.inv_b
            ff_right = self.half_r * (ff_v + ff_w_b)
            ff_left = self.half_r * (ff_v - ff_w_b)
            if not (_isfinite(w_right_d) and _isfinite(w_left_d) and _isfinite(ff_right) and _isfinite(ff_left)):
                self.safe_stop(Status.NONFINITE_OUTPUT)
                return self.status
            self.tau_ff_right = ff_right
            self.tau_ff_left = ff_left
            return _OK
        tau_v = bank.tau_v
        tau_w = bank.tau_w
        # B_bar^{-1}: tau_R = r/2 (tau_v + tau_omega / b), tau_L = r/2 (tau_v - tau_omega / b).
        tw_b = tau_w * self.inv_b
        tau_right = self.half_r * (tau_v + tw_b)
        tau_left = self.half_r * (tau_v - tw_b)
        if not (_isfinite(tau_right) and _isfinite(tau_left)):
            self.safe_stop(Status.NONFINITE_OUTPUT)
            return self.status
        self.tau_right = tau_right
        self.tau_left = tau_left
        # The identification filter must see the torque actually applied (decision D14).
        self.set_applied(tau_right, tau_left)
        return _OK
