"""The fault campaign's command line: every injected fault, in lockstep and in real time, and what the controller
did about it (the engine: :mod:`hil.campaign.faults`, whose lockstep runs go to the campaign engine's executors,
:mod:`hil.campaign.engine`, as a comparison campaign's runs do).

    python -m tools.fault_campaign [--mode lockstep|realtime|both] [--quick] [--out out/faults]
                                   [--workers N | --dask tcp://host:8786]

For each case the table gives: whether the fault was detected and how long that took (from the injection), the
time to zero torque at the drives after the detection (in control periods; "sent" when no drive is left to
apply it), the peak tracking error |h~| of the true robot from the injection on, the controller's final state,
and whether the run's MCAP flight log is complete and readable. Goals: every fault detected; zero torque within
3 periods of detecting stale feedback; no crash, no traceback, no lost or unreadable log. Exit status 0 when every
run met its goals, 1 otherwise (or when the executor failed), 2 for an output folder that cannot be written.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Sequence
from pathlib import Path

from hil.campaign.engine import EngineError, make_executor
from hil.campaign.faults import format_table, legend, run_campaign
from hil.cli.args import add_executor
from wmr_rt.cli.outputs import OutputError, check_writable_dir


def main(argv: Sequence[str] | None = None) -> int:
    """Command line (an output folder that cannot be written: one line, exit status 2, before any run)."""
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--mode", choices=("lockstep", "realtime", "both"), default="both")
    ap.add_argument("--quick", action="store_true", help="the payload step at 8 s instead of 30 s")
    ap.add_argument("--out", type=Path, default=Path("out/faults"), help="folder of the flight logs")
    add_executor(
        ap,
        workers="processes for the lockstep runs (default: one per CPU; 1: serially); real time runs alone",
        dask="the lockstep runs on a Dask cluster (tcp://host:8786)",
    )
    args = ap.parse_args(argv)
    try:
        check_writable_dir(args.out, "--out folder")
    except OutputError as exc:
        print(f"fault_campaign: error: {exc}", file=sys.stderr)
        return 2
    modes = ("lockstep", "realtime") if args.mode == "both" else (args.mode,)
    t0 = time.monotonic()
    executor = make_executor(args.workers, args.dask)
    try:
        rows = run_campaign(
            modes, args.quick, args.out, lambda s: print(f"  ran {s}", file=sys.stderr, flush=True), executor
        )
    except EngineError as exc:
        print(f"fault_campaign: error: {exc}", file=sys.stderr)
        return 1
    print(format_table(rows))
    print(legend(rows, args.quick, time.monotonic() - t0, args.out))
    return 0 if all(r.goals_met(c) for c, r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
