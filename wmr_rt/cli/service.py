"""``wmr-rt service install --config ROBOT.toml``: the systemd unit that runs ``wmr-rt run`` on the robot.

The unit's text is a function of the robot configuration and a few install options (:func:`unit_text`, no I/O);
the command loads and checks the configuration, builds the text and writes it (``--dry-run``: prints it). What the
unit does:

- **CAN first.** For ``socketcan`` and ``raw``, the interface ``[bus] channel`` is brought up before the
  controller starts, with privileges whatever ``User=`` is (``ExecStartPre=+``): ``ip link set CH down``, ``... up
  type can bitrate [bus] bitrate``, ``... txqueuelen N`` (``--txqueuelen``); a vcan interface has no bitrate.
  The unit requires the interface's device, so at boot it waits for a USB adapter to appear. ``slcan`` opens its
  serial adapter itself (with ``--user``: in group dialout).
- **Real-time limits.** ``LimitRTPRIO`` allows ``[loop] priority`` and the I/O threads' priority one above it,
  ``LimitMEMLOCK=infinity`` allows ``mlockall``: ``[loop] realtime = true`` then needs no root and no capability.
  ``[loop] cpu`` (when not -1) becomes ``CPUAffinity``.
- **No restart into motion.** ``Restart=no`` by default (``--restart on-failure``: a restart only after an
  exception or a crash, at most 3 starts in 5 minutes). A start is always a full bring-up and a new session
  (odometry from ``[initial]``, the trajectory from t = 0), so it never resumes motion as it was; but a robot that
  crashed mid-run is not at ``[initial]``, and only a person can tell whether starting over is safe there. A
  refused start (2), a safe stop (3), a bring-up refusal (4) and a lost output (5) are never restarted
  (``RestartPreventExitStatus``)
  whatever ``Restart=`` says, even in a drop-in; a stop by SIGINT or SIGTERM (130, 143) is a success.
- **Stopping** sends SIGTERM to the controller alone (``KillMode=mixed``): it zeroes the torque, puts the drives
  in IDLE and waits for its flight-log writer to finish the file, then the unit's other processes are killed.
- **Output** to the journal (``journalctl -u NAME``), unbuffered, under ``SyslogIdentifier=NAME``.
- **Flight logs** in ``/var/lib/NAME/logs`` (``StateDirectory``, the working directory), within ``[log]
  disk_budget_mb`` when set (:mod:`wmr_rt.flightlog.retention`).
"""

from __future__ import annotations

import argparse
import os
import pwd
import re
import shutil
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from wmr_rt import __version__
from wmr_rt.cli.args import int_range_arg
from wmr_rt.cli.outputs import OutputError, check_writable
from wmr_rt.config.loader import ConfigError
from wmr_rt.config.names import shown, unit_name_problem, unit_path_problem, user_problem
from wmr_rt.config.robot import RobotConfig, check_on_this_machine, load_robot_config
from wmr_rt.loop.rt_setup import io_priority
from wmr_rt.session import ExitCode

__all__ = ["RESTART_POLICIES", "ServiceOptions", "device_unit", "link_commands", "register", "unit_text"]

RESTART_POLICIES = ("no", "on-failure")
#: Exit statuses systemd must never restart: a refused start, a safe stop, a bring-up refusal.
# A lost output (5) stopped the robot mid-run wherever it was, as a safe stop does: not a place to start over.
NO_RESTART = (ExitCode.REFUSED, ExitCode.SAFE_STOP, ExitCode.BRINGUP, ExitCode.OUTPUT)
#: Stopped by SIGINT or SIGTERM (128 + N): the run ended as asked, with the shutdown sequence.
STOPPED = (130, 143)
#: Interfaces that are network devices (``ip link``); slcan is a serial adapter that wmr-rt opens itself.
NETDEV_INTERFACES = ("socketcan", "raw")
DEFAULT_DEST = "/etc/systemd/system"
DEFAULT_TXQUEUELEN = 128
START_LIMIT = (300, 3)  # with --restart on-failure: at most 3 starts in 300 s, then the unit stays failed
SUFFIX = ".service"


