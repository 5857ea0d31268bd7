"""Benchmark: the control tick's µs per drive family, this tree beside another revision in ONE run (issue 29).

    python -m tools.bench_drive [--rev main] [--ticks 3000] [--repeats 7]

CAN Simple: the ``paper-multi`` loopback rig's :meth:`ControlLoop.tick` (encoder frames in, the 10-model step,
torque frames out), timed alone (``time.thread_time_ns`` around each tick: the time other processes hold the core is
not counted; the plant and the frames' injection are outside), in child processes that alternate between this tree
and ``--rev`` (``git archive REV`` unpacked into a temporary directory), the median of ``--repeats`` children each.
ASCII (this tree only; the family is new): the same tick over :class:`~wmr_rt.drive.ascii_drive.AsciiDrive` on a
socketpair whose far end an in-process loop answers with the board's feedback replies (the replies are written
before the tick: the tick's read, parse, format and write are what is timed).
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


def _ascii_tick(ticks: int) -> float:
    """µs per ASCII tick (mean over ``ticks`` after a warm-up)."""
    from hil.scenario import load_scenario

    ascii_rig: Any = importlib.import_module("hil.ascii_rig")  # this tree's only
    rig = ascii_rig.AsciiLoopRig(load_scenario("paper-multi"))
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
    us = _can_tick(ticks) if family == "cansimple" else _ascii_tick(ticks)
    print(json.dumps({"us": us}))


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
    a = p.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        _unpack(a.rev, Path(tmp))
        old_tree = Path(tmp) / "tree"
        new, old, asc = [], [], []
        for _ in range(a.repeats):  # alternating: a load that comes and goes falls on both
            old.append(_run_child(old_tree, "cansimple", a.ticks))
            new.append(_run_child(ROOT, "cansimple", a.ticks))
            if (ROOT / "hil" / "ascii_rig.py").exists():
                asc.append(_run_child(ROOT, "ascii", a.ticks))
    out: dict[str, Any] = {"cansimple_rev": statistics.median(old), "cansimple": statistics.median(new)}
    print(f"the tick's µs (paper-multi, N=10; median of {a.repeats} children x {a.ticks} ticks, thread time):")
    print(
        f"  cansimple  {a.rev}: {out['cansimple_rev']:.2f}  this tree: {out['cansimple']:.2f}"
        f"  ratio {out['cansimple'] / out['cansimple_rev']:.3f}"
    )
    if asc:
        print(f"  ascii      this tree: {statistics.median(asc):.2f}")


if __name__ == "__main__":
    main()
