"""``wmr-rt log info|frames|plot|export FILE``: answer the usual questions about a run from its MCAP log.

``info`` answers from the summary (counts, duration, metadata, drops) and the message indexes (the events, the
first and last steps), with every chunk's CRC checked (by the data section's own CRC when the file has one) and
nothing decoded beyond those messages; ``info --full`` reads every message for the whole-run statistics (bus load,
deadline misses, step duration, tracking error), also chunk by chunk into streaming estimators
(:mod:`wmr_rt.flightlog.reader.stats`: the medians and p99s to 1 %, counts, means, maxima and RMS exact). ``frames`` and
``export`` stream chunk by chunk: memory stays bounded whatever the file's size, and ``frames --limit N`` stops
after N frames.

All subcommands read unfinished files (a crashed or killed run) as far as they go and say so; a missing, empty,
truncated or non-MCAP file, an MCAP file that is not a flight log, and an output that cannot be written get a
one-line error naming it (exit 2), never a traceback; damaged chunks are listed and skipped (exit 3).
"""

from __future__ import annotations

import argparse
import heapq
import math
import operator
import re
import struct
import sys
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from wmr_rt.cli.args import int_range_arg
from wmr_rt.cli.outputs import OutputError, check_writable
from wmr_rt.drive.cia402 import describe_frame as describe_cia402
from wmr_rt.drive.odrive_can import NAMES_05, AxisState, Cmd, ControlMode, InputMode, Version, profile, split_id
from wmr_rt.flightlog.producer.step_record import COLUMNS, write_csv
from wmr_rt.flightlog.producer.telemetry import SCALARS, SERIAL_NODE
from wmr_rt.flightlog.reader.reader import (
    FRAME_TOPICS,
    FlightLog,
    Frame,
    LogError,
    LogFile,
    Telemetry,
    check_readable,
    load,
    theta_of_active,
)
from wmr_rt.flightlog.reader.stats import LogHistogram
from wmr_rt.flightlog.recorder import TOPIC_EVENTS, TOPIC_SERIAL, TOPIC_TELEMETRY, TOPIC_TRUTH


def register(subparsers: Any) -> None:
    """Add ``log`` and its subcommands."""
    p: argparse.ArgumentParser = subparsers.add_parser("log", help="inspect an MCAP flight log")
    sub = p.add_subparsers(dest="log_command", metavar="SUBCOMMAND", required=True)
    info = sub.add_parser("info", help="duration, channels, rates, drops, bus load, misses, switches, errors")
    info.add_argument("file")
    info.add_argument(
        "--full",
        action="store_true",
        help="read every message: also bus load, deadline misses, feedback age (p50/p99/max), torque feed-forward,"
        " tracking error",
    )
    info.add_argument(
        "--no-verify", action="store_true", help="trust the file: skip the CRC check of the chunks not read"
    )
    info.set_defaults(func=cmd_info)
    fr = sub.add_parser(
        "frames", help="a candump-like listing, decoded by the ODrive profile, with the serial port's lines (ASCII)"
    )
    fr.add_argument("file")
    fr.add_argument("--delta", action="store_true", help="timestamps as deltas to the previous frame")
    fr.add_argument(
        "--filter", action="append", default=[], metavar="ID:MASK", help="hex CAN id:mask (repeatable; no serial lines)"
    )
    fr.add_argument(
        "--protocol",
        choices=("0.5", "0.6", "cia402"),
        default=None,
        help="how to name the frames: CAN Simple 0.5 or 0.6, or CANopen CiA 402 (default: the [drive] of the robot"
        " configuration the log recorded; 0.6 when it recorded none)",
    )
    fr.add_argument(
        "--limit", type=int_range_arg(0, None, "line count"), default=0, help="at most this many lines (0: all)"
    )
    fr.set_defaults(func=cmd_frames)
    ex = sub.add_parser(
        "export", help="the step telemetry as CSV (the simulator's columns; --telemetry: every telemetry field)"
    )
    ex.add_argument("file")
    ex.add_argument("--csv", type=Path, required=True, metavar="OUT")
    ex.add_argument(
        "--telemetry",
        action="store_true",
        help="every telemetry field as the log holds it (the step record's controller and loop fields: the loop's"
        " timing, the feedback ages, the drives' torque feed-forward) instead of the simulator's columns",
    )
    ex.set_defaults(func=cmd_export)
    # Subcommands that live outside the controller package (``plot``: the paper's figures, in hil) register through
    # this entry-point group, so that wmr_rt imports nothing of theirs.
    from importlib.metadata import entry_points

    for ep in sorted(entry_points(group=LOG_COMMANDS), key=lambda e: e.name):
        ep.load()(sub)


