"""Controller parameters: frozen dataclasses loaded from TOML and validated.

Symbols follow Onat & Ozkan (the spec); units are SI. A file holding a controller configuration has the
tables ``[robot]`` (geometry known to the controller), ``[controller]`` (gains, model bank, switching) and
optionally ``[trajectory]`` and ``[initial]``. Scenario files (``hil``) add plant and simulation tables.

Validation errors are :class:`wmr_rt.config.loader.ConfigError` naming the file, table and key.
"""

from __future__ import annotations

import math
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from wmr_rt.config.loader import ConfigError, build, in_range, quantity, range_text, read_toml, shown

__all__ = [
    "CONTROLLER_KINDS",
    "EMULATED_WHEELS",
    "CircleConfig",
    "ConfigError",
    "ControllerConfig",
    "DynamicGains",
    "FigureEightConfig",
    "InitialPose",
    "KinematicGains",
    "LineConfig",
    "ModelBankConfig",
    "OdometryConfig",
    "ProjectionConfig",
    "RobotGeometry",
    "SwitchingParams",
    "TrajectoryConfig",
    "VelocityLoopConfig",
    "WheelConfig",
    "WheelsConfig",
    "controller_config_from_table",
    "initial_pose_from_table",
    "load_controller_config",
    "robot_geometry_from_table",
    "trajectory_from_table",
]


#: Physical ceilings of what this controller may command (the ranges are in docs/config.md).
MAX_MOTOR_TORQUE = 100.0  # [N m] at the motor: above any motor an ODrive drives (ODrive Pro: 120 A peak)
MAX_MOTOR_SPEED = 500.0  # [turns/s] at the motor (30 000 rpm)
MAX_REFERENCE_SPEED = 10.0  # [m/s] of the reference point Pa
MAX_MODELS = 64  # identification models in the bank
#: theta = [m, I, m_c d] of every model: (unit, name), low end, high end, low end open.
THETA_RANGES = (
    (("kg", "m"), 0.0, 1e4, True),
    (("kg m^2", "I"), 0.0, 1e4, True),
    (("kg m", "m_c d"), -1e4, 1e4, False),
)
#: With ``[controller.dynamic] friction = true`` (D83) theta goes on with theta_f = [f_v,R, f_v,L, f_c,R, f_c,L]
#: (wmr_rt.law.friction): per-wheel viscous [N m s/rad] and Coulomb [N m] coefficients, never negative.
FRICTION_RANGES = (
    (("N m s/rad", "f_v,R"), 0.0, 1e4, False),
    (("N m s/rad", "f_v,L"), 0.0, 1e4, False),
    (("N m", "f_c,R"), 0.0, 1e4, False),
    (("N m", "f_c,L"), 0.0, 1e4, False),
)
#: The entries of theta without and with the friction terms.
N_THETA = 3
N_THETA_FRICTION = N_THETA + len(FRICTION_RANGES)
#: The default tanh width of the Coulomb term [rad/s of the wheel]: wmr_rt.law.friction.COULOMB_WIDTH (the law's,
#: which the configuration, a layer below the law, cannot import; tests/test_friction.py checks they agree).
DEFAULT_COULOMB_WIDTH = 0.5
_POSITION = quantity("m", -1e6, 1e6)


def _check_speed(where: str, key: str, speed: float) -> None:
    if not speed <= MAX_REFERENCE_SPEED:
        raise ConfigError(
            f"{where} {key}: the reference speed of Pa reaches {speed:.4g} m/s, above {MAX_REFERENCE_SPEED:g} m/s"
        )


@dataclass(frozen=True)
class RobotGeometry:
    """Geometry the controller knows (Table 1)."""

    r: float = field(metadata=quantity("m", 0.01, 2.0))  # driving wheel radius
    # Half of the distance between the two wheels (2b = track width).
    b: float = field(metadata=quantity("m", 0.01, 5.0))
    # Distance from P0 (axle midpoint) to the tracked point Pa; a > 0 makes T of (14) invertible, and its inverse
    # (1/a in the heading row) multiplies every velocity error: 1 cm at least.
    a: float = field(metadata=quantity("m", 0.01, 5.0))


@dataclass(frozen=True)
class KinematicGains:
    """Gains of the kinematic controller (17)."""

    k_x: float = field(metadata=quantity("1/s", 0.0, 1e3, lo_open=True))
    k_y: float = field(metadata=quantity("1/s", 0.0, 1e3, lo_open=True))
    # Saturation constants (the paper prints I_x, I_y, decision D4): they bound the correction (17) adds to the
    # reference velocity of Pa, so they move the motors.
    l_x: float = field(metadata=quantity("m/s", 0.0, 10.0, lo_open=True))
    l_y: float = field(metadata=quantity("m/s", 0.0, 10.0, lo_open=True))


