"""Our two MCAP implementations against the mcap package, on a flight log's own channels.

wmr_rt writes MCAP with its block writer (:mod:`wmr_rt.flightlog.writer.mcap_block`) and reads it with its own
reader (:mod:`wmr_rt.flightlog.reader.reader`); the mcap package has a writer and a reader of its own. The same
schemas, channels, metadata and messages (telemetry, CAN frames on /can/rx and /can/tx, events, true poses, and a
few frames of another interface that the reader's fixed layouts do not fit) go to both writers, and:

- the two files are equal byte for byte, and the mcap package's reader reads the records we wrote (the messages in
  order, their channels and times, the summary's statistics);
- our reader and the mcap package's reader (with mcap-ros2-support's decoder) read every field of every message
  identically, from either writer's file;
- a file cut after a chunk (a killed run) reads as far as that chunk in both readers.
"""

from __future__ import annotations

import io
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.records import Chunk, Message
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.writer import CompressionType, Writer
from mcap_ros2.decoder import DecoderFactory

from wmr_rt.flightlog.producer.telemetry import SCALARS
from wmr_rt.flightlog.reader.reader import FlightLog, load
from wmr_rt.flightlog.recorder import (
    FRAME_SCHEMA,
    TELEMETRY_SCHEMA,
    TOPIC_EVENTS,
    TOPIC_RX,
    TOPIC_TELEMETRY,
    TOPIC_TRUTH,
    TOPIC_TX,
    TRUTH_SCHEMA,
    log_topics,
)
from wmr_rt.flightlog.writer import cdr
from wmr_rt.flightlog.writer.mcap_block import BlockWriter

N = 3  # models in the bank
CHANNEL = "vcan0"
LIBRARY = "wmr-rt conformance"
BLOCKS = 60  # writes per file
CHUNK = 64 * 1024  # small chunks: many chunk boundaries, blocks cut across them

TEL = cdr.FixedLayout("wmr_rt/msg/Telemetry", TELEMETRY_SCHEMA, lengths={"cost": N, "theta_hat": 3 * N})
FRAME = cdr.FixedLayout("can_msgs/msg/Frame", FRAME_SCHEMA, strings={"header.frame_id": CHANNEL})
TRUTH = cdr.FixedLayout("wmr_rt/msg/Pose", TRUTH_SCHEMA)
ENCODERS = {topic: cdr.encoder(name, text) for topic, name, text in log_topics()}

Call = tuple[Any, ...]


def _telemetry(rng: np.random.Generator, k: int, ns: np.ndarray) -> bytes:
    rec = TEL.empty(k)
    for name in SCALARS:
        kind = rec.dtype[name].kind
        if kind == "f":
            rec[name] = rng.normal(0.0, 10.0, k)
        elif kind == "u":
            rec[name] = rng.integers(0, 200, k)
        else:
            rec[name] = rng.integers(-100, 100, k)
    rec["stamp"] = ns * 1e-9
    rec["active_model"] = rng.integers(1, N + 1, k)
    rec["cost"] = rng.random((k, N))
    rec["theta_hat"] = rng.normal(size=(k, 3 * N))
    return bytes(rec.tobytes())


def _frames(rng: np.random.Generator, k: int, ns: np.ndarray) -> bytes:
    rec = FRAME.empty(k)
    rec["header.stamp.sec"] = ns // 1_000_000_000
    rec["header.stamp.nanosec"] = ns % 1_000_000_000
    rec["id"] = rng.integers(0, 1 << 11, k)
    rtr = rng.random(k) < 0.2
    rec["is_rtr"] = rtr
    rec["dlc"] = rng.integers(0, 9, k)
    rec["data"] = np.where(rtr[:, None], 0, rng.integers(0, 256, (k, 8)))
    return bytes(rec.tobytes())


