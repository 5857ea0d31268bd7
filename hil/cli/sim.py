"""``wmr-rt sim SCENARIO...``: the offline closed-loop simulator (registered as a ``wmr_rt.commands`` plugin)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from hil import metrics
from hil.cli.args import add_no_progress, cpus
from hil.profiles import add_profile_argument, get_profile
from hil.progress import ProgressBar
from hil.scenario import Scenario, list_scenarios, load_scenario, with_profile
from hil.simulator import SimResult, SimulationError, check_record_size, simulate
from wmr_rt.cli.args import duration_arg, int_range_arg, nonnegative_seconds_arg
from wmr_rt.cli.outputs import OutputError, check_writable, check_writable_dir
from wmr_rt.config.loader import ConfigError
from wmr_rt.flightlog.producer import step_record
from wmr_rt.loop.rt_setup import RtRequest


def register(subparsers: Any) -> None:
    """Add the ``sim`` subcommand."""
    p: argparse.ArgumentParser = subparsers.add_parser(
        "sim",
        help="run scenarios in the offline closed-loop simulator",
        description="Run the controller at its fixed rate against the plant. Shipped scenarios: "
        + ", ".join(list_scenarios()),
    )
    p.add_argument("scenarios", nargs="+", metavar="SCENARIO", help="a shipped scenario name or a TOML file")
    p.add_argument(
        "--duration", type=duration_arg, default=None, help="override the scenario's duration [s] (> 0, finite)"
    )
    p.add_argument(
        "--csv",
        type=Path,
        default=None,
        metavar="FILE",
        help="one row per control step; with several scenarios, FILE gets each scenario's name before its suffix",
    )
    p.add_argument("--plots", type=Path, default=None, metavar="DIR", help="write the paper's Figs. 3-14 as PNGs")
    add_no_progress(p)
    add_profile_argument(p)
    p.add_argument(
        "--log",
        type=Path,
        default=None,
        metavar="FILE",
        help="also write an MCAP flight log (one per scenario, named like --csv); costs ~20x the run time",
    )
    rt = p.add_argument_group("real time", "pace the closed loop by the fixed-rate scheduler on the wall clock")
    rt.add_argument("--realtime", action="store_true", help="run in wall-clock time and print the loop summary")
    rt.add_argument("--rt", action="store_true", help="with --realtime: SCHED_FIFO, mlockall, frozen gc")
    rt.add_argument(
        "--priority",
        type=int_range_arg(1, 99, "SCHED_FIFO priority"),
        default=80,
        help="SCHED_FIFO priority with --rt, 1..99 (default 80)",
    )
    rt.add_argument(
        "--cpu", type=int_range_arg(0, cpus() - 1, "CPU"), default=None, help="pin the loop to this CPU with --rt"
    )
    rt.add_argument(
        "--spin",
        type=nonnegative_seconds_arg,
        default=0.0,
        help="busy-wait the last SPIN seconds before each deadline (default 0)",
    )
    p.set_defaults(func=run)


def csv_path(base: Path, name: str, several: bool) -> Path:
    """The CSV file of one scenario."""
    return base.with_name(f"{base.stem}.{name}{base.suffix or '.csv'}") if several else base


def write_csv(res: SimResult, path: Path) -> None:
    """Write the per-step record with a header row; a write that fails (a full disk) is an :class:`OutputError`."""
    try:
        step_record.write_csv(path, res.data)
    except OSError as exc:
        raise OutputError(f"CSV file {path}: cannot be written ({exc.strerror or exc})") from None


def _run_realtime(sc: Scenario, args: argparse.Namespace, log: Path | None) -> SimResult:
    """The scenario in real time through the robot's own session (bring-up, the loop, shutdown over CAN Simple
    frames on the built-in virtual bus, the emulator on its own thread), with the demo's desktop profile."""
    from hil.cli.demo import DEMO_OVERRUN, DEMO_STALE, DEMO_WAITS, DEMO_WATCHDOG
    from hil.hil_run import run_realtime
    from wmr_rt.drive.bringup import Timeouts

    h = sc.controller.period
    res = run_realtime(
        sc,
        duration=sc.sim.duration if args.duration is None else args.duration,
        version=get_profile(sc.profile).firmware,  # the profile's firmware (0.6 on the ideal one)
        log_path=log,
        stale_periods=max(1, round(DEMO_STALE / h)),
        watchdog_timeout=DEMO_WATCHDOG,
        max_consecutive_overruns=max(1, round(DEMO_OVERRUN / h)),
        timeouts=Timeouts(heartbeat=DEMO_WAITS, closed_loop=DEMO_WAITS),
        rt=RtRequest(realtime=args.rt, priority=args.priority, cpu=args.cpu),
        spin=args.spin,
    )
    rep = res.report
    assert rep is not None
    for w in rep.rt_warnings:
        print(f"wmr-rt: warning: {w}", file=sys.stderr)
    print(f"{sc.name}: real time, {res.result}; applied: {', '.join(rep.rt_applied) or 'nothing'}")
    if res.stop_reason:
        print(f"safe stop at t = {res.stop_time:.3f} s: {res.stop_reason}")
    if res.loop_summary is not None:
        print(res.loop_summary.format())
    print(f"emulator thread: longest gap between its ticks {res.emulator_gap * 1e3:.1f} ms")
    return res.sim


def run(args: argparse.Namespace) -> int:
    """Run every scenario, print the metrics table, write the requested outputs. Every input and every output path
    is checked before the first scenario runs; errors are one line (``wmr-rt: error: ...``, exit 2)."""
    # validate all before running any
    scenarios = [with_profile(load_scenario(s), args.profile) for s in args.scenarios]
    several = len(scenarios) > 1
    for sc in scenarios:
        check_record_size(sc, args.duration)
    csvs = [csv_path(args.csv, sc.name, several) if args.csv is not None else None for sc in scenarios]
    logs = [csv_path(args.log, sc.name, several) if args.log is not None else None for sc in scenarios]
    for path in csvs:
        if path is not None:
            check_writable(path, "CSV file")
    for path in logs:
        if path is not None:
            check_writable(path, "flight log")
    if args.plots is not None:
        check_writable_dir(args.plots, "--plots folder")
    results: list[SimResult] = []
    for sc, csv, log in zip(scenarios, csvs, logs, strict=True):
        bar = ProgressBar(f"{sc.name:>14}") if not args.no_progress else None
        try:
            if args.realtime:
                res = _run_realtime(sc, args, log)
            else:
                res = simulate(sc, duration=args.duration, progress=bar, log_path=log)
        except SimulationError as exc:
            raise ConfigError(str(exc)) from None
        except RuntimeError as exc:  # the flight recorder could not write (a full disk: /dev/full)
            from wmr_rt.flightlog.recorder import RecorderError

            if not isinstance(exc, RecorderError):
                raise
            raise OutputError(str(exc)) from None
        finally:
            if bar is not None:
                bar.close()
        results.append(res)
        if csv is not None:
            write_csv(res, csv)
            print(f"wrote {csv}", file=sys.stderr)
    print(metrics.format_table([metrics.compute(r) for r in results]))
    if args.plots is not None:
        from hil.plots import write_figures

        try:
            paths = write_figures(results, args.plots)
        except OSError as exc:
            raise OutputError(f"--plots folder {args.plots}: cannot be written ({exc.strerror or exc})") from None
        print(f"wrote {len(paths)} figures to {args.plots}/", file=sys.stderr)
    return 0