@dataclass(frozen=True)
class DynamicGains:
    """Gains of the adaptive dynamic controller (18)-(28). Diagonal matrices are given by their diagonal."""

    K_v: tuple[float, ...] = field(metadata={**quantity("", 0.0, 1e4, lo_open=True), "length": 2})  # (26), diag
    lam: tuple[float, ...] = field(metadata={**quantity("1/s", 0.0, 1e4, lo_open=True), "length": 2})  # (18)
    # Gamma of (28), diag. Zero is allowed: it freezes the estimate (used to test the non-adaptive law). 3 entries,
    # 7 with ``friction`` (theta's friction entries, D83).
    Gamma: tuple[float, ...] = field(metadata={**quantity("", 0.0, 1e4), "length": None})
    alpha: float = field(metadata=quantity("1/s", 0.0, 1e4, lo_open=True))  # identification filter alpha/(s+alpha)
    # Per-wheel viscous and smoothed Coulomb friction in the law's model (an extension of the paper, opt-in, D83):
    # theta = [m, I, m_c d, f_v,R, f_v,L, f_c,R, f_c,L], and Gamma, every bank model and the projection box have 7.
    friction: bool = False
    # The Coulomb term's tanh width w: tau_f,i = f_v,i q'_i + f_c,i tanh(q'_i / w) (D80, D83).
    coulomb_width: float = field(
        default=DEFAULT_COULOMB_WIDTH, metadata=quantity("rad/s of the wheel", 0.0, 1e3, lo_open=True)
    )

    @property
    def n_theta(self) -> int:
        """The entries of theta: 3, or 7 with the friction terms."""
        return N_THETA_FRICTION if self.friction else N_THETA

    def validate(self, where: str) -> None:
        n = self.n_theta
        if len(self.Gamma) != n:
            with_ = "friction = true: [m, I, m_c d, f_v,R, f_v,L, f_c,R, f_c,L]" if self.friction else "[m, I, m_c d]"
            raise ConfigError(f"{where} Gamma: expected {n} entries ({with_}), got {len(self.Gamma)}")


@dataclass(frozen=True)
class SwitchingParams:
    """Cost (55) and the permissible switching sequence (42)-(43)."""

    # Dwell time; checks happen only at t = k*T_min (decision D9).
    T_min: float = field(metadata=quantity("s", 0.0, 60.0, lo_open=True))
    G1: tuple[tuple[float, ...], ...] = field(
        default=((1.0, 0.0), (0.0, 1.0)), metadata={**quantity("", -1e6, 1e6), "length": (2, 2)}
    )
    G2: tuple[tuple[float, ...], ...] = field(
        default=((1.0, 0.0), (0.0, 1.0)), metadata={**quantity("", -1e6, 1e6), "length": (2, 2)}
    )
    forgetting: float = field(default=1.0, metadata=quantity("1/s", 0.0, 1e3))  # lambda of (55)

    def validate(self, where: str) -> None:
        for name in ("G1", "G2"):
            g = getattr(self, name)
            if abs(g[0][1] - g[1][0]) > 1e-12 * max(1.0, abs(g[0][1])):
                raise ConfigError(f"{where} {name}: must be symmetric, got {g}")
            # A symmetric 2x2 matrix is positive semi-definite iff its diagonal and determinant are >= 0.
            if g[0][0] < 0.0 or g[1][1] < 0.0 or g[0][0] * g[1][1] - g[0][1] * g[1][0] < -1e-12:
                raise ConfigError(f"{where} {name}: must be positive semi-definite, got {g}")


