"""Reading wmr-rt flight logs (MCAP), finished or not.

:func:`load` returns the decoded telemetry as arrays, the frames, the events, the truth (simulations) and the
metadata. A file that was never finished (a crashed or killed run: no summary, maybe a cut last chunk) is read as
far as it goes and says so; an empty, truncated-at-the-header or non-MCAP file, and an MCAP file without the
flight log's channels (or with other schemas on them), raise :class:`LogError` with one line naming it.
"""

from __future__ import annotations

import io
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from mcap.reader import SeekingReader
from mcap.records import Channel, Chunk, Message, Metadata, Schema
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap_ros2.decoder import DecoderFactory

from wmr_rt.flightlog.recorder import TOPIC_EVENTS, TOPIC_RX, TOPIC_TELEMETRY, TOPIC_TRUTH, TOPIC_TX
from wmr_rt.flightlog.telemetry import SCALARS

MAGIC = b"\x89MCAP0\r\n"

#: The flight log's channels and their schemas (ros2msg, messages in cdr); other channels of a file are skipped.
SCHEMAS = {
    TOPIC_RX: "can_msgs/msg/Frame",
    TOPIC_TX: "can_msgs/msg/Frame",
    TOPIC_TELEMETRY: "wmr_rt/msg/Telemetry",
    TOPIC_EVENTS: "wmr_rt/msg/Event",
    TOPIC_TRUTH: "wmr_rt/msg/Pose",
}


class LogError(ValueError):
    """The file cannot be read as a flight log; the message names it."""


@dataclass
class Frame:
    """One logged CAN frame."""

    t: float  # log time [s since the Unix epoch]
    tx: bool
    can_id: int
    dlc: int
    data: bytes
    channel: str
    rtr: bool = False


@dataclass
class FlightLog:
    """Everything a log holds."""

    path: Path
    finished: bool
    telemetry: dict[str, np.ndarray]
    cost: np.ndarray  # (steps, N)
    theta_hat: np.ndarray  # (steps, 3N)
    frames: list[Frame]
    events: list[tuple[float, str, str]]
    truth: dict[str, np.ndarray]
    metadata: dict[str, dict[str, str]]
    counts: dict[str, int] = field(default_factory=dict)
    problem: str = ""  # why reading stopped early, for an unfinished file
    # Chunks whose CRC (or decompression) failed: (first, last log time [s] they covered, why); skipped.
    damaged: list[tuple[float, float, str]] = field(default_factory=list)

    @property
    def n_models(self) -> int:
        """Models in the bank."""
        return int(self.cost.shape[1]) if self.cost.ndim == 2 and self.cost.size else 0


