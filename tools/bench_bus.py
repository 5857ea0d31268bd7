"""Benchmark: frames per second through the virtual bus and through slcan, the bus load at 1 kHz, and the
lockstep HIL's speed.

    python -m tools.bench_bus [--frames 20000] [--hil-seconds 160]
    python -m tools.bench_bus --demo-ratio    # only: the CLI's demo against its simulator, and the buses' allocations
    python -m tools.bench_bus --tick-breakdown [--hil-seconds 40]   # only: where a lockstep tick's time goes
    python -m tools.bench_bus --compiled-trial [--repeat 3]  # only: the demo with parts compiled by mypyc (a trial)
    python -m tools.bench_bus --bus-load [SCENARIO ...]  # only: the bus load per controller kind (see below)

- virtual: python-can ``virtual`` bus, one send and one receive per frame (``PythonCanIO`` both ends);
- slcan: python-can's ``slcan`` interface on a pseudo-terminal against :class:`hil.slcan_server.SlcanPty`, each
  direction separately (adapter -> python-can is what feedback takes);
- bus load: the frames a lockstep run of ``paper-multi`` actually put on the bus in 10 s, in bits at 1 Mbit/s,
  nominal and worst case with bit stuffing (11-bit frame with n data bytes: 47 + 8n bits, plus up to
  floor((34 + 8n - 1) / 4) stuff bits);
- bus load per kind (``--bus-load``): the same count for each scenario named (default :data:`BUS_LOAD_SCENARIOS`:
  torque mode, kind "velocity" and kind "hybrid" on the paper's robot and on ``geared``), each frame's bits exact
  for its payload (:func:`hil.wire.frame_bits`: the stuff bits these bits need) beside the worst case, per command
  and direction, at each scenario's bit rate (its profile's bus; 1 Mbit/s on ``ideal``);
- lockstep HIL: ``paper-multi`` over the in-process bus (:mod:`hil.inprocess_bus`, the lockstep default) and over
  python-can's virtual bus (bring-up, ControlLoop, emulator, shutdown) as real-time factors, beside the in-memory
  :class:`hil.rig.LoopbackRig` and the offline simulator;
- demo ratio (``--demo-ratio``, also part of the full run): the wall times of ``wmr-rt sim paper-multi`` and
  ``wmr-rt demo --log ''`` (lockstep, the scenario's 160 s), each a fresh process, run one after the other, and
  their ratio (sim / demo; issue 14 asks for at least 0.5); and the heap allocations per frame (send + receive
  through :class:`~wmr_rt.drive.frame_io.PythonCanIO`) of the in-process bus and of python-can's virtual bus, counted at
  the allocator as :mod:`tools.alloc_probe` counts them (needs a C compiler);
- tick breakdown (``--tick-breakdown``): a lockstep tick and a simulator step in microseconds, each split into
  its parts by timing wrappers around the control law, the emulator (its advance: plant, axes, feedback frames;
  its frame handler), the harness's record and the plant (the wrappers' own cost, measured on an empty function,
  is subtracted); the rest of the tick is the robot's loop and I/O path (ControlLoop, DriveIO, PythonCanIO, the
  in-process bus, the scheduler, LoopStats). From the parts, the ratio the demo could reach if the harness's
  side (emulator and record) cost nothing: the bound of what speeding up the harness alone can give;
- compiled trial (``--compiled-trial``): what compiling parts with mypyc (it comes with the pinned mypy) would give
  the demo, for issue 14's decision. In a copy of HEAD (``git archive``), for each set of :data:`COMPILED_TRIALS`,
  mypyc compiles those modules in place; the demo runs there (``python -m wmr_rt.cli`` from that folder imports
  the copy's modules, compiled ones first) against ``wmr-rt sim paper-multi`` here, and its printed summary is
  compared with this tree's line for line but the wall time. A trial only: nothing here is built for use, and the
  test suite does not run on compiled modules (interpreted subclasses of compiled classes, such as the harness's
  LoopbackIO of FrameIO, and patched methods fail there).
"""