@dataclass(frozen=True)
class ModelBankConfig:
    """The N identification models (36): the initial estimate theta_hat_j(0) = [m, I, m_c*d] of each (with
    ``[controller.dynamic] friction``, then [f_v,R, f_v,L, f_c,R, f_c,L]: 7 entries, D83)."""

    models: tuple[tuple[float, ...], ...] = field(metadata={"row": {"length": None}})
    initial_active: int = 1  # the model whose torque is applied at t = 0, numbered from 1

    def validate(self, where: str) -> None:
        if len(self.models) == 0:
            raise ConfigError(f"{where} models: needs at least one model")
        if len(self.models) > MAX_MODELS:
            raise ConfigError(f"{where} models: at most {MAX_MODELS} models, got {len(self.models)}")
        n = len(self.models[0])
        for j, th in enumerate(self.models, start=1):
            if len(th) not in (N_THETA, N_THETA_FRICTION) or len(th) != n:
                raise ConfigError(
                    f"{where} models[{j - 1}]: expected {N_THETA} entries [m, I, m_c d], or {N_THETA_FRICTION} with"
                    f" [controller.dynamic] friction = true (then f_v,R, f_v,L, f_c,R, f_c,L), the same in every model;"
                    f" got {len(th)} (model 1 has {n})"
                )
            # A model is a robot: positive mass and inertia whether or not the projection is on (a negative
            # estimate inverts the torque the law asks for); friction coefficients are never negative.
            for i, (what, lo, hi, lo_open) in enumerate((THETA_RANGES + FRICTION_RANGES)[: len(th)]):
                meta = quantity(what[0], lo, hi, lo_open=lo_open)
                if not in_range(th[i], meta):
                    raise ConfigError(
                        f"{where} models: model {j} entry {i} ({what[1]}): must be in {range_text(meta)}, got {th[i]!r}"
                    )
        if not 1 <= self.initial_active <= len(self.models):
            raise ConfigError(
                f"{where} initial_active: must be between 1 and {len(self.models)}, got {self.initial_active}"
            )


@dataclass(frozen=True)
class ProjectionConfig:
    """Optional box projection of every theta_hat_j onto the compact parameter set."""

    enabled: bool = False
    theta_min: tuple[float, ...] = field(default=(), metadata={**quantity("", -1e4, 1e4), "length": None})
    theta_max: tuple[float, ...] = field(default=(), metadata={**quantity("", -1e4, 1e4), "length": None})

    def validate(self, where: str) -> None:
        if not self.enabled:
            return
        for name in ("theta_min", "theta_max"):
            if len(getattr(self, name)) not in (N_THETA, N_THETA_FRICTION):
                raise ConfigError(
                    f"{where} {name}: projection is enabled, so {N_THETA} bounds [m, I, m_c*d] are needed, or"
                    f" {N_THETA_FRICTION} with [controller.dynamic] friction = true (then f_v,R, f_v,L, f_c,R, f_c,L),"
                    f" got {len(getattr(self, name))}"
                )
        lo, hi = self.theta_min, self.theta_max
        if len(lo) != len(hi):
            raise ConfigError(f"{where} theta_max: {len(hi)} bounds, but theta_min has {len(lo)}")
        if not (lo[0] > 0.0 and lo[1] > 0.0):
            raise ConfigError(f"{where} theta_min: the mass and inertia bounds must be > 0, got {lo}")
        for i in range(len(lo)):
            if not lo[i] < hi[i]:
                raise ConfigError(f"{where} theta_max: entry {i} must exceed theta_min, got {lo[i]} >= {hi[i]}")


#: ``[controller] kind``: the paper's law; the same law without adaptation; law (17) in front of the drives' own
#: velocity loops (the baseline of ros2_control's diff_drive_controller with odrive_ros2_control); the same with the
#: adaptive model's Y2 theta_hat as the drives' torque feed-forward (decision D84).
CONTROLLER_KINDS = ("adaptive", "fixed", "velocity", "hybrid")

#: The kinds whose commands are Set_Input_Vel to the drives' own velocity loops ([controller.velocity] required).
VELOCITY_LOOP_KINDS = ("velocity", "hybrid")


@dataclass(frozen=True)
class VelocityLoopConfig:
    """``[controller.velocity]``, for ``kind = "velocity"`` and ``"hybrid"`` only: the drives' velocity PI (ODrive's
    ``controller.config``), which bring-up writes with Set_Vel_Gains (0x1B), and the clamp of the wheel commands.
    0 means not set: both kinds refuse a zero ``vel_gain`` or ``vel_limit`` (nothing that moves a motor has a
    default)."""

    # torque = vel_gain * (vel_setpoint - vel_estimate) + integrator, at the motor.
    # The range reaches the 8 kHz loop's own stability limit on a heavy direct-drive robot (2 pi J / dt: about 3e4
    # for the paper's robot, docs/odrive-can.md "Velocity control").
    vel_gain: float = field(default=0.0, metadata=quantity("N m/(turn/s) at the motor", 0.0, 1e5))
    # integrator += vel_integrator_gain * v_err * dt at the drive's loop rate; 0: P only.
    vel_integrator_gain: float = field(default=0.0, metadata=quantity("N m/turn at the motor", 0.0, 1e8))
    # Every Set_Input_Vel is clamped to it. The drives' own controller.config.vel_limit (set with odrivetool:
    # CAN Simple's Set_Limits would overwrite the current limit too) must not be lower: 1.2 times it trips them.
    vel_limit: float = field(default=0.0, metadata=quantity("motor turns/s", 0.0, MAX_MOTOR_SPEED))