LOG_COMMANDS = "wmr_rt.log_commands"


#: Exit status of a ``wmr-rt log`` command whose file had damaged chunks (reported, skipped; the rest was read).
EXIT_DAMAGED = 3


def load_for_cli(path: str, frames: bool = True) -> FlightLog:
    """Read a whole log into memory for a command (``frames=False``: without its CAN frames): notes on stderr for an
    unfinished file and for each damaged chunk."""
    log = load(path, frames=frames)
    _notes(path, log.finished, log.problem, log.damaged, log.damage_notes)
    return log


def _notes(
    path: str | Path, finished: bool, problem: str, damaged: list[tuple[float, float, str]], others: list[str]
) -> int:
    """The notes of a read on stderr: the file was never finished, chunks and records that were damaged; the exit
    status they make (:data:`EXIT_DAMAGED` or 0)."""
    if not finished:
        reason = f" ({problem})" if problem else ""
        print(f"note: {path} was never finished (a crashed or killed run); read what it holds{reason}", file=sys.stderr)
    for start, end, why in damaged:
        print(
            f"damaged: {path}: the chunk with the messages logged from {_when(start)} to {_when(end)} failed its "
            f"check ({why}) and was skipped",
            file=sys.stderr,
        )
    for note in others:
        print(f"damaged: {path}: {note}", file=sys.stderr)
    return EXIT_DAMAGED if damaged or others else 0


def _done(log: LogFile) -> int:
    return _notes(log.path, log.finished, log.problem, log.damaged, log.damage_notes)


def _when(t: float) -> str:
    """A log time [s since the epoch] as UTC with milliseconds."""
    import datetime

    try:
        stamp = datetime.datetime.fromtimestamp(t, tz=datetime.UTC)
    except (OverflowError, OSError, ValueError):  # a chunk header's damaged time
        return f"{t:.3f} s"
    return stamp.strftime("%Y-%m-%d %H:%M:%S.") + f"{stamp.microsecond // 1000:03d} UTC"


def _status(log: FlightLog) -> int:
    return EXIT_DAMAGED if log.damaged or log.damage_notes else 0


def _frame_bits(dlc: int) -> int:
    return 47 + 8 * dlc


@dataclass
class _Info:
    """What ``log info`` prints, gathered from the summary or from a walk of every chunk."""

    counts: dict[str, int]
    steps: int = 0
    t_first: float = 0.0
    t_last: float = 0.0
    last_active: int = 0
    last_theta: np.ndarray = field(default_factory=lambda: np.zeros(0))
    n_models: int = 0
    events: list[tuple[float, str, str]] = field(default_factory=list)
    checked: str = ""
    full: _Full | None = None

    def add_telemetry(self, tel: Telemetry) -> None:
        if not len(tel):
            return
        t = tel.col("t")
        if not self.steps:
            self.t_first = float(t[0])
        self.steps += len(tel)
        self.t_last = float(t[-1])
        self.last_active = int(tel.col("active_model")[-1])
        self.last_theta = tel.theta_hat[-1]
        self.n_models = int(tel.cost.shape[1])


