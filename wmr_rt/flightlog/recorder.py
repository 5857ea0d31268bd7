"""MCAP flight recorder: a writer thread drains the telemetry and frame rings and owns the MCAP writer.

Channels (all ``ros2msg`` schemas with ``cdr`` encoding, so ROS 2 tools and Foxglove read them natively):

- ``/can/rx``, ``/can/tx``: ``can_msgs/msg/Frame`` (header.frame_id = interface/channel);
- ``/wmr_rt/telemetry``: ``wmr_rt/msg/Telemetry``, one message per control step (field by field plottable);
- ``/wmr_rt/events``: ``wmr_rt/msg/Event`` (bring-up, switches, faults, safe stop, shutdown).

Run metadata (config file contents, package versions, git commit) goes into MCAP metadata records. Chunks are
closed at least once a second (by time, not only by size), so a SIGKILL loses at most about a second and leaves a
readable file; :meth:`FlightRecorder.close` writes the summary and indexes, plus the ring drop counts.
The mcap writer is not thread-safe: only the writer thread touches it.
"""

from __future__ import annotations

import contextlib
import queue
import threading
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from wmr_rt import status
from wmr_rt.drive.frame_io import REMOTE
from wmr_rt.errors import WmrRtError
from wmr_rt.flightlog.producer.step_record import BY_NAME
from wmr_rt.flightlog.producer.telemetry import (
    FAILED_FLAG,
    FRAME_PAYLOAD,
    N_SCALARS,
    SCALARS,
    STOP_FLAG,
    BatchTaker,
    TelemetrySource,
)
from wmr_rt.flightlog.writer import cdr
from wmr_rt.flightlog.writer.mcap_block import BlockWriter

FRAME_SCHEMA = """std_msgs/Header header
uint32 id
bool is_rtr
bool is_extended
bool is_error
uint8 dlc
uint8[8] data
================================================================================
MSG: std_msgs/Header
builtin_interfaces/Time stamp
string frame_id
================================================================================
MSG: builtin_interfaces/Time
int32 sec
uint32 nanosec
"""

TELEMETRY_SCHEMA = (
    "# One control step of wmr-rt: the step record (wmr_rt.flightlog.producer.step_record).\n"
    "# SI units; cost: J_j of (55); theta_hat: [m, I, m_c d] of each model, flattened; stamp: session time (the log\n"
    "# time less the run's epoch).\n"
    + "".join(
        f"# {BY_NAME[name].doc} [{BY_NAME[name].unit or '-'}]\n{BY_NAME[name].ros_type} {name}\n" for name in SCALARS
    )
    + "float64[] cost\nfloat64[] theta_hat\n"
)
EVENT_SCHEMA = "float64 t\nstring kind\nstring text\n"

TOPIC_RX = "/can/rx"
TOPIC_TX = "/can/tx"
TOPIC_TELEMETRY = "/wmr_rt/telemetry"
TOPIC_EVENTS = "/wmr_rt/events"
TOPIC_TRUTH = "/hil/truth"  # written by simulations only: the plant's true pose of Pa
TRUTH_BATCH = 500  # true poses per line to the writer (at least: FlightRecorder.feed_truth)
TRUTH_SCHEMA = "float64 t\nfloat64 x\nfloat64 y\nfloat64 phi\n"


def log_topics() -> list[tuple[str, str, str]]:
    """(topic, schema name, ``ros2msg`` text) of every channel of the log: what a live view serves."""
    return [
        (TOPIC_RX, "can_msgs/msg/Frame", FRAME_SCHEMA),
        (TOPIC_TX, "can_msgs/msg/Frame", FRAME_SCHEMA),
        (TOPIC_TELEMETRY, "wmr_rt/msg/Telemetry", TELEMETRY_SCHEMA),
        (TOPIC_EVENTS, "wmr_rt/msg/Event", EVENT_SCHEMA),
        (TOPIC_TRUTH, "wmr_rt/msg/Pose", TRUTH_SCHEMA),
    ]