@dataclass(frozen=True)
class ServiceOptions:
    """What the unit needs beyond the configuration: where things are and how to run."""

    config_path: str  # absolute path of the robot configuration
    command: tuple[str, ...]  # the wmr-rt program, absolute (the console script, or python -m wmr_rt.cli)
    name: str = "wmr-rt"  # the unit is NAME.service, its state directory /var/lib/NAME
    user: str | None = None  # User= (None: root)
    txqueuelen: int = DEFAULT_TXQUEUELEN
    restart: str = "no"  # one of RESTART_POLICIES
    ip: str = "/usr/sbin/ip"  # the iproute2 program, absolute


def _quote(arg: str) -> str:
    """One word of a systemd command line (systemd.service, "Command lines"): ``%`` as ``%%`` (specifiers), ``$``
    as ``$$`` (variables), backslash and double quote escaped, in double quotes when needed. A word with a control
    character has no quoting: it is refused (:func:`check_unit_fields`)."""
    bad = unit_path_problem("/" + arg)  # the control characters' check, for any word
    if bad:
        raise ValueError(f"a unit's command-line word {shown(arg)} {bad}")
    text = arg.replace("\\", "\\\\").replace('"', '\\"').replace("%", "%%").replace("$", "$$")
    if not text or re.search(r"[\s\"';\\]", arg):
        return f'"{text}"'
    return text


def _text(value: str) -> str:
    """Free text in a setting (``Description=``): specifiers escaped."""
    return value.replace("%", "%%")


def check_unit_fields(cfg: RobotConfig, opts: ServiceOptions) -> None:
    """Every field that reaches the unit, by its own rules (:class:`ValueError` naming the field): the unit's
    name, the user, the configuration's path, the programs, ``[bus] channel`` (the configuration checks it too:
    a network interface's name by the kernel's rules, a device path)."""
    problems = [
        ("--name", opts.name, unit_name_problem(opts.name)),
        ("--user", opts.user, user_problem(opts.user) if opts.user is not None else ""),
        ("--config", opts.config_path, unit_path_problem(opts.config_path)),
        ("the iproute2 program", opts.ip, unit_path_problem(opts.ip)),
        *(
            ("the wmr-rt command", w, unit_path_problem(w) if i == 0 else unit_path_problem("/" + w))
            for i, w in enumerate(opts.command)
        ),
    ]
    for what, value, bad in problems:
        if bad:
            raise ValueError(f"{what} {shown(value)} {bad}")
    cfg.bus.validate(f"{cfg.source}: [bus]")


def device_unit(interface: str) -> str:
    """The systemd device unit of a network interface: the path /sys/subsystem/net/devices/IF escaped as
    ``systemd-escape --path`` does (``/`` as ``-``; ``-`` and every byte outside ``[A-Za-z0-9:_.]`` as
    ``\\xNN``)."""
    out = []
    for c in interface:
        plain = c.isascii() and (c.isalnum() or c in ":_.")
        out.append(c if plain else "".join(f"\\x{b:02x}" for b in c.encode()))
    return f"sys-subsystem-net-devices-{''.join(out)}.device"


def _command_line(words: Sequence[str]) -> str:
    return " ".join(_quote(w) for w in words)


def link_commands(cfg: RobotConfig, txqueuelen: int, ip: str = "/usr/sbin/ip") -> list[list[str]]:
    """The ``ip link`` commands that bring ``[bus] channel`` up before the controller (none for slcan)."""
    if cfg.bus.interface not in NETDEV_INTERFACES:
        return []
    ch = cfg.bus.channel
    up = [ip, "link", "set", ch, "up"]
    if not ch.startswith("vcan"):  # a virtual CAN interface has no bit timing
        up += ["type", "can", "bitrate", str(cfg.bus.bitrate)]
    return [[ip, "link", "set", ch, "down"], up, [ip, "link", "set", ch, "txqueuelen", str(txqueuelen)]]


