"""``wmr-rt log info|frames|plot|export FILE``: answer the usual questions about a run from its MCAP log.

All subcommands read unfinished files (a crashed or killed run) as far as they go and say so; a missing, empty,
truncated or non-MCAP file, an MCAP file that is not a flight log, and an output that cannot be written get a
one-line error naming it (exit 2), never a traceback; damaged chunks are listed and skipped (exit 3).
"""

from __future__ import annotations

import argparse
import re
import struct
import sys
from pathlib import Path
from typing import Any

import numpy as np

from wmr_rt.flightlog.reader import FlightLog, Frame, LogError, active_theta, load, position
from wmr_rt.odrive_can import AxisState, Cmd, ControlMode, InputMode, profile, split_id
from wmr_rt.outputs import OutputError, check_writable
from wmr_rt.step_record import COLUMNS, write_csv


def register(subparsers: Any) -> None:
    """Add ``log`` and its subcommands."""
    p: argparse.ArgumentParser = subparsers.add_parser("log", help="inspect an MCAP flight log")
    sub = p.add_subparsers(dest="log_command", metavar="SUBCOMMAND", required=True)
    info = sub.add_parser("info", help="duration, channels, rates, drops, bus load, misses, switches, errors")
    info.add_argument("file")
    info.set_defaults(func=cmd_info)
    fr = sub.add_parser("frames", help="a candump-like listing, decoded by the ODrive profile")
    fr.add_argument("file")
    fr.add_argument("--delta", action="store_true", help="timestamps as deltas to the previous frame")
    fr.add_argument("--filter", action="append", default=[], metavar="ID:MASK", help="hex id:mask (repeatable)")
    fr.add_argument("--protocol", choices=("0.5", "0.6"), default="0.6")
    fr.add_argument("--limit", type=int, default=0, help="at most this many lines (0: all)")
    fr.set_defaults(func=cmd_frames)
    ex = sub.add_parser("export", help="the step telemetry as CSV (the simulator's columns)")
    ex.add_argument("file")
    ex.add_argument("--csv", type=Path, required=True, metavar="OUT")
    ex.set_defaults(func=cmd_export)
    # Subcommands that live outside the controller package (``plot``: the paper's figures, in hil) register through
    # this entry-point group, so that wmr_rt imports nothing of theirs.
    from importlib.metadata import entry_points

    for ep in sorted(entry_points(group=LOG_COMMANDS), key=lambda e: e.name):
        ep.load()(sub)


LOG_COMMANDS = "wmr_rt.log_commands"


#: Exit status of a ``wmr-rt log`` command whose file had damaged chunks (reported, skipped; the rest was read).
EXIT_DAMAGED = 3


def load_for_cli(path: str) -> FlightLog:
    """Read a log for a command: notes on stderr for an unfinished file and for each damaged chunk."""
    log = load(path)
    if not log.finished:
        reason = f" ({log.problem})" if log.problem else ""
        print(f"note: {path} was never finished (a crashed or killed run); read what it holds{reason}", file=sys.stderr)
    for start, end, why in log.damaged:
        print(
            f"damaged: {path}: the chunk with the messages logged from {_when(start)} to {_when(end)} failed its "
            f"check ({why}) and was skipped",
            file=sys.stderr,
        )
    return log


def _when(t: float) -> str:
    """A log time [s since the epoch] as UTC with milliseconds."""
    import datetime

    try:
        stamp = datetime.datetime.fromtimestamp(t, tz=datetime.UTC)
    except (OverflowError, OSError, ValueError):  # a chunk header's damaged time
        return f"{t:.3f} s"
    return stamp.strftime("%Y-%m-%d %H:%M:%S.") + f"{stamp.microsecond // 1000:03d} UTC"


def _status(log: FlightLog) -> int:
    return EXIT_DAMAGED if log.damaged else 0


def _frame_bits(dlc: int) -> int:
    return 47 + 8 * dlc