#: ``[controller.odometry] instant``: the instant both wheels' angles are brought to (D91): the later of the two
#: feedback receive times, or the tick's start.
ODOMETRY_INSTANTS = ("feedback", "tick")


@dataclass(frozen=True)
class OdometryConfig:
    """``[controller.odometry]``: time-aligned odometry (D91, opt-in; off, the odometry integrates the wheel angles as
    they arrived, the paper's). With ``align``, each wheel's angle is brought to one instant before it is integrated,
    theta + omega (t_ref - t_rx) with its own speed estimate and receive time (the drives sample their wheels on
    their own clocks), the extrapolation bounded to ``max_age`` control periods either way."""

    align: bool = False
    instant: str = field(default="feedback", metadata={"unit": '"feedback" or "tick"'})
    max_age: float = field(default=2.0, metadata=quantity("control periods", 0.0, 10.0, lo_open=True))

    def validate(self, where: str) -> None:
        if self.instant not in ODOMETRY_INSTANTS:
            raise ConfigError(f"{where} instant: must be one of {', '.join(ODOMETRY_INSTANTS)}, got {self.instant!r}")


@dataclass(frozen=True)
class ControllerConfig:
    """The ``[controller]`` table: the fixed control period h, gains, model bank, switching, projection, and which
    law drives the wheels (``kind``)."""

    period: float = field(metadata=quantity("s", 1e-4, 0.1, why="10 kHz to 10 Hz"))
    kinematic: KinematicGains
    dynamic: DynamicGains
    switching: SwitchingParams
    bank: ModelBankConfig
    projection: ProjectionConfig = field(default_factory=ProjectionConfig)
    # "adaptive": (17) and the adaptive multi-model law (18)-(43), torques to the drives. "fixed": the same law
    # without adaptation (checked: Gamma = 0 and one model, its theta_hat fixed). "velocity": (17), its (v_d, omega_d)
    # as wheel speeds to the drives' velocity loops ([controller.velocity]; the dynamic tables are then unused).
    # "hybrid": as "velocity", with the adaptive bank's Y2 theta_hat_a as the drives' torque feed-forward (D84: K_v s
    # is left out, the drives' PI closes the loop; lam, alpha, Gamma, the bank and switching all apply).
    kind: str = field(default="adaptive", metadata={"unit": '"adaptive", "fixed", "velocity" or "hybrid"'})
    velocity: VelocityLoopConfig = field(default_factory=VelocityLoopConfig)
    # Time-aligned odometry (D91): off by default, the odometry integrates the wheel angles as they arrived.
    odometry: OdometryConfig = field(default_factory=OdometryConfig)

    @property
    def switch_every(self) -> int:
        """Control periods between two instants of the switching sequence (T_min / period)."""
        return round(self.switching.T_min / self.period)

    def validate(self, where: str) -> None:
        if self.kind not in CONTROLLER_KINDS:
            raise ConfigError(f"{where} kind: must be one of {', '.join(CONTROLLER_KINDS)}, got {self.kind!r}")
        if self.kind == "fixed" and (any(g != 0.0 for g in self.dynamic.Gamma) or len(self.bank.models) != 1):
            raise ConfigError(
                f'{where} kind: "fixed" is the law without adaptation: it needs [controller.dynamic] Gamma ='
                f" [{', '.join(['0'] * self.dynamic.n_theta)}]"
                f" and a single model in [controller.bank], got Gamma = {list(self.dynamic.Gamma)} and"
                f" {len(self.bank.models)} models"
            )
        if self.kind in VELOCITY_LOOP_KINDS:
            for key in ("vel_gain", "vel_limit"):
                if not getattr(self.velocity, key) > 0.0:
                    raise ConfigError(
                        f'{where} velocity.{key}: kind = "{self.kind}" needs it > 0 (the drives\' velocity loop), got'
                        f" {getattr(self.velocity, key)!r}"
                    )
        ratio = self.switching.T_min / self.period
        if abs(ratio - round(ratio)) > 1e-6 * ratio or round(ratio) < 1:
            raise ConfigError(
                f"{where} switching.T_min: must be a whole multiple of period={self.period}, got {self.switching.T_min}"
            )
        n = self.dynamic.n_theta
        friction = "friction = true: [m, I, m_c d, f_v,R, f_v,L, f_c,R, f_c,L]" if n > N_THETA else "[m, I, m_c d]"
        if len(self.bank.models[0]) != n:
            raise ConfigError(
                f"{where} bank.models: [controller.dynamic] has {friction}, so every model needs {n} entries, got"
                f" {len(self.bank.models[0])}"
            )
        if self.projection.enabled:
            lo, hi = self.projection.theta_min, self.projection.theta_max
            if len(lo) != n:
                raise ConfigError(
                    f"{where} projection.theta_min: [controller.dynamic] has {friction}, so {n} bounds are needed, got"
                    f" {len(lo)}"
                )
            for j, th in enumerate(self.bank.models, start=1):
                if not all(lo[i] <= th[i] <= hi[i] for i in range(n)):
                    raise ConfigError(f"{where} bank.models: model {j} {th} lies outside the projection box")


