"""Scenario files: robot, true plant, controller, trajectory, initial pose, duration and rates, in one TOML (and,
optionally, the emulated drives' encoder model: ``[emulator]``, :class:`EmulatorParams`).

Scenarios shipped with the package live in ``hil/scenarios/`` and are addressed by name (``paper-multi``);
any other argument is read as a path. Every table is validated; errors name the file, the table and the key.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from importlib import resources
from pathlib import Path
from typing import Any

from hil.faults import FaultSpec, check_fault_nodes, faults_from_list
from hil.profiles import get_profile
from wmr_rt.config.controller import (
    EMULATED_WHEELS,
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
from wmr_rt.config.loader import ConfigError, build, check_root, quantity, read_toml
from wmr_rt.law.dynamics import PhysicalParams, theta_from_physical

_TOP_LEVEL = (
    "name",
    "description",
    "robot",
    "plant",
    "controller",
    "trajectory",
    "initial",
    "sim",
    "wheels",
    "faults",
    "emulator",
    "profile",
    "robot_config",
)

#: The tables a scenario takes from its ``robot_config`` (what the robot's controller is configured with) unless
#: it has them itself.
_FROM_ROBOT_CONFIG = ("robot", "controller", "trajectory", "initial", "wheels")


@dataclass(frozen=True)
class SimParams:
    """How the offline simulator runs the closed loop."""

    duration: float = field(metadata=quantity("s", 0.0, 1e5, lo_open=True))
    # RK4 steps per control period (the sub-step never exceeds the period).
    plant_substeps: int = field(default=1, metadata=quantity("", 1, 1000))


#: The encoder model's largest resolution [counts/turn]: 2^18 (ODrive 3.x counts an incremental encoder with a 16-bit
#: timer, so below 32768 counts per 8 kHz cycle: 1000 turns/s at 2^18).
MAX_ENCODER_CPR = 1 << 18

#: The PLL bandwidth's bound [rad/s]: the firmware's stability check at ODrive 3.x's 8 kHz (pll_kp = 2 bandwidth must
#: stay under the loop rate: ERROR_UNSTABLE_GAIN).
MAX_PLL_BANDWIDTH = 4000.0


@dataclass(frozen=True)
class EmulatorParams:
    """How the emulated drives measure their motors (:mod:`hil.emulator`, :mod:`firmware_model.odrive_axis`): the
    ``[emulator]`` table. The offline simulator and the loopback rig have no drives and ignore it."""

    # Counts per motor turn of the incremental encoder model (ODrive's default 8192); 0: the ideal encoder, the
    # plant's exact motor position and velocity are the drives' estimates.
    encoder_cpr: int = field(default=0, metadata=quantity("counts/turn", 0, MAX_ENCODER_CPR))
    # The drives' encoder PLL bandwidth (encoder.config.bandwidth; ODrive's default 1000); used with encoder_cpr > 0.
    pll_bandwidth: float = field(
        default=1000.0,
        metadata=quantity("rad/s", 0.0, MAX_PLL_BANDWIDTH, lo_open=True, hi_open=True, why="stable at 8 kHz"),
    )


@dataclass(frozen=True)
class Scenario:
    """A validated scenario."""

    name: str
    description: str
    source: str
    robot: RobotGeometry
    plant: PhysicalParams
    controller: ControllerConfig
    trajectory: TrajectoryConfig
    initial: InitialPose
    sim: SimParams
    wheels: WheelsConfig = EMULATED_WHEELS  # the emulated drives
    faults: tuple[FaultSpec, ...] = ()  # injected in HIL runs (hil.faults); the offline simulator has no bus
    emulator: EmulatorParams = EmulatorParams()  # the emulated drives' encoder model (HIL runs only)
    profile: str = "ideal"  # the hardware profile's name (hil.profiles): the emulated robot's hardware truth

    @property
    def theta_true(self) -> tuple[float, float, float]:
        """The plant's true theta = [m, I, m_c d] from Table 1's parameters (11)."""
        return theta_from_physical(self.plant, self.robot.b)


def scenario_dir() -> Path:
    """The folder of the scenarios shipped with the package."""
    return Path(str(resources.files("hil") / "scenarios"))


def list_scenarios() -> list[str]:
    """Names of the shipped scenarios."""
    return sorted(p.stem for p in scenario_dir().glob("*.toml"))


def resolve(name_or_path: str) -> Path:
    """A shipped scenario's file by name, or the given path."""
    shipped = scenario_dir() / f"{name_or_path}.toml"
    if shipped.is_file():
        return shipped
    p = Path(name_or_path)
    if p.is_file():
        return p
    if p.is_dir():
        raise ConfigError(f"{name_or_path}: is a directory, not a scenario file")
    if p.exists():  # /dev/zero, a pipe, a socket: it exists, but is no file to read a scenario from
        raise ConfigError(f"{name_or_path}: not a regular file (a device, a pipe or a socket): not a scenario file")
    raise ConfigError(f"{name_or_path}: no such scenario (shipped: {', '.join(list_scenarios())}) and no such file")


