"""``wmr-rt run --config ROBOT.toml`` (registered as a ``wmr_rt.commands`` entry point)."""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

from wmr_rt.cli.args import LIVE_HELP, live_arg, log_choice, nonnegative_seconds_arg
from wmr_rt.config.robot import LogConfig, load_robot_config
from wmr_rt.drive.bringup import BringupError
from wmr_rt.flightlog.retention import prune
from wmr_rt.session import EXIT_BRINGUP, EXIT_REFUSED, SessionError, run_robot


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
        help="the MCAP flight log (default logs/wmr-rt-YYYYMMDD-HHMMSS.mcap; 'none' or '' for no log)",
    )
    p.add_argument("--live", type=live_arg, default="", metavar="[HOST:]PORT", help=LIVE_HELP)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Load, run, print the summary. Exit status: 0 completed, 3 safe stop, 2 bad input or a refused start (a
    flight log that cannot be written, a bus that cannot be opened), 4 bring-up refused a drive, 128 + N stopped by
    signal N (130 Ctrl-C, 143 SIGTERM), 1 an exception (:data:`wmr_rt.session.EXIT_CODES`)."""
    cfg = load_robot_config(args.config)
    if args.duration is not None:
        cfg = replace(cfg, loop=replace(cfg.loop, duration=args.duration))
    if args.channel is not None:
        cfg = replace(cfg, bus=replace(cfg.bus, channel=args.channel))
    if args.rt:
        cfg = replace(cfg, loop=replace(cfg.loop, realtime=True))
    log_path = log_choice(args.log, time.strftime("logs/wmr-rt-%Y%m%d-%H%M%S.mcap"))
    if log_path is not None and cfg.log.disk_budget_mb > 0.0:
        _keep_logs_within_budget(log_path, cfg.log)
    try:
        rep = run_robot(cfg, log_path=log_path, live=args.live)
    except BringupError as exc:
        print(f"wmr-rt: bring-up failed: {exc}", file=sys.stderr)
        return EXIT_BRINGUP
    except SessionError as exc:
        print(f"wmr-rt: {exc}", file=sys.stderr)
        return EXIT_REFUSED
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
    return rep.exit_code


def _keep_logs_within_budget(log_path: str, log: LogConfig) -> None:
    """``[log] disk_budget_mb``: delete the oldest default-named logs in the new log's folder until the rest fit,
    before the new one is opened; say so on stderr (the journal, under the service)."""
    folder = Path(log_path).parent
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