def load(path: str | Path) -> FlightLog:
    """Read a flight log."""
    p = Path(path)
    try:
        with p.open("rb") as fh:
            raw = fh.read(len(MAGIC))  # the magic first: a device or a pipe of something else is never read whole
            if len(raw) == 0:
                raise LogError(f"{p}: empty file, not an MCAP log")
            if MAGIC.startswith(raw) and len(raw) < len(MAGIC):
                raise LogError(f"{p}: truncated MCAP file, no readable messages")
            if raw != MAGIC:
                raise LogError(f"{p}: not an MCAP file (bad magic)")
            raw += fh.read()
    except OSError as exc:
        raise LogError(f"{p}: {exc.strerror or exc}") from None
    finished = False
    summary = None
    try:
        summary = SeekingReader(io.BytesIO(raw)).get_summary()
        finished = summary is not None and raw.endswith(MAGIC)
    except Exception:
        finished = False
    tele_rows: list[list[float]] = []
    cost: list[list[float]] = []
    theta: list[list[float]] = []
    frames: list[Frame] = []
    events: list[tuple[float, str, str]] = []
    truth: list[tuple[float, float, float, float]] = []
    counts: dict[str, int] = {}
    metadata: dict[str, dict[str, str]] = {}
    problem = ""
    # A finished file repeats every schema and channel in its summary: messages after a damaged chunk that held
    # their definitions still decode.
    schemas: dict[int, Any] = dict(summary.schemas) if finished and summary is not None else {}
    channels: dict[int, Any] = dict(summary.channels) if finished and summary is not None else {}
    decoders: dict[int, Any] = {}  # None: a channel of another topic, skipped
    factory = DecoderFactory()
    damaged: list[tuple[float, float, str]] = []
    buf = io.BytesIO(raw)
    at = 0  # where the record being read starts

    def records() -> Any:
        """Every record, chunk by chunk, up to where a file was cut; a chunk whose CRC fails is noted, skipped."""
        nonlocal at
        stream = StreamReader(buf, skip_magic=False, emit_chunks=True).records
        while True:
            at = buf.tell()
            rec = next(stream, None)
            if rec is None:
                return
            if isinstance(rec, Chunk):
                try:
                    inner = breakup_chunk(rec, validate_crc=True)
                except Exception as exc:
                    damaged.append((rec.message_start_time * 1e-9, rec.message_end_time * 1e-9, _why(exc)))
                    continue
                yield from inner
            else:
                yield rec

    try:
        for rec in records():
            if isinstance(rec, Schema):
                schemas[rec.id] = rec
            elif isinstance(rec, Channel):
                channels[rec.id] = rec
                decoders.pop(rec.id, None)
            elif isinstance(rec, Metadata):
                metadata[rec.name] = dict(rec.metadata)
            elif isinstance(rec, Message):
                if rec.channel_id not in decoders:
                    channel = channels.get(rec.channel_id)
                    if channel is None:
                        if damaged:  # defined in a damaged chunk: lost with it
                            continue
                        raise ValueError(f"a message on channel {rec.channel_id}, which the file never defines")
                    decoders[rec.channel_id] = _decoder(p, channel, schemas, factory)
                dec_fn = decoders[rec.channel_id]
                if dec_fn is not None:
                    topic = channels[rec.channel_id].topic
                    try:
                        dec = dec_fn(rec.data)
                        _collect(topic, dec, counts, tele_rows, cost, theta, frames, events, truth)
                    except Exception as exc:  # in a chunk whose CRC held: written by something else
                        raise LogError(
                            f"{p}: a {SCHEMAS[topic]} message on {topic} does not decode as wmr-rt writes it "
                            f"({_why(exc)}): not a wmr-rt flight log"
                        ) from None
    except LogError:
        raise
    except Exception as exc:
        if finished:  # it has its summary and end magic: the damage lies inside
            raise LogError(f"{p}: corrupt MCAP file (unreadable record at byte {at}: {_why(exc)})") from None
        if buf.tell() < len(raw):
            problem = f"unreadable record at byte {at}: {_why(exc)}"
        else:  # the record at ``at`` runs past the end: a cut (a killed run, a copy in progress)
            problem = f"cut at byte {len(raw)}" + (f", inside the record at byte {at}" if at < len(raw) else "")
    ours = sorted({c.topic for c in channels.values() if c.topic in SCHEMAS})
    if not ours and not damaged and (channels or finished):
        others = ", ".join(sorted({c.topic for c in channels.values()})) or "none"
        raise LogError(f"{p}: not a wmr-rt flight log (an MCAP file without its channels; channels here: {others})")
    if not counts and not finished and not damaged:
        raise LogError(f"{p}: truncated MCAP file, no readable messages")
    try:
        arr = np.array(tele_rows) if tele_rows else np.zeros((0, len(SCALARS)))
        cost_arr = np.array(cost, dtype=float) if cost else np.zeros((0, 0))
        theta_arr = np.array(theta, dtype=float) if theta else np.zeros((0, 0))
    except ValueError:  # rows of different lengths: banks of different sizes in one file
        raise LogError(f"{p}: telemetry of different model banks in one file: not one run") from None
    tele = {name: arr[:, i] for i, name in enumerate(SCALARS)}
    tr = np.array(truth) if truth else np.zeros((0, 4))
    return FlightLog(
        path=p,
        finished=finished,
        telemetry=tele,
        cost=cost_arr,
        theta_hat=theta_arr,
        frames=frames,
        events=events,
        truth={"t": tr[:, 0], "x": tr[:, 1], "y": tr[:, 2], "phi": tr[:, 3]},
        metadata=metadata,
        counts=counts,
        problem=problem,
        damaged=damaged,
    )