def robot_geometry_from_table(table: Any, source: str, name: str = "robot") -> RobotGeometry:
    """Build the robot geometry from the ``[robot]`` table of ``source``."""
    if not isinstance(table, dict):
        raise ConfigError(f"{source}: [{name}] must be a table")
    return build(RobotGeometry, table, source, name)


def controller_config_from_table(table: Any, source: str, name: str = "controller") -> ControllerConfig:
    """Build a :class:`ControllerConfig` from the ``[controller]`` table of ``source``."""
    if not isinstance(table, dict):
        raise ConfigError(f"{source}: [{name}] must be a table")
    return build(ControllerConfig, table, source, name)


@dataclass(frozen=True)
class WheelConfig:
    """One driven wheel's motor controller: CAN node, mounting and limits."""

    # The drive's address: a CAN Simple axis (6 bits, 0-63), an ASCII board's axis (0, 1) or a CANopen node
    # (1-127); the family's own range is checked with [drive] (RobotConfig.validate).
    node_id: int = field(metadata=quantity("", 0, 127))
    # +1, or -1 for the mirrored motor: wheel forward = direction * motor positive. No default: a wrong sign
    # drives the robot in circles.
    direction: int
    # The largest torque ever commanded to this motor. No default: it is the robot's.
    torque_limit: float = field(metadata=quantity("N m at the motor", 0.0, MAX_MOTOR_TORQUE, lo_open=True))
    gear_ratio: float = field(default=1.0, metadata=quantity("motor turns per wheel turn", 0.01, 1000.0))
    # Encoder estimates beyond this speed are implausible (a corrupted frame): counted and ignored.
    speed_limit: float = field(default=200.0, metadata=quantity("motor turns/s", 0.0, MAX_MOTOR_SPEED, lo_open=True))

    def validate(self, where: str) -> None:
        if self.direction not in (1, -1):
            raise ConfigError(f"{where} direction: must be 1 or -1, got {self.direction}")


@dataclass(frozen=True)
class WheelsConfig:
    """The two drives, each named in full (``[wheels.right]``, ``[wheels.left]``): no defaults for what moves a
    motor. (:data:`EMULATED_WHEELS` is the pair the shipped scenarios drive in emulation.)"""

    right: WheelConfig
    left: WheelConfig

    def validate(self, where: str) -> None:
        if self.right.node_id == self.left.node_id:
            raise ConfigError(f"{where} left.node_id: both wheels use node id {self.left.node_id}")


#: The pair the shipped scenarios drive in emulation (hil): right node 0, left node 1 mounted mirrored, direct
#: drive, a limit the paper's robot never reaches (its initial transient asks for about 60 N m).
EMULATED_WHEELS = WheelsConfig(
    right=WheelConfig(node_id=0, direction=1, torque_limit=MAX_MOTOR_TORQUE),
    left=WheelConfig(node_id=1, direction=-1, torque_limit=MAX_MOTOR_TORQUE),
)


# --- trajectories -----------------------------------------------------------------------------------------


@dataclass(frozen=True)
class FigureEightConfig:
    """The figure-eight of (56): x_r = x_g + R sin(2 omega_r t), y_r = y_g + R sin(omega_r t)."""

    kind: str
    x_g: float = field(metadata=_POSITION)
    y_g: float = field(metadata=_POSITION)
    omega_r: float = field(metadata=quantity("rad/s", 0.0, 10.0, lo_open=True))
    R: float = field(metadata=quantity("m", 0.0, 1e4, lo_open=True))

    def validate(self, where: str) -> None:
        # |h_d'| peaks at R omega_r sqrt(4 + 1) (at t = 0); the reference speed moves the motors.
        _check_speed(where, "R", self.R * self.omega_r * math.sqrt(5.0))


