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
from wmr_rt.cli.args import OneLineParser
from wmr_rt.cli.outputs import OutputError
from wmr_rt.config.loader import ConfigError

ENTRY_POINT_GROUP = "wmr_rt.commands"


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    """The argument parser with every registered subcommand (``only``: just that one, when it is registered: a
    command's start-up then imports nothing of the others, e.g. ``wmr-rt log`` nothing of the simulator)."""
    parser = OneLineParser(prog="wmr-rt", description="Trajectory-tracking controller for wheeled robots")
    parser.add_argument("--version", action="version", version=f"wmr-rt {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    eps = sorted(entry_points(group=ENTRY_POINT_GROUP), key=lambda e: e.name)
    if only is not None and any(ep.name == only for ep in eps):
        eps = [ep for ep in eps if ep.name == only]
    for ep in eps:
        try:
            register = ep.load()
        except ImportError as exc:  # a plugin whose package is not installed on this machine
            print(f"wmr-rt: warning: command {ep.name!r} unavailable ({exc})", file=sys.stderr)
            continue
        register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``wmr-rt`` console script."""
    words = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser(words[0] if words and not words[0].startswith("-") else None)
    args = parser.parse_args(words)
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
