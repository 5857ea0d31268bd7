"""``wmr-rt log plot``: the paper's figures from flight logs (registered through ``wmr_rt.log_commands``)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from wmr_rt.cli.outputs import OutputError, check_writable_dir
from wmr_rt.flightlog.cli import EXIT_DAMAGED, LogRun, load_for_cli
from wmr_rt.flightlog.reader import LogError


def register(sub: Any) -> None:
    """Add ``log plot``."""
    pl: argparse.ArgumentParser = sub.add_parser("plot", help="the paper's figures from one or more logs, as PNG")
    pl.add_argument("files", nargs="+")
    pl.add_argument("--out", type=Path, default=Path("out/log-plots"))
    pl.set_defaults(func=cmd_plot)


def cmd_plot(args: argparse.Namespace) -> int:
    """The paper's figures from logs."""
    check_writable_dir(args.out, "figure folder")  # before reading: a bad output is refused at once (exit 2)
    try:
        runs = [LogRun(load_for_cli(f, frames=False)) for f in args.files]  # the figures need no frames
    except LogError as exc:
        print(f"wmr-rt: error: {exc}", file=sys.stderr)
        return 2
    from hil.plots import write_figures

    try:
        paths = write_figures(runs, args.out)  # type: ignore[arg-type]
    except OSError as exc:  # a full disk, a quota
        raise OutputError(f"figure folder {args.out}: {exc.strerror or exc}") from None
    print(f"wrote {len(paths)} figures to {args.out}/")
    return EXIT_DAMAGED if any(r.log.damaged or r.log.damage_notes for r in runs) else 0