def _decoder(p: Path, channel: Any, schemas: dict[int, Any], factory: DecoderFactory) -> Any:
    """The decoder of one of the flight log's channels; None for another topic; LogError for a foreign schema."""
    expected = SCHEMAS.get(channel.topic)
    if expected is None:
        return None
    schema = schemas.get(channel.schema_id)
    if schema is None or schema.name != expected or schema.encoding != "ros2msg" or channel.message_encoding != "cdr":
        what = f"{schema.name} ({schema.encoding or 'no schema encoding'})" if schema is not None else "no schema"
        raise LogError(
            f"{p}: channel {channel.topic} holds {what} in {channel.message_encoding or 'no encoding'}, not "
            f"{expected} (ros2msg) in cdr: not a wmr-rt flight log"
        )
    try:
        dec = factory.decoder_for(channel.message_encoding, schema)
    except Exception as exc:  # mcap_ros2 raises its own errors and ValueError for a definition it cannot parse
        raise LogError(f"{p}: channel {channel.topic}: its {expected} schema does not parse ({_why(exc)})") from None
    if dec is None:  # pragma: no cover - the checks above are the factory's own conditions
        raise LogError(f"{p}: channel {channel.topic}: no decoder for {channel.message_encoding}")
    return dec


def _why(exc: BaseException) -> str:
    """An exception as one short line."""
    text = " ".join(str(exc).split())
    return f"{type(exc).__name__}: {text[:200]}" if text else type(exc).__name__


def _collect(
    topic: str,
    dec: Any,
    counts: dict[str, int],
    tele_rows: list[list[float]],
    cost: list[list[float]],
    theta: list[list[float]],
    frames: list[Frame],
    events: list[tuple[float, str, str]],
    truth: list[tuple[float, float, float, float]],
) -> None:
    counts[topic] = counts.get(topic, 0) + 1
    if topic == TOPIC_TELEMETRY:
        tele_rows.append([float(getattr(dec, name)) for name in SCALARS])
        cost.append(list(dec.cost))
        theta.append(list(dec.theta_hat))
    elif topic in (TOPIC_RX, TOPIC_TX):
        t = dec.header.stamp.sec + dec.header.stamp.nanosec * 1e-9
        data = b"" if dec.is_rtr else bytes(dec.data[: dec.dlc])
        frames.append(Frame(t, topic == TOPIC_TX, dec.id, dec.dlc, data, dec.header.frame_id, bool(dec.is_rtr)))
    elif topic == TOPIC_EVENTS:
        events.append((dec.t, dec.kind, dec.text))
    elif topic == TOPIC_TRUTH:
        truth.append((dec.t, dec.x, dec.y, dec.phi))


def active_theta(log: FlightLog) -> np.ndarray:
    """The active model's theta_hat per step, shape (steps, 3)."""
    n = log.n_models
    if n == 0:
        return np.zeros((0, 3))
    idx = log.telemetry["active_model"].astype(int) - 1
    if log.theta_hat.shape != (len(idx), 3 * n) or (idx.size and (idx.min() < 0 or idx.max() >= n)):
        return np.zeros((0, 3))  # not one bank's estimates per step (a foreign file)
    th = log.theta_hat.reshape(len(idx), n, 3)
    out: np.ndarray = th[np.arange(len(idx)), idx]
    return out


def position(log: FlightLog) -> tuple[np.ndarray, np.ndarray, str]:
    """(x, y) of Pa per step: the true pose when the log has one (simulation), else odometry."""
    t = log.telemetry["t"]
    if log.truth["t"].size == t.size and t.size:
        return log.truth["x"], log.truth["y"], "true pose"
    return log.telemetry["x_odo"], log.telemetry["y_odo"], "odometry"
