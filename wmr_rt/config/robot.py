"""The robot's own configuration file (``wmr-rt run --config ROBOT.toml``).

Tables: ``[robot]`` (geometry), ``[controller]`` (the law), ``[trajectory]``, ``[initial]`` (the start pose of Pa),
``[wheels.right]`` / ``[wheels.left]`` (node id, direction, gear ratio, torque limit), ``[drive]`` (the drive
family, its protocol version and timeouts), ``[bus]`` (python-can interface, channel, bitrate; or the serial port
and baud rate of the ASCII family) and ``[loop]`` (duration and real-time options). Every key is validated; errors
name the file, the table and the key.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from wmr_rt.config.controller import (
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
from wmr_rt.config.loader import ConfigError, build, check_root, check_values, quantity, read_toml
from wmr_rt.config.names import control_problem, device_problem, ifname_problem, shown

_TABLES = ("robot", "controller", "trajectory", "initial", "wheels", "drive", "bus", "loop", "log")
_HARNESS = " (a scenario's or a bank description's table, the harness's: not a robot configuration's)"
#: What a missing table must hold, and what a key of another kind of file is (decision D86).
_WHY = {
    "wheels": " (each wheel's node_id, direction and torque_limit: what moves a motor has no default)",
    "drive": " (at least watchdog_timeout, the drives' axis watchdog)",
    **dict.fromkeys(
        ("plant", "sim", "emulator", "faults", "profile", "robot_config", "uncertainty", "payload"), _HARNESS
    ),
}
INTERFACES = ("virtual", "socketcan", "slcan", "raw", "serial")
#: ``[drive] protocol``: the drive families (the one table; wmr_rt.drive.interface re-exports it). The CAN Simple
#: versions "0.5" and "0.6" are accepted there too, as "cansimple" at that ``version`` (the files written before the
#: families).
FAMILIES = ("cansimple", "cia402", "ascii")
CAN_VERSIONS = ("0.5", "0.6")
#: The serial family's baud rates (termios's standard rates from 9600 up; ODrive's UART default is 115200).
BAUD_RATES = (9600, 19200, 38400, 57600, 115_200, 230_400, 460_800, 500_000, 576_000, 921_600, 1_000_000, 2_000_000)
#: The bit rates an slcan adapter can be set to (its S0..S9 commands: S7 is 750k, S9 83.3k; python-can's slcan opens
#: at these only).
SLCAN_BITRATES = (10_000, 20_000, 50_000, 83_300, 100_000, 125_000, 250_000, 500_000, 750_000, 1_000_000)
#: The bit rates a SocketCAN controller is set to (``ip link ... bitrate``): the CiA 301 table and 100 kbit/s, the
#: rates CAN controllers' clocks divide to exactly and drives (ODrive: 125k, 250k, 500k, 1M) are configured with.
SOCKETCAN_BITRATES = (10_000, 20_000, 50_000, 100_000, 125_000, 250_000, 500_000, 800_000, 1_000_000)


@dataclass(frozen=True)
class Cia402Config:
    """``[drive.cia402]``: CANopen CiA 402 drives (``[drive] protocol = "cia402"``, issue 29 item 2). Either two
    single-axis drives, one node per wheel (``nodes = [right, left]``, the ``[wheels.*] node_id``), or one dual-axis
    drive (``node = n`` with ``axes = 2``; ``[wheels.*] node_id`` are its axes 0 and 1, the second axis's objects
    at the CiA 402 multi-axis offset +0x800)."""

    nodes: tuple[int, ...] = ()  # two single-axis drives: the right and the left wheel's node ids
    node: int = field(default=0, metadata=quantity("node id; 0: nodes instead", 0, 127))  # one dual-axis drive
    axes: int = field(default=1, metadata=quantity("axes per node", 1, 2))
    # The robot's own node id: its heartbeat producer (0x700 + master_id), what the drives' consumer 0x1016 watches.
    master_id: int = field(default=127, metadata=quantity("node id", 1, 127))
    # The heartbeat period of the master and of the drives (their producer 0x1017, written at bring-up).
    heartbeat_ms: int = field(default=20, metadata=quantity("ms", 1, 65535))
    # The robot's consumer time of the drives' heartbeats: a node silent longer stops the robot (stale feedback);
    # 0: three heartbeat periods.
    consumer_ms: int = field(default=0, metadata=quantity("ms; 0: 3 heartbeat_ms", 0, 65535))
    # The drive's EDS (the user's own drive's, or the harness's firmware_model/data/wmr_rt_cia402.eds); a relative
    # path is the configuration file's folder's.
    eds: str = ""
    # The motor's rated torque [N m] (0x6076's scale of the torques in per mille); 0: read 0x6076 at bring-up.
    rated_torque: float = field(default=0.0, metadata=quantity("N m; 0: read 0x6076", 0.0, 1e4))
    # The drive's position and velocity units per motor turn (increments; per s for the velocity).
    increments_per_turn: float = field(default=65536.0, metadata=quantity("increments per turn", 1.0, 1e9))

    @property
    def dual_axis(self) -> bool:
        return self.axes == 2

    @property
    def consumer_time(self) -> float:
        """[s] the robot's consumer time of the drives' heartbeats."""
        return (self.consumer_ms or 3 * self.heartbeat_ms) / 1000.0

    def node_ids(self) -> tuple[int, int]:
        """The right and the left wheel's node ids (a dual-axis drive's one node twice)."""
        if self.dual_axis:
            return (self.node, self.node)
        return (self.nodes[0], self.nodes[1])

    def validate(self, where: str) -> None:
        if self.axes == 2:
            if self.nodes:
                raise ConfigError(f"{where} nodes: a dual-axis drive (axes = 2) is one node: give node = n, not nodes")
            if self.node == 0:
                raise ConfigError(f"{where} node: a dual-axis drive (axes = 2) needs its node id (1-127)")
        else:
            if self.node != 0:
                raise ConfigError(
                    f"{where} node: one node drives both wheels only as a dual-axis drive: add axes = 2, or give"
                    " nodes = [right, left] for two single-axis drives"
                )
            if self.nodes and len(self.nodes) != 2:
                raise ConfigError(f"{where} nodes: [right, left], two node ids, got {len(self.nodes)}")
            for n in self.nodes:
                if not 1 <= n <= 127:
                    raise ConfigError(f"{where} nodes: node ids are 1-127, got {n}")
            if self.nodes and self.nodes[0] == self.nodes[1]:
                raise ConfigError(
                    f"{where} nodes: both wheels on node {self.nodes[0]}: a dual-axis drive is node = n with axes = 2"
                )
        if self.master_id in self.nodes or self.master_id == self.node:
            raise ConfigError(f"{where} master_id: {self.master_id} is a drive's node id too")
        if self.consumer_ms and self.consumer_ms <= self.heartbeat_ms:
            raise ConfigError(
                f"{where} consumer_ms: {self.consumer_ms} ms must be longer than heartbeat_ms {self.heartbeat_ms} ms"
            )


@dataclass(frozen=True)
class DriveConfig:
    """How the drives are talked to."""

    # The axis watchdog the drives are configured with (ODrive: ``axis.config.watchdog_timeout``, set with
    # odrivetool; CAN Simple cannot set it). No default: the loop's own limits are checked against it.
    watchdog_timeout: float = field(metadata=quantity("s", 0.0, 10.0, lo_open=True))
    # The drive family: "cansimple" (ODrive CAN Simple), "ascii" (ODrive's ASCII protocol on [bus] interface
    # "serial"), "cia402" (CANopen CiA 402 drives, [drive.cia402]). "0.5" / "0.6" mean "cansimple" at that version
    # (older files).
    protocol: str = "cansimple"
    version: str = "0.6"  # CAN Simple version: "0.6" (ODrive Pro / S1) or "0.5" (ODrive v3.6)
    # Feedback older than this many control periods stops the robot (its time must be under the watchdog's).
    stale_periods: int = field(default=5, metadata=quantity("control periods", 1, 10_000))
    # Bring-up's waits: bounded, so a missing drive ends bring-up instead of waiting for ever.
    heartbeat_timeout: float = field(default=1.0, metadata=quantity("s", 0.0, 60.0, lo_open=True))
    version_timeout: float = field(default=0.3, metadata=quantity("s", 0.0, 60.0, lo_open=True))
    closed_loop_timeout: float = field(default=1.0, metadata=quantity("s", 0.0, 60.0, lo_open=True))
    cia402: Cia402Config = Cia402Config()  # [drive.cia402], protocol "cia402" only

    @property
    def family(self) -> str:
        """The drive family (``protocol``, with a CAN Simple version read as "cansimple")."""
        return "cansimple" if self.protocol in CAN_VERSIONS else self.protocol

    @property
    def can_version(self) -> str:
        """The CAN Simple version: ``protocol`` where it is one (older files), else ``version``."""
        return self.protocol if self.protocol in CAN_VERSIONS else self.version

    def validate(self, where: str) -> None:
        if self.protocol not in FAMILIES + CAN_VERSIONS:
            raise ConfigError(
                f'{where} protocol: must be "cansimple", "ascii" or "cia402" (or a CAN Simple version "0.5" or'
                f' "0.6"), got {shown(self.protocol)}'
            )
        if self.protocol == "cia402":
            c = self.cia402
            if not c.nodes and not c.node:
                raise ConfigError(
                    f'{where[:-1]}.cia402] nodes: protocol "cia402" needs the drives\' node ids: nodes = [right, left]'
                    " (two single-axis drives) or node = n with axes = 2 (one dual-axis drive)"
                )
            if not c.eds:
                raise ConfigError(
                    f"{where[:-1]}.cia402] eds: protocol \"cia402\" needs the drive's EDS file (bring-up's object"
                    " dictionary)"
                )
            hb = c.heartbeat_ms / 1000.0
            if not hb < self.watchdog_timeout:
                raise ConfigError(
                    f"{where[:-1]}.cia402] heartbeat_ms: {c.heartbeat_ms} ms must be under watchdog_timeout"
                    f" {self.watchdog_timeout:g} s (the drives' heartbeat consumer time of the robot)"
                )
        elif self.cia402 != Cia402Config():
            raise ConfigError(f'{where[:-1]}.cia402]: only for protocol = "cia402", not {self.protocol!r}')
        if self.version not in CAN_VERSIONS:
            raise ConfigError(f'{where} version: must be "0.5" or "0.6", got {shown(self.version)}')
        if self.protocol in CAN_VERSIONS and self.version not in (self.protocol, "0.6"):
            raise ConfigError(
                f"{where} version: {self.version!r} contradicts protocol {self.protocol!r} (a CAN Simple version);"
                ' write protocol = "cansimple" and the version here'
            )


@dataclass(frozen=True)
class BusConfig:
    """The CAN interface (python-can names; ``raw`` is wmr-rt's own allocation-free AF_CAN socket)."""

    interface: str = "socketcan"
    channel: str = "can0"
    bitrate: int = field(default=1_000_000, metadata=quantity("bit/s", 10_000, 1_000_000, why="classic CAN"))
    sleep_after_open: float = field(default=2.0, metadata=quantity("s", 0.0, 10.0))  # slcan only
    # interface "serial" (the ASCII family): the UART's baud rate (8N1), checked against the loop rate
    baud: int = field(default=115_200, metadata=quantity("bit/s", 9600, 2_000_000))

    def validate(self, where: str) -> None:
        if self.interface not in INTERFACES:
            raise ConfigError(f"{where} interface: must be one of {', '.join(INTERFACES)}, got {shown(self.interface)}")
        if self.interface in ("socketcan", "raw"):
            bad = ifname_problem(self.channel)
            what = "a network interface (such as can0)"
        elif self.interface in ("slcan", "serial"):
            bad = device_problem(self.channel)
            what = "a serial device (such as /dev/ttyACM0)"
        else:
            bad = control_problem(self.channel) or ("" if self.channel else "is empty")
            what = "a python-can virtual channel name"
        if bad:
            raise ConfigError(f"{where} channel: {shown(self.channel)} {bad} ({self.interface}: {what})")
        rates = {"slcan": SLCAN_BITRATES, "socketcan": SOCKETCAN_BITRATES, "raw": SOCKETCAN_BITRATES}.get(
            self.interface
        )
        if self.interface == "serial" and self.baud not in BAUD_RATES:
            raise ConfigError(
                f"{where} baud: {self.baud} bit/s is not a standard serial rate; one of"
                f" {', '.join(str(r) for r in BAUD_RATES)}"
            )
        if rates is not None and self.bitrate not in rates:
            raise ConfigError(
                f"{where} bitrate: {self.bitrate} bit/s is not a rate a {self.interface} CAN controller is set to;"
                f" one of {', '.join(str(r) for r in rates)}"
            )


#: ``[loop] tick_on``'s values (decision D85).
TICK_ON = ("deadline", "feedback")


@dataclass(frozen=True)
class LoopConfig:
    """How long and how the loop runs."""

    # Time, on the wall clock (robot time in lockstep); 0: until stopped.
    duration: float = field(default=0.0, metadata=quantity("s", 0.0, 1e7))
    realtime: bool = False  # SCHED_FIFO, mlockall, frozen gc, cpu_dma_latency 0 (where permitted)
    priority: int = field(default=80, metadata=quantity("SCHED_FIFO priority", 1, 99))
    cpu: int = field(default=-1, metadata=quantity("CPU number; -1: no pinning", -1, 4095))
    spin: float = field(default=0.0, metadata=quantity("s", 0.0, 0.1, why="and shorter than the period"))
    max_consecutive_overruns: int = field(default=10, metadata=quantity("ticks", 1, 100_000))
    # The longest time allowed between two consecutive torque commands: a stalled loop finds the gap at the next
    # tick's start or before its next send, commands zero torque and stops (command_gap). Well under the drives'
    # watchdog (checked).
    command_gap: float = field(default=0.05, metadata=quantity("s", 0.0, 10.0, lo_open=True))
    # What starts a tick: "deadline" (the fixed-rate deadline) or "feedback" (both wheels' encoder estimates of the
    # new cycle have arrived, waited for on the bus from half a period before the deadline; the deadline plus
    # feedback_margin is the fallback), decision D85.
    tick_on: str = "deadline"
    # tick_on = "feedback": how long after its deadline a tick still waits for the feedback, as a fraction of the
    # control period.
    feedback_margin: float = field(default=0.25, metadata=quantity("control periods", 0.0, 0.5))

    def validate(self, where: str) -> None:
        if self.tick_on not in TICK_ON:
            raise ConfigError(f'{where} tick_on: must be "deadline" or "feedback", got {self.tick_on!r}')


@dataclass(frozen=True)
class LogConfig:
    """The flight log (its path is the command line's: ``wmr-rt run --log``)."""

    # What a flight log that cannot be written mid-run does: "stop" (a safe stop, cause recorder_failed) or
    # "continue" (drive on without a log; the report and the console say so).
    on_failure: str = "stop"
    # The disk the flight logs of ``wmr-rt run`` may take in their folder: before a run opens its log, the oldest
    # default-named logs (wmr-rt-*.mcap) there are deleted until the rest fit, the newest always kept
    # (wmr_rt.flightlog.retention). 0: no limit.
    disk_budget_mb: float = field(default=0.0, metadata=quantity("MB (10^6 bytes); 0: no limit", 0.0, 1e9))

    @property
    def disk_budget_bytes(self) -> int:
        """The budget in bytes (0: no limit)."""
        return round(self.disk_budget_mb * 1e6)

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

    def validate(self, where: str = "") -> None:
        """The limits that must agree with each other (``where`` is the file's name)."""
        src = where or self.source
        h = self.controller.period
        family = self.drive.family
        if (family == "ascii") != (self.bus.interface == "serial"):
            raise ConfigError(
                f"{src}: [bus] interface: {self.bus.interface!r} with [drive] protocol {self.drive.protocol!r}: the"
                ' "ascii" family runs on interface "serial" (a serial port), and only it does'
            )
        if family == "cia402":
            c = self.drive.cia402
            expect = (0, 1) if c.dual_axis else c.node_ids()
            what = f"axis {{}} of the dual-axis node {c.node}" if c.dual_axis else "node {} ([drive.cia402] nodes)"
            for side, want in zip(("right", "left"), expect, strict=True):
                got = getattr(self.wheels, side).node_id
                if got != want:
                    raise ConfigError(
                        f"{src}: [wheels.{side}] node_id: {got}, but the {side} wheel's drive is {what.format(want)}"
                    )
            if self.controller.period * 1000.0 > c.heartbeat_ms:
                raise ConfigError(
                    f"{src}: [drive.cia402] heartbeat_ms: {c.heartbeat_ms} ms is shorter than the control period"
                    f" {h:g} s (the master's heartbeat goes out with a tick)"
                )
        if family == "cansimple":
            for side in ("right", "left"):
                node = getattr(self.wheels, side).node_id
                if node > 63:
                    raise ConfigError(
                        f"{src}: [wheels.{side}] node_id: {node} is over 63, CAN Simple's largest node id (6 bits)"
                    )
        if family == "ascii":
            for side in ("right", "left"):
                axis = getattr(self.wheels, side).node_id
                if axis not in (0, 1):
                    raise ConfigError(
                        f"{src}: [wheels.{side}] node_id: {axis} is no axis of an ODrive board on the ASCII"
                        " protocol (0 or 1)"
                    )
        watchdog = self.drive.watchdog_timeout
        stale = self.drive.stale_periods * h
        if not stale < watchdog:
            raise ConfigError(
                f"{src}: [drive] stale_periods: {self.drive.stale_periods} periods of {h:g} s = {stale:g} s must be"
                f" under the drives' watchdog_timeout {watchdog:g} s (the loop must notice before the drive does)"
            )
        gap = self.loop.command_gap
        if not gap < watchdog:
            raise ConfigError(
                f"{src}: [loop] command_gap: {gap:g} s must be under [drive] watchdog_timeout {watchdog:g} s"
            )
        if not gap >= 2.0 * h:
            raise ConfigError(
                f"{src}: [loop] command_gap: {gap:g} s must be at least two control periods ({2 * h:g} s)"
            )
        if not self.loop.spin < h:
            raise ConfigError(
                f"{src}: [loop] spin: must be shorter than the control period {h:g} s, got {self.loop.spin}"
            )


def check_on_this_machine(cfg: RobotConfig) -> None:
    """What only the machine that runs the configuration can check (a run, a service install; not the doctor,
    which may check another machine's root): ``[loop] cpu`` is a CPU it has (isolated ones included: isolcpus
    leaves them present). :class:`ConfigError` naming the key."""
    present = os.cpu_count() or 1
    if cfg.loop.cpu >= present:
        raise ConfigError(
            f"{cfg.source}: [loop] cpu: CPU {cfg.loop.cpu} does not exist on this machine (CPUs 0..{present - 1};"
            " -1: no pinning)"
        )


def check_robot_config(cfg: RobotConfig) -> None:
    """Check a configuration however it was made (a file, code, an override with ``dataclasses.replace``):
    every range of every table and the limits that must agree. Raises :class:`ConfigError` naming the key."""
    for name in ("robot", "controller", "trajectory", "initial", "wheels", "drive", "bus", "loop", "log"):
        check_values(getattr(cfg, name), cfg.source, name)
    cfg.validate()


def robot_config_from_dict(data: dict[str, Any], source: str) -> RobotConfig:
    """Validate parsed tables."""
    check_root(data, source, _TABLES, ("robot", "controller", "trajectory", "initial", "wheels", "drive"), _WHY)

    def table(name: str) -> dict[str, Any]:
        t = data.get(name, {})
        if not isinstance(t, dict):
            raise ConfigError(f"{source}: [{name}] must be a table")
        return t

    cfg = RobotConfig(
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
    cfg.validate()
    return cfg


def load_robot_config(path: str | Path) -> RobotConfig:
    """Load and validate a robot configuration file."""
    return robot_config_from_dict(read_toml(path), str(path))
