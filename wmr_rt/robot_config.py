"""The robot's own configuration file (``wmr-rt run --config ROBOT.toml``).

Tables: ``[robot]`` (geometry), ``[controller]`` (the law), ``[trajectory]``, ``[initial]`` (the start pose of Pa),
``[wheels.right]`` / ``[wheels.left]`` (node id, direction, gear ratio, torque limit), ``[drive]`` (protocol version
and timeouts), ``[bus]`` (python-can interface, channel, bitrate) and ``[loop]`` (duration and real-time
options). Every key is validated; errors name the file, the table and the key.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from wmr_rt.config import (
    ControllerConfig,
    InitialPose,
    RobotGeometry,
    TrajectoryConfig,
    WheelsConfig,
    controller_config_from_table,
    initial_pose_from_table,
    robot_geometry_from_table,
    trajectory_from_table,
)
from wmr_rt.config_loader import ConfigError, build, read_toml
from wmr_rt.odrive_can import Version

_TABLES = ("robot", "controller", "trajectory", "initial", "wheels", "drive", "bus", "loop", "log")
INTERFACES = ("virtual", "socketcan", "slcan", "raw")


@dataclass(frozen=True)
class DriveConfig:
    """How the drives are talked to."""

    protocol: str = "0.6"  # CAN Simple version: "0.6" (ODrive Pro / S1) or "0.5" (ODrive v3.6)
    stale_periods: int = 5  # feedback older than this many control periods stops the robot
    heartbeat_timeout: float = field(default=1.0, metadata={"check": "positive", "unit": "s"})
    version_timeout: float = field(default=0.3, metadata={"check": "positive", "unit": "s"})
    closed_loop_timeout: float = field(default=1.0, metadata={"check": "positive", "unit": "s"})

    @property
    def version(self) -> Version:
        """The protocol as a :class:`Version`."""
        return Version(self.protocol)

    def validate(self, where: str) -> None:
        if self.protocol not in ("0.5", "0.6"):
            raise ConfigError(f'{where} protocol: must be "0.5" or "0.6", got {self.protocol!r}')
        if self.stale_periods < 1:
            raise ConfigError(f"{where} stale_periods: must be >= 1, got {self.stale_periods}")


@dataclass(frozen=True)
class BusConfig:
    """The CAN interface (python-can names; ``raw`` is wmr-rt's own allocation-free AF_CAN socket)."""

    interface: str = "socketcan"
    channel: str = "can0"
    bitrate: int = 1_000_000
    sleep_after_open: float = field(default=2.0, metadata={"check": "nonnegative", "unit": "s"})  # slcan only

    def validate(self, where: str) -> None:
        if self.interface not in INTERFACES:
            raise ConfigError(f"{where} interface: must be one of {', '.join(INTERFACES)}, got {self.interface!r}")
        if self.bitrate <= 0:
            raise ConfigError(f"{where} bitrate: must be > 0, got {self.bitrate}")


@dataclass(frozen=True)
class LoopConfig:
    """How long and how the loop runs."""

    duration: float = field(default=0.0, metadata={"check": "nonnegative", "unit": "s"})  # 0: until stopped
    realtime: bool = False  # SCHED_FIFO, mlockall, frozen gc, cpu_dma_latency 0 (where permitted)
    priority: int = 80
    cpu: int = -1  # -1: no pinning
    spin: float = field(default=0.0, metadata={"check": "nonnegative", "unit": "s"})
    max_consecutive_overruns: int = 10

    def validate(self, where: str) -> None:
        if not 1 <= self.priority <= 99:
            raise ConfigError(f"{where} priority: must be in 1..99, got {self.priority}")
        if self.max_consecutive_overruns < 1:
            raise ConfigError(f"{where} max_consecutive_overruns: must be >= 1, got {self.max_consecutive_overruns}")


@dataclass(frozen=True)
class LogConfig:
    """The flight log (its path is the command line's: ``wmr-rt run --log``)."""

    # What a flight log that cannot be written mid-run does: "stop" (a safe stop, cause recorder_failed) or
    # "continue" (drive on without a log; the report and the console say so).
    on_failure: str = "stop"

    def validate(self, where: str) -> None:
        if self.on_failure not in ("stop", "continue"):
            raise ConfigError(f'{where} on_failure: must be "stop" or "continue", got {self.on_failure!r}')


@dataclass(frozen=True)
class RobotConfig:
    """A validated robot configuration."""

    source: str
    robot: RobotGeometry
    controller: ControllerConfig
    trajectory: TrajectoryConfig
    initial: InitialPose
    wheels: WheelsConfig
    drive: DriveConfig
    bus: BusConfig
    loop: LoopConfig
    log: LogConfig = LogConfig()


def robot_config_from_dict(data: dict[str, Any], source: str) -> RobotConfig:
    """Validate parsed tables."""
    unknown = [k for k in data if k not in _TABLES]
    if unknown:
        raise ConfigError(f"{source}: unknown table [{unknown[0]}] (expected: {', '.join(_TABLES)})")
    for key in ("robot", "controller", "trajectory", "initial"):
        if key not in data:
            raise ConfigError(f"{source}: missing table [{key}]")

    def table(name: str) -> dict[str, Any]:
        t = data.get(name, {})
        if not isinstance(t, dict):
            raise ConfigError(f"{source}: [{name}] must be a table")
        return t

    return RobotConfig(
        source=source,
        robot=robot_geometry_from_table(data["robot"], source),
        controller=controller_config_from_table(data["controller"], source),
        trajectory=trajectory_from_table(data["trajectory"], source),
        initial=initial_pose_from_table(data["initial"], source),
        wheels=build(WheelsConfig, table("wheels"), source, "wheels"),
        drive=build(DriveConfig, table("drive"), source, "drive"),
        bus=build(BusConfig, table("bus"), source, "bus"),
        loop=build(LoopConfig, table("loop"), source, "loop"),
        log=build(LogConfig, table("log"), source, "log"),
    )


def load_robot_config(path: str | Path) -> RobotConfig:
    """Load and validate a robot configuration file."""
    return robot_config_from_dict(read_toml(path), str(path))