from __future__ import annotations

import argparse
import ctypes
import itertools
import json
import subprocess
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path
from typing import Any

import can

from hil.hil_run import run_lockstep, virtual_buses
from hil.inprocess_bus import inprocess_buses
from hil.rig import LoopbackRig
from hil.scenario import load_scenario
from hil.simulator import simulate
from hil.slcan_server import SlcanPty
from wmr_rt.drive.frame_io import PythonCanIO, slcan_pending


def frame_bits(dlc: int) -> tuple[int, int]:
    """(nominal, worst-case stuffed) bits of an 11-bit-id data frame with ``dlc`` bytes, interframe space included."""
    nominal = 47 + 8 * dlc
    return nominal, nominal + (34 + 8 * dlc - 1) // 4


def bench_virtual(frames: int, make: Any = virtual_buses) -> float:
    """Frames per second, send + receive, over python-can's virtual bus (or the pair ``make()`` gives)."""
    a, b = make()
    tx, rx = PythonCanIO(a), PythonCanIO(b)
    slot = tx.tx_slot(0x009, 8)
    got = [0]

    def handler(node: int, cmd: int, data: object, dlc: int) -> int:
        got[0] += 1
        return 0

    t0 = time.perf_counter()
    for _ in range(frames):
        tx.send(slot)
        rx.poll(handler)
    dt = time.perf_counter() - t0
    a.shutdown()
    b.shutdown()
    assert got[0] == frames
    return frames / dt


def bench_slcan(frames: int) -> tuple[float, float]:
    """(adapter -> python-can, python-can -> adapter) frames per second over a pty."""
    pty = SlcanPty()
    received: list[int] = []
    pty.sink = lambda can_id, data, remote: received.append(can_id)
    bus = can.Bus(interface="slcan", channel=pty.path, bitrate=1_000_000, sleep_after_open=0.0)
    pty.pump()  # the open sequence
    io = PythonCanIO(bus, pending=slcan_pending(bus))
    got = [0]

    def handler(node: int, cmd: int, data: object, dlc: int) -> int:
        got[0] += 1
        return 0

    payload = bytes(range(8))
    t0 = time.perf_counter()
    sent = 0
    while got[0] < frames:
        if sent < frames and sent - got[0] < 64:  # keep a short queue: the pty buffer is small
            pty.emit(0x009, payload)
            sent += 1
        else:
            io.poll(handler)
    down = frames / (time.perf_counter() - t0)
    slot = io.tx_slot(0x00E, 4)
    t0 = time.perf_counter()
    for i in range(frames):
        io.send(slot)
        if i % 32 == 0:
            pty.pump()
    while len(received) < frames and time.perf_counter() - t0 < 60:
        pty.pump()
    up = len(received) / (time.perf_counter() - t0)
    bus.shutdown()
    pty.close()
    return down, up


def bus_load() -> tuple[float, float, Counter[tuple[str, int]]]:
    """Bus load [%] at 1 Mbit/s (nominal, worst case) from a 10 s lockstep run's frames, and the frame counts."""
    a, b = virtual_buses()
    counts: Counter[tuple[str, int]] = Counter()
    send_a, send_b = a.send, b.send

    def count(side: str, send: object) -> object:
        def wrapped(msg: can.Message, timeout: float | None = None) -> None:
            counts[(side, msg.dlc)] += 1
            send(msg, timeout)  # type: ignore[operator]

        return wrapped

    a.send = count("controller", send_a)
    b.send = count("drives", send_b)
    res = run_lockstep(load_scenario("paper-multi"), duration=10.0, buses=(a, b))
    seconds = res.sim.col("t")[-1] - res.sim.col("t")[0]
    nominal = sum(n * frame_bits(dlc)[0] for (_, dlc), n in counts.items())
    worst = sum(n * frame_bits(dlc)[1] for (_, dlc), n in counts.items())
    return 100.0 * nominal / (seconds * 1e6), 100.0 * worst / (seconds * 1e6), counts