@dataclass
class _Full:
    """Whole-run statistics of ``info --full``, accumulated batch by batch in memory flat in the file's size: the
    tick intervals, step durations, wake latenesses and feedback ages [us] in :class:`LogHistogram` estimators
    (percentiles to 1 %, counts, min, max exact), the tracking errors as sums (RMS and peak exact)."""

    bits: int = 0
    frames: int = 0
    steps: int = 0
    t_finite: bool = True
    t_last: float = math.nan
    interval: LogHistogram = field(default_factory=LogHistogram)  # [us] t[i] - t[i-1]
    lateness: LogHistogram = field(default_factory=LogHistogram)  # [us]
    duration: LogHistogram = field(default_factory=LogHistogram)  # [us]
    age_right: LogHistogram = field(default_factory=LogHistogram)  # [us] the feedback's age per step
    age_left: LogHistogram = field(default_factory=LogHistogram)
    # [N m] the torque feed-forward the drives received (kind "hybrid"): sum of squares, peak |.|, n per wheel
    ff_right: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    ff_left: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    odo: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])  # sum of squares, peak, n
    true: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    _ref: list[np.ndarray] = field(default_factory=list)  # x_d, y_d of steps not yet paired with a true pose
    _pose: list[np.ndarray] = field(default_factory=list)  # true x, y not yet paired with a step
    truth_rows: int = 0

    def add(self, tel: Telemetry | None, truth: np.ndarray | None, frames: Any) -> None:
        if frames is not None and len(frames):
            self.frames += len(frames)
            self.bits += int(47 * len(frames) + 8 * frames.dlc.astype(np.int64).sum())
        if tel is not None and len(tel):
            t = tel.col("t")
            self.steps += len(t)
            self.t_finite = self.t_finite and bool(np.all(np.isfinite(t)))
            if self.t_finite:
                self.interval.add(
                    np.diff(np.concatenate([[self.t_last], t]) if math.isfinite(self.t_last) else t) * 1e6
                )
            self.t_last = float(t[-1])
            self.lateness.add(tel.col("wake_lateness") * 1e6)
            self.duration.add(tel.col("step_duration") * 1e6)
            self.age_right.add(tel.col("feedback_age_right"))
            self.age_left.add(tel.col("feedback_age_left"))
            for acc, name in ((self.ff_right, "tau_ff_right"), (self.ff_left, "tau_ff_left")):
                ff = tel.col(name)
                _accumulate(acc, np.abs(ff[np.isfinite(ff)]))
            ref = np.stack([tel.col("x_d"), tel.col("y_d")], axis=1)
            _accumulate(self.odo, np.hypot(ref[:, 0] - tel.col("x_odo"), ref[:, 1] - tel.col("y_odo")))
            self._ref.append(ref)
        if truth is not None and len(truth):
            self.truth_rows += len(truth)
            self._pose.append(truth[:, 1:3])
        ref = np.concatenate(self._ref) if self._ref else np.zeros((0, 2))
        pose = np.concatenate(self._pose) if self._pose else np.zeros((0, 2))
        n = min(len(ref), len(pose))
        if n:
            _accumulate(self.true, np.hypot(ref[:n, 0] - pose[:n, 0], ref[:n, 1] - pose[:n, 1]))
        self._ref = [ref[n:]]
        self._pose = [pose[n:]]


def _accumulate(acc: list[float], err: np.ndarray) -> None:
    if err.size:
        acc[0] += float(np.sum(err**2))
        acc[1] = max(acc[1], float(err.max()))
        acc[2] += err.size