def unit_text(cfg: RobotConfig, opts: ServiceOptions) -> str:
    """The systemd unit for ``wmr-rt run --config opts.config_path``, from ``cfg`` (that file, loaded)."""
    if opts.restart not in RESTART_POLICIES:
        raise ValueError(f"restart must be one of {RESTART_POLICIES}, got {opts.restart!r}")
    check_unit_fields(cfg, opts)
    bus = cfg.bus
    netdev = bus.interface in NETDEV_INTERFACES
    device = device_unit(bus.channel)
    unit = [
        f"# Written by `wmr-rt service install` (wmr-rt {__version__}) from {opts.config_path}:",
        "# its [bus] and [loop] are in here, so install again after changing them.",
        "[Unit]",
        f"Description=wmr-rt trajectory-tracking controller ({_text(opts.config_path)})",
    ]
    if netdev:
        unit += [f"Requires={device}", f"After={device}"]
    if opts.restart == "on-failure":
        unit += [f"StartLimitIntervalSec={START_LIMIT[0]}", f"StartLimitBurst={START_LIMIT[1]}"]
    service = ["", "[Service]", "Type=exec"]
    if opts.user is not None:
        service.append(f"User={opts.user}")
        if bus.interface == "slcan":
            service.append("SupplementaryGroups=dialout")
    if netdev:
        service.append(f"# {bus.channel} at {bus.bitrate} bit/s, brought up as root whatever User= is (+)")
        service += [f"ExecStartPre=+{_command_line(c)}" for c in link_commands(cfg, opts.txqueuelen, opts.ip)]
    else:
        service.append(f"# {bus.interface} adapter {bus.channel}: opened by wmr-rt itself")
    service += [
        f"ExecStart={_command_line([*opts.command, 'run', '--config', opts.config_path])}",
        f"# Flight logs in /var/lib/{opts.name}/logs ([log] disk_budget_mb bounds them)",
        f"StateDirectory={opts.name}",
        f"WorkingDirectory=/var/lib/{opts.name}",
        "Environment=PYTHONUNBUFFERED=1",
        "StandardOutput=journal",
        "StandardError=journal",
        f"SyslogIdentifier={opts.name}",
        f"# Real time ([loop] realtime = {str(cfg.loop.realtime).lower()}): SCHED_FIFO {cfg.loop.priority}, I/O threads"
        f" {io_priority(cfg.loop.priority)}; mlockall",
        f"LimitRTPRIO={io_priority(cfg.loop.priority)}",
        "LimitMEMLOCK=infinity",
    ]
    if cfg.loop.cpu >= 0:
        service.append(f"CPUAffinity={cfg.loop.cpu}")
    service += [
        "# A start is a full bring-up; 2 refused, 3 safe stop, 4 bring-up refused: never restarted",
        f"Restart={opts.restart}",
    ]
    if opts.restart == "on-failure":
        service.append("RestartSec=5")
    service += [
        f"RestartPreventExitStatus={' '.join(map(str, NO_RESTART))}",
        f"SuccessExitStatus={' '.join(map(str, STOPPED))}",
        "# SIGTERM to the controller alone: zero torque, IDLE, the flight log finished; then the rest",
        "KillMode=mixed",
        "TimeoutStopSec=30",
    ]
    install = ["", "[Install]", "WantedBy=multi-user.target"]
    return "\n".join(unit + service + install) + "\n"


# --- the command ------------------------------------------------------------------------------------------------


