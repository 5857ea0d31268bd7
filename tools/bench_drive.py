"""Benchmark: the control tick's µs per drive family, this tree beside another revision in ONE run (issue 29).

    python -m tools.bench_drive [--rev main] [--ticks 3000] [--repeats 7] [--tracking SECONDS]

CAN Simple: the ``paper-multi`` loopback rig's :meth:`ControlLoop.tick` (encoder frames in, the 10-model step,
torque frames out), timed alone (``time.thread_time_ns`` around each tick: the time other processes hold the core is
not counted; the plant and the frames' injection are outside), in child processes that alternate between this tree
and ``--rev`` (``git archive REV`` unpacked into a temporary directory), the median of ``--repeats`` children each.
ASCII (this tree only; the family is new): the same tick over :class:`~wmr_rt.drive.ascii_drive.AsciiDrive` on a
socketpair whose far end an in-process loop answers with the board's feedback replies (the replies are written
before the tick: the tick's read, parse, format and write are what is timed), with the flight log off and on (the
step's row and every serial line into the recorder's rings). Then the ASCII family's line load
per baud rate (at 1 kHz, and the highest rate at 100 % and at the 80 % the configuration allows), and with
``--tracking`` the paper scenario's tracking on each family in lockstep (CAN Simple over the virtual bus, ASCII
over the pty): the true plant's RMS and largest error against the reference after 5 s.
"""

from __future__ import annotations

import argparse
import importlib
import json
import os
import statistics
import subprocess
import sys
import tarfile
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent


def _can_tick(ticks: int) -> float:
    """µs per CAN Simple tick (mean over ``ticks`` after a warm-up)."""
    from hil.rig import LoopbackRig
    from hil.scenario import load_scenario

    rig = LoopbackRig(load_scenario("paper-multi"))
    h = rig.h
    tick = rig.loop.tick
    clock = time.thread_time_ns
    total = 0
    t = 0.0
    for i in range(ticks + 500):
        t += h
        rig.advance_plant(t)
        rig.publish_feedback()
        a = clock()
        tick(t)
        b = clock()
        if i >= 500:
            total += b - a
    return total / ticks / 1e3


def _ascii_tick(ticks: int, log: bool = False) -> float:
    """µs per ASCII tick (mean over ``ticks`` after a warm-up); ``log``: with the flight log's side of the tick on
    (the step's telemetry row and every serial line copied into the recorder's rings by the link's tap)."""
    from hil.scenario import load_scenario

    ascii_rig: Any = importlib.import_module("hil.ascii_rig")  # this tree's only
    rig = ascii_rig.AsciiLoopRig(load_scenario("paper-multi"))
    if log:
        from wmr_rt.flightlog.producer.telemetry import TelemetrySource

        src = TelemetrySource(rig.controller, capacity=8192)
        rig.loop.telemetry = src
        rig.link.set_tap(src.serial_tap)
    h = rig.h
    tick = rig.loop.tick
    clock = time.thread_time_ns
    total = 0
    t = 0.0
    try:
        for i in range(ticks + 500):
            t += h
            rig.serve(t)
            a = clock()
            tick(t)
            b = clock()
            if i >= 500:
                total += b - a
    finally:
        rig.close()
    return total / ticks / 1e3


def _child(family: str, ticks: int) -> None:
    us = _can_tick(ticks) if family == "cansimple" else _ascii_tick(ticks, log=family == "ascii_log")
    print(json.dumps({"us": us}))


def _tracking(seconds: float) -> None:
    import numpy as np

    from hil.ascii_rig import run_ascii_lockstep
    from hil.hil_run import run_lockstep
    from hil.scenario import load_scenario

    print(f"the paper scenario's tracking (paper-multi, {seconds:g} s lockstep; |h_d - h| of the true plant, t > 5 s):")
    can = run_lockstep(load_scenario("paper-multi"), duration=seconds)
    sim = can.sim
    t = sim.col("t")
    err = np.hypot(sim.col("x_d") - sim.col("x"), sim.col("y_d") - sim.col("y"))[t > 5.0]
    print(
        f"  cansimple  {can.result}: RMS {1e3 * float(np.sqrt(np.mean(err**2))):.2f} mm, max {1e3 * err.max():.2f} mm"
    )
    run = run_ascii_lockstep(load_scenario("paper-multi"), seconds)
    print(
        f"  ascii      {run.report.result}: RMS {1e3 * run.rms_error:.2f} mm, max {1e3 * run.max_error:.2f} mm"
        f" ({run.bytes_to_board} bytes to the board, {run.bytes_from_board} back, {run.ticks} ticks)"
    )


