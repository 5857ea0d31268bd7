"""Controller parameters: frozen dataclasses loaded from TOML and validated.

Symbols follow Onat & Ozkan (the spec); units are SI. A file holding a controller configuration has the
tables ``[robot]`` (geometry known to the controller), ``[controller]`` (gains, model bank, switching) and
optionally ``[trajectory]`` and ``[initial]``. Scenario files (``hil``) add plant and simulation tables.

Validation errors are :class:`wmr_rt.config_loader.ConfigError` naming the file, table and key.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from wmr_rt.config_loader import ConfigError, build, read_toml

__all__ = [
    "CircleConfig",
    "ConfigError",
    "ControllerConfig",
    "DynamicGains",
    "FigureEightConfig",
    "InitialPose",
    "KinematicGains",
    "LineConfig",
    "ModelBankConfig",
    "ProjectionConfig",
    "RobotGeometry",
    "SwitchingParams",
    "TrajectoryConfig",
    "WheelConfig",
    "WheelsConfig",
    "controller_config_from_table",
    "initial_pose_from_table",
    "load_controller_config",
    "robot_geometry_from_table",
    "trajectory_from_table",
]


def _pos(unit: str) -> dict[str, Any]:
    """Field metadata: a positive quantity in ``unit``."""
    return {"check": "positive", "unit": unit}


@dataclass(frozen=True)
class RobotGeometry:
    """Geometry the controller knows (Table 1)."""

    r: float = field(metadata=_pos("m"))  # driving wheel radius
    b: float = field(metadata=_pos("m"))  # half of the distance between the two wheels (2b = track width)
    # Distance from P0 (axle midpoint) to the tracked point Pa; a > 0 makes T of (14) invertible.
    a: float = field(metadata=_pos("m"))


@dataclass(frozen=True)
class KinematicGains:
    """Gains of the kinematic controller (17)."""

    k_x: float = field(metadata=_pos("1/s"))
    k_y: float = field(metadata=_pos("1/s"))
    l_x: float = field(metadata=_pos("m/s"))  # saturation constants; the paper prints I_x, I_y (decision D4)
    l_y: float = field(metadata=_pos("m/s"))


@dataclass(frozen=True)
class DynamicGains:
    """Gains of the adaptive dynamic controller (18)-(28). Diagonal matrices are given by their diagonal."""

    K_v: tuple[float, ...] = field(metadata={"check": "positive", "length": 2})  # K_v of (26), diag
    lam: tuple[float, ...] = field(metadata={"check": "positive", "length": 2, "unit": "1/s"})  # lambda of (18)
    # Gamma of (28), diag. Zero is allowed: it freezes the estimate (used to test the non-adaptive law).
    Gamma: tuple[float, ...] = field(metadata={"check": "nonnegative", "length": 3})
    alpha: float = field(metadata=_pos("1/s"))  # identification filter alpha/(s+alpha)


@dataclass(frozen=True)
class SwitchingParams:
    """Cost (55) and the permissible switching sequence (42)-(43)."""

    T_min: float = field(metadata=_pos("s"))  # dwell time; checks happen only at t = k*T_min (decision D9)
    G1: tuple[tuple[float, ...], ...] = field(default=((1.0, 0.0), (0.0, 1.0)), metadata={"length": (2, 2)})
    G2: tuple[tuple[float, ...], ...] = field(default=((1.0, 0.0), (0.0, 1.0)), metadata={"length": (2, 2)})
    forgetting: float = field(default=1.0, metadata={"check": "nonnegative", "unit": "1/s"})  # lambda of (55)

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
    """The N identification models (36): the initial estimate theta_hat_j(0) = [m, I, m_c*d] of each."""

    models: tuple[tuple[float, ...], ...] = field(metadata={"row": {"length": 3}})
    initial_active: int = 1  # the model whose torque is applied at t = 0, numbered from 1

    def validate(self, where: str) -> None:
        if len(self.models) == 0:
            raise ConfigError(f"{where} models: needs at least one model")
        if not 1 <= self.initial_active <= len(self.models):
            raise ConfigError(
                f"{where} initial_active: must be between 1 and {len(self.models)}, got {self.initial_active}"
            )


@dataclass(frozen=True)
class ProjectionConfig:
    """Optional box projection of every theta_hat_j onto the compact parameter set."""

    enabled: bool = False
    theta_min: tuple[float, ...] = field(default=(), metadata={"length": None})
    theta_max: tuple[float, ...] = field(default=(), metadata={"length": None})

    def validate(self, where: str) -> None:
        if not self.enabled:
            return
        for name in ("theta_min", "theta_max"):
            if len(getattr(self, name)) != 3:
                raise ConfigError(f"{where} {name}: projection is enabled, so 3 bounds [m, I, m_c*d] are needed")
        lo, hi = self.theta_min, self.theta_max
        if not (lo[0] > 0.0 and lo[1] > 0.0):
            raise ConfigError(f"{where} theta_min: the mass and inertia bounds must be > 0, got {lo}")
        for i in range(3):
            if not lo[i] < hi[i]:
                raise ConfigError(f"{where} theta_max: entry {i} must exceed theta_min, got {lo[i]} >= {hi[i]}")


@dataclass(frozen=True)
class ControllerConfig:
    """The ``[controller]`` table: the fixed control period h, gains, model bank, switching, projection."""

    period: float = field(metadata=_pos("s"))
    kinematic: KinematicGains
    dynamic: DynamicGains
    switching: SwitchingParams
    bank: ModelBankConfig
    projection: ProjectionConfig = field(default_factory=ProjectionConfig)

    @property
    def switch_every(self) -> int:
        """Control periods between two instants of the switching sequence (T_min / period)."""
        return round(self.switching.T_min / self.period)

    def validate(self, where: str) -> None:
        ratio = self.switching.T_min / self.period
        if abs(ratio - round(ratio)) > 1e-6 * ratio or round(ratio) < 1:
            raise ConfigError(
                f"{where} switching.T_min: must be a whole multiple of period={self.period}, got {self.switching.T_min}"
            )
        if self.projection.enabled:
            lo, hi = self.projection.theta_min, self.projection.theta_max
            for j, th in enumerate(self.bank.models, start=1):
                if not all(lo[i] <= th[i] <= hi[i] for i in range(3)):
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

    node_id: int  # ODrive axis node id, 0..63
    direction: int = 1  # +1, or -1 for the mirrored motor: wheel forward = direction * motor positive
    gear_ratio: float = field(default=1.0, metadata=_pos("motor turns per wheel turn"))
    torque_limit: float = field(default=10.0, metadata=_pos("N m at the motor"))
    # Encoder estimates beyond this speed are implausible (a corrupted frame): counted and ignored.
    speed_limit: float = field(default=200.0, metadata=_pos("motor turns/s"))

    def validate(self, where: str) -> None:
        if not 0 <= self.node_id <= 63:
            raise ConfigError(f"{where} node_id: must be in 0..63, got {self.node_id}")
        if self.direction not in (1, -1):
            raise ConfigError(f"{where} direction: must be 1 or -1, got {self.direction}")


@dataclass(frozen=True)
class WheelsConfig:
    """The two drives. Defaults: right node 0, left node 1 mounted mirrored, direct drive, a limit the paper's
    robot never reaches (its initial transient asks for about 60 N m)."""

    right: WheelConfig = field(default_factory=lambda: WheelConfig(node_id=0, direction=1, torque_limit=200.0))
    left: WheelConfig = field(default_factory=lambda: WheelConfig(node_id=1, direction=-1, torque_limit=200.0))

    def validate(self, where: str) -> None:
        if self.right.node_id == self.left.node_id:
            raise ConfigError(f"{where} left.node_id: both wheels use node id {self.left.node_id}")


# --- trajectories -----------------------------------------------------------------------------------------


@dataclass(frozen=True)
class FigureEightConfig:
    """The figure-eight of (56): x_r = x_g + R sin(2 omega_r t), y_r = y_g + R sin(omega_r t)."""

    kind: str
    x_g: float = field(metadata={"unit": "m"})
    y_g: float = field(metadata={"unit": "m"})
    omega_r: float = field(metadata=_pos("rad/s"))
    R: float = field(metadata=_pos("m"))


@dataclass(frozen=True)
class CircleConfig:
    """x = x_c + radius cos(omega t + phase), y = y_c + radius sin(omega t + phase); omega < 0 turns clockwise."""

    kind: str
    x_c: float = field(metadata={"unit": "m"})
    y_c: float = field(metadata={"unit": "m"})
    radius: float = field(metadata=_pos("m"))
    omega: float = field(metadata={"unit": "rad/s"})
    phase: float = field(default=0.0, metadata={"unit": "rad"})

    def validate(self, where: str) -> None:
        if self.omega == 0.0:
            raise ConfigError(f"{where} omega: must be non-zero")


@dataclass(frozen=True)
class LineConfig:
    """A straight line at constant speed: (x0, y0) + speed * t * (cos heading, sin heading)."""

    kind: str
    x0: float = field(metadata={"unit": "m"})
    y0: float = field(metadata={"unit": "m"})
    heading: float = field(metadata={"unit": "rad"})
    speed: float = field(metadata=_pos("m/s"))


TrajectoryConfig = FigureEightConfig | CircleConfig | LineConfig
_TRAJECTORY_KINDS: dict[str, type[Any]] = {
    "figure_eight": FigureEightConfig,
    "circle": CircleConfig,
    "line": LineConfig,
}


def trajectory_from_table(table: Any, source: str, name: str = "trajectory") -> TrajectoryConfig:
    """Build the trajectory named by ``kind`` in the ``[trajectory]`` table."""
    if not isinstance(table, dict):
        raise ConfigError(f"{source}: [{name}] must be a table")
    kind = table.get("kind")
    if not isinstance(kind, str) or kind not in _TRAJECTORY_KINDS:
        raise ConfigError(f"{source}: [{name}] kind: expected one of {', '.join(_TRAJECTORY_KINDS)}, got {kind!r}")
    cfg: TrajectoryConfig = build(_TRAJECTORY_KINDS[kind], table, source, name)
    return cfg


@dataclass(frozen=True)
class InitialPose:
    """Initial pose: (x, y) is the point Pa (decision D2), phi the heading; given as phi [rad] or phi_deg."""

    x: float = field(metadata={"unit": "m"})
    y: float = field(metadata={"unit": "m"})
    phi: float | None = None
    phi_deg: float | None = None
    v: float = field(default=0.0, metadata={"unit": "m/s"})
    omega: float = field(default=0.0, metadata={"unit": "rad/s"})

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
    if isinstance(heading, bool) or not isinstance(heading, int | float) or not math.isfinite(heading):
        raise ConfigError(f"{source}: [{name}] {heading_key}: expected a finite number, got {heading!r}")
    return InitialPose(
        x=base.x,
        y=base.y,
        v=base.v,
        omega=base.omega,
        **{heading_key: float(heading)},
    )


@dataclass(frozen=True)
class _PoseNumbers:
    x: float
    y: float
    v: float = 0.0
    omega: float = 0.0


def load_controller_config(path: str | Path) -> tuple[RobotGeometry, ControllerConfig]:
    """Load ``[robot]`` and ``[controller]`` from a TOML file (other tables are left to their owners)."""
    data = read_toml(path)
    for key in ("robot", "controller"):
        if key not in data:
            raise ConfigError(f"{path}: missing table [{key}]")
    return robot_geometry_from_table(data["robot"], str(path)), controller_config_from_table(
        data["controller"], str(path)
    )
