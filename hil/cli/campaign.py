"""``wmr-rt campaign SPEC.toml``: a comparison campaign, scenarios x controllers x seeds (registered as a
``wmr_rt.commands`` plugin; ``python -m hil.cli.campaign SPEC.toml`` is the same command).

Runs go to a local process pool by default (``--workers N``, one per CPU; 1: serially in this process) or to a
Dask cluster (``--dask tcp://host:8786``). Each is a lockstep HIL run unless ``--runner offline``. The results table
(CSV, one row per run) and the summary (per scenario x controller: median and p90 of every metric) are the same
whatever ran them: every run is seeded from the campaign seed and its coordinates.

A spec's top-level ``overrides`` table is merged into every run's scenario tables, under the controller's and the
scenario's own overrides (which win): ``overrides = { controller = { odometry = { align = true } } }`` runs every
controller with time-aligned odometry (D91), and a controller with ``overrides.controller.odometry.align = false``
keeps one unaligned (hil/campaigns/*-comparison-aligned.toml; the spec's keys: hil/campaign/spec.py).
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from hil.campaign import report
from hil.campaign.engine import EngineError, Executor, make_executor
from hil.campaign.runner import execute
from hil.campaign.spec import RUNNERS, CampaignSpec, RunSpec, load_spec, plan
from hil.cli.args import add_executor, add_no_progress
from hil.profiles import add_profile_argument
from hil.progress import ProgressBar
from wmr_rt.cli.args import OneLineParser, duration_arg
from wmr_rt.cli.outputs import OutputError, check_writable, check_writable_dir
from wmr_rt.config.loader import ConfigError


def run_campaign(
    runs: Sequence[RunSpec], executor: Executor, on_done: Callable[[int, Any], None] | None = None
) -> list[dict[str, Any]]:
    """Every run on ``executor``; the rows in the runs' order."""
    return executor.map(execute, runs, on_done)


def register(subparsers: Any) -> None:
    """Add the ``campaign`` subcommand."""
    p: argparse.ArgumentParser = subparsers.add_parser(
        "campaign",
        help="run a comparison campaign: scenarios x controllers x seeds",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_arguments(p)
    p.set_defaults(func=run)


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The command's options (also :func:`main`'s)."""
    p.add_argument("spec", metavar="SPEC", type=Path, help="the campaign spec (TOML; examples in hil/campaigns/)")
    add_executor(p)
    p.add_argument("--runner", choices=RUNNERS, default=None, help="lockstep HIL (default) or the offline simulator")
    p.add_argument("--duration", type=duration_arg, default=None, help="robot time of every run [s] (for a quick look)")
    p.add_argument(
        "--csv", type=Path, default=None, metavar="FILE", help="the results table (default: out/campaigns/NAME.csv)"
    )
    p.add_argument("--plots", type=Path, default=None, metavar="DIR", help="distributions per controller as PNGs")
    add_profile_argument(p)
    p.add_argument("--dry-run", action="store_true", help="list the runs and exit")
    add_no_progress(p)


def _plan_table(spec: CampaignSpec, runs: Sequence[RunSpec]) -> str:
    lines = [f"{spec.name}: {len(runs)} runs ({runs[0].runner if runs else '-'})"]
    for r in runs:
        drawn = ", ".join(f"{k}={v:.4g}" for k, v in r.draws.items() if not math.isnan(v))
        faults = ", ".join(f.label() for f in r.faults)
        lines.append(
            f"{r.index:5d}  {r.scenario} x {r.controller}  seed {r.seed_index} ({r.seed})  {r.duration:g} s"
            + (f"  profile {r.data['profile']}" if r.data.get("profile", "ideal") != "ideal" else "")
            + (f"  {drawn}" if drawn else "")
            + (f"  faults: {faults}" if faults else "")
        )
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    """Plan (every run validated first), run, write the table, print the summary. Exit status 1 when a run
    crashed (an exception in the harness; safe stops and blow-ups are results)."""
    spec = load_spec(args.spec)
    runs = plan(spec, runner=args.runner, duration=args.duration, profile=args.profile)
    if args.dry_run:
        print(_plan_table(spec, runs))
        return 0
    csv_path = args.csv if args.csv is not None else Path("out/campaigns") / f"{spec.name}.csv"
    check_writable(csv_path, "CSV file", create_folder=args.csv is None)  # out/campaigns/ is made
    if args.plots is not None:
        check_writable_dir(args.plots, "--plots folder")
    executor = make_executor(args.workers, args.dask)
    bar = None if args.no_progress else ProgressBar(f"{spec.name:>14}")
    done = [0]

    def on_done(i: int, row: Any) -> None:
        done[0] += 1
        if bar is not None:
            bar(done[0] / len(runs))

    t0 = time.perf_counter()
    try:
        rows = run_campaign(runs, executor, on_done)
    except EngineError as exc:
        print(f"wmr-rt: error: campaign {spec.name}: {exc}", file=sys.stderr)
        return 1
    finally:
        if bar is not None:
            bar.close()
    wall = time.perf_counter() - t0
    try:
        report.write_csv(rows, csv_path)
    except OSError as exc:
        raise OutputError(f"CSV file {csv_path}: cannot be written ({exc.strerror or exc})") from None
    print(report.summary(rows, spec.windows.early, spec.windows.late))
    crashed = [r for r in rows if r["result"] == "crashed"]
    others = sorted({str(r["result"]) for r in rows} - {"completed", "crashed"})
    rss = sorted(executor.worker_rss.values())
    print(
        f"\n{len(runs)} runs ({runs[0].runner}) in {wall:.1f} s {executor.describe()}: {len(runs) / wall:.2f} runs/s, "
        f"{executor.cpu_seconds:.1f} CPU s"
        + (f"; {executor.resubmitted} resubmitted after a worker died" if executor.resubmitted else "")
        + (f"; peak RSS per worker {', '.join(f'{x / 2**20:.0f}' for x in rss)} MiB" if rss else "")
    )
    print(f"results: {csv_path}" + (f"; ended otherwise: {', '.join(others)}" if others else ""))
    if args.plots is not None:
        try:
            paths = report.write_plots(rows, args.plots, spec.windows.early, spec.windows.late)
        except OSError as exc:
            raise OutputError(f"--plots folder {args.plots}: cannot be written ({exc.strerror or exc})") from None
        print(f"wrote {len(paths)} figures to {args.plots}/", file=sys.stderr)
    for r in crashed:
        print(f"run {r['index']} ({r['scenario']} x {r['controller']}, seed {r['seed_index']}): {r['error']}")
    return 1 if crashed else 0


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m hil.cli.campaign``: the command on its own (errors one line, exit status 2)."""
    parser = OneLineParser(prog="wmr-rt campaign", description=__doc__)
    add_arguments(parser)
    args = parser.parse_args(argv)
    try:
        return run(args)
    except (ConfigError, OutputError) as exc:
        print(f"wmr-rt: error: {exc}", file=sys.stderr)
        return 2
    except BrokenPipeError:  # the output went to a pager or `head` that closed early
        return 0


if __name__ == "__main__":
    sys.exit(main())
