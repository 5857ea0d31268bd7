"""``wmr-rt run --config ROBOT.toml`` (registered as a ``wmr_rt.commands`` entry point)."""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import sys
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

from wmr_rt.cli.args import LIVE_HELP, live_arg, log_choice, nonnegative_seconds_arg
from wmr_rt.cli.outputs import OutputError, check_writable
from wmr_rt.config.robot import LogConfig, check_on_this_machine, load_robot_config
from wmr_rt.drive.bringup import BringupError
from wmr_rt.flightlog.retention import prune
from wmr_rt.session import ExitCode, RunReport, SessionError, run_robot


def register(subparsers: Any) -> None:
    """Add the ``run`` subcommand."""
    p: argparse.ArgumentParser = subparsers.add_parser(
        "run", help="drive the robot over its configured CAN bus", description=__doc__
    )
    p.add_argument("--config", required=True, help="the robot's TOML configuration")
    p.add_argument(
        "--duration",
        type=nonnegative_seconds_arg,
        default=None,
        help="override [loop] duration: seconds of the wall clock (0: until stopped)",
    )
    p.add_argument("--channel", default=None, help="override [bus] channel")
    p.add_argument("--rt", action="store_true", help="override [loop] realtime = true")
    p.add_argument("--json", action="store_true", help="print the summary as one JSON line")
    p.add_argument(
        "--log",
        default=None,
        help=(
            "the MCAP flight log, in a folder that exists (default logs/wmr-rt-YYYYMMDD-HHMMSS.mcap, a -N suffix when"
            " taken; 'none' or '' for no log)"
        ),
    )
    p.add_argument("--live", type=live_arg, default="", metavar="[HOST:]PORT", help=LIVE_HELP)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Load, run, print the summary. Exit status: 0 completed, 3 safe stop (or a live-reference packet refused
    beyond its limits), 2 bad input or a refused start (a flight log that cannot be written, a bus that cannot be
    opened), 4 bring-up refused a drive, 5 the output was lost (stdout or stderr a closed pipe or a full disk: the
    robot stopped under control, one line on stderr), 128 + N stopped by signal N (129 SIGHUP, 130 Ctrl-C,
    131 SIGQUIT, 143 SIGTERM, ...: every signal that would end the process), 1 an exception
    (:class:`wmr_rt.session.ExitCode`)."""
    cfg = load_robot_config(args.config)
    if args.duration is not None:
        cfg = replace(cfg, loop=replace(cfg.loop, duration=args.duration))
    if args.channel is not None:
        cfg = replace(cfg, bus=replace(cfg.bus, channel=args.channel))
    if args.rt:
        cfg = replace(cfg, loop=replace(cfg.loop, realtime=True))
    check_on_this_machine(cfg)
    log_path = log_choice(args.log, "")
    reserved: Path | None = None
    if log_path is not None and log_path != "":
        check_writable(log_path, "flight log")  # a folder that does not exist is refused, never made
    if log_path is not None and cfg.log.disk_budget_mb > 0.0:
        _keep_logs_within_budget(str(Path(log_path or "logs/x").parent), cfg.log)  # before the new log exists
    if log_path == "":
        reserved = new_log_name(Path("logs"))  # the default: logs/ is made, the name reserved
        log_path = str(reserved)
    try:
        rep = run_robot(cfg, log_path=log_path, live=args.live)
    except BringupError as exc:
        print(f"wmr-rt: bring-up failed: {exc}", file=sys.stderr)
        return ExitCode.BRINGUP
    except SessionError as exc:
        print(f"wmr-rt: {exc}", file=sys.stderr)
        return ExitCode.REFUSED
    finally:
        if reserved is not None:
            with contextlib.suppress(OSError):
                if reserved.stat().st_size == 0:  # reserved, never written (refused before the writer started)
                    reserved.unlink()
    try:
        _print_summary(args, rep, log_path)
        sys.stdout.flush()  # here, where a closed pipe or a full disk can still be reported
    except OSError as exc:
        # The drives are at rest already (zero torque, IDLE, the log finished): the lost output is the exit status.
        with contextlib.suppress(OSError):
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())  # the exit's own flush would fail too
        _stderr_line(f"wmr-rt: cannot write the output: {_why(exc)}; the run ended: {rep.result}")
        return ExitCode.OUTPUT if rep.exit_code == ExitCode.COMPLETED else rep.exit_code
    if rep.exit_code == ExitCode.OUTPUT:
        _stderr_line(f"wmr-rt: {rep.result}")
    return rep.exit_code


def _why(exc: OSError) -> str:
    return f"[Errno {exc.errno}] {exc.strerror}" if exc.strerror else str(exc)


def _stderr_line(line: str) -> None:
    """One line on stderr, if it can be written at all (it may be what was lost)."""
    with contextlib.suppress(OSError, ValueError):
        print(line, file=sys.stderr, flush=True)


def _print_summary(args: argparse.Namespace, rep: RunReport, log_path: str | None) -> None:
    summary = {
        "result": rep.result,
        "status": rep.status,
        "duration": rep.final_time,
        "odometry": rep.odometry,
        "tracking_error_odometry": rep.tracking_error,
        "ticks": rep.loop.ticks if rep.loop else 0,
        "missed": rep.loop.missed if rep.loop else 0,
        "log": log_path,
    }
    if args.json:
        print(json.dumps(summary))
    else:
        print(f"run: {rep.result} after {rep.final_time:.2f} s")
        if rep.loop is not None:
            print(rep.loop.format())
        x, y, phi = rep.odometry
        print(f"pose of Pa (odometry): x {x:.4f} m, y {y:.4f} m, phi {phi:.4f} rad")
        print(f"tracking error (reference - odometry) at the end: {rep.tracking_error:.4e} m")
        if rep.recorder_failure:
            print(f"flight log: {rep.recorder_failure}")


def new_log_name(folder: Path, now: float | None = None) -> Path:
    """A new default flight log in ``folder`` (made if missing, its parent not): ``wmr-rt-YYYYMMDD-HHMMSS.mcap``,
    or ``...-HHMMSS-N.mcap`` (N = 1, 2, ...) when that name is taken, reserved by creating it with ``O_EXCL``: two
    runs started in the same second in one folder never write the same file."""
    try:
        folder.mkdir(exist_ok=True)
    except OSError as exc:
        raise OutputError(f"flight log folder {folder}: cannot be created ({exc.strerror or exc})") from None
    stamp = time.strftime("wmr-rt-%Y%m%d-%H%M%S", time.localtime(now))
    for n in range(10_000):
        path = folder / (f"{stamp}.mcap" if n == 0 else f"{stamp}-{n}.mcap")
        try:
            fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
        except FileExistsError:
            continue
        except OSError as exc:
            raise OutputError(f"flight log {path}: cannot be written ({exc.strerror or exc})") from None
        os.close(fd)
        return path
    raise OutputError(f"flight log folder {folder}: 10000 logs named {stamp}*.mcap already")


def _keep_logs_within_budget(log_folder: str, log: LogConfig) -> None:
    """``[log] disk_budget_mb``: delete the oldest default-named logs in the new log's folder until the rest fit,
    before the new one is opened; say so on stderr (the journal, under the service)."""
    folder = Path(log_folder)
    rep = prune(folder, log.disk_budget_bytes, keep_newest=1)
    if rep.removed:
        names = ", ".join(rep.removed) if len(rep.removed) <= 5 else f"{rep.removed[0]} ... {rep.removed[-1]}"
        print(
            f"wmr-rt: flight logs: removed the {len(rep.removed)} oldest in {folder}/ ({rep.freed / 1e6:.1f} MB) to"
            f" keep them within [log] disk_budget_mb = {log.disk_budget_mb:g}: {names}",
            file=sys.stderr,
        )
    for name, why in rep.failed:
        print(f"wmr-rt: warning: flight log {folder / name} over the budget, not removed: {why}", file=sys.stderr)
