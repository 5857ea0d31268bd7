"""The harness commands' shared arguments, once: ``wmr-rt sim``, ``demo``, ``bank``, ``campaign`` (hil/cli/) and the
fault campaign (tools/fault_campaign.py) took the same options through copies of the same argparse lines.

The argument types (durations, integer ranges, the live view's address) are the robot's own, in
:mod:`wmr_rt.cli.args`; the hardware profile's ``--profile`` is :func:`hil.profiles.add_profile_argument`.
"""

from __future__ import annotations

import argparse
import os

from wmr_rt.cli.args import int_range_arg

MAX_WORKERS = 1024


def cpus() -> int:
    """The machine's CPUs (at least 1): the bound of ``--cpu`` and of the process counts."""
    return os.cpu_count() or 1


def add_no_progress(p: argparse.ArgumentParser, drawn: str = "the progress bar") -> None:
    """``--no-progress``: never draw ``drawn`` (a command draws it on a terminal only)."""
    p.add_argument("--no-progress", action="store_true", help=f"never draw {drawn}")


def add_executor(
    p: argparse.ArgumentParser,
    workers: str = "processes of the local pool (default: one per CPU; 1: serially in this process)",
    dask: str = "a Dask scheduler, e.g. tcp://host:8786",
) -> None:
    """Where a campaign's runs go: ``--workers N`` local processes or ``--dask ADDRESS``, one or the other
    (:func:`hil.campaign.engine.make_executor` takes both)."""
    where = p.add_mutually_exclusive_group()
    where.add_argument("--workers", type=int_range_arg(1, MAX_WORKERS, "workers"), default=None, help=workers)
    where.add_argument("--dask", metavar="ADDRESS", default=None, help=dask)
