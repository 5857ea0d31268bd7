"""The plant emulator as its own process: two emulated ODrive axes and the plant, in real time.

    python -m hil.emulator_main --scenario paper-multi --slcan-pty [--summary FILE]
    python -m hil.emulator_main --scenario paper-multi --socketcan vcan0
    python -m hil.emulator_main --scenario paper-multi --socketcan vcan0 --lockstep vcan1 [--truth FILE.npy]

With ``--slcan-pty`` it prints ``SLCAN_PTY /dev/pts/N`` (the adapter a controller opens with python-can's
``slcan`` interface) and runs until SIGTERM or SIGINT; then it writes a JSON summary (true pose of Pa, axis
states and errors, frame counts) to ``--summary`` or stdout. With ``--lockstep SYNC_CHANNEL`` its time is the
controller's (see :mod:`hil.lockstep_sync`; the controller side is :func:`hil.hil_run.run_lockstep_remote`): it
prints ``LOCKSTEP vcan0 vcan1``, serves until the controller's FINISH, and can save the true pose of Pa at every
period as an (n, 4) array [t, x, y, phi] with ``--truth``.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from types import FrameType

from hil.emulator import DriveEmulator, Emit, PythonCanPort, RealtimeEmulator
from hil.faults import FaultInjector, FaultSpec, parse_fault
from hil.scenario import Scenario, load_scenario
from hil.slcan_server import SlcanPty
from wmr_rt.odrive_can import Version


@contextlib.contextmanager
def spawned(*args: str, ready: str, new_session: bool = False) -> Iterator[tuple[subprocess.Popen[str], str]]:
    """``python -m hil.emulator_main ARGS`` as a child process, once it has printed its ready line (``SLCAN_PTY
    /dev/pts/N``, ``SOCKETCAN vcan0``, ``LOCKSTEP ...``): yields the process and that line; at exit it is sent
    SIGTERM (SIGKILL after 10 s) and reaped. ``new_session``: its own process group (to kill it as a whole)."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "hil.emulator_main", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=new_session,
        cwd=Path(__file__).resolve().parents[1],
    )
    try:
        assert proc.stdout is not None
        line = proc.stdout.readline().strip()
        if not line.startswith(ready):
            proc.kill()
            err = proc.communicate(timeout=10)[1]
            raise RuntimeError(f"the emulator process did not start (said {line!r}): {err.strip()[-500:]}")
        yield proc, line
    finally:
        if proc.poll() is None:
            proc.terminate()
        try:
            proc.communicate(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.communicate(timeout=10)


def main() -> int:
    """Run the emulator until told to stop."""
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenario", default="paper-multi")
    ap.add_argument("--protocol", choices=("0.5", "0.6"), default="0.6")
    where = ap.add_mutually_exclusive_group(required=True)
    where.add_argument("--slcan-pty", action="store_true", help="present an slcan adapter on a pseudo-terminal")
    where.add_argument("--socketcan", metavar="CHANNEL", help="join a SocketCAN interface (vcan0)")
    ap.add_argument("--lockstep", metavar="SYNC_CHANNEL", help="lockstep: time from the controller on this channel")
    ap.add_argument(
        "--fault",
        action="append",
        default=[],
        metavar="KIND[:key=value,...]",
        help="inject a fault (repeatable, see hil.faults), e.g. silent:node=1,start=5; added to the scenario's",
    )
    ap.add_argument("--truth", default=None, help="lockstep: save the true pose at every period here (.npy)")
    ap.add_argument("--summary", default=None, help="write the JSON summary here at exit")
    ap.add_argument("--watchdog", type=float, default=0.1, help="axis watchdog timeout [s] (0: off)")
    ap.add_argument(
        "--encoder-period",
        type=float,
        default=None,
        help="Get_Encoder_Estimates period [s] (default: the control period; 5 ms with --slcan-pty: "
        "python-can's slcan parses byte by byte through pyserial, ~70 us per frame here, so 400 frames/s keep "
        "its receive cost near 3 % of a 1 ms period)",
    )
    args = ap.parse_args()

    sc = load_scenario(args.scenario)
    stop = threading.Event()

    def on_signal(signum: int, frame: FrameType | None) -> None:
        stop.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    version = Version(args.protocol)
    if args.lockstep:
        if not args.socketcan:
            ap.error("--lockstep needs --socketcan CHANNEL (the control channel)")
        return _lockstep(args, sc, version)
    faults = (*sc.faults, *(parse_fault(text) for text in args.fault))
    if args.slcan_pty:
        pty = SlcanPty()
        enc = 0.005 if args.encoder_period is None else args.encoder_period
        emit, inj = _faulty(faults, pty.emit)
        emu = DriveEmulator(sc, emit, version=version, watchdog_timeout=args.watchdog, encoder_period=enc)
        pty.sink = _attach(inj, emu).on_frame
        pump = pty.pump
        print(f"SLCAN_PTY {pty.path}", flush=True)

        def counts() -> dict[str, object]:
            return {"frames_in": pty.frames_in, "frames_out": pty.frames_out, "commands": pty.commands}

    else:
        import can

        bus = can.Bus(interface="socketcan", channel=args.socketcan)
        port = PythonCanPort(bus)
        emit, inj = _faulty(faults, port.emit)
        emu = DriveEmulator(
            sc, emit, version=version, watchdog_timeout=args.watchdog, encoder_period=args.encoder_period
        )
        port.emulator = _attach(inj, emu)  # type: ignore[assignment]
        pump = port.pump
        print(f"SOCKETCAN {args.socketcan}", flush=True)

        def counts() -> dict[str, object]:
            return {"frames_in": port.frames_in, "frames_out": port.frames_out}

    rt = RealtimeEmulator(_attach(inj, emu), pump)  # type: ignore[arg-type]
    rt.start()
    while not stop.is_set() and rt.thread.is_alive():
        stop.wait(0.05)
    rt.stop()
    time.sleep(0.01)
    _write_summary(args.summary, emu, {**counts(), "max_gap": rt.max_gap})
    return 0


def _faulty(faults: tuple[FaultSpec, ...], emit: Emit) -> tuple[Emit, FaultInjector | None]:
    """The axes' emit, through a fault injector when there are faults (loop time 0: the first torque command
    to armed drives, since this process cannot see the controller's clock)."""
    if not faults:
        return emit, None
    inj = FaultInjector(faults, emit, auto_arm=True)
    return inj.to_robot, inj


def _attach(inj: FaultInjector | None, emu: DriveEmulator) -> DriveEmulator | FaultInjector:
    if inj is None:
        return emu
    if inj.emulator is None:
        inj.attach(emu)
    return inj


def _write_summary(path: str | None, emu: DriveEmulator, counts: dict[str, object]) -> None:
    p = emu.plant
    summary = {
        "true_pose": [p.x, p.y, p.phi],
        "time": emu.now,
        "axes": [
            {"node_id": a.node_id, "state": a.state.name, "error": a.error, "frames_in": a.frames_in} for a in emu.axes
        ],
        **counts,
    }
    text = json.dumps(summary)
    if path:
        with open(path, "w") as fh:
            fh.write(text)
    else:
        print(text, flush=True)


def _lockstep(args: argparse.Namespace, sc: Scenario, version: Version) -> int:
    import can
    import numpy as np

    from hil.lockstep_sync import LockstepError, serve

    control = can.Bus(interface="socketcan", channel=args.socketcan)
    sync = can.Bus(interface="socketcan", channel=args.lockstep)
    try:
        port = PythonCanPort(control)
        emit, inj = _faulty((*sc.faults, *(parse_fault(text) for text in args.fault)), port.emit)
        emu = DriveEmulator(
            sc, emit, version=version, watchdog_timeout=args.watchdog, encoder_period=args.encoder_period
        )
        target = _attach(inj, emu)
        port.emulator = target  # type: ignore[assignment]
        print(f"LOCKSTEP {args.socketcan} {args.lockstep}", flush=True)
        try:
            res = serve(target, port, sync)  # type: ignore[arg-type]
        except LockstepError as exc:
            print(f"emulator: lockstep failed: {exc}", file=sys.stderr, flush=True)
            return 1
        if args.truth:
            np.save(args.truth, np.array(res.truth, dtype=float).reshape(-1, 4))
        _write_summary(args.summary, emu, {"frames_in": port.frames_in, "frames_out": port.frames_out})
        return 0
    finally:
        control.shutdown()
        sync.shutdown()


if __name__ == "__main__":
    sys.exit(main())