@dataclass(frozen=True)
class CircleConfig:
    """x = x_c + radius cos(omega t + phase), y = y_c + radius sin(omega t + phase); omega < 0 turns clockwise."""

    kind: str
    x_c: float = field(metadata=_POSITION)
    y_c: float = field(metadata=_POSITION)
    radius: float = field(metadata=quantity("m", 0.0, 1e4, lo_open=True))
    omega: float = field(metadata=quantity("rad/s", -10.0, 10.0))
    phase: float = field(default=0.0, metadata=quantity("rad", -1e3, 1e3))

    def validate(self, where: str) -> None:
        if self.omega == 0.0:
            raise ConfigError(f"{where} omega: must be non-zero")
        _check_speed(where, "radius", self.radius * abs(self.omega))


@dataclass(frozen=True)
class LineConfig:
    """A straight line at constant speed: (x0, y0) + speed * t * (cos heading, sin heading)."""

    kind: str
    x0: float = field(metadata=_POSITION)
    y0: float = field(metadata=_POSITION)
    heading: float = field(metadata=quantity("rad", -1e3, 1e3))
    speed: float = field(metadata=quantity("m/s", 0.0, MAX_REFERENCE_SPEED, lo_open=True))


MAX_REFERENCE_ACCEL = 100.0  # [m/s^2] of the reference point Pa (about 10 g)


@dataclass(frozen=True)
class ExciteConfig:
    """An identification run (``wmr-rt identify``): a figure-eight of Pa whose speed varies, so that m (accelerating
    and braking), I (turning both ways at varying rates) and m_c d (turning while driving) are all excited.

        phi(t) = omega t + (k omega / omega_m) sin(omega_m t)        (phi' = omega (1 + k cos(omega_m t)))
        x = x_c + half_width sin(2 phi),   y = y_c + half_height sin(phi)

    Pa stays inside the stated area [x_c +- half_width] x [y_c +- half_height] (the robot's body reaches beyond it
    by its own size); its speed and acceleration peaks are checked against ``max_speed`` and ``max_accel``."""

    kind: str
    x_c: float = field(metadata=_POSITION)
    y_c: float = field(metadata=_POSITION)
    half_width: float = field(metadata=quantity("m", 0.0, 1e3, lo_open=True))
    half_height: float = field(metadata=quantity("m", 0.0, 1e3, lo_open=True))
    omega: float = field(metadata=quantity("rad/s", 0.0, 10.0, lo_open=True))  # the figure's mean rate
    speed_variation: float = field(default=0.5, metadata=quantity("", 0.0, 0.9))  # k: phi' within omega (1 +- k)
    omega_m: float = field(default=0.7, metadata=quantity("rad/s", 0.0, 20.0, lo_open=True))  # rate of the variation
    max_speed: float = field(default=1.0, metadata=quantity("m/s", 0.0, MAX_REFERENCE_SPEED, lo_open=True))
    max_accel: float = field(default=2.0, metadata=quantity("m/s^2", 0.0, MAX_REFERENCE_ACCEL, lo_open=True))

    def peaks(self) -> tuple[float, float]:
        """The largest |h_d'| [m/s] and |h_d''| [m/s^2] over the figure (sampled finely over the common period)."""
        from wmr_rt.path.trajectory import Excite

        traj = Excite(self)
        period = 2.0 * math.pi / min(self.omega, self.omega_m)
        n = 20_000
        out = [0.0] * 6
        v_max = a_max = 0.0
        for i in range(n + 1):
            traj.eval_into(4.0 * period * i / n, out)
            v_max = max(v_max, math.hypot(out[2], out[3]))
            a_max = max(a_max, math.hypot(out[4], out[5]))
        return v_max, a_max

    def validate(self, where: str) -> None:
        v_max, a_max = self.peaks()
        if v_max > self.max_speed:
            raise ConfigError(
                f"{where} omega: the figure's peak speed {v_max:.3g} m/s exceeds max_speed = {self.max_speed} m/s"
                " (lower omega, speed_variation or the area)"
            )
        if a_max > self.max_accel:
            raise ConfigError(
                f"{where} omega: the figure's peak acceleration {a_max:.3g} m/s^2 exceeds max_accel ="
                f" {self.max_accel} m/s^2 (lower omega, omega_m, speed_variation or the area)"
            )
        _check_speed(where, "omega", v_max)