#: ``--bus-load``'s default: torque mode, the velocity-mode baseline and the hybrid, on the paper's robot and geared.
BUS_LOAD_SCENARIOS = (
    "paper-multi",
    "paper-velocity",
    "paper-hybrid",
    "geared-multi",
    "geared-velocity",
    "geared-hybrid",
)


def bus_load_of(name: str, seconds: float = 10.0) -> tuple[float, float, float, dict[tuple[str, str, int], int]]:
    """A ``seconds`` lockstep run of scenario ``name`` over python-can's virtual buses (bring-up and shutdown
    included): (bit rate [bit/s], load [%] with each frame's exact bits, load [%] at each frame's worst case, frames
    per (direction, command, dlc))."""
    from hil.profiles import get_profile
    from hil.wire import frame_bits as exact_bits
    from hil.wire import worst_case_bits
    from wmr_rt.drive.odrive_can import Cmd

    a, b = virtual_buses()
    counts: Counter[tuple[str, str, int]] = Counter()
    bits = [0, 0]

    def count(side: str, send: Any) -> Any:
        def wrapped(msg: can.Message, timeout: float | None = None) -> None:
            try:
                cmd = Cmd(msg.arbitration_id & 0x1F).name
            except ValueError:
                cmd = f"0x{msg.arbitration_id & 0x1F:02x}"
            counts[(side, cmd, msg.dlc)] += 1
            bits[0] += exact_bits(msg.arbitration_id, bytes(msg.data), remote=msg.is_remote_frame, dlc=msg.dlc)
            bits[1] += worst_case_bits(msg.dlc)
            send(msg, timeout)

        return wrapped

    a.send = count("controller", a.send)
    b.send = count("drives", b.send)
    sc = load_scenario(name)
    res = run_lockstep(sc, duration=seconds, buses=(a, b))
    span = float(res.sim.col("t")[-1] - res.sim.col("t")[0])
    prof = get_profile(sc.profile)
    rate = 1e6 if prof.bus is None else prof.bus.bitrate
    return rate, 100.0 * bits[0] / (span * rate), 100.0 * bits[1] / (span * rate), dict(counts)


def print_bus_load(names: list[str], seconds: float = 10.0) -> None:
    print(f"bus load at 1 kHz control from the frames of {seconds:g} s lockstep runs (bring-up and shutdown included):")
    for name in names:
        rate, exact, worst, counts = bus_load_of(name, seconds)
        kind = load_scenario(name).controller.kind
        print(f"  {name} (kind {kind!r}, {rate / 1e6:g} Mbit/s): {exact:.1f} % exact, {worst:.1f} % worst case")
        for (side, cmd, dlc), n in sorted(counts.items()):
            if n >= seconds:  # at least 1 frame/s: the cyclic ones, not bring-up's
                print(f"    {side:<10} {cmd:<22} dlc {dlc}: {n / seconds:7.1f} frames/s")


ROOT = Path(__file__).parent.parent


def cli_wall(argv: list[str], cwd: Path = ROOT, out: list[str] | None = None) -> float:
    """Wall time [s] of ``wmr-rt ARGV`` in a fresh process (its start-up included, as a user sees it), run in
    ``cwd`` (whose packages it imports first); ``out``: the printed lines appended there."""
    t0 = time.perf_counter()
    done = subprocess.run(
        [sys.executable, "-m", "wmr_rt.cli", *argv],
        check=True,
        stdout=subprocess.PIPE if out is not None else subprocess.DEVNULL,
        text=True,
        cwd=cwd,
    )
    wall = time.perf_counter() - t0
    if out is not None:
        out.extend(done.stdout.splitlines())
    return wall


#: The module sets the compiled trial compiles: the robot's own per-tick path (loop, drive I/O, wheels, scheduler;
#: not the law, which the simulator runs too), the harness's stand-ins for hardware (the firmware model and the
#: in-process bus; not the plant, which the simulator runs too), and both.
COMPILED_TRIALS = {
    "robot path": [
        "wmr_rt/drive/frame_io.py",
        "wmr_rt/drive/wheels.py",
        "wmr_rt/loop/control_loop.py",
        "wmr_rt/loop/scheduler.py",
    ],
    "firmware model + bus": ["firmware_model/odrive_axis.py", "hil/inprocess_bus.py"],
}
COMPILED_TRIALS["both"] = COMPILED_TRIALS["robot path"] + COMPILED_TRIALS["firmware model + bus"]