def cmd_info(args: argparse.Namespace) -> int:
    """Print the run's summary."""
    try:
        log = load_for_cli(args.file)
    except LogError as exc:
        print(f"wmr-rt: error: {exc}", file=sys.stderr)
        return 2
    tel = log.telemetry
    t = tel["t"]
    duration = float(t[-1] - t[0]) if t.size > 1 else 0.0
    print(f"file: {log.path} ({'finished' if log.finished else 'NOT finished'})")
    print(f"duration: {duration:.3f} s of control ({t.size} steps)")
    for topic, n in sorted(log.counts.items()):
        rate = f"{n / duration:9.1f} /s" if duration > 0 else ""
        print(f"  {topic:<20} {n:8d} messages {rate}")
    dropped = log.metadata.get("wmr_rt.dropped", {})
    print(f"dropped records: telemetry {dropped.get('telemetry', '?')}, frames {dropped.get('frames', '?')}")
    if log.frames and duration > 0:
        bits = sum(_frame_bits(f.dlc) for f in log.frames)
        print(f"bus load (logged frames, 1 Mbit/s, no stuffing): {100.0 * bits / (duration * 1e6):.1f} %")
    period = float(np.median(np.diff(t))) if t.size > 1 and bool(np.all(np.isfinite(t))) else 0.0
    if period > 0:
        gaps = np.round(np.diff(t) / period) - 1
        late = tel["wake_lateness"]
        step_us = float(np.median(tel["step_duration"])) * 1e6
        print(
            f"deadline misses: {int(gaps[gaps > 0].sum())} skipped periods; wake lateness > 1 period "
            f"{int(np.count_nonzero(late > period))}; step duration median {step_us:.1f} us"
        )
    switches = [e for e in log.events if e[1] == "switch"]
    print(f"switching events: {len(switches)}")
    if t.size:
        x, y, which = position(log)
        err = np.hypot(tel["x_d"] - x, tel["y_d"] - y)
        print(f"tracking error |h~| ({which}): RMS {np.sqrt(np.mean(err**2)):.4e} m, peak {err.max():.4e} m")
        th = active_theta(log)
        if th.size:
            print(f"final theta_hat (model {int(tel['active_model'][-1])}): [{', '.join(f'{v:.4f}' for v in th[-1])}]")
    faults = [e for e in log.events if is_fault(e[1], e[2])]
    print(f"faults: {len(faults)}")
    for e in sorted(faults, key=lambda e: e[0]):
        print(f"  t={e[0]:.3f} s {e[1]}: {e[2]}")
    for e in log.events:
        if e[1] == "counters":
            print(f"loop counters: {e[2]}")
    return _status(log)


#: The texts of a run's ``end`` event that say it completed: the session's, and the offline simulator's (which
#: runs its whole duration; hil/simulator.py).
COMPLETED_END = re.compile(r"(end: )?completed|offline run of .*")


def is_fault(kind: str, text: str) -> bool:
    """Whether an event of the log is a fault: a safe stop, an injected fault, an error (a simulation that blew up),
    a status other than ok, or an end other than a completed run."""
    if kind in ("fault", "fault-injection", "error"):
        return True
    if kind == "status":
        return text != "status ok"
    return kind == "end" and COMPLETED_END.fullmatch(text) is None


def describe(can_id: int, data: bytes, proto: str) -> str:
    """A frame in words, by the ODrive CAN Simple profile."""
    node, cmd = split_id(can_id)
    p = profile(proto)
    try:
        c = Cmd(cmd)
    except ValueError:
        return f"node {node} cmd {cmd:#04x}"
    name = "_".join(w.capitalize() for w in c.name.split("_"))
    try:
        if c is Cmd.SET_INPUT_TORQUE:
            return f"node {node} Set_Input_Torque {struct.unpack_from('<f', data)[0]:.3f} Nm"
        if c is Cmd.GET_ENCODER_ESTIMATES:
            pos, vel = struct.unpack_from("<ff", data)
            return f"node {node} Get_Encoder_Estimates pos {pos:.4f} rev vel {vel:.4f} rev/s"
        if c is Cmd.HEARTBEAT:
            hb = p.decode_heartbeat(data)
            state = AxisState(hb.axis_state).name if hb.axis_state in AxisState._value2member_map_ else hb.axis_state
            return f"node {node} Heartbeat {state} errors {p.describe_errors(hb.axis_error)}"
        if c is Cmd.SET_AXIS_STATE:
            return f"node {node} Set_Axis_State {AxisState(struct.unpack_from('<I', data)[0]).name}"
        if c is Cmd.SET_CONTROLLER_MODE:
            cm, im = struct.unpack_from("<II", data)
            return f"node {node} Set_Controller_Mode {ControlMode(cm).name} {InputMode(im).name}"
    except (struct.error, ValueError):
        return f"node {node} {name} (malformed)"
    return f"node {node} {name}"


