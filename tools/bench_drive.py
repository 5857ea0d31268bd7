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
CiA 402 (this tree only): the tick over :class:`~hil.cia402_rig.Cia402LoopRig` (the emulated nodes answer the SYNC
between ticks), one dual-axis node and two single-axis nodes; the family's bus load at 1 kHz in exact bits
(:func:`hil.wire.frame_bits`); what canopen's own PDO objects would cost per frame in the loop (µs and allocations,
under the allocation counter) beside the family's codec; with ``--tracking`` both layouts in lockstep.
"""

from __future__ import annotations

import argparse
import importlib
import itertools
import json
import math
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
    return _served_tick_us(rig, ticks)


def _cia402_tick(ticks: int, dual: bool = True) -> float:
    """µs per CiA 402 tick (mean over ``ticks`` after a warm-up): the TPDOs decoded, the step, the RPDOs, the SYNC."""
    from hil.scenario import load_scenario

    cia402_rig: Any = importlib.import_module("hil.cia402_rig")  # this tree's only
    rig = cia402_rig.Cia402LoopRig(load_scenario("paper-multi"), dual=dual)
    return _served_tick_us(rig, ticks)


def _served_tick_us(rig: Any, ticks: int) -> float:
    """µs per tick (mean over ``ticks`` after 500) of a rig whose emulated drives answer between ticks
    (``rig.serve(t)``: the ASCII and CiA 402 rigs): only ``rig.loop.tick`` timed, in thread time; the rig closed."""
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
    if family == "cansimple":
        us = _can_tick(ticks)
    elif family in ("ascii", "ascii_log"):
        us = _ascii_tick(ticks, log=family == "ascii_log")
    else:
        us = _cia402_tick(ticks, dual=family == "cia402")
    print(json.dumps({"us": us}))


class _NullBus:
    """A python-can bus that takes every frame and keeps none (canopen's cost without a bus's)."""

    channel_info = "null"

    def send(self, msg: Any, timeout: float | None = None) -> None:
        return None


def _synchronous_pdo(pdo: Any, cob_id: int, *indices: int) -> Any:
    """canopen's PDO ``pdo`` mapped to the objects ``indices`` (sub 0) on ``cob_id``, sent on every SYNC."""
    pdo.clear()
    for index in indices:
        pdo.add_variable(index)
    pdo.cob_id = cob_id
    pdo.trans_type = 1
    pdo.enabled = True
    return pdo


def canopen_per_frame(frames: int = 20000, count: Any = None) -> dict[str, float]:
    """What one RPDO and one TPDO cost through canopen's own objects, beside the family's own codec: µs per frame
    (thread time) and, with ``count`` (the allocation counter's reader), heap allocations per frame. canopen, per
    RPDO: ``rpdo[1]["Controlword"].raw = cw; rpdo[1]["Target torque"].raw = x; rpdo[1].transmit()`` (a can.Message
    built by Network.send_message, to a bus that drops it); per TPDO: ``tpdo[1].on_message(...)`` and the two
    ``.raw`` reads. The family's own: :meth:`Cia402Drive.encode` of both wheels (two RPDOs) and
    :meth:`Cia402Drive.on_frame` of one feedback TPDO, no bus either."""
    import canopen

    from firmware_model.cia402_node import EDS
    from wmr_rt.config.controller import EMULATED_WHEELS
    from wmr_rt.drive.cia402_drive import Cia402Drive

    net = canopen.Network(_NullBus())  # type: ignore[arg-type]
    node = canopen.RemoteNode(1, str(EDS))
    net.add_node(node)
    rpdo = _synchronous_pdo(node.rpdo[1], 0x201, 0x6040, 0x6071)
    cw_var = rpdo["Controlword"]
    tq_var = rpdo["Target torque"]
    tpdo = _synchronous_pdo(node.tpdo[1], 0x181, 0x6064, 0x606C)
    pos_var = tpdo["Position actual value"]
    vel_var = tpdo["Velocity actual value"]
    payload = bytes(bytearray([1, 2, 3, 0, 200, 1, 0, 0]))

    class _Slots:
        def tx_slot(self, can_id: int, dlc: int) -> Any:
            from wmr_rt.drive.frame_io import TxSlot

            return TxSlot(can_id, bytearray(dlc), None)

        def poll(self, handler: Any) -> int:
            return 0

        rx_time = 0.0

    drive = Cia402Drive(_Slots(), EMULATED_WHEELS.right, EMULATED_WHEELS.left, (1, 1), rated_torque=3.0)  # type: ignore[arg-type]
    on_frame = drive.on_frame

    def canopen_tx(n: int) -> None:
        x = 0
        for _ in itertools.repeat(None, n):
            cw_var.raw = 0x0F
            tq_var.raw = x
            rpdo.transmit()
            x = 200 - x  # small ints: the loop itself allocates nothing

    def canopen_rx(n: int) -> None:
        on_message = tpdo.on_message
        for _ in itertools.repeat(None, n):
            on_message(0x181, payload, 0.0)
            pos_var.raw  # noqa: B018 - the read is the cost
            vel_var.raw  # noqa: B018

    def own_tx(n: int) -> None:
        x = 0.0
        for _ in itertools.repeat(None, n):
            drive.encode(x, -x)
            x = 0.7 - x

    def own_rx(n: int) -> None:
        for _ in itertools.repeat(None, n):
            drive.right.age = 1.0
            on_frame(6, 1, payload, 8)  # 0x181: node 1's feedback TPDO

    out: dict[str, float] = {}
    clock = time.thread_time_ns
    for name, fn, per in (
        ("canopen_rpdo", canopen_tx, 1),
        ("canopen_tpdo", canopen_rx, 1),
        ("own_rpdo", own_tx, 2),
        ("own_tpdo", own_rx, 1),
    ):
        fn(500)
        a = clock()
        fn(frames)
        out[f"{name}_us"] = (clock() - a) / 1e3 / (frames * per)
        if count is not None:
            fn(500)
            c0 = count()
            fn(frames)
            c1 = count()
            fn(2 * frames)
            c2 = count()
            out[f"{name}_allocs"] = ((c2 - c1) - (c1 - c0)) / (frames * per)
    return out