def _summary(lines: list[str]) -> list[str]:
    return [ln for ln in lines if not ln.startswith("wall time")]


def compiled_trial(repeat: int = 3) -> list[tuple[str, float, bool]]:
    """(set, median demo wall [s], summary identical) for Python and each :data:`COMPILED_TRIALS` set, and the
    simulator's median wall [s] as the set "sim"."""
    import statistics

    mypyc = Path(sys.executable).parent / "mypyc"
    demo = ["demo", "--log", "", "--no-progress"]
    reference: list[str] = []
    cli_wall(demo, out=reference)
    rows = [("sim", statistics.median(cli_wall(["sim", "paper-multi", "--no-progress"]) for _ in range(repeat)), True)]
    rows.append(("python", statistics.median(cli_wall(demo) for _ in range(repeat)), True))
    for name, modules in COMPILED_TRIALS.items():
        with tempfile.TemporaryDirectory() as tmp:
            copy = Path(tmp)
            archive = subprocess.run(["git", "archive", "HEAD"], cwd=ROOT, check=True, capture_output=True).stdout
            subprocess.run(["tar", "-x", "-C", tmp], input=archive, check=True)
            # mypyc builds with the venv's setuptools, which may not read the project's pyproject (its license
            # table needs the pinned build backend); the copy's pyproject is not needed to compile modules.
            (copy / "pyproject.toml").unlink()
            subprocess.run([str(mypyc), *modules], cwd=copy, check=True, capture_output=True)
            lines: list[str] = []
            cli_wall(demo, copy, lines)
            walls = [cli_wall(demo, copy) for _ in range(repeat)]
            rows.append((name, statistics.median(walls), _summary(lines) == _summary(reference)))
    return rows


def print_compiled_trial(repeat: int) -> None:
    """The compiled trial's table."""
    rows = compiled_trial(repeat)
    sim = rows[0][1]
    print(f"wmr-rt sim paper-multi: {sim:.2f} s (median of {repeat}); wmr-rt demo --log '' with:")
    print(f"  {'compiled':<24}{'wall [s]':>9}{'sim / demo':>12}  summary as the Python demo's")
    for name, wall, same in rows[1:]:
        print(
            f"  {('nothing' if name == 'python' else name):<24}{wall:9.2f}{sim / wall:12.3f}  {'yes' if same else 'NO'}"
        )


def demo_ratio(repeat: int = 1) -> tuple[float, float, float]:
    """(sim, demo, demo with its log) wall times [s] of ``wmr-rt sim paper-multi``, ``wmr-rt demo --log ''`` and
    ``wmr-rt demo`` (``make demo``: with its flight log), the median of ``repeat`` alternating runs of each."""
    import statistics

    sims: list[float] = []
    demos: list[float] = []
    logged: list[float] = []
    with tempfile.TemporaryDirectory() as tmp:
        for _ in range(repeat):
            sims.append(cli_wall(["sim", "paper-multi", "--no-progress"]))
            demos.append(cli_wall(["demo", "--log", "", "--no-progress"]))
            logged.append(cli_wall(["demo", "--log", str(Path(tmp) / "demo.mcap"), "--no-progress"]))
    return statistics.median(sims), statistics.median(demos), statistics.median(logged)


def _timed(fn: Any, acc: list[float]) -> Any:
    """``fn`` wrapped to add its inclusive time [s] to ``acc[0]`` and count its calls in ``acc[1]``."""
    clock = time.perf_counter

    def wrapper(*args: Any) -> Any:
        t0 = clock()
        r = fn(*args)
        acc[0] += clock() - t0
        acc[1] += 1.0
        return r

    return wrapper


