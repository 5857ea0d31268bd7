"""Reading wmr-rt flight logs (MCAP), finished or not.

:func:`load` returns the decoded telemetry as arrays, the frames, the events, the truth (simulations) and the
metadata. A file that was never finished (a crashed or killed run: no summary, maybe a cut last chunk) is read as
far as it goes and says so; an empty, truncated-at-the-header or non-MCAP file raises :class:`LogError` with one
line naming it.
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
        raw = p.read_bytes()
    except OSError as exc:
        raise LogError(f"{p}: {exc.strerror or exc}") from None
    if len(raw) == 0:
        raise LogError(f"{p}: empty file, not an MCAP log")
    if not raw.startswith(MAGIC):
        raise LogError(f"{p}: not an MCAP file (bad magic)")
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
    schemas: dict[int, Any] = {}
    channels: dict[int, Any] = {}
    decoders: dict[int, Any] = {}
    factory = DecoderFactory()
    damaged: list[tuple[float, float, str]] = []

    def records() -> Any:
        """Every record, chunk by chunk, up to where a file was cut; a chunk whose CRC fails is noted, skipped."""
        for rec in StreamReader(io.BytesIO(raw), skip_magic=False, emit_chunks=True).records:
            if isinstance(rec, Chunk):
                try:
                    inner = breakup_chunk(rec, validate_crc=True)
                except Exception as exc:
                    damaged.append((rec.message_start_time * 1e-9, rec.message_end_time * 1e-9, str(exc)))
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
            elif isinstance(rec, Metadata):
                metadata[rec.name] = dict(rec.metadata)
            elif isinstance(rec, Message):
                channel = channels[rec.channel_id]
                dec_fn = decoders.get(rec.channel_id)
                if dec_fn is None:
                    dec_fn = factory.decoder_for(channel.message_encoding, schemas[channel.schema_id])
                    if dec_fn is None:
                        raise LogError(f"{p}: channel {channel.topic}: no decoder for {channel.message_encoding}")
                    decoders[rec.channel_id] = dec_fn
                dec = dec_fn(rec.data)
                _collect(channel.topic, dec, counts, tele_rows, cost, theta, frames, events, truth)
    except LogError:
        raise
    except Exception as exc:
        if finished:
            raise LogError(f"{p}: corrupt MCAP file ({type(exc).__name__} {exc})") from None
        problem = f"{type(exc).__name__} {exc}".strip()
    if not counts and not finished:
        raise LogError(f"{p}: truncated MCAP file, no readable messages")
    arr = np.array(tele_rows) if tele_rows else np.zeros((0, len(SCALARS)))
    tele = {name: arr[:, i] for i, name in enumerate(SCALARS)}
    tr = np.array(truth) if truth else np.zeros((0, 4))
    return FlightLog(
        path=p,
        finished=finished,
        telemetry=tele,
        cost=np.array(cost) if cost else np.zeros((0, 0)),
        theta_hat=np.array(theta) if theta else np.zeros((0, 0)),
        frames=frames,
        events=events,
        truth={"t": tr[:, 0], "x": tr[:, 1], "y": tr[:, 2], "phi": tr[:, 3]},
        metadata=metadata,
        counts=counts,
        problem=problem,
        damaged=damaged,
    )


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
    th = log.theta_hat.reshape(len(idx), n, 3)
    out: np.ndarray = th[np.arange(len(idx)), idx]
    return out


def position(log: FlightLog) -> tuple[np.ndarray, np.ndarray, str]:
    """(x, y) of Pa per step: the true pose when the log has one (simulation), else odometry."""
    t = log.telemetry["t"]
    if log.truth["t"].size == t.size and t.size:
        return log.truth["x"], log.truth["y"], "true pose"
    return log.telemetry["x_odo"], log.telemetry["y_odo"], "odometry"