def scenario_from_dict(data: dict[str, Any], source: str, base_dir: str | Path | None = None) -> Scenario:
    """Validate a parsed scenario table. A relative ``[trajectory] path`` (``kind = "file"``) is relative to
    ``base_dir``, by default the folder of ``source``."""
    check_root(data, source, _TOP_LEVEL, ("robot", "plant", "controller", "trajectory", "initial", "sim"))
    for key in ("name", "description"):
        if key in data and not isinstance(data[key], str):
            raise ConfigError(f"{source}: {key}: expected a string, got {data[key]!r}")
    if not isinstance(data["plant"], dict):
        raise ConfigError(f"{source}: [plant] must be a table")
    if not isinstance(data["sim"], dict):
        raise ConfigError(f"{source}: [sim] must be a table")
    robot = robot_geometry_from_table(data["robot"], source)
    plant = build(PhysicalParams, data["plant"], source, "plant")
    controller = controller_config_from_table(data["controller"], source)
    trajectory = trajectory_from_table(data["trajectory"], source, base_dir=base_dir)
    initial = initial_pose_from_table(data["initial"], source)
    sim = build(SimParams, data["sim"], source, "sim")
    wheels_table = data.get("wheels")
    if wheels_table is not None and not isinstance(wheels_table, dict):
        raise ConfigError(f"{source}: [wheels] must be a table")
    # A scenario drives emulated drives: EMULATED_WHEELS unless it names its own (then in full, as a robot's).
    wheels = EMULATED_WHEELS if wheels_table is None else build(WheelsConfig, wheels_table, source, "wheels")
    emulator_table = data.get("emulator", {})
    if not isinstance(emulator_table, dict):
        raise ConfigError(f"{source}: [emulator] must be a table")
    emulator = build(EmulatorParams, emulator_table, source, "emulator")
    profile = data.get("profile", "ideal")
    if not isinstance(profile, str):
        raise ConfigError(f"{source}: profile: expected a hardware profile's name, got {profile!r}")
    get_profile(profile, f"{source}: profile")
    if profile != "ideal" and emulator != EmulatorParams():
        raise ConfigError(
            f"{source}: [emulator] and profile = {profile!r} both set the drives' encoder: the profile has its own"
        )
    theta = theta_from_physical(plant, robot.b)
    if not (theta[0] > 0.0 and theta[1] > 0.0):
        raise ConfigError(f"{source}: [plant] gives a non-positive mass or inertia: theta = {theta}")
    faults = faults_from_list(data.get("faults", []), source)
    check_fault_nodes(faults, (wheels.right.node_id, wheels.left.node_id), f"{source}:")
    return Scenario(
        name=str(data.get("name", Path(source).stem)),
        description=str(data.get("description", "")),
        source=source,
        robot=robot,
        plant=plant,
        controller=controller,
        trajectory=trajectory,
        initial=initial,
        sim=sim,
        wheels=wheels,
        faults=faults,
        emulator=emulator,
        profile=profile,
    )