def _info_from_summary(log: LogFile, verify: bool) -> _Info | None:
    """``info`` from a finished file's summary and indexes (None: it cannot be answered so, or the file turned
    out damaged: then every chunk is walked)."""
    counts = log.summary_counts()
    cis = log.chunk_indexes()
    if counts is None or any(not ci.message_index_offsets for ci in cis):
        return None  # no statistics, or chunks without message indexes: only a walk can tell
    log.check_foreign()
    per_channel = log.channel_counts()
    ours = {cid: ch for cid, ch in log.channels.items() if ch.topic in counts and per_channel.get(cid)}
    needs: dict[int, dict[int, str]] = {}
    firsts: set[int] = set()
    for ci in cis:  # every channel's first message (it must decode), every event, the last step
        for cid in ci.message_index_offsets:
            if cid not in ours:
                continue
            if ours[cid].topic == TOPIC_EVENTS:
                needs.setdefault(ci.chunk_start_offset, {})[cid] = "all"
            elif cid not in firsts:
                firsts.add(cid)
                needs.setdefault(ci.chunk_start_offset, {})[cid] = "first"
    for cid, ch in ours.items():
        if ch.topic == TOPIC_TELEMETRY:
            last = [ci for ci in cis if cid in ci.message_index_offsets][-1]
            need = needs.setdefault(last.chunk_start_offset, {})
            need[cid] = "all" if need.get(cid) in ("first", "all") else "last"
    info = _Info(counts=counts)
    for batch in log.indexed(needs, set(counts), check=verify):
        if batch.telemetry is not None and len(batch.telemetry):
            tel = batch.telemetry
            if not info.steps:
                info.t_first = float(tel.col("t")[0])
            info.steps = 1
            info.t_last = float(tel.col("t")[-1])
            info.last_active = int(tel.col("active_model")[-1])
            info.last_theta = tel.theta_hat[-1]
            info.n_models = int(tel.cost.shape[1])
        info.events.extend(batch.events)
    if log.damaged or log.damage_notes:
        return None
    info.steps = counts.get(TOPIC_TELEMETRY, 0)
    if not verify:
        info.checked = "from the summary and indexes; the chunks' CRCs not checked (--no-verify)"
    elif log.has_data_crc:
        info.checked = "from the summary and indexes; checked: the summary's and the data section's CRCs"
    else:
        info.checked = f"from the summary and indexes; checked: the summary's CRC and every chunk's ({len(cis)})"
    return info


def _info_from_walk(log: LogFile, full: bool, verify: bool = True) -> _Info:
    """``info`` (and ``info --full``) from every chunk."""
    info = _Info(counts={}, full=_Full() if full else None)
    if verify and log.has_data_crc:
        log.verify()  # the data section's CRC: a failure outside the chunks is noted as export notes it
    topics = {TOPIC_TELEMETRY, TOPIC_EVENTS} | ({TOPIC_TRUTH, *FRAME_TOPICS} if full else set())
    for batch in log.batches(topics):
        for k, v in batch.counts.items():
            info.counts[k] = info.counts.get(k, 0) + v
        if batch.telemetry is not None:
            info.add_telemetry(batch.telemetry)
        info.events.extend(batch.events)
        if info.full is not None:
            info.full.add(batch.telemetry, batch.truth, batch.frames)
    check_readable(log, info.counts)
    info.checked = (
        ""
        if full
        else "every chunk read; --full adds bus load, deadline misses, feedback age, torque feed-forward, tracking"
        " error"
    )
    return info