def tick_breakdown(seconds: float) -> dict[str, float]:
    """Microseconds per tick (lockstep ``paper-multi``, ``seconds`` of robot time, no flight log) and per step
    (the offline simulator): totals unwrapped, parts from timed wrappers less their own cost."""
    from hil import hil_run
    from hil.emulator import DriveEmulator
    from hil.plant import DiffDrivePlant
    from wmr_rt.law.controller import Controller

    sc = load_scenario("paper-multi")
    n = round(seconds / sc.controller.period)
    run_lockstep(sc, duration=min(seconds, 2.0))  # warm-up: imports, caches
    t0 = time.perf_counter()
    run_lockstep(sc, duration=seconds)
    tick = (time.perf_counter() - t0) / n
    t0 = time.perf_counter()
    simulate(sc, duration=seconds)
    sim_step = (time.perf_counter() - t0) / n
    # The wrappers' own cost per call: an empty function, wrapped, against the same unwrapped.
    acc = [0.0, 0.0]

    def empty(*args: Any) -> None:
        return None

    wrapped = _timed(empty, acc)
    calls = 200_000
    t0 = time.perf_counter()
    for _ in range(calls):
        empty(1, 2)
    bare = time.perf_counter() - t0
    t0 = time.perf_counter()
    for _ in range(calls):
        wrapped(1, 2)
    overhead = (time.perf_counter() - t0 - bare) / calls  # what a wrapper adds to its caller
    inner = acc[0] / calls  # what a wrapper's own clock reads for an empty call
    parts = {
        "law": (Controller, "step"),
        "emulator advance": (DriveEmulator, "advance_to"),
        "emulator frames": (DriveEmulator, "on_frame"),
        "record": (hil_run._Recorder, "tick"),
        "plant": (DiffDrivePlant, "step"),
    }
    accs = {k: [0.0, 0.0] for k in parts}
    saved = {k: getattr(cls, name) for k, (cls, name) in parts.items()}

    def measure(run: Any) -> dict[str, float]:
        for a in accs.values():
            a[0] = a[1] = 0.0
        for k, (cls, name) in parts.items():
            setattr(cls, name, _timed(saved[k], accs[k]))
        try:
            run()
        finally:
            for k, (cls, name) in parts.items():
                setattr(cls, name, saved[k])
        return {k: (a[0] - a[1] * inner) / n for k, a in accs.items()}

    lock = measure(lambda: run_lockstep(sc, duration=seconds))
    off = measure(lambda: simulate(sc, duration=seconds))
    # The plant runs inside the emulator's advance: it is part of that, not beside it.
    harness = lock["emulator advance"] + lock["emulator frames"] + lock["record"]
    robot = tick - harness - lock["law"]
    return {
        "tick": tick,
        "sim_step": sim_step,
        "law": lock["law"],
        "emulator_advance": lock["emulator advance"],
        "plant": lock["plant"],
        "emulator_frames": lock["emulator frames"],
        "record": lock["record"],
        "robot_path": robot,
        "sim_law": off["law"],
        "sim_plant": off["plant"],
        "sim_rest": sim_step - off["law"] - off["plant"],
        "wrapper_overhead": overhead,
        "bound_ratio": sim_step / (tick - harness),
    }


def print_tick_breakdown(seconds: float) -> None:
    """The lockstep tick and the simulator step, part by part."""
    b = tick_breakdown(seconds)
    us = 1e6
    print(f"paper-multi, {seconds:g} s of robot time, no flight log; microseconds per period:")
    print(f"  lockstep tick (demo --log ''):      {b['tick'] * us:6.2f}")
    print(f"    control law (Controller.step):    {b['law'] * us:6.2f}")
    print(f"    emulator advance (plant, axes, feedback frames): {b['emulator_advance'] * us:6.2f}")
    print(f"      of which the plant:             {b['plant'] * us:6.2f}")
    print(f"    emulator frame handler:           {b['emulator_frames'] * us:6.2f}")
    print(f"    harness record (truth row):       {b['record'] * us:6.2f}")
    print(f"    the robot's loop and I/O path:    {b['robot_path'] * us:6.2f}  (the rest)")
    print(f"  simulator step (wmr-rt sim):        {b['sim_step'] * us:6.2f}")
    print(f"    control law:                      {b['sim_law'] * us:6.2f}")
    print(f"    plant:                            {b['sim_plant'] * us:6.2f}")
    print(f"    the rest (record, loop):          {b['sim_rest'] * us:6.2f}")
    print(f"  ratio sim / lockstep:               {b['sim_step'] / b['tick']:6.3f}")
    print(f"  the same if the harness's side (emulator, record) cost nothing: {b['bound_ratio']:6.3f}")
    print(f"  (timing wrappers add {b['wrapper_overhead'] * us:.2f} us a call to the totals' runs they are not in)")