class _Sink:
    """The MCAP side: schemas, channels, encoders, and draining the rings and queues into the file."""

    def __init__(
        self,
        path: Path,
        ring: BatchTaker,
        frames: BatchTaker,
        n_models: int,
        channel: str,
        metadata: Mapping[str, Mapping[str, str]],
        events: Any,
        truth: Any,
        epoch_ns: int = 0,
        n_theta: int = 3,
    ) -> None:
        self.epoch_ns = epoch_ns  # log time of session time 0
        self.ring = ring
        self.frames = frames
        self.n = n_models
        self.n_theta = n_theta  # entries of each model's theta_hat: 3, 7 with the friction terms (D83)
        self.channel = channel
        self.events = events
        self.truth = truth
        self.written = {"telemetry": 0, "frames": 0, "events": 0}
        self._fh = path.open("wb")
        # zstd chunks, the data-section CRC (a reader verifies every chunk in one pass over the bytes, D36): the
        # file mcap's Writer writes, a block of messages per call (D73).
        self._w = BlockWriter(self._fh)
        self._w.start(profile="ros2", library="wmr-rt flight recorder")
        self._enc: dict[str, Any] = {}
        self._ch: dict[str, int] = {}
        for topic, name, text in log_topics():
            schema_id = self._w.register_schema(name, "ros2msg", text.encode())
            self._ch[topic] = self._w.register_channel(topic, "cdr", schema_id)
            self._enc[topic] = cdr.encoder(name, text)
        # The fixed-size channels, encoded a block of rows at a time (the events stay one message at a time).
        self._tel_layout = cdr.FixedLayout(
            "wmr_rt/msg/Telemetry", TELEMETRY_SCHEMA, lengths={"cost": n_models, "theta_hat": n_theta * n_models}
        )
        self._tel_columns = [(name, i) for i, name in enumerate(SCALARS)]
        self._i_stamp = SCALARS.index("stamp")
        self._frame_layout = cdr.FixedLayout("can_msgs/msg/Frame", FRAME_SCHEMA, strings={"header.frame_id": channel})
        self._truth_layout = cdr.FixedLayout("wmr_rt/msg/Pose", TRUTH_SCHEMA)
        for name, data in metadata.items():
            self._w.add_metadata(name, dict(data))
        # n_theta only when it is not the paper's 3 (a log without friction is byte for byte as before; readers take
        # the length from the messages themselves).
        models_meta = {"n_models": str(n_models)} | ({"n_theta": str(n_theta)} if n_theta != 3 else {})
        self._w.add_metadata("wmr_rt.models", models_meta)
        self._w.flush()  # header, schemas, channels, metadata on disk now
        self._fh.flush()  # and written to the OS: a full disk or /dev/full fails here, before the run starts
        self._last_status = 0
        self._last_active = 0
        self.live: Any = None  # a LiveView (wmr_rt.flightlog.writer.live): the same messages, served to Foxglove

    def run(self, stop: Callable[[], bool], chunk_seconds: float, poll_seconds: float) -> None:
        """Drain until ``stop()``; close a chunk at least every ``chunk_seconds``."""
        next_flush = time.monotonic() + chunk_seconds
        while not stop():
            self.drain(until_empty=False)
            now = time.monotonic()
            if now >= next_flush:
                self._w.flush()  # a SIGKILL loses at most ~chunk_seconds
                self._fh.flush()
                next_flush = now + chunk_seconds
            time.sleep(poll_seconds)
        self.drain()

    def _ns(self, t: float) -> int:
        """Log time [ns] of session time ``t`` [s]."""
        return max(0, self.epoch_ns + round(t * 1e9))

    def _write(self, topic: str, t: float, msg: dict[str, Any], ns: int | None = None) -> None:
        ns = self._ns(t) if ns is None else ns
        data = self._enc[topic](msg)
        self._w.add_message(self._ch[topic], log_time=ns, publish_time=ns, data=data, sequence=0)
        if self.live is not None:
            self.live.log(topic, data, ns)

    def drain(self, until_empty: bool = True) -> None:
        """What is available, a block of rows at a time: each block encoded at once into its messages' CDR bytes
        (:class:`~wmr_rt.flightlog.writer.cdr.FixedLayout`)
        and written as one block of MCAP records (D73). Between polls
        (``until_empty`` false) a ring is read again only while it gave a full block: a producer faster than the
        writer's poll would otherwise be followed a few rows per block, each block's fixed cost for a few messages."""
        ring_full = len(self.ring.out)
        frames_full = len(self.frames.out)
        while self._telemetry_block() >= ring_full or (until_empty and self.ring.pending()):
            pass
        while self._frame_block() >= frames_full or (until_empty and self.frames.pending()):
            pass
        while True:
            try:
                t, kind, text = self.events.get_nowait()
            except queue.Empty:
                break
            self._event(t, kind, text)
        poses = []
        while True:
            try:
                poses.append(self.truth.get_nowait())
            except queue.Empty:
                break
        if poses:
            self._truth_block(np.concatenate(poses) if len(poses) > 1 else poses[0])

    def _truth_block(self, poses: Any) -> None:
        rec = self._truth_layout.empty(len(poses))
        for i, name in enumerate(("t", "x", "y", "phi")):
            rec[name] = poses[:, i]
        data = rec.tobytes()
        times = self._log_times(poses[:, 0])
        self._w.add_messages(self._ch[TOPIC_TRUTH], times, data)
        if self.live is not None:
            self.live.block(TOPIC_TRUTH, data, self._truth_layout.size, times.tolist())

    def _log_times(self, t: Any) -> np.ndarray[Any, Any]:
        """Log times [ns] of session times ``t`` [s], as :meth:`_ns` (round half to even, then the epoch)."""
        ns = np.rint(t * 1e9).astype(np.int64) + np.int64(self.epoch_ns)
        out: np.ndarray[Any, Any] = np.maximum(ns, 0)
        return out

    def _telemetry_block(self) -> int:
        rows = self.ring.take()
        k = len(rows)
        if k == 0:
            return 0
        lay = self._tel_layout
        rec = lay.empty(k)
        for name, col in self._tel_columns:
            rec[name] = rows[:, col]
        n = self.n
        rec["cost"] = rows[:, N_SCALARS : N_SCALARS + n]
        rec["theta_hat"] = rows[:, N_SCALARS + n : N_SCALARS + (1 + self.n_theta) * n]
        data = rec.tobytes()
        stamps = rows[:, self._i_stamp]
        times = self._log_times(stamps)
        self._w.add_messages(self._ch[TOPIC_TELEMETRY], times, data)
        if self.live is not None:
            self.live.block(TOPIC_TELEMETRY, data, lay.size, times.tolist())
        self.written["telemetry"] += k
        self._telemetry_events(rec, stamps)
        return k

    def _telemetry_events(self, rec: Any, stamps: Any) -> None:
        """Model switches and status changes within a block (and against the block before it)."""
        active = rec["active_model"].astype(np.int64)
        st = rec["status"].astype(np.int64)
        prev_active = np.concatenate(([self._last_active], active[:-1]))
        prev_status = np.concatenate(([self._last_status], st[:-1]))
        changed = np.flatnonzero(((prev_active != 0) & (active != prev_active)) | (st != prev_status))
        for i in changed.tolist():
            t = float(stamps[i])
            a, pa, code, pc = int(active[i]), int(prev_active[i]), int(st[i]), int(prev_status[i])
            if pa and a != pa:
                self._event(t, "switch", f"model {pa} -> {a}")
            if code != pc:
                self._event(t, "status", f"status {status.name(code)}")
        self._last_active = int(active[-1])
        self._last_status = int(st[-1])

    def _frame_block(self) -> int:
        rows = self.frames.take()
        k = len(rows)
        if k == 0:
            return 0
        lay = self._frame_layout
        rec = lay.empty(k)
        ns = self._log_times(rows[:, 0])
        direction = rows[:, 1].astype(np.int64)
        remote = direction >= REMOTE
        rec["header.stamp.sec"] = ns // 1_000_000_000
        rec["header.stamp.nanosec"] = ns % 1_000_000_000
        rec["id"] = (rows[:, 2].astype(np.int64) << 5) | rows[:, 3].astype(np.int64)
        rec["is_rtr"] = remote
        rec["is_extended"] = False
        rec["is_error"] = False
        rec["dlc"] = rows[:, 4]
        payload = np.ascontiguousarray(rows[:, FRAME_PAYLOAD]).view(np.uint8).reshape(k, 8)  # the bytes as stored
        rec["data"] = np.where(remote[:, None], 0, payload)
        data = rec.tobytes()
        size = lay.size
        sent = direction % REMOTE
        self._w.add_messages(np.where(sent != 0, self._ch[TOPIC_TX], self._ch[TOPIC_RX]).astype(np.uint16), ns, data)
        live = self.live
        if live is not None and (live.wants(TOPIC_TX) or live.wants(TOPIC_RX)):
            for i, (t_ns, is_tx) in enumerate(zip(ns.tolist(), sent.tolist(), strict=True)):
                live.log(TOPIC_TX if is_tx else TOPIC_RX, data[i * size : (i + 1) * size], t_ns)
        self.written["frames"] += k
        return k

    def _event(self, t: float, kind: str, text: str) -> None:
        self._write(TOPIC_EVENTS, t, {"t": t, "kind": kind, "text": text})
        self.written["events"] += 1

    def finish(self) -> None:
        """Drop counts, summary, indexes; close the file."""
        self._w.add_metadata(
            "wmr_rt.dropped", {"telemetry": str(int(self.ring.dropped)), "frames": str(int(self.frames.dropped))}
        )
        self._w.finish()
        self._fh.close()


