"""``wmr-rt demo``: the controller drives the emulated robot over the built-in virtual CAN bus.

Two emulated ODrive axes and the plant sit on a python-can ``virtual`` bus; the robot side runs exactly what it
runs on a real robot (bring-up, the fixed-rate ControlLoop over CAN Simple frames, shutdown). Lockstep by
default (simulated time, deterministic, the 160 s figure-eight in seconds); ``--realtime`` paces it by the wall
clock with the emulator on its own thread.

The real-time demo runs on a desktop, beside whatever else the desktop does, with the emulator as a thread of the
same process: it uses a demo profile whose limits are stated in time and wide enough for a busy desktop's stalls
(:data:`DEMO_STALE`, :data:`DEMO_WATCHDOG`, :data:`DEMO_OVERRUN`), printed with the report. A robot's own
defaults (``[drive] stale_periods`` 5 ms, the drives' own watchdog) stay strict.
"""

from __future__ import annotations

import argparse
import sys
from typing import Any

from hil import metrics
from hil.cli.args import add_no_progress
from hil.faults import KINDS, check_fault_nodes, parse_fault
from hil.hil_run import HilResult, run_lockstep, run_realtime
from hil.profiles import add_profile_argument, get_profile
from hil.progress import ProgressBar
from hil.scenario import load_scenario, with_profile
from hil.simulator import check_record_size
from wmr_rt.cli.args import LIVE_HELP, duration_arg, live_arg, log_choice
from wmr_rt.cli.outputs import check_writable
from wmr_rt.config.loader import ConfigError
from wmr_rt.drive.bringup import Timeouts
from wmr_rt.drive.odrive_can import Version
from wmr_rt.session import ExitCode, SessionError

#: The real-time demo's profile [s]: missing feedback stops it after DEMO_STALE, consecutive overruns after
#: DEMO_OVERRUN; the emulated drives' watchdog; bring-up's waits for heartbeats and closed loop.
DEFAULT_LOG = "out/demo.mcap"  # the default --log: its folder is made
DEMO_STALE = 0.25
DEMO_OVERRUN = 0.25
DEMO_WATCHDOG = 0.5
DEMO_WAITS = 2.0
DEMO_REALTIME_DURATION = 20.0  # [s] of wall-clock time, when --realtime has no --duration


def register(subparsers: Any) -> None:
    """Add the ``demo`` subcommand."""
    p: argparse.ArgumentParser = subparsers.add_parser("demo", help="track the figure-eight over a virtual CAN bus")
    p.add_argument("scenario", nargs="?", default="paper-multi", help="a shipped scenario or a file (paper-multi)")
    p.add_argument(
        "--duration",
        type=duration_arg,
        default=None,
        help="robot time [s] in lockstep, wall-clock time with --realtime (> 0, finite; default: the scenario's, "
        f"{DEMO_REALTIME_DURATION:g} s with --realtime)",
    )
    p.add_argument(
        "--protocol",
        choices=("0.5", "0.6"),
        default=None,
        help="CAN Simple version (default: the hardware profile's firmware; 0.6 on the ideal one)",
    )
    add_profile_argument(p)
    add_no_progress(p, "the progress line (drawn on a terminal)")
    p.add_argument("--realtime", action="store_true", help="pace by the wall clock instead of lockstep")
    p.add_argument(
        "--log", default=DEFAULT_LOG, help="the MCAP flight log (default out/demo.mcap; 'none' or '' for none)"
    )
    p.add_argument("--live", type=live_arg, default="", metavar="[HOST:]PORT", help=LIVE_HELP)
    p.add_argument(
        "--fault",
        action="append",
        default=[],
        metavar="KIND[:key=value,...]",
        help="inject a fault (repeatable; added to the scenario's [[faults]]), e.g. silent:node=1,start=5 or "
        "loss:rate=0.05; kinds: " + ", ".join(KINDS),
    )
    p.set_defaults(func=run)


def _say(line: str) -> None:
    """The session's lines as they happen (bring-up, a safe stop, shutdown)."""
    if line.startswith(("bring-up: ", "shutdown: ", "safe stop", "warning: ", "flight log failed", "live view: ")):
        print(line, flush=True)