def _alloc_child(frames: int) -> dict[str, float]:
    """Under the allocation counter: allocations per frame sent and received, on the Bus API (``send`` of one
    reused Message, ``recv(0)``) and through PythonCanIO (``send`` of a slot, one ``poll`` per frame)."""
    lib = ctypes.CDLL(None)
    get = lib.alloc_counter_get
    get.restype = ctypes.c_uint64

    def handler(node: int, cmd: int, data: object, dlc: int) -> int:
        return 0

    out: dict[str, float] = {}
    for name, make in (("inprocess", inprocess_buses), ("virtual", virtual_buses)):
        a, b = make()
        tx, rx = PythonCanIO(a), PythonCanIO(b)
        slot = tx.tx_slot(0x009, 8)
        send, recv, msg = a.send, b.recv, slot.native

        def io_window(n: int, tx: PythonCanIO = tx, rx: PythonCanIO = rx, slot: Any = slot) -> None:
            for _ in itertools.repeat(None, n):
                tx.send(slot)
                rx.poll(handler)

        def bus_window(n: int, send: Any = send, recv: Any = recv, msg: Any = msg) -> None:
            for _ in itertools.repeat(None, n):
                send(msg)
                recv(0.0)

        for key, window in ((f"{name}_bus", bus_window), (f"{name}_io", io_window)):
            window(3 * 4096)  # past the in-process ring's first pass (its slots are made on first use)
            n2 = 2 * frames  # made before counting: an int above 256 is itself an allocation
            a0 = get()
            window(frames)
            one = get() - a0
            a0 = get()
            window(n2)
            two = get() - a0
            out[key] = (two - one) / frames
        a.shutdown()
        b.shutdown()
    return out


def bus_allocations(frames: int = 5000) -> dict[str, float]:
    """Heap allocations per frame (one send and one receive through PythonCanIO) of the in-process bus and of
    python-can's virtual bus, counted by tools/alloc_counter in a child process."""
    from tools.alloc_probe import counted_child

    return counted_child("tools.bench_bus", ["--alloc-child", str(frames)])


def print_demo_ratio(repeat: int) -> None:
    """The demo against the simulator, and the buses' allocations per frame."""
    sim, demo, logged = demo_ratio(repeat)
    print(f"medians of {repeat} alternating runs of each:")
    print(f"wmr-rt sim paper-multi:   {sim:6.2f} s wall (160 s of robot time, offline)")
    print(f"wmr-rt demo --log '':     {demo:6.2f} s wall (160 s, lockstep HIL over the in-process bus)")
    print(f"wmr-rt demo (its log):    {logged:6.2f} s wall (make demo: the same with out/demo.mcap)")
    print(f"ratio sim / demo:         {sim / demo:6.3f} (the demo runs at {sim / demo:.2f}x the simulator's speed)")
    print(f"ratio demo with log / without: {logged / demo:6.3f}")
    try:
        allocs = bus_allocations()
    except RuntimeError as exc:
        print(f"allocations per frame: not counted ({exc})")
        return
    print("heap allocations per frame, send + receive:  Bus.send + Bus.recv   PythonCanIO send + poll")
    for name, label in (("inprocess", "in-process bus"), ("virtual", "python-can virtual bus")):
        print(f"  {label:<24}{allocs[name + '_bus']:18.2f}{allocs[name + '_io']:24.2f}")