def cmd_info(args: argparse.Namespace) -> int:
    """Print the run's summary."""
    try:
        with LogFile(args.file) as log:
            info = None if args.full or log.summary is None else _info_from_summary(log, not args.no_verify)
        if info is None:
            with LogFile(args.file) as log:
                info = _info_from_walk(log, args.full, not args.no_verify)
    except LogError as exc:
        print(f"wmr-rt: error: {exc}", file=sys.stderr)
        return 2
    duration = info.t_last - info.t_first if info.steps > 1 else 0.0
    print(f"file: {log.path} ({'finished' if log.finished else 'NOT finished'})")
    print(f"duration: {duration:.3f} s of control ({info.steps} steps)")
    for topic, n in sorted(info.counts.items()):
        rate = f"{n / duration:9.1f} /s" if duration > 0 else ""
        print(f"  {topic:<20} {n:8d} messages {rate}")
    dropped = log.metadata.get("wmr_rt.dropped", {})
    serial = f", serial lines {dropped['serial']}" if "serial" in dropped else ""  # a session with a serial port
    print(f"dropped records: telemetry {dropped.get('telemetry', '?')}, frames {dropped.get('frames', '?')}{serial}")
    full = info.full
    if full is not None:
        _print_full(full, duration)
    switches = [e for e in info.events if e[1] == "switch"]
    print(f"switching events: {len(switches)}")
    if full is not None and full.steps:
        acc, which = (full.true, "true pose") if full.truth_rows == info.steps else (full.odo, "odometry")
        if acc[2]:
            print(f"tracking error |h~| ({which}): RMS {np.sqrt(acc[0] / acc[2]):.4e} m, peak {acc[1]:.4e} m")
    if info.steps and info.n_models:
        th = theta_of_active(np.array([info.last_active]), info.last_theta[None, :], info.n_models)
        if th.size:
            print(f"final theta_hat (model {info.last_active}): [{', '.join(f'{v:.4f}' for v in th[-1])}]")
    faults = [e for e in info.events if is_fault(e[1], e[2])]
    print(f"faults: {len(faults)}")
    for e in sorted(faults, key=lambda e: e[0]):
        print(f"  t={e[0]:.3f} s {e[1]}: {e[2]}")
    for e in info.events:
        if e[1] == "counters":
            print(f"loop counters: {e[2]}")
    if info.checked:
        print(f"({info.checked})")
    return _done(log)


def _print_full(full: _Full, duration: float) -> None:
    if full.frames and duration > 0:
        print(f"bus load (logged frames, 1 Mbit/s, no stuffing): {100.0 * full.bits / (duration * 1e6):.1f} %")
    # The period: the median tick interval (to 1 %); the skipped periods and late wakes counted against it from
    # the same bins (exact but for intervals within 1 % of a half-period, latenesses within 2 % of the period).
    period = full.interval.percentile(50.0) if full.steps > 1 and full.t_finite else 0.0
    if period > 0:
        print(
            f"deadline misses: {full.interval.steps_over(period)} skipped periods; wake lateness > 1 period "
            f"{full.lateness.count_above(period)}; step duration median {full.duration.percentile(50.0):.1f} us"
        )
    print(feedback_age_line(full.age_right, full.age_left))
    print(feed_forward_line(full.ff_right, full.ff_left))


def feedback_age_line(right: LogHistogram, left: LogHistogram) -> str:
    """``info --full``'s line on the age of the encoder estimates the steps used [us]: p50, p99 (to 1 %, see
    :mod:`wmr_rt.flightlog.reader.stats`) and max (exact) per wheel over the steps that measured it (NaN: no bus, the
    offline simulator)."""
    parts = []
    for side, h in (("right", right), ("left", left)):
        if h.n:
            parts.append(f"{side} p50 {h.percentile(50.0):.1f} p99 {h.percentile(99.0):.1f} max {h.max:.1f}")
    if not parts:
        return "feedback age [us]: not measured (no bus)"
    return f"feedback age [us] (tick start less the encoder estimate's receive time): {'; '.join(parts)}"


def feed_forward_line(right: list[float], left: list[float]) -> str:
    """``info --full``'s line on the torque feed-forward the drives received [N m at the wheel] (kind "hybrid",
    ``tau_ff_right``/``tau_ff_left``): RMS and peak |.| per wheel, from (sum of squares, peak, count) over the steps
    that recorded it (NaN: no drive; a log from before the field has none)."""
    if not right[2] and not left[2]:
        return "torque feed-forward [N m]: not recorded (no drive, or a log from before the field)"
    if right[1] == 0.0 and left[1] == 0.0:
        return "torque feed-forward [N m]: 0 on every step (not kind hybrid)"
    parts = [
        f"{side} RMS {math.sqrt(acc[0] / acc[2]):.4f} peak {acc[1]:.4f}"
        for side, acc in (("right", right), ("left", left))
        if acc[2]
    ]
    return f"torque feed-forward [N m] (the drives received, at the wheel): {'; '.join(parts)}"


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
    if p.version is Version.V0_5 and cmd in NAMES_05:
        name = NAMES_05[cmd]  # the ids whose meaning changed in 0.6
    try:
        if c is Cmd.SET_INPUT_TORQUE:
            return f"node {node} Set_Input_Torque {struct.unpack_from('<f', data)[0]:.3f} Nm"
        if c is Cmd.SET_INPUT_VEL:
            vel, ff = struct.unpack_from("<ff", data)
            return f"node {node} Set_Input_Vel {vel:.4f} rev/s ff {ff:.3f} Nm"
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