def _script(seed: int, blocks: int) -> list[Call]:
    """A flight log's writes: blocks of telemetry, of frames over both directions, of true poses; events and
    frames of another interface one at a time; metadata and flushes. Log times go back and forth between
    blocks, as the recorder's rings do."""
    rng = np.random.default_rng(seed)
    t = 1_700_000_000 * 10**9
    calls: list[Call] = [("meta", "wmr_rt.models", {"n_models": str(N)})]
    for _ in range(blocks):
        k = int(rng.integers(1, 400))
        ns = t + np.sort(rng.integers(0, 10**9, k)).astype(np.int64)
        what = int(rng.integers(0, 10))
        if what < 3:
            calls.append(("block", TOPIC_TELEMETRY, ns, _telemetry(rng, k, ns)))
        elif what < 6:
            ids = np.where(rng.random(k) < 0.5, TOPIC_RX, TOPIC_TX)
            calls.append(("block", ids, ns, _frames(rng, k, ns)))
        elif what < 7:
            rec = TRUTH.empty(k)
            for name in ("x", "y", "phi"):
                rec[name] = rng.normal(size=k)
            rec["t"] = ns * 1e-9
            calls.append(("block", TOPIC_TRUTH, ns, bytes(rec.tobytes())))
        elif what < 8:
            msg = {"t": float(ns[0]) * 1e-9, "kind": "switch", "text": f"model {int(rng.integers(1, 4))} é"}
            calls.append(("one", TOPIC_EVENTS, int(ns[0]), ENCODERS[TOPIC_EVENTS](msg)))
        elif what < 9:  # another interface's name: not the fixed layout's size, the generic decoder reads it
            frame = {
                "header": {"stamp": {"sec": int(ns[0] // 10**9), "nanosec": int(ns[0] % 10**9)}, "frame_id": "can10"},
                "id": int(rng.integers(0, 1 << 29)),
                "is_rtr": False,
                "is_extended": True,
                "is_error": False,
                "dlc": 8,
                "data": [int(b) for b in rng.integers(0, 256, 8)],
            }
            calls.append(("one", TOPIC_RX, int(ns[0]), ENCODERS[TOPIC_RX](frame)))
        else:
            calls.append(("meta", f"run{len(calls)}", {"k": str(k)}))
        if rng.random() < 0.1:
            calls.append(("flush",))
        t += int(rng.integers(-(10**8), 2 * 10**9))
    return calls


def _write(w: Writer | BlockWriter, calls: list[Call]) -> None:
    w.start(profile="ros2", library=LIBRARY)
    ch = {}
    for topic, name, text in log_topics():
        ch[topic] = w.register_channel(topic, "cdr", w.register_schema(name, "ros2msg", text.encode()))
    for call in calls:
        if call[0] == "block":
            _, topics, ns, data = call
            ids: Any = np.vectorize(ch.get, otypes=[np.uint16])(topics) if np.ndim(topics) else ch[topics]
            if isinstance(w, BlockWriter):
                w.add_messages(ids, ns, data)
            else:
                size = len(data) // len(ns)
                for i, t in enumerate(ns.tolist()):
                    c = int(ids) if np.ndim(ids) == 0 else int(ids[i])
                    w.add_message(c, log_time=t, publish_time=t, data=data[i * size : (i + 1) * size], sequence=0)
        elif call[0] == "one":
            _, topic, t, data = call
            w.add_message(ch[topic], log_time=t, publish_time=t, data=data, sequence=0)
        elif call[0] == "meta":
            w.add_metadata(call[1], call[2])
        else:
            w.flush()
    w.finish()


def _files(tmp_path: Path, seed: int) -> tuple[Path, Path]:
    calls = _script(seed, BLOCKS)
    ours, theirs = tmp_path / "block.mcap", tmp_path / "mcap.mcap"
    with ours.open("wb") as f:
        _write(BlockWriter(f, chunk_size=CHUNK), calls)
    with theirs.open("wb") as f:
        _write(Writer(f, chunk_size=CHUNK, compression=CompressionType.ZSTD, enable_data_crcs=True), calls)
    return ours, theirs


def _from_mcap(path: Path) -> dict[str, Any]:
    """What the mcap package's reader and mcap-ros2-support's decoder read, in the shape of our reader's
    :class:`FlightLog`."""
    tel: list[Any] = []
    frames: list[tuple[float, bool, int, int, bytes, str, bool]] = []
    events: list[tuple[float, str, str]] = []
    truth: list[tuple[float, float, float, float]] = []
    with path.open("rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
        stats = reader.get_summary().statistics  # type: ignore[union-attr]
        topics = {c.id: c.topic for c in reader.get_summary().channels.values()}  # type: ignore[union-attr]
        for _schema, channel, _msg, m in reader.iter_decoded_messages(log_time_order=False):
            if channel.topic == TOPIC_TELEMETRY:
                tel.append(m)
            elif channel.topic in (TOPIC_RX, TOPIC_TX):
                t = m.header.stamp.sec + m.header.stamp.nanosec * 1e-9
                data = b"" if m.is_rtr else bytes(m.data[: min(m.dlc, 8)])
                frames.append((t, channel.topic == TOPIC_TX, m.id, m.dlc, data, m.header.frame_id, m.is_rtr))
            elif channel.topic == TOPIC_EVENTS:
                events.append((m.t, m.kind, m.text))
            else:
                truth.append((m.t, m.x, m.y, m.phi))
    assert stats is not None
    return {
        "telemetry": {name: np.array([getattr(m, name) for m in tel], dtype=np.float64) for name in SCALARS},
        "cost": np.array([list(m.cost) for m in tel]).reshape(len(tel), N),
        "theta_hat": np.array([list(m.theta_hat) for m in tel]).reshape(len(tel), 3 * N),
        "frames": frames,
        "events": events,
        "truth": np.array(truth).reshape(len(truth), 4),
        "metadata": metadata,
        "counts": {topics[cid]: n for cid, n in stats.channel_message_counts.items()},
    }


def _ours(log: FlightLog) -> dict[str, Any]:
    return {
        "telemetry": log.telemetry,
        "cost": log.cost,
        "theta_hat": log.theta_hat,
        "frames": [(f.t, f.tx, f.can_id, f.dlc, f.data, f.channel, f.rtr) for f in log.frames],
        "events": log.events,
        "truth": np.column_stack([log.truth[k] for k in ("t", "x", "y", "phi")]),
        "metadata": log.metadata,
        "counts": {k: v for k, v in log.counts.items() if v},
    }


def _assert_same(ours: dict[str, Any], theirs: dict[str, Any]) -> None:
    assert ours["telemetry"].keys() == theirs["telemetry"].keys()
    for name, col in theirs["telemetry"].items():
        np.testing.assert_array_equal(ours["telemetry"][name], col, err_msg=name)
    for key in ("cost", "theta_hat", "truth"):
        np.testing.assert_array_equal(ours[key], theirs[key], err_msg=key)
    assert ours["frames"] == theirs["frames"]
    assert ours["events"] == theirs["events"]
    assert ours["metadata"] == theirs["metadata"]
    assert ours["counts"] == theirs["counts"]


@pytest.mark.parametrize("seed", [1, 2])
def test_both_writers_write_the_same_file_and_both_readers_read_it_alike(tmp_path: Path, seed: int) -> None:
    ours, theirs = _files(tmp_path, seed)
    assert ours.read_bytes() == theirs.read_bytes()
    expected = _from_mcap(theirs)
    # The file holds what the script wrote: every kind of message, many chunks, the generic decoder's frames.
    assert len(expected["telemetry"]["t"]) > 1000 and len(expected["truth"]) > 50 and expected["events"]
    assert any(f[5] == "can10" for f in expected["frames"]) and any(f[5] == CHANNEL for f in expected["frames"])
    with theirs.open("rb") as f:
        assert len(make_reader(f).get_summary().chunk_indexes) > 10  # type: ignore[union-attr]
    for path in (ours, theirs):
        log = load(path)
        assert log.finished and not log.damaged and not log.problem
        _assert_same(_ours(log), expected)


def test_the_records_we_write_are_the_ones_the_script_wrote(tmp_path: Path) -> None:
    # Record by record through the mcap package's stream reader: each message's channel, times and bytes, in the
    # order written (the block writer lays out the Message records itself; the mcap package only reads them).
    ours, _ = _files(tmp_path, 3)
    with ours.open("rb") as f:
        topics = {c.id: c.topic for c in make_reader(f).get_summary().channels.values()}  # type: ignore[union-attr]
    got = [
        (topics[m.channel_id], m.log_time, m.data)
        for m in StreamReader(io.BytesIO(ours.read_bytes()), emit_chunks=True).records
        for m in (breakup_chunk(m) if isinstance(m, Chunk) else [m])
        if isinstance(m, Message)
    ]
    want: list[tuple[str, int, bytes]] = []
    for call in _script(3, BLOCKS):
        if call[0] == "block":
            _, tp, ns, data = call
            size = len(data) // len(ns)
            for i, t in enumerate(ns.tolist()):
                want.append((str(tp) if np.ndim(tp) == 0 else str(tp[i]), t, data[i * size : (i + 1) * size]))
        elif call[0] == "one":
            want.append((call[1], call[2], call[3]))
    assert len(got) == len(want) > 5_000
    assert got == want


def test_a_file_cut_after_a_chunk_reads_that_far_in_both_readers(tmp_path: Path) -> None:
    ours, _ = _files(tmp_path, 4)
    with ours.open("rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    cis = summary.chunk_indexes
    topic = {c.id: c.topic for c in summary.channels.values()}
    ci = cis[len(cis) // 2]
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(ours.read_bytes()[: ci.chunk_start_offset + ci.chunk_length])
    log = load(cut)
    assert not log.finished and not log.damaged
    # The mcap package's stream reader reads the chunks up to the cut, then meets the end of the file.
    theirs = {"tel": 0, "frames": 0}
    with pytest.raises(Exception):  # noqa: B017 - mcap says "end of file" in its own way
        for rec in StreamReader(io.BytesIO(cut.read_bytes()), emit_chunks=True).records:
            if isinstance(rec, Chunk):
                for m in breakup_chunk(rec):
                    if isinstance(m, Message) and topic[m.channel_id] in (TOPIC_RX, TOPIC_TX):
                        theirs["frames"] += 1
                    elif isinstance(m, Message) and topic[m.channel_id] == TOPIC_TELEMETRY:
                        theirs["tel"] += 1
    whole = load(ours)
    assert 0 < len(log.telemetry["t"]) < len(whole.telemetry["t"])
    assert theirs == {"tel": len(log.telemetry["t"]), "frames": len(log.frames)}
    np.testing.assert_array_equal(log.telemetry["t"], whole.telemetry["t"][: len(log.telemetry["t"])])
