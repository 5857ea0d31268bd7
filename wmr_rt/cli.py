"""The ``wmr-rt`` command.

Subcommands outside the controller package (the simulator in ``hil``, for instance) register through the
``wmr_rt.commands`` entry-point group: each entry point is a function ``register(subparsers)`` that adds a
parser whose ``func(args) -> int`` runs the command. So ``wmr_rt`` imports nothing from ``hil`` or ``tools``,
and a robot that installs the controller alone still has a working command.

Errors a user can cause (a bad config key, a missing file) print one line ``wmr-rt: error: ...`` and exit 2.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from importlib.metadata import entry_points

from wmr_rt import __version__
from wmr_rt.cli_args import OneLineParser
from wmr_rt.config_loader import ConfigError
from wmr_rt.outputs import OutputError

ENTRY_POINT_GROUP = "wmr_rt.commands"


def build_parser() -> argparse.ArgumentParser:
    """The argument parser with every registered subcommand."""
    parser = OneLineParser(prog="wmr-rt", description="Trajectory-tracking controller for wheeled robots")
    parser.add_argument("--version", action="version", version=f"wmr-rt {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for ep in sorted(entry_points(group=ENTRY_POINT_GROUP), key=lambda e: e.name):
        try:
            register = ep.load()
        except ImportError as exc:  # a plugin whose package is not installed on this machine
            print(f"wmr-rt: warning: command {ep.name!r} unavailable ({exc})", file=sys.stderr)
            continue
        register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``wmr-rt`` console script."""
    parser = build_parser()
    args = parser.parse_args(argv)
    func = getattr(args, "func", None)
    if func is None:
        parser.print_help()
        return 2
    try:
        code: int = func(args)
    except (ConfigError, OutputError) as exc:
        print(f"wmr-rt: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("wmr-rt: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # the output went to a pager or `head` that closed early
        return 0
    return code


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