def recorded_protocol(log: LogFile) -> str:
    """How the log's frames are named (``log frames``): the ``[drive]`` of the robot configuration the session
    recorded in the log's metadata (``config:NAME``): ``"cia402"``, or the CAN Simple version (``"0.5"``,
    ``"0.6"``); ``"0.6"`` when none is recorded or it cannot be read."""
    import tomllib

    for name, meta in log.metadata.items():
        if not name.startswith("config:"):
            continue
        try:
            drive = tomllib.loads(meta.get("contents", "")).get("drive", {})
        except tomllib.TOMLDecodeError:
            continue
        if not isinstance(drive, dict) or not ("protocol" in drive or "version" in drive):
            continue
        proto = str(drive.get("protocol", "cansimple"))
        if proto == "cia402":
            return "cia402"
        if proto in ("0.5", "0.6"):
            return proto
        return str(drive.get("version", "0.6")) if str(drive.get("version", "0.6")) in ("0.5", "0.6") else "0.6"
    return "0.6"


def _filters(specs: list[str]) -> list[tuple[int, int]]:
    out = []
    for s in specs:
        ident, _, mask = s.partition(":")
        try:
            out.append((int(ident, 16), int(mask or "7FF", 16)))
        except ValueError:
            raise LogError(f"--filter {s!r}: expected hex ID:MASK, e.g. 00E:01F") from None
    return out


class _SerialLine:
    """A serial line of a log written before the serial channel, put together from its pieces in the CAN frame
    channels (up to 8 bytes each, ids 0x800 + the piece's index: the telemetry's SERIAL_NODE), then listed as
    text."""

    def __init__(self, out: list[tuple[float, str]]) -> None:
        self.out = out
        self.t = 0.0
        self.head = ""
        self.text = b""

    def done(self) -> None:
        if self.head:
            self.out.append((self.t, f"{self.head} {self.text.decode('ascii', 'backslashreplace')!r}\n"))
        self.head = ""
        self.text = b""


def serial_text(line: bytes) -> str:
    """A serial line as ``log frames`` shows it: its bytes as a Python literal (a reply's ``\\r`` shown)."""
    return repr(line.decode("ascii", "backslashreplace"))