@dataclass(frozen=True)
class FileTrajectoryConfig:
    """Waypoints from a CSV file (:mod:`wmr_rt.path.trajectory_file`): header ``t,x,y`` (timed, s and m) or ``x,y``
    (untimed, m; time-parametrised within the limits). The curve is a C2 cubic spline from rest to rest; a timed file
    whose spline exceeds a limit is refused. The file is read and fitted when the configuration is loaded."""

    kind: str
    path: str = field(metadata={"unit": "CSV file, relative to the configuration file"})
    # The largest |h_d'| and |h_d''| of the reference: an untimed path is timed within them, a timed one checked.
    max_speed: float = field(metadata=quantity("m/s", 0.0, MAX_REFERENCE_SPEED, lo_open=True))
    max_accel: float = field(metadata=quantity("m/s^2", 0.0, MAX_REFERENCE_ACCEL, lo_open=True))

    def validate(self, where: str) -> None:
        from wmr_rt.path.trajectory_file import fit_config

        fit_config(self, where)


@dataclass(frozen=True)
class LiveTrajectoryConfig:
    """The reference streamed by another process on the robot over UDP (:mod:`wmr_rt.path.live_reference`, the packet
    in docs/live.md): poses of Pa with their derivatives, or velocity commands (v, omega) driving a reference
    unicycle from where the robot starts. A stale or refused stream brings the reference to rest at ``max_accel``."""

    kind: str
    port: int = field(metadata=quantity("UDP port (0: any free one, printed)", 0, 65535))
    mode: str = field(default="velocity", metadata={"unit": '"velocity" or "pose"'})
    host: str = field(default="127.0.0.1", metadata={"unit": "address to listen on"})
    timeout: float = field(default=0.2, metadata=quantity("s of loop time", 0.0, 10.0, lo_open=True))
    max_speed: float = field(default=0.5, metadata=quantity("m/s", 0.0, MAX_REFERENCE_SPEED, lo_open=True))
    max_accel: float = field(default=0.5, metadata=quantity("m/s^2", 0.0, MAX_REFERENCE_ACCEL, lo_open=True))
    max_angular_speed: float = field(default=1.5, metadata=quantity("rad/s", 0.0, 20.0, lo_open=True))
    max_angular_accel: float = field(default=3.0, metadata=quantity("rad/s^2", 0.0, 200.0, lo_open=True))
    max_jump: float = field(default=0.05, metadata=quantity("m", 0.0, 10.0))
    # The shared secret that signs every packet (docs/live.md): 64 hex digits in a file of the running user, mode
    # 0600 (`wmr-rt live-key FILE` makes one). "": no key.
    key_file: str = field(default="", metadata={"unit": "file, relative to the configuration file"})
    # Unsigned packets accepted too: on a loopback host only; needs saying even without a key.
    allow_unsigned: bool = False
    # The link ids whose signed packets are taken ([]: any link signed with the key).
    links: tuple[int, ...] = field(default=(), metadata={**quantity("link ids", 0, 255), "length": None})
    # The source addresses packets are taken from ([]: any).
    sources: tuple[str, ...] = field(default=(), metadata={"unit": "IP addresses", "length": None})

    def validate(self, where: str) -> None:
        from wmr_rt.path.live_reference import KeyFileError, is_loopback, load_key

        if self.mode not in ("velocity", "pose"):
            raise ConfigError(f'{where} mode: must be "velocity" or "pose", got {self.mode!r}')
        loopback = is_loopback(self.host)
        if not self.key_file and not loopback:
            raise ConfigError(
                f"{where} host: {self.host} is not a loopback address, so anyone on the network could steer the robot:"
                " a key_file is required (wmr-rt live-key FILE; docs/live.md)"
            )
        if self.allow_unsigned and not loopback:
            raise ConfigError(
                f"{where} allow_unsigned: unsigned packets are taken on a loopback host only, not {self.host}"
            )
        if not self.key_file and not self.allow_unsigned:
            raise ConfigError(
                f"{where} key_file: a live reference needs a key_file (wmr-rt live-key FILE), or allow_unsigned = true"
                " on a loopback host (any process on the robot may then steer it; docs/live.md)"
            )
        for addr in self.sources:
            if not _is_ip(addr):
                raise ConfigError(f"{where} sources: {addr!r} is not an IP address")
        if self.key_file:
            try:
                load_key(self.key_file)
            except KeyFileError as exc:
                raise ConfigError(f"{where} key_file: {exc}") from None


def _is_ip(text: str) -> bool:
    import ipaddress

    try:
        ipaddress.ip_address(text)
    except ValueError:
        return False
    return True


TrajectoryConfig = (
    FigureEightConfig | CircleConfig | LineConfig | FileTrajectoryConfig | LiveTrajectoryConfig | ExciteConfig
)
_TRAJECTORY_KINDS: dict[str, type[Any]] = {
    "figure_eight": FigureEightConfig,
    "circle": CircleConfig,
    "line": LineConfig,
    "file": FileTrajectoryConfig,
    "live": LiveTrajectoryConfig,
    "excite": ExciteConfig,
}