def with_profile(sc: Scenario, profile: str | None) -> Scenario:
    """``sc`` on the hardware profile ``profile`` (``--profile``; None: the scenario's own). A ConfigError names
    an unknown profile, or a scenario whose own ``[emulator]`` encoder model would contradict the profile's."""
    if profile is None or profile == sc.profile:
        return sc
    get_profile(profile, "--profile")
    if profile != "ideal" and sc.emulator != EmulatorParams():
        raise ConfigError(f"--profile {profile}: scenario {sc.name} has its own [emulator] encoder model")
    return replace(sc, profile=profile)


def _absolute_trajectory_path(data: dict[str, Any], base_dir: Path) -> dict[str, Any]:
    """``data`` with a relative ``[trajectory] path`` made absolute (relative to the scenario file's folder), so
    that the tables still name the file wherever they are validated from."""
    table = data.get("trajectory")
    if isinstance(table, dict) and table.get("kind") == "file" and isinstance(table.get("path"), str):
        table["path"] = str((base_dir / table["path"]).absolute())
    return data


def _with_robot_config(data: dict[str, Any], path: Path) -> dict[str, Any]:
    """A scenario with ``robot_config = "FILE"`` (relative to the scenario's folder): the robot configuration's
    robot, controller, trajectory, initial and wheels tables, where the scenario does not give its own. So a
    hardware profile's scenario runs its robot's own configuration, one file for both. A scenario's own
    ``[controller]`` is merged into the config's, sub-table by sub-table (:func:`_merge_controller`): a controller
    variant of a profile (``hil/scenarios/hoverboard-fixed.toml``) names only the keys it changes."""
    ref = data.pop("robot_config", None)
    if ref is None:
        return data
    if not isinstance(ref, str):
        raise ConfigError(f"{path}: robot_config: expected a file name, got {ref!r}")
    cfg_path = (path.parent / ref).resolve()
    if not cfg_path.is_file():
        raise ConfigError(f"{path}: robot_config: {ref}: no such file")
    cfg = read_toml(cfg_path)
    for key in _FROM_ROBOT_CONFIG:
        if key not in data and key in cfg:
            data[key] = cfg[key]
        elif key == "controller" and isinstance(data.get(key), dict) and isinstance(cfg.get(key), dict):
            data[key] = _merge_controller(cfg[key], data[key])
    return data


def _merge_controller(cfg: dict[str, Any], own: dict[str, Any]) -> dict[str, Any]:
    """The robot config's ``[controller]`` with a scenario's own ``[controller]`` on top: the scenario's keys win,
    and each of its sub-tables (``[controller.dynamic]``, ``[controller.bank]``, ...) is merged key by key into the
    config's, so a controller variant names only what it changes (a key's value, an array such as ``models``,
    replaces the config's whole)."""
    out = dict(cfg)
    for key, value in own.items():
        old = out.get(key)
        out[key] = {**old, **value} if isinstance(value, dict) and isinstance(old, dict) else value
    return out


def load_scenario_data(name_or_path: str) -> dict[str, Any]:
    """The parsed, not yet validated tables of a scenario (a fresh copy, to modify and pass to
    :func:`scenario_from_dict`); a waypoint file's path in it is absolute."""
    path = resolve(name_or_path)
    return _absolute_trajectory_path(_with_robot_config(read_toml(path), path), path.parent)


def load_scenario(name_or_path: str) -> Scenario:
    """Load and validate a scenario by shipped name or path."""
    path = resolve(name_or_path)
    shown = path.name if path.parent == scenario_dir() else str(path)
    return scenario_from_dict(_with_robot_config(read_toml(path), path), shown, base_dir=path.parent)