def _filters(specs: list[str]) -> list[tuple[int, int]]:
    out = []
    for s in specs:
        ident, _, mask = s.partition(":")
        try:
            out.append((int(ident, 16), int(mask or "7FF", 16)))
        except ValueError:
            raise LogError(f"--filter {s!r}: expected hex ID:MASK, e.g. 00E:01F") from None
    return out


def cmd_frames(args: argparse.Namespace) -> int:
    """candump-like listing."""
    try:
        flt = _filters(args.filter)  # before reading: a bad filter is the only line
        log = load_for_cli(args.file)
    except LogError as exc:
        print(f"wmr-rt: error: {exc}", file=sys.stderr)
        return 2
    prev = None
    shown = 0
    for f in log.frames:
        if flt and not any((f.can_id & m) == (i & m) for i, m in flt):
            continue
        ts = f.t - prev if (args.delta and prev is not None) else (0.0 if args.delta else f.t)
        prev = f.t
        hexdata = " ".join(f"{b:02X}" for b in f.data)
        arrow = "TX" if f.tx else "RX"
        text = describe(f.can_id, f.data, args.protocol)
        print(f"({ts:12.6f}) {f.channel} {arrow} {f.can_id:03X} [{f.dlc}] {hexdata:<23}  {text}")
        shown += 1
        if args.limit and shown >= args.limit:
            break
    return _status(log)


class LogRun:
    """A flight log seen through the simulator's record interface (for the figures and the CSV)."""

    def __init__(self, log: FlightLog) -> None:
        self.log = log
        tel = log.telemetry
        truth = log.truth["t"].size == tel["t"].size and tel["t"].size > 0
        # The step record's columns (wmr_rt.step_record): the controller's from the telemetry, the plant's true pose
        # from the truth channel of a simulation's log, else the odometry (a robot has no truth).
        self._cols: dict[str, np.ndarray] = {}
        for name in COLUMNS:
            if name in ("x", "y", "phi"):
                self._cols[name] = log.truth[name] if truth else tel[f"{name}_odo"]
            else:
                self._cols[name] = tel[name]
        n = log.n_models

        class _Bank:
            models = [(0.0, 0.0, 0.0)] * n

        class _Ctrl:
            bank = _Bank()

        class _Sc:
            name = log.path.stem
            controller = _Ctrl()

        self.scenario = _Sc()

    def col(self, name: str) -> np.ndarray:
        """One column by name."""
        return self._cols[name]


def cmd_export(args: argparse.Namespace) -> int:
    """CSV with the simulator's columns."""
    check_writable(args.csv, "CSV")  # before reading: a bad output is refused at once (OutputError: exit 2)
    try:
        run = LogRun(load_for_cli(args.file))
    except LogError as exc:
        print(f"wmr-rt: error: {exc}", file=sys.stderr)
        return 2
    cols = [run.col(c) for c in COLUMNS]
    try:
        n = write_csv(args.csv, zip(*cols, strict=True))
    except OSError as exc:  # a full disk, /dev/full, a quota
        raise OutputError(f"CSV {args.csv}: {exc.strerror or exc}") from None
    print(f"wrote {n} rows to {args.csv}")
    return _status(run.log)


__all__ = ["Frame", "register"]