def main() -> None:
    """Print every figure."""
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=20000)
    ap.add_argument("--hil-seconds", type=float, default=160.0)
    ap.add_argument("--demo-ratio", action="store_true", help="only the demo/simulator ratio and the allocations")
    ap.add_argument("--repeat", type=int, default=1, help="--demo-ratio: runs of each (the median counts)")
    ap.add_argument("--tick-breakdown", action="store_true", help="only where a lockstep tick's time goes")
    ap.add_argument("--compiled-trial", action="store_true", help="only the demo with parts compiled by mypyc")
    ap.add_argument("--alloc-child", type=int, default=0, help=argparse.SUPPRESS)
    ap.add_argument(
        "--bus-load",
        nargs="*",
        metavar="SCENARIO",
        default=None,
        help="only the bus load of each scenario (default: torque, velocity and hybrid kinds, paper and geared)",
    )
    args = ap.parse_args()
    if args.bus_load is not None:
        print_bus_load(args.bus_load or list(BUS_LOAD_SCENARIOS))
        return
    if args.compiled_trial:
        print_compiled_trial(args.repeat if args.repeat > 1 else 3)
        return
    if args.tick_breakdown:
        print_tick_breakdown(args.hil_seconds if args.hil_seconds != 160.0 else 40.0)
        return
    if args.alloc_child:
        print(json.dumps(_alloc_child(args.alloc_child)))
        return
    if args.demo_ratio:
        print_demo_ratio(args.repeat)
        return
    print(f"virtual bus: {bench_virtual(args.frames):,.0f} frames/s (send + receive)")
    print(f"in-process bus: {bench_virtual(args.frames, inprocess_buses):,.0f} frames/s (send + receive)")
    down, up = bench_slcan(min(args.frames, 5000))
    print(f"slcan over a pty: adapter -> python-can {down:,.0f} frames/s, python-can -> adapter {up:,.0f} frames/s")
    nominal, worst, counts = bus_load()
    print("bus load at 1 kHz control, 1 Mbit/s, from the frames of a 10 s lockstep paper-multi run:")
    for (side, dlc), n in sorted(counts.items()):
        print(f"  {side:<10} dlc {dlc}: {n / 10.0:8.1f} frames/s ({frame_bits(dlc)[0]}-{frame_bits(dlc)[1]} bits each)")
    print(f"  load: {nominal:.1f} % nominal, {worst:.1f} % worst case with bit stuffing")
    sc = load_scenario("paper-multi")
    t0 = time.perf_counter()
    res = run_lockstep(sc, duration=args.hil_seconds)
    hil_wall = time.perf_counter() - t0
    t0 = time.perf_counter()
    run_lockstep(sc, duration=args.hil_seconds, buses=virtual_buses())
    virtual_wall = time.perf_counter() - t0
    rig = LoopbackRig(sc)
    n = round(args.hil_seconds / sc.controller.period) + 1
    t0 = time.perf_counter()
    for k in range(n):
        rig.tick(k * sc.controller.period)
    rig_wall = time.perf_counter() - t0
    off = simulate(sc, duration=args.hil_seconds)
    print(f"paper-multi, {args.hil_seconds:g} s of robot time ({res.result}):")
    print(f"  lockstep HIL, in-process bus:      {hil_wall:6.2f} s wall, {args.hil_seconds / hil_wall:6.1f}x real time")
    rtf = args.hil_seconds / virtual_wall
    print(f"  lockstep HIL, python-can virtual:  {virtual_wall:6.2f} s wall, {rtf:6.1f}x real time")
    print(f"  in-memory frames (LoopbackRig):    {rig_wall:6.2f} s wall, {args.hil_seconds / rig_wall:6.1f}x real time")
    rtf = args.hil_seconds / off.wall_time
    print(f"  offline simulator:                 {off.wall_time:6.2f} s wall, {rtf:6.1f}x real time")
    print_demo_ratio(1)


if __name__ == "__main__":
    main()
