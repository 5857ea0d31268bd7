"""MCAP flight recorder, the controller's side: it starts the writer process (:mod:`wmr_rt.flightlog.writer`), whose
:class:`~wmr_rt.flightlog.writer.sink.Sink` drains the telemetry and frame rings and owns the MCAP writer.

Channels (all ``ros2msg`` schemas with ``cdr`` encoding, so ROS 2 tools and Foxglove read them natively):

- ``/can/rx``, ``/can/tx``: ``can_msgs/msg/Frame`` (header.frame_id = interface/channel);
- ``/serial/lines``: ``wmr_rt/msg/SerialLine``, every line the ASCII family writes or reads on its serial port
  (header.frame_id = the port; ``tx``; the line's bytes without its ``\\n``);
- ``/wmr_rt/telemetry``: ``wmr_rt/msg/Telemetry``, one message per control step (field by field plottable);
- ``/wmr_rt/events``: ``wmr_rt/msg/Event`` (bring-up, switches, faults, safe stop, shutdown).

Run metadata (config file contents, package versions, git commit) goes into MCAP metadata records. Chunks are
closed at least once a second (by time, not only by size), so a SIGKILL loses at most about a second and leaves a
readable file; :meth:`FlightRecorder.close` writes the summary and indexes, plus the ring drop counts.
The mcap writer is not thread-safe: only the writer thread touches it.
"""

from __future__ import annotations

import contextlib
import threading
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from wmr_rt.errors import WmrRtError
from wmr_rt.flightlog.producer.step_record import BY_NAME
from wmr_rt.flightlog.producer.telemetry import FAILED_FLAG, SCALARS, STOP_FLAG, TelemetrySource
from wmr_rt.law.dynamics import theta_names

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


def theta_label(n_theta: int) -> str:
    """What each model's ``theta_hat`` holds, by the law's names of theta's entries
    (:func:`wmr_rt.law.dynamics.theta_names`): ``[m, I, m_c d]``, 7 names with the friction terms (D83)."""
    return f"[{', '.join(theta_names(n_theta))}]"


def telemetry_schema(n_theta: int = 3) -> str:
    """The ``wmr_rt/msg/Telemetry`` schema of a run whose models have ``n_theta`` entries each (3, or 7 with the
    friction terms): the fields and their order are the same for both, the comment names theta_hat's entries."""
    return (
        "# One control step of wmr-rt: the step record (wmr_rt.flightlog.producer.step_record).\n"
        "# SI units; cost: J_j of (55); stamp: session time (the log time less the run's epoch).\n"
        f"# theta_hat: {theta_label(n_theta)} of each model, flattened.\n"
        + "".join(
            f"# {BY_NAME[name].doc} [{BY_NAME[name].unit or '-'}]\n{BY_NAME[name].ros_type} {name}\n"
            for name in SCALARS
        )
        + "float64[] cost\nfloat64[] theta_hat\n"
    )


#: The telemetry schema of the paper's law (3 entries of theta per model).
TELEMETRY_SCHEMA = telemetry_schema(3)
EVENT_SCHEMA = "float64 t\nstring kind\nstring text\n"
SERIAL_SCHEMA = """# One line on the serial port of ODrive's ASCII protocol (wmr-rt's ascii drive family).
# header.stamp: when it was written or read; header.frame_id: the port (serial:PATH@BAUD or the session's channel)
std_msgs/Header header
# true: written by the robot (a command or a request); false: read from the board (a reply)
bool tx
# the line's bytes without its ending newline (a reply's carriage return stays)
uint8[] data
================================================================================
MSG: std_msgs/Header
builtin_interfaces/Time stamp
string frame_id
================================================================================
MSG: builtin_interfaces/Time
int32 sec
uint32 nanosec
"""

TOPIC_RX = "/can/rx"
TOPIC_TX = "/can/tx"
TOPIC_TELEMETRY = "/wmr_rt/telemetry"
TOPIC_EVENTS = "/wmr_rt/events"
TOPIC_SERIAL = "/serial/lines"
TOPIC_TRUTH = "/hil/truth"  # written by simulations only: the plant's true pose of Pa
TRUTH_BATCH = 500  # true poses per line to the writer (at least: FlightRecorder.feed_truth)
TRUTH_SCHEMA = "float64 t\nfloat64 x\nfloat64 y\nfloat64 phi\n"


def log_topics(n_theta: int = 3) -> list[tuple[str, str, str]]:
    """(topic, schema name, ``ros2msg`` text) of every channel of the log of a run with ``n_theta`` entries of theta
    per model: what a live view serves."""
    return [
        (TOPIC_RX, "can_msgs/msg/Frame", FRAME_SCHEMA),
        (TOPIC_TX, "can_msgs/msg/Frame", FRAME_SCHEMA),
        (TOPIC_TELEMETRY, "wmr_rt/msg/Telemetry", telemetry_schema(n_theta)),
        (TOPIC_EVENTS, "wmr_rt/msg/Event", EVENT_SCHEMA),
        (TOPIC_TRUTH, "wmr_rt/msg/Pose", TRUTH_SCHEMA),
        (TOPIC_SERIAL, "wmr_rt/msg/SerialLine", SERIAL_SCHEMA),
    ]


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
            or src.serial.written - src.serial.read > fraction * src.serial.capacity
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