def print_report(res: HilResult, mode: str, live: bool = True) -> None:
    """Frames, metrics, counters (bring-up and shutdown were printed as they happened, unless not ``live``)."""
    for line in [] if live else res.bringup_log:
        print(f"bring-up: {line}")
    print(
        f"{mode}: {res.result}; frames to the drives {res.frames_to_drives}, from the drives {res.frames_from_drives}"
    )
    if res.loop_summary is not None:
        print(res.loop_summary.format())
    if res.emulator_gap == res.emulator_gap:  # real time: the emulator thread's worst stall, beside the loop's
        print(f"emulator thread: longest gap between its ticks {res.emulator_gap * 1e3:.1f} ms")
    if len(res.sim.data) > 1:
        print(metrics.format_table([metrics.compute(res.sim)]))
    if res.injector is not None:
        for t, what in res.injector.events:
            print(f"t = {t:8.3f} s  {what}")
        counts = res.injector.counts()
        if counts:
            print("fault injector: " + ", ".join(f"{k} {v}" for k, v in counts.items()))
    if res.stop_reason and not live:
        print(f"t = {res.stop_time:8.3f} s  safe stop: {res.stop_reason}")
    if res.counters:
        print("loop counters: " + ", ".join(f"{k} {v:.0f}" for k, v in res.counters.items() if v))
    for line in [] if live else res.shutdown_log:
        print(f"shutdown: {line}")
    for line in res.axis_states:
        print(f"emulated axis {line}")


def run(args: argparse.Namespace) -> int:
    """Run the demo and print its summary."""
    sc = with_profile(load_scenario(args.scenario), args.profile)
    faults = (*sc.faults, *(parse_fault(text) for text in args.fault))
    check_fault_nodes(faults, (sc.wheels.right.node_id, sc.wheels.left.node_id), f"scenario {sc.name}, --fault:")
    version = Version(args.protocol) if args.protocol is not None else get_profile(sc.profile).firmware
    log = log_choice(args.log, None)  # as wmr-rt run: 'none' or '' is no log
    if log is not None:
        check_writable(log, "flight log", create_folder=args.log == DEFAULT_LOG)
    duration = args.duration
    if args.realtime and duration is None:
        duration = DEMO_REALTIME_DURATION
    check_record_size(sc, duration)
    try:
        if args.realtime:
            h = sc.controller.period
            print(
                f"demo profile (real time on a desktop): stale feedback after {DEMO_STALE * 1e3:.0f} ms, overrun "
                f"limit {DEMO_OVERRUN * 1e3:.0f} ms, drive watchdog {DEMO_WATCHDOG * 1e3:.0f} ms",
                flush=True,
            )
            res = run_realtime(
                sc,
                duration=duration,
                version=version,
                faults=faults,
                log_path=log,
                stale_periods=max(1, round(DEMO_STALE / h)),
                watchdog_timeout=DEMO_WATCHDOG,
                max_consecutive_overruns=max(1, round(DEMO_OVERRUN / h)),
                timeouts=Timeouts(heartbeat=DEMO_WAITS, closed_loop=DEMO_WAITS),
                log=_say,
                live=args.live,
            )
            mode = "real time over the virtual bus"
        else:
            T = sc.sim.duration if duration is None else duration
            bar = ProgressBar("lockstep") if not args.no_progress else None

            def progress(t: float, emu: object, loop: object) -> None:
                if bar is not None and int(t * 1000.0) % 1000 == 0:  # once a second of robot time
                    bar(min(1.0, t / T))

            # No hook at all when nothing is drawn (not a terminal, or --no-progress): the run's every tick is spared
            # the calls.
            draws = bar is not None and bar.enabled

            def say(line: str) -> None:
                if bar is not None:
                    bar.close()  # end the progress line before a line of the session's
                _say(line)

            try:
                res = run_lockstep(
                    sc,
                    duration=duration,
                    version=version,
                    log_path=log,
                    faults=faults,
                    log=say,
                    on_tick=progress if draws else None,
                    live=args.live,
                )
            finally:
                if bar is not None:
                    bar.close()
            mode = "lockstep over the in-process bus"
    except SessionError as exc:
        print(f"wmr-rt: {exc}", file=sys.stderr)
        return ExitCode.REFUSED
    except (ArithmeticError, ValueError) as exc:  # the scenario's values overflow the plant or the controller
        if isinstance(exc, ValueError) and str(exc) != "math domain error":  # (cos of an infinite heading)
            raise
        raise ConfigError(
            f"{sc.source}: the run blew up numerically ({exc}): the scenario's values (gains, plant, trajectory, "
            "robot) are outside what the closed loop can integrate"
        ) from None
    print_report(res, mode)
    if log:
        print(f"flight log: {log} (inspect with: wmr-rt log info {log})")
    if res.result != "completed":
        print(f"wmr-rt: demo ended early: {res.result}", file=sys.stderr)
    # The robot session's own exit status: 0 completed, 3 safe stop, 128 + N a signal (wmr_rt.session.ExitCode).
    return res.report.exit_code if res.report is not None else 1
