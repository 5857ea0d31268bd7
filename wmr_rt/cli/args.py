"""Argument types shared by every command line of the project (``wmr-rt run``, the hil commands, the emulator).

Each is an argparse ``type=``: a bad value gets argparse's usage line and one error line naming the option, exit 2.
Durations are time [s]: robot time in lockstep and offline runs, the wall clock in real time; NaN, infinities and
negative values are refused, and zero where it means nothing.
"""

from __future__ import annotations

import argparse
import math
import typing
from collections.abc import Callable

__all__ = ["NO_LOG", "OneLineParser", "duration_arg", "int_range_arg", "log_choice", "nonnegative_seconds_arg"]

#: ``--log`` values that mean no flight log, for every command that writes one.
NO_LOG = ("", "none")


def log_choice(text: str | None, default: str | None) -> str | None:
    """The flight log path of a ``--log`` option: ``default`` when not given, None (no log) for ``none`` or ``''``."""
    if text is None:
        return default
    return None if text in NO_LOG else text


class OneLineParser(argparse.ArgumentParser):
    """An argument parser whose usage errors are one line (``PROG: error: ...; see PROG --help``), exit 2.
    Subcommands' parsers made from it are of the same class."""

    def error(self, message: str) -> typing.NoReturn:
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def _seconds(text: str, zero: bool) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number of seconds, got {text!r}") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"must be a finite number of seconds, got {text!r}")
    if value < 0.0 or (value == 0.0 and not zero):
        raise argparse.ArgumentTypeError(f"must be {'>= 0' if zero else '> 0'} s, got {text!r}")
    return value


def duration_arg(text: str) -> float:
    """A time span [s] that must be > 0 and finite (a run's duration, a period)."""
    return _seconds(text, zero=False)


def nonnegative_seconds_arg(text: str) -> float:
    """A time [s] that may be 0 (``wmr-rt run --duration 0``: until stopped; a timeout where 0 means off)."""
    return _seconds(text, zero=True)


def int_range_arg(lo: int, hi: int | None, what: str) -> Callable[[str], int]:
    """An integer in [lo, hi] (decimal or 0x hex; ``hi`` None: no upper bound)."""

    def parse(text: str) -> int:
        try:
            value = int(text, 0)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer {what}, got {text!r}") from None
        if hi is None and value < lo:
            raise argparse.ArgumentTypeError(f"{what} must be >= {lo}, got {text!r}")
        if hi is not None and not lo <= value <= hi:
            raise argparse.ArgumentTypeError(f"{what} must be in {lo}..{hi}, got {text!r}")
        return value

    parse.__name__ = what
    return parse


LIVE_HELP = (
    "serve the flight log's channels live to Foxglove (ws://HOST:PORT; HOST defaults to 127.0.0.1, port 0 picks a "
    "free one; needs the log and the foxglove-sdk package: pip install 'wmr-rt[live]')"
)


def live_arg(text: str) -> str:
    """``--live [HOST:]PORT``, checked here so that a typo is one line before anything starts."""
    from wmr_rt.flightlog.writer.live import parse_address

    if not text:  # the default (argparse converts a string default too): no live view
        return ""
    try:
        host, port = parse_address(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc).removeprefix(f"--live {text!r}: ")) from None
    return f"{host}:{port}"