def cmd_frames(args: argparse.Namespace) -> int:
    """candump-like listing, streamed chunk by chunk: the CAN frames and the serial port's lines (``/serial/lines``;
    in logs written before it, the frame channels' 0x800 pieces) in time order. A ``--filter`` selects CAN ids:
    serial lines, which have none, are then left out (the old logs' pieces go by their 0x800 ids)."""
    try:
        flt = _filters(args.filter)  # before reading: a bad filter is the only line
        log = LogFile(args.file)
    except LogError as exc:
        print(f"wmr-rt: error: {exc}", file=sys.stderr)
        return 2
    with log:
        try:
            log.check_foreign()
            protocol = args.protocol or recorded_protocol(log)
            counts: dict[str, int] = {}
            prev: float | None = None
            shown = 0
            for batch in log.batches((*FRAME_TOPICS, TOPIC_SERIAL)):
                for k, v in batch.counts.items():
                    counts[k] = counts.get(k, 0) + v
                fr = batch.frames
                entries: list[tuple[float, str]] = []  # (log time, its line)
                if fr is not None and len(fr):
                    if flt:
                        keep = np.zeros(len(fr), bool)
                        for i, m in flt:
                            keep |= (fr.can_id & m) == (i & m)
                        fr = fr.take(keep)
                    serial = _SerialLine(entries)
                    for f in fr.rows():
                        if f.can_id >> 5 == SERIAL_NODE:  # a piece of a serial line (an old log's ASCII port)
                            if f.can_id & 0x1F == 0:
                                serial.done()
                                serial.t = f.t
                                serial.head = f"{f.channel} {'TX' if f.tx else 'RX'} serial"
                            serial.text += bytes(f.data[: f.dlc])
                            if f.dlc < 8:
                                serial.done()
                            continue
                        serial.done()
                        hexdata = " ".join(f"{b:02X}" for b in f.data)
                        arrow = "TX" if f.tx else "RX"
                        data = bytes(f.data[: f.dlc])
                        text = (
                            describe_cia402(f.can_id, data)
                            if protocol == "cia402"
                            else describe(f.can_id, data, protocol)
                        )
                        entries.append((f.t, f"{f.channel} {arrow} {f.can_id:03X} [{f.dlc}] {hexdata:<23}  {text}\n"))
                    serial.done()
                if batch.serial and not flt:
                    lines = [
                        (s.t, f"{s.port} {'TX' if s.tx else 'RX'} serial {serial_text(s.data)}\n") for s in batch.serial
                    ]
                    entries = list(heapq.merge(entries, lines, key=operator.itemgetter(0))) if entries else lines
                if args.limit:
                    entries = entries[: args.limit - shown]
                out: list[str] = []
                for t, text in entries:
                    ts = t - prev if (args.delta and prev is not None) else (0.0 if args.delta else t)
                    prev = t
                    out.append(f"({ts:12.6f}) {text}")
                sys.stdout.write("".join(out))
                shown += len(entries)
                if args.limit and shown >= args.limit:
                    counts = counts or {"": 1}  # stopped early: what was read had frames
                    break
            check_readable(log, counts)
        except LogError as exc:
            print(f"wmr-rt: error: {exc}", file=sys.stderr)
            return 2
        return _done(log)


class LogRun:
    """A flight log seen through the simulator's record interface (for the figures and the CSV)."""

    def __init__(self, log: FlightLog) -> None:
        self.log = log
        tel = log.telemetry
        truth = log.truth["t"].size == tel["t"].size and tel["t"].size > 0
        # The step record's columns (wmr_rt.flightlog.producer.step_record): the controller's from the telemetry, the
        # plant's true pose from the truth channel of a simulation's log, else the odometry (a robot has no truth).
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


#: Telemetry rows written to the CSV at a time (the rows of a chunk, at most).
EXPORT_ROWS = 4096
_SCALAR = {name: i for i, name in enumerate(SCALARS)}


def cmd_export(args: argparse.Namespace) -> int:
    """CSV with the simulator's columns, streamed chunk by chunk."""
    check_writable(args.csv, "CSV")  # before reading: a bad output is refused at once (OutputError: exit 2)
    try:
        log = LogFile(args.file)
    except LogError as exc:
        print(f"wmr-rt: error: {exc}", file=sys.stderr)
        return 2
    with log:
        written = False
        try:
            log.check_foreign()
            # The true pose of a simulation's log, when it has one per step, else the odometry (a robot has no
            # truth): decided from the counts before the first row (the summary's, if the file checks out at
            # once; else a walk that counts the messages of every chunk).
            counts = log.summary_counts() if log.verified_at_once() else None
            if counts is None:
                counts = {}
                for batch in log.batches(()):
                    for k, v in batch.counts.items():
                        counts[k] = counts.get(k, 0) + v
            check_readable(log, counts)
            if args.telemetry:  # the telemetry's own fields, step by step: no true pose to pair
                written = True
                n = write_csv(args.csv, _telemetry_rows(log), SCALARS)
                print(f"wrote {n} rows to {args.csv}")
                return _done(log)
            steps = counts.get(TOPIC_TELEMETRY, 0)
            truths = counts.get(TOPIC_TRUTH, 0)
            use_truth = steps > 0 and truths == steps
            # A simulation's log whose true poses and steps no longer pair (damaged chunks): x, y, phi are NaN,
            # never the odometry under the true pose's header.
            no_pose = steps > 0 and 0 < truths != steps
            written = True
            n = write_csv(args.csv, _rows(log, use_truth, no_pose))
        except LogError as exc:
            if written and args.csv.is_file():
                args.csv.unlink()  # no half CSV of a file that turned out not to be a flight log
            print(f"wmr-rt: error: {exc}", file=sys.stderr)
            return 2
        except OSError as exc:  # a full disk, /dev/full, a quota
            raise OutputError(f"CSV {args.csv}: {exc.strerror or exc}") from None
        print(f"wrote {n} rows to {args.csv}")
        if no_pose:
            print(
                f"damaged: {log.path}: {truths} true poses for {steps} steps: they cannot be paired, so x, y, phi"
                " are nan (the odometry is in x_odo, y_odo, phi_odo)",
                file=sys.stderr,
            )
        status = _done(log)
        return status or (EXIT_DAMAGED if no_pose else 0)