class RecorderError(WmrRtError, RuntimeError):
    """The flight log cannot be written; the message names the path and the operating system's error."""


class FlightRecorder:
    """Owns the flight log through its writer process (``python -m wmr_rt.flightlog.writer``).

    The writer runs in its own session (a Ctrl-C or a SIGKILL of the controller's process group does not reach
    it), maps the source's anonymous shared buffer, and says ``ready`` once the file's header, schemas and
    metadata are on disk: the constructor returns only then, or raises :class:`RecorderError` with the writer's
    one-line reason (a read-only folder, ``/dev/full``...), so a session can refuse to start before any frame
    reaches a drive. A watcher thread reads what the writer says afterwards: a write error mid-run, or the writer
    dying, sets the failed flag in the shared buffer, which the control loop reads every tick (its reaction is
    configured: a safe stop, or driving on). When the controller dies, the writer finishes the file by itself.

    Log times: ``epoch_ns`` + the records' session stamps (see :mod:`wmr_rt.flightlog.producer.telemetry`).
    """

    def __init__(
        self,
        path: str | Path,
        source: TelemetrySource,
        channel: str = "can",
        metadata: Mapping[str, Mapping[str, str]] | Callable[[], Mapping[str, Mapping[str, str]]] | None = None,
        chunk_seconds: float = 1.0,
        poll_seconds: float = 0.01,
        epoch_ns: int | None = None,
        start_timeout: float = 60.0,
        live: str = "",
        avoid_cpu: int = -1,
    ) -> None:
        import json
        import os
        import subprocess
        import sys

        self.path = Path(path)
        self.source = source
        self.failure = ""  # what went wrong with the writer ("" while it writes)
        self.written: dict[str, int] = {}
        if source.fd < 0:
            raise ValueError("the flight recorder needs a TelemetrySource(shared=True)")
        self.epoch_ns = time.time_ns() if epoch_ns is None else epoch_ns
        cmd = [
            sys.executable,
            "-m",
            "wmr_rt.flightlog.writer",
            "--fd",
            str(source.fd),
            "--size",
            str(source.size),
            "--models",
            str(source.n_models),
            "--theta",
            str(source.n_theta),
            "--capacity",
            str(source.capacity),
            "--path",
            str(self.path),
            "--channel",
            channel,
            "--chunk",
            str(chunk_seconds),
            "--poll",
            str(poll_seconds),
            "--epoch-ns",
            str(self.epoch_ns),
            "--parent",
            str(os.getpid()),
            "--live",
            live,
            "--avoid-cpu",  # the loop's CPU (-1: none): the writer keeps off it
            str(avoid_cpu),
        ]
        self.live_address = ""  # HOST:PORT of the live view, as bound ("" without one)
        self._json = json
        self._plock = threading.Lock()
        # Poses not yet sent (truth()): t, x, y, phi of each, TRUTH_BATCH of them, sent as the array's bytes in hex.
        # A simulation's true poses, pulled from its own record (feed_truth): stamps, poses, how many are filled.
        self._feed: tuple[Any, Any, Callable[[], int]] | None = None
        self._fed = 0  # rows of the feed sent
        self._closing = False
        import signal

        from wmr_rt.status import STOP_SIGNALS

        # The writer inherits these blocked and unblocks them once it ignores them: a hang-up or a SIGQUIT sent
        # while it starts cannot kill it before its first line (and leave an empty log). The parent's own arrive
        # when unblocked below, to its handlers.
        blocked = signal.pthread_sigmask(signal.SIG_BLOCK, STOP_SIGNALS)
        try:
            self._proc = subprocess.Popen(
                cmd,
                stdin=subprocess.PIPE,
                stdout=subprocess.PIPE,
                text=True,
                pass_fds=(source.fd,),
                start_new_session=True,
            )
        finally:
            signal.pthread_sigmask(signal.SIG_SETMASK, blocked)
        assert self._proc.stdin is not None and self._proc.stdout is not None
        self._pipe = self._proc.stdin
        self._out = self._proc.stdout
        # The metadata after the start (a callable: e.g. run_metadata, whose git call then overlaps the writer's
        # own start-up); the writer reads it as its first line.
        try:
            meta = {k: dict(v) for k, v in ((metadata() if callable(metadata) else metadata) or {}).items()}
        except BaseException:
            self._proc.kill()  # no writer left waiting for its first line
            self._proc.wait()
            source.release_shared()
            raise
        try:
            self._pipe.write(json.dumps(meta) + "\n")
            self._pipe.flush()
        except OSError:
            pass  # the writer is gone already: its first line says why
        first = _read_line(self._out, start_timeout)
        if first.startswith("ready live="):
            self.live_address = first[len("ready live=") :]
            first = "ready"
        if first != "ready":
            self._proc.kill()
            self._proc.wait()
            source.release_shared()
            if first.startswith("live-error: "):  # the flight log was fine: the live view could not start
                raise RecorderError(f"cannot serve the live view on {live}: {first[len('live-error: ') :]}")
            why = first[len("error: ") :] if first.startswith("error: ") else f"the writer did not start ({first!r})"
            raise RecorderError(f"cannot write the flight log {self.path}: {why}")
        self._watcher = threading.Thread(target=self._watch, name="wmr-rt-recorder-watch", daemon=True)
        self._watcher.start()

    def _watch(self) -> None:
        """What the writer says after ``ready``; a failure, or the writer's end before close(), flags the loop."""
        for line in self._out:
            text = line.strip()
            if text.startswith("error: "):
                self._fail(text[len("error: ") :])
            elif text.startswith("written "):
                with contextlib.suppress(ValueError):
                    self.written = self._json.loads(text[len("written ") :])
        code = self._proc.wait()
        if not self._closing and not self.failure:
            self._fail(f"the writer process ended (exit status {code})")

    def _fail(self, why: str) -> None:
        self.failure = f"{self.path}: {why}"
        with contextlib.suppress(ValueError, TypeError, IndexError):
            ctl = self.source.control
            ctl[len(ctl) + FAILED_FLAG] = 1.0

    # --- any thread, not the control step ---------------------------------------------------------------

    def _send(self, rec: dict[str, Any]) -> None:
        with self._plock, contextlib.suppress(OSError, ValueError):
            self._pipe.write(self._json.dumps(rec) + "\n")
            self._pipe.flush()

    def _write_truth(self, final: bool = False) -> None:
        """The feed's rows not sent yet, as one line, once there are :data:`TRUTH_BATCH` of them (``final``: any);
        the caller holds the pipe's lock."""
        feed = self._feed
        if feed is None:
            return
        stamps, poses, count = feed
        n = count()
        a = self._fed
        if n - a >= TRUTH_BATCH or (final and n > a):
            block = np.empty((n - a, 4))
            block[:, 0] = stamps[a:n]
            block[:, 1:] = poses[a:n]
            # Native doubles t, x, y, phi of each pose, in hex (no float formatting and parsing).
            self._pipe.write('{"trb": "' + block.tobytes().hex() + '"}\n')
            self._pipe.flush()
            self._fed = n

    def event(self, kind: str, text: str, t: float | None = None) -> None:
        """Log an event (bring-up, fault, shutdown...) at session time ``t`` (default: now). Allocates: not for
        the control step."""
        self._send({"e": (self.source.now() if t is None else t, kind, text)})

    def feed_truth(self, stamps: Any, poses: Any, count: Callable[[], int]) -> None:
        """A simulation's true poses (a robot has none), read from the simulation's own record rather than handed
        over every step: row i < ``count()`` of ``stamps`` (session time [s]) and ``poses`` (x, y, phi of Pa
        [m, m, rad]; arrays, or views of the record's columns) is filled. The simulation calls
        :meth:`send_truth` every :data:`TRUTH_BATCH` rows or so; :meth:`close` sends the rest. The writer orders
        every channel by log time, so the poses may follow later events."""
        self._feed = (stamps, poses, count)
        self._fed = 0

    def send_truth(self) -> None:
        """The fed poses not sent yet, if there are :data:`TRUTH_BATCH` of them (one pipe write)."""
        with self._plock, contextlib.suppress(OSError, ValueError):
            self._write_truth()

    def failure_text(self, timeout: float = 2.0) -> str:
        """Why the writer failed, waiting up to ``timeout`` s for its message (its flag can come first)."""
        end = time.monotonic() + timeout
        while not self.failure and time.monotonic() < end:
            time.sleep(0.005)
        return self.failure or f"{self.path}: the writer failed"

    @property
    def failed(self) -> bool:
        """The writer reported a failure or ended on its own."""
        return bool(self.failure)

    def alive(self) -> bool:
        """Whether the writer still runs (and has not failed)."""
        return not self.failure and self._proc.poll() is None

    def wait_for_space(self, fraction: float = 0.5) -> None:
        """Block until the rings are at most ``fraction`` full. For simulations faster than real time only: the
        robot's loop never waits for the recorder (a full ring drops and counts)."""
        src = self.source
        while (
            src.ring.written - src.ring.read > fraction * src.ring.capacity
            or src.frames.written - src.frames.read > fraction * src.frames.capacity
        ) and self.alive():
            time.sleep(0.0005)

    def close(self) -> None:
        """Let the writer drain everything and write the drop counts, the summary and the indexes; then unmap the
        shared buffer. A writer that failed leaves the file as far as it got (readable, unfinished)."""
        self._closing = True
        with self._plock, contextlib.suppress(OSError, ValueError):
            self._write_truth(final=True)
        with contextlib.suppress(ValueError, TypeError, IndexError):
            ctl = self.source.control
            ctl[len(ctl) + STOP_FLAG] = 1.0
            del ctl  # a view of the shared buffer: release_shared below can unmap it only with no view left
        with contextlib.suppress(OSError):
            self._pipe.close()
        try:
            code = self._proc.wait(timeout=120.0)
        except Exception:
            self._proc.kill()
            code = self._proc.wait()
        self._watcher.join(timeout=10.0)
        if code != 0 and not self.failure:
            self.failure = f"{self.path}: the writer process exited with status {code}"
        self.source.release_shared()