def _canopen_child() -> None:
    from tools.alloc_probe import _counter

    print(json.dumps(canopen_per_frame(count=_counter())))


def _print_canopen() -> None:
    try:
        from tools.alloc_probe import counted_child

        res = counted_child("tools.bench_drive", ["--canopen-child"])
    except (RuntimeError, OSError) as exc:  # no compiler: the times alone
        print(f"  (no allocation counts: {exc})")
        res = canopen_per_frame()
    print("a CiA 402 PDO per frame, canopen's objects (to a bus that drops it) against the family's own codec:")
    for what, key in (("RPDO out", "rpdo"), ("TPDO in ", "tpdo")):
        own_a = res.get(f"own_{key}_allocs", math.nan)
        co_a = res.get(f"canopen_{key}_allocs", math.nan)
        print(
            f"  {what}: canopen {res[f'canopen_{key}_us']:.2f} µs, {co_a:.1f} allocations;"
            f" wmr_rt.drive.cia402_drive {res[f'own_{key}_us']:.2f} µs, {own_a:.1f} allocations"
        )


def _cia402_bus_load(seconds: float = 5.0) -> None:
    """The CiA 402 family's bus load at 1 kHz: every frame of lockstep runs both ways (bring-up and shutdown
    included), in exact bits (:func:`hil.wire.frame_bits`, stuffing included), as ``tools.bench_bus --bus-load``
    counts CAN Simple's; the harness's heartbeats every 20 ms each way."""
    from hil.cia402_rig import run_cia402_lockstep
    from hil.scenario import load_scenario

    print(f"the CiA 402 family's bus load at 1 kHz ({seconds:g} s lockstep runs, exact bits at 1 Mbit/s):")
    for name in ("paper-multi", "paper-velocity", "paper-hybrid"):
        for dual in (True, False):
            run = run_cia402_lockstep(load_scenario(name), seconds, dual=dual, count_bits=True)
            rate = run.wire_bits / seconds
            layout = "one dual-axis node" if dual else "two single-axis nodes"
            print(f"  {name:<15} {layout:<22}: {rate / 1e3:.0f} kbit/s, {rate / 1e6:.1%} of 1 Mbit/s")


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
    from hil.cia402_rig import run_cia402_lockstep

    for dual in (True, False):
        cr = run_cia402_lockstep(load_scenario("paper-multi"), seconds, dual=dual)
        print(
            f"  cia402     {cr.report.result}: RMS {1e3 * cr.rms_error:.2f} mm, max {1e3 * cr.max_error:.2f} mm"
            f" ({'one dual-axis node' if dual else 'two single-axis nodes'}, {cr.frames_to_drives} frames to the"
            f" drives, {cr.ticks} ticks)"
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
    p.add_argument("--canopen-child", action="store_true", help=argparse.SUPPRESS)
    a = p.parse_args(argv)
    if a.canopen_child:
        _canopen_child()
        return
    with tempfile.TemporaryDirectory() as tmp:
        _unpack(a.rev, Path(tmp))
        old_tree = Path(tmp) / "tree"
        new, old, asc, asc_log, cia, cia1 = [], [], [], [], [], []
        for _ in range(a.repeats):  # alternating: a load that comes and goes falls on both
            old.append(_run_child(old_tree, "cansimple", a.ticks))
            new.append(_run_child(ROOT, "cansimple", a.ticks))
            if (ROOT / "hil" / "ascii_rig.py").exists():
                asc.append(_run_child(ROOT, "ascii", a.ticks))
            cia.append(_run_child(ROOT, "cia402", a.ticks))
            cia1.append(_run_child(ROOT, "cia402-single", a.ticks))
            if (ROOT / "hil" / "ascii_rig.py").exists():
                asc_log.append(_run_child(ROOT, "ascii_log", a.ticks))
    out: dict[str, Any] = {"cansimple_rev": statistics.median(old), "cansimple": statistics.median(new)}
    print(f"the tick's µs (paper-multi, N=10; median of {a.repeats} children x {a.ticks} ticks, thread time):")
    print(
        f"  cansimple  {a.rev}: {out['cansimple_rev']:.2f}  this tree: {out['cansimple']:.2f}"
        f"  ratio {out['cansimple'] / out['cansimple_rev']:.3f}"
    )
    if asc:
        print(f"  ascii      this tree: {statistics.median(asc):.2f}")
    if asc:
        print(f"  ascii      this tree, flight log on (rings and serial tap): {statistics.median(asc_log):.2f}")
    print(
        f"  cia402     this tree: {statistics.median(cia):.2f} (one dual-axis node),"
        f" {statistics.median(cia1):.2f} (two single-axis nodes)"
    )
    if asc:
        _line_loads()
    _cia402_bus_load()
    _print_canopen()
    if a.tracking > 0.0:
        _tracking(a.tracking)


if __name__ == "__main__":
    main()