def register(subparsers: Any) -> None:
    """Add ``service`` and its subcommand ``install``."""
    p: argparse.ArgumentParser = subparsers.add_parser(
        "service", help="the systemd unit that runs the controller at boot", description=__doc__
    )
    p.formatter_class = argparse.RawDescriptionHelpFormatter
    sub = p.add_subparsers(dest="service_command", metavar="SUBCOMMAND", required=True)
    ins = sub.add_parser("install", help="write NAME.service for a robot configuration (--dry-run: print it)")
    ins.add_argument("--config", required=True, help="the robot's TOML configuration (its absolute path goes in)")
    ins.add_argument("--user", default=None, help="run as this user (default: root)")
    ins.add_argument("--dest", default=DEFAULT_DEST, help=f"the folder the unit goes in (default {DEFAULT_DEST})")
    ins.add_argument("--name", default="wmr-rt", help="the unit's name: NAME.service, /var/lib/NAME (wmr-rt)")
    ins.add_argument(
        "--txqueuelen",
        type=int_range_arg(1, 100_000, "txqueuelen"),
        default=DEFAULT_TXQUEUELEN,
        help=f"the CAN interface's transmit queue in frames (default {DEFAULT_TXQUEUELEN})",
    )
    ins.add_argument(
        "--restart",
        choices=RESTART_POLICIES,
        default="no",
        help="Restart= (default no; on-failure: after an exception or a crash only, 3 starts in 5 min at most)",
    )
    ins.add_argument("--dry-run", action="store_true", help="print the unit and where it would go; write nothing")
    ins.set_defaults(func=cmd_install)


def _command() -> tuple[str, ...]:
    """This installation's wmr-rt, absolute: the console script beside the interpreter, else ``python -m``."""
    script = Path(sys.executable).with_name("wmr-rt")
    if script.is_file() and os.access(script, os.X_OK):
        return (str(script),)
    return (sys.executable, "-m", "wmr_rt.cli")


def _ip() -> str:
    found = shutil.which("ip") or shutil.which("ip", path="/usr/sbin:/sbin:/usr/bin:/bin")
    return os.path.abspath(found) if found else "/usr/sbin/ip"


def cmd_install(args: argparse.Namespace) -> int:
    """Check everything, then write (or print) the unit. Bad input: one line, exit 2."""
    name = args.name[: -len(SUFFIX)] if args.name.endswith(SUFFIX) else args.name  # NAME.service is NAME
    bad = unit_name_problem(name)
    if bad:
        raise ConfigError(f"--name {shown(args.name)}: {bad}")
    if args.user is not None and user_problem(args.user):
        raise ConfigError(f"--user {shown(args.user)}: {user_problem(args.user)}")
    bad = unit_path_problem(os.path.abspath(args.config))
    if bad:
        raise ConfigError(f"--config {shown(args.config)}: {bad} (it goes into the unit)")
    config_path = os.path.abspath(args.config)
    cfg = load_robot_config(config_path)
    check_on_this_machine(cfg)  # the unit is installed where it runs: its CPUAffinity is a CPU this one has
    if cfg.bus.interface == "virtual":
        raise ConfigError(
            f'{config_path}: [bus] interface "virtual": a service drives a robot; use socketcan, raw or slcan'
        )
    if args.user is not None:
        try:
            pwd.getpwnam(args.user)
        except KeyError:
            raise ConfigError(f"--user {shown(args.user)}: no such user on this machine") from None
    dest = Path(args.dest)
    if not dest.is_dir():
        raise OutputError(f"--dest {dest}: {'not a folder' if dest.exists() else 'no such folder'}")
    opts = ServiceOptions(
        config_path=config_path,
        command=_command(),
        name=name,
        user=args.user,
        txqueuelen=args.txqueuelen,
        restart=args.restart,
        ip=_ip(),
    )
    try:
        text = unit_text(cfg, opts)
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    path = dest / f"{name}{SUFFIX}"
    if args.dry_run:
        print(f"# {path} (dry run: nothing written)")
        print(text, end="")
        return 0
    check_writable(path, "unit file")
    try:
        path.write_text(text)
    except OSError as exc:
        raise OutputError(f"unit file {path}: cannot be written ({exc.strerror or exc})") from None
    print(f"wrote {path}")
    print(f"next: systemctl daemon-reload && systemctl enable --now {name}{SUFFIX}; journalctl -u {name} -f")
    return 0