def _read_line(stream: Any, timeout: float) -> str:
    """The first line of ``stream`` within ``timeout`` s ("" at its end, "timeout" if none came)."""
    import select

    ready, _, _ = select.select([stream], [], [], timeout)
    if not ready:
        return "timeout"
    return str(stream.readline()).strip()


def run_metadata(config_files: list[str | Path] | None = None) -> dict[str, dict[str, str]]:
    """Metadata of a run: package versions, the git commit when there is one, the config files' contents."""
    import platform
    import subprocess
    from importlib.metadata import PackageNotFoundError, version

    versions: dict[str, str] = {"python": platform.python_version()}
    for pkg in ("wmr-rt", "numpy", "python-can", "mcap", "mcap-ros2-support"):
        try:
            versions[pkg] = version(pkg)
        except PackageNotFoundError:
            versions[pkg] = "not installed"
    out: dict[str, dict[str, str]] = {"wmr_rt.versions": versions}
    try:
        commit = subprocess.run(
            ["git", "rev-parse", "HEAD"],
            capture_output=True,
            text=True,
            timeout=5,
            check=False,
            cwd=Path(__file__).resolve().parent,
        ).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        commit = ""
    if commit:
        out["wmr_rt.git"] = {"commit": commit}
    for f in config_files or []:
        p = Path(f)
        with contextlib.suppress(OSError):
            out[f"config:{p.name}"] = {"path": str(p), "contents": p.read_text()}
    return out
