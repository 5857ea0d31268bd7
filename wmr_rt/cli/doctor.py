"""``wmr-rt doctor [--config ROBOT.toml] [--json]``: is this machine ready to drive the robot?

Each check prints ``pass``, ``warn`` or ``fail`` with what it found and, under a warning or a failure, the command
that fixes it. With a configuration: the CAN interface (present, up, bit rate, controller state and error
counters, transmit queue against the loop's frame rate, bus load), or for ``[drive] protocol = "ascii"`` the serial
port (a terminal, this user's access or the group to join, no other process holding it, the baud rate; ``--probe``
asks the board ``r vbus_voltage``), the loop's CPU (isolated, its governor);
always: permission for SCHED_FIFO and enough locked memory for ``mlockall`` (what :mod:`wmr_rt.loop.rt_setup` does at
start), ``/dev/cpu_dma_latency``, the CPU governors, the kernel's preemption model and its clock source.

Exit status: 1 when a check fails (the robot cannot run as configured), 0 otherwise (warnings allowed), 2 for bad
input (an unreadable configuration, a bad key: one line ``wmr-rt: error: ...``).

Every check is a function of files under a root (``/``; a fake tree in the tests) and of injected readers for
``ip`` and the resource limits (:class:`Env`), returning a :class:`Check`.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import json
from typing import Any

from wmr_rt.config.robot import RobotConfig, load_robot_config
from wmr_rt.doctor.can import can_checks
from wmr_rt.doctor.common import (
    CONFIG_CHECKS,
    FAIL,
    PASS,
    WARN,
    Check,
    ConfigCheck,
    Env,
    needs_config,
    not_checked,
)
from wmr_rt.doctor.machine import (
    check_clocksource,
    check_cpu_isolation,
    check_dma_latency,
    check_governor,
    check_memlock,
    check_preemption,
    check_rt_priority,
)
from wmr_rt.doctor.serial import SERIAL_FAMILIES, serial_checks

__all__ = [
    "CONFIG_CHECKS",
    "ENV",
    "FAIL",
    "PASS",
    "WARN",
    "Check",
    "Env",
    "format_text",
    "not_checked",
    "register",
    "run_checks",
]

#: the machine the command checks (tests replace it with a fake tree)
ENV = Env()

#: python-can's module for each interface the run opens (imported before the memory is measured)
_INTERFACE_MODULES = {
    "socketcan": "can.interfaces.socketcan",
    "slcan": "can.interfaces.slcan",
    "virtual": "can.interfaces.virtual",
}


def register(subparsers: Any) -> None:
    """Add the ``doctor`` subcommand."""
    p: argparse.ArgumentParser = subparsers.add_parser(
        "doctor",
        help="check this machine before a run (CAN interface, real-time limits, CPU, kernel)",
        description=__doc__.split("\n\n")[0] if __doc__ else None,
    )
    p.add_argument("--config", default=None, help="the robot's TOML configuration (without it: the machine only)")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of the lines")
    p.add_argument(
        "--probe",
        action="store_true",
        help='[drive] protocol = "ascii": ask the board on the serial port for its bus voltage (r vbus_voltage)',
    )
    p.set_defaults(func=run)


@needs_config("realtime")
def check_realtime_mode(cfg: RobotConfig) -> Check:
    """Whether the configuration asks for the real-time set-up at all."""
    lp = cfg.loop
    if lp.realtime:
        cpu = f", cpu {lp.cpu}" if lp.cpu >= 0 else ""
        return Check("realtime", PASS, f"[loop] realtime = true: SCHED_FIFO {lp.priority}{cpu}, mlockall")
    return Check(
        "realtime",
        WARN,
        "[loop] realtime = false: the loop runs at normal priority, unpinned and unlocked, unless started with --rt",
        (f"wmr-rt run --rt --config {cfg.source}   # or in {cfg.source}: [loop] realtime = true",),
    )


def run_checks(cfg: RobotConfig | None, env: Env, probe: bool = False) -> list[Check]:
    """Every check for ``cfg`` (None: the machine only), in the order they are printed; ``probe``: on a serial
    port (the ASCII family), ask the board too."""
    checks: list[Check] = []
    if cfg is not None:
        checks += serial_checks(cfg, env, probe) if cfg.drive.family in SERIAL_FAMILIES else can_checks(cfg, env)
        checks.append(check_realtime_mode(cfg))
    checks.append(
        check_rt_priority(cfg.loop if cfg else None, cfg.bus.interface if cfg else None, env.root, env.getrlimit)
    )
    checks.append(check_memlock(cfg, env.root, env.getrlimit))
    checks.append(check_dma_latency(env.root, env.access))
    if cfg is not None:
        checks.append(check_cpu_isolation(cfg.loop, cfg.source, env.root))
    checks.append(check_governor(cfg.loop.cpu if cfg else None, env.root))
    checks.append(check_preemption(env.root))
    checks.append(check_clocksource(env.root))
    return checks


def verdict(checks: list[Check]) -> str:
    """The worst level of ``checks``."""
    levels = {c.level for c in checks}
    return FAIL if FAIL in levels else WARN if WARN in levels else PASS


def skipped(cfg: RobotConfig | None, probe: bool) -> dict[str, list[ConfigCheck]]:
    """What this run of the doctor did not look at, per drive family (:func:`~wmr_rt.doctor.common.not_checked`):
    without a configuration every family's configuration checks, with one its family's checks that need an option
    not given (``--probe``)."""
    return not_checked(None if cfg is None else cfg.drive.family, ("--probe",) if probe else ())


def skipped_line(skip: dict[str, list[ConfigCheck]], with_config: bool) -> str:
    """The closing line on what was not checked ("" if nothing): the checks of every family once, the families with
    the same checks together."""
    if not skip:
        return ""
    if with_config:  # one family: its checks that need an option not given
        by_option: dict[str, list[str]] = {}
        for c in next(iter(skip.values())):
            by_option.setdefault(c.option, []).append(c.name)
        return "; ".join(f"not checked without {option}: {', '.join(names)}" for option, names in by_option.items())

    def named(c: ConfigCheck) -> str:
        return f"{c.name} (with {c.option})" if c.option else c.name

    every = [c for c in next(iter(skip.values())) if all(c in checks for checks in skip.values())]
    groups: dict[tuple[str, ...], list[str]] = {}
    for family, checks in skip.items():
        groups.setdefault(tuple(named(c) for c in checks if c not in every), []).append(family)
    parts = [
        "protocol " + " or ".join(f'"{f}"' for f in families) + ": " + ", ".join(names)
        for names, families in groups.items()
        if names
    ]
    if every:
        parts.append(f"every protocol: {', '.join(named(c) for c in every)}")
    return f"not checked without --config ROBOT.toml: {'; '.join(parts)}"


def format_text(checks: list[Check], with_config: bool, skip: dict[str, list[ConfigCheck]] | None = None) -> str:
    """One aligned line per check, ``fix:`` lines under warnings and failures, and a closing line; then what was not
    checked (``skip``, :func:`skipped`; default: every configuration check without a configuration, else nothing)."""
    width = max((len(c.name) for c in checks), default=0)
    lines: list[str] = []
    for c in checks:
        lines.append(f"{c.level}  {c.name.ljust(width)}  {c.detail}")
        lines.extend(f"      fix: {f}" for f in c.fix)
    n = {lvl: sum(c.level == lvl for c in checks) for lvl in (FAIL, WARN, PASS)}
    counts = f"{n[FAIL]} failed, {n[WARN]} warned, {n[PASS]} passed"
    worst = verdict(checks)
    if worst == FAIL:
        lines.append(f"{counts}: the robot cannot run as it is")
    else:
        lines.append(f"{counts}: the robot can run" + (" (see the warnings)" if worst == WARN else ""))
    line = skipped_line(not_checked(None) if skip is None and not with_config else skip or {}, with_config)
    if line:
        lines.append(line)
    return "\n".join(lines)


def _load_run_modules(cfg: RobotConfig | None) -> None:
    """Import what ``wmr-rt run`` imports, so that this process's size is a run's (the locked-memory need)."""
    importlib.import_module("wmr_rt.session")
    interface = cfg.bus.interface if cfg is not None else "socketcan"
    name = _INTERFACE_MODULES.get(interface)
    if name is not None:
        with contextlib.suppress(ImportError):
            importlib.import_module(name)


def run(args: argparse.Namespace) -> int:
    """Check, print, and exit 1 if a check failed."""
    cfg = load_robot_config(args.config) if args.config is not None else None
    _load_run_modules(cfg)
    probe = getattr(args, "probe", False)
    checks = run_checks(cfg, ENV, probe=probe)
    skip = skipped(cfg, probe)
    if args.json:
        doc = {
            "config": args.config,
            "result": verdict(checks),
            "checks": [{"name": c.name, "level": c.level, "detail": c.detail, "fix": list(c.fix)} for c in checks],
            # every check not looked at (each once), and per drive family ([drive] protocol)
            "not_checked": list(dict.fromkeys(c.name for checks in skip.values() for c in checks)),
            "not_checked_by_family": {family: [c.name for c in checks] for family, checks in skip.items()},
        }
        print(json.dumps(doc))
    else:
        print(format_text(checks, cfg is not None, skip))
    return 1 if verdict(checks) == FAIL else 0