def _line_loads() -> None:
    from wmr_rt.drive.family import LINE_MARGIN, ascii_line_load

    print("the ASCII family's line load (8N1; per tick 2 command lines + 2 f requests out, 2 replies in, longest):")
    for baud in (115_200, 230_400, 460_800, 921_600, 2_000_000):
        for velocity in (False, True):
            ld = ascii_line_load(1000.0, baud, velocity)
            print(
                f"  {baud:>9} bit/s {'velocity' if velocity else 'torque  '}: {ld.tx_bytes} B out, {ld.rx_bytes} B in;"
                f" at 1 kHz {ld.tx_load:.0%} out, {ld.rx_load:.0%} in; highest rate {ld.max_rate:.0f} Hz"
                f" ({LINE_MARGIN * ld.max_rate:.0f} Hz at {LINE_MARGIN:.0%})"
            )


def _run_child(tree: Path, family: str, ticks: int) -> float:
    env = dict(os.environ, PYTHONPATH=str(tree))
    code = f"import tools.bench_drive as b; b._child({family!r}, {ticks})"
    proc = subprocess.run(
        [sys.executable, "-c", code], cwd=tree, env=env, capture_output=True, text=True, check=False, timeout=600
    )
    if proc.returncode != 0:
        raise SystemExit(f"the benchmark child in {tree} failed:\n{proc.stderr}")
    us: float = json.loads(proc.stdout.strip().splitlines()[-1])["us"]
    return us


def _unpack(rev: str, into: Path) -> None:
    proc = subprocess.run(["git", "archive", rev], cwd=ROOT, capture_output=True, check=False)
    if proc.returncode != 0:
        raise SystemExit(f"git archive {rev} failed: {proc.stderr.decode(errors='replace')}")
    archive = into / "rev.tar"
    archive.write_bytes(proc.stdout)
    with tarfile.open(archive) as tf:
        tf.extractall(into / "tree", filter="data")
    # this module's timing in the other tree (the same code times both; it imports only what both have)
    (into / "tree" / "tools" / "bench_drive.py").write_text(Path(__file__).read_text())


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--rev", default="main", help="the git revision to compare the CAN Simple tick with")
    p.add_argument("--ticks", type=int, default=3000)
    p.add_argument("--repeats", type=int, default=7)
    p.add_argument("--tracking", type=float, default=0.0, metavar="SECONDS", help="also the tracking (0: not)")
    a = p.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        _unpack(a.rev, Path(tmp))
        old_tree = Path(tmp) / "tree"
        new, old, asc, asc_log = [], [], [], []
        for _ in range(a.repeats):  # alternating: a load that comes and goes falls on both
            old.append(_run_child(old_tree, "cansimple", a.ticks))
            new.append(_run_child(ROOT, "cansimple", a.ticks))
            if (ROOT / "hil" / "ascii_rig.py").exists():
                asc.append(_run_child(ROOT, "ascii", a.ticks))
                asc_log.append(_run_child(ROOT, "ascii_log", a.ticks))
    out: dict[str, Any] = {"cansimple_rev": statistics.median(old), "cansimple": statistics.median(new)}
    print(f"the tick's µs (paper-multi, N=10; median of {a.repeats} children x {a.ticks} ticks, thread time):")
    print(
        f"  cansimple  {a.rev}: {out['cansimple_rev']:.2f}  this tree: {out['cansimple']:.2f}"
        f"  ratio {out['cansimple'] / out['cansimple_rev']:.3f}"
    )
    if asc:
        print(f"  ascii      this tree: {statistics.median(asc):.2f}")
        print(f"  ascii      this tree, flight log on (rings and serial tap): {statistics.median(asc_log):.2f}")
        _line_loads()
    if a.tracking > 0.0:
        _tracking(a.tracking)


if __name__ == "__main__":
    main()
