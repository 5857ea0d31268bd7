"""The closed loop over CAN frames in one process: plant + two emulated encoders/torque inputs + ControlLoop.

Per control period: the plant's wheel state goes out as Get_Encoder_Estimates frames (motor turns and
turns/s, f32), the robot's :class:`~wmr_rt.loop.control_loop.ControlLoop` ticks, and the Set_Input_Torque frames it
sent drive the plant over the next period. Frames travel through an allocation-free
:class:`~hil.loopback_io.LoopbackIO`, so the whole rig allocates nothing per period: it is what the allocation
test and the real-time simulator run. (The full firmware emulation on a real bus comes with the CAN issue.)
"""

from __future__ import annotations

import math

from hil.loopback_io import LoopbackIO
from hil.plant import DiffDrivePlant
from hil.scenario import Scenario
from wmr_rt.config.controller import WheelConfig
from wmr_rt.config.trajectory import make_trajectory
from wmr_rt.drive.odrive_can import ENCODER_ESTIMATES, INPUT_TORQUE, Cmd, arbitration_id
from wmr_rt.drive.wheels import DriveIO
from wmr_rt.law.controller import Controller
from wmr_rt.loop.control_loop import ControlLoop

_pack_enc = ENCODER_ESTIMATES.pack_into
_unpack_torque = INPUT_TORQUE.unpack_from
_ENC = int(Cmd.GET_ENCODER_ESTIMATES)
_TWO_PI = 2.0 * math.pi


class _DriveSide:
    """What an ODrive axis does in this rig: report its motor, apply its torque input."""

    def __init__(self, cfg: WheelConfig, io: LoopbackIO) -> None:
        self.node_id = cfg.node_id
        self.to_motor_turns = cfg.direction * cfg.gear_ratio / _TWO_PI  # wheel rad -> motor turns
        self.to_wheel_torque = cfg.direction * cfg.gear_ratio  # motor N m -> wheel N m
        self.cmd_slot = io.sent(arbitration_id(cfg.node_id, Cmd.SET_INPUT_TORQUE))  # the controller's slot
        self.io = io

    def publish(self, wheel_angle: float, wheel_speed: float) -> None:
        buf = self.io.inject(self.node_id, _ENC, 8)
        k = self.to_motor_turns
        _pack_enc(buf, 0, k * wheel_angle, k * wheel_speed)

    def wheel_torque(self) -> float:
        motor: float = _unpack_torque(self.cmd_slot.data)[0]
        return motor * self.to_wheel_torque


class LoopbackRig:
    """Plant, drives and controller of a scenario, closed through CAN Simple frames in memory."""

    def __init__(self, sc: Scenario) -> None:
        self.scenario = sc
        robot = sc.robot
        self.h = sc.controller.period
        self.substeps = sc.sim.plant_substeps
        self.plant = DiffDrivePlant(sc.theta_true, robot.r, robot.b, robot.a)
        self.io = LoopbackIO()
        self.controller = Controller(robot, sc.controller, make_trajectory(sc.trajectory))
        # The controller's DriveIO takes the command slots first; the drive side reads the same slots.
        self.drive = DriveIO(self.io, sc.wheels.right, sc.wheels.left)
        self.loop = ControlLoop(self.controller, self.drive)
        self.right = _DriveSide(sc.wheels.right, self.io)
        self.left = _DriveSide(sc.wheels.left, self.io)
        self.reset()

    def reset(self) -> None:
        """Plant at the initial pose, feedback delivered once, controller activated."""
        init = self.scenario.initial
        self.plant.reset(init.x, init.y, init.heading, init.v, init.omega)
        self.plant_time = 0.0
        self.publish_feedback()
        self.io.poll(self.loop.on_frame)
        self.loop.activate(init.x, init.y, init.heading)

    def publish_feedback(self) -> None:
        """Encoder estimates of both wheels as frames (f32 motor turns and turns/s)."""
        p = self.plant
        self.right.publish(p.theta_right, p.w_right)
        self.left.publish(p.theta_left, p.w_left)

    def advance_plant(self, until: float) -> None:
        """Integrate the plant in control periods, with the torques last sent, until ``until`` [s]."""
        h = self.h
        p = self.plant
        tau_r = self.right.wheel_torque()
        tau_l = self.left.wheel_torque()
        limit = until - 0.5 * h
        while self.plant_time < limit:
            p.step(tau_r, tau_l, h, self.substeps)
            self.plant_time += h

    def tick(self, t: float) -> int:
        """One period at time t: the plant catches up to t, reports, and the controller ticks."""
        self.advance_plant(t)
        self.publish_feedback()
        return self.loop.tick(t)