def trajectory_from_table(
    table: Any, source: str, name: str = "trajectory", base_dir: str | Path | None = None
) -> TrajectoryConfig:
    """Build the trajectory named by ``kind`` in the ``[trajectory]`` table. A file trajectory's relative ``path`` is
    relative to ``base_dir`` (default: the folder of ``source``, the configuration file) and is stored absolute."""
    if not isinstance(table, dict):
        raise ConfigError(f"{source}: [{name}] must be a table")
    kind = table.get("kind")
    if not isinstance(kind, str) or kind not in _TRAJECTORY_KINDS:
        raise ConfigError(f"{source}: [{name}] kind: expected one of {', '.join(_TRAJECTORY_KINDS)}, got {kind!r}")
    base = Path(source).parent if base_dir is None else Path(base_dir)
    if kind == "file" and isinstance(table.get("path"), str):
        table = {**table, "path": str((base / table["path"]).absolute())}
    if kind == "live" and isinstance(table.get("key_file"), str) and table["key_file"]:
        table = {**table, "key_file": str((base / table["key_file"]).absolute())}
    cfg: TrajectoryConfig = build(_TRAJECTORY_KINDS[kind], table, source, name)
    return cfg


@dataclass(frozen=True)
class InitialPose:
    """Initial pose: (x, y) is the point Pa (decision D2), phi the heading; given as phi [rad] or phi_deg."""

    x: float = field(metadata=_POSITION)
    y: float = field(metadata=_POSITION)
    phi: float | None = None
    phi_deg: float | None = None
    v: float = field(default=0.0, metadata=quantity("m/s", -MAX_REFERENCE_SPEED, MAX_REFERENCE_SPEED))
    omega: float = field(default=0.0, metadata=quantity("rad/s", -10.0, 10.0))

    @property
    def heading(self) -> float:
        """The heading in radians, whichever way it was given."""
        if self.phi is not None:
            return self.phi
        assert self.phi_deg is not None
        return math.radians(self.phi_deg)


def initial_pose_from_table(table: Any, source: str, name: str = "initial") -> InitialPose:
    """Build the initial pose; exactly one of ``phi`` and ``phi_deg`` must be given."""
    if not isinstance(table, dict):
        raise ConfigError(f"{source}: [{name}] must be a table")
    given = [k for k in ("phi", "phi_deg") if k in table]
    if len(given) != 1:
        raise ConfigError(f"{source}: [{name}] give exactly one of 'phi' [rad] and 'phi_deg' [deg], got {given}")
    plain = {k: v for k, v in table.items() if k not in given}
    base = build(_PoseNumbers, plain, source, name)
    heading_key = given[0]
    heading = table[heading_key]
    # TOML integers have no size limit: ints are range-checked as they are (abs and <= are exact on ints), never
    # through float(), which overflows.
    bad = isinstance(heading, bool) or not isinstance(heading, int | float)
    if bad or (isinstance(heading, float) and not math.isfinite(heading)):
        raise ConfigError(f"{source}: [{name}] {heading_key}: expected a finite number, got {heading!r}")
    if not abs(heading) <= 1e4:
        raise ConfigError(f"{source}: [{name}] {heading_key}: must be in [-10000, 10000], got {shown(heading)}")
    if isinstance(heading, float) and heading != 0.0 and abs(heading) < sys.float_info.min:
        # as the loader refuses one in every other key (check_values would refuse this one after loading)
        raise ConfigError(
            f"{source}: [{name}] {heading_key}: {shown(heading)} is a subnormal number (under"
            f" {sys.float_info.min:.3g}): use 0 or a real value"
        )
    return InitialPose(
        x=base.x,
        y=base.y,
        v=base.v,
        omega=base.omega,
        **{heading_key: float(heading)},
    )


@dataclass(frozen=True)
class _PoseNumbers:
    x: float = field(metadata=_POSITION)
    y: float = field(metadata=_POSITION)
    v: float = field(default=0.0, metadata=quantity("m/s", -MAX_REFERENCE_SPEED, MAX_REFERENCE_SPEED))
    omega: float = field(default=0.0, metadata=quantity("rad/s", -10.0, 10.0))


def load_controller_config(path: str | Path) -> tuple[RobotGeometry, ControllerConfig]:
    """Load ``[robot]`` and ``[controller]`` from a TOML file (other tables are left to their owners)."""
    data = read_toml(path)
    for key in ("robot", "controller"):
        if key not in data:
            raise ConfigError(f"{path}: missing table [{key}]")
    return robot_geometry_from_table(data["robot"], str(path)), controller_config_from_table(
        data["controller"], str(path)
    )