def _telemetry_rows(log: LogFile) -> Iterator[list[float]]:
    """Every step's telemetry scalars (:data:`SCALARS` order; a field a log from before it lacks: NaN), chunk by
    chunk."""
    for batch in log.batches({TOPIC_TELEMETRY}):
        if batch.telemetry is not None and len(batch.telemetry):
            yield from batch.telemetry.scalars.tolist()


def _rows(log: LogFile, use_truth: bool, no_pose: bool = False) -> Iterator[tuple[Any, ...]]:
    """The step records (:data:`COLUMNS` order) of every chunk, block by block; each step paired with the true pose
    of the same index (the truth channel lags the telemetry by a few messages at most). ``no_pose``: x, y, phi
    are NaN (a simulation's log that lost some of its true poses: the rest can no longer be paired by index, and
    the odometry is not the true pose; it is in x_odo, y_odo, phi_odo)."""
    topics = {TOPIC_TELEMETRY, TOPIC_TRUTH} if use_truth else {TOPIC_TELEMETRY}
    tel_parts: list[np.ndarray] = []
    pose_parts: list[np.ndarray] = []
    names = [("truth", ("x", "y", "phi").index(c) + 1) if use_truth and c in ("x", "y", "phi") else c for c in COLUMNS]
    tel_cols = [c if c not in ("x", "y", "phi") else f"{c}_odo" for c in COLUMNS]
    for batch in log.batches(topics):
        if batch.telemetry is not None and len(batch.telemetry):
            tel_parts.append(batch.telemetry.scalars)
        if use_truth and batch.truth is not None and len(batch.truth):
            pose_parts.append(batch.truth)
        tel = np.concatenate(tel_parts) if len(tel_parts) > 1 else (tel_parts[0] if tel_parts else None)
        if tel is None:
            continue
        pose = (
            (np.concatenate(pose_parts) if len(pose_parts) > 1 else (pose_parts[0] if pose_parts else None))
            if (use_truth)
            else None
        )
        n = len(tel) if not use_truth else min(len(tel), len(pose) if pose is not None else 0)
        for lo in range(0, n, EXPORT_ROWS):
            hi = min(n, lo + EXPORT_ROWS)
            cols = []
            for name, tname in zip(names, tel_cols, strict=True):
                if isinstance(name, tuple):
                    assert pose is not None
                    cols.append(pose[lo:hi, name[1]].tolist())
                elif no_pose and name in ("x", "y", "phi"):
                    cols.append([math.nan] * (hi - lo))
                else:
                    cols.append(tel[lo:hi, _SCALAR[tname]].tolist())
            yield from zip(*cols, strict=True)
        tel_parts = [tel[n:]] if n < len(tel) else []
        if pose is not None:
            pose_parts = [pose[n:]] if n < len(pose) else []


__all__ = ["Frame", "register"]
