"""Bad input to the flight-log readers: one line and exit 2 (``wmr-rt log``), python-can's documented error (the
``.mcap`` reader plugin), never a traceback; cut files read up to the cut, damaged chunks skipped and reported.

The fuzz targets use the project's hypothesis profiles (``ci``: 300 examples each, as tests/test_fuzz.py).
"""

from __future__ import annotations

import errno
import io
import json
import logging
import os
import re
import struct
import subprocess
import sys
from pathlib import Path
from typing import Any

import can
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from mcap.reader import make_reader
from mcap.records import Channel, Chunk, DataEnd, Message
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.writer import Writer
from mcap_ros2.writer import Writer as Ros2Writer

from hil.hil_run import run_lockstep, virtual_buses
from hil.scenario import load_scenario
from wmr_rt.cli.main import main
from wmr_rt.flightlog.reader.reader import load
from wmr_rt.flightlog.recorder import FRAME_SCHEMA, TOPIC_RX, TOPIC_TX

settings.register_profile("ci", max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
settings.register_profile("long", max_examples=10_000, deadline=None, suppress_health_check=list(HealthCheck))
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))

FIXTURE = [HealthCheck.function_scoped_fixture]


def rechunk(raw: bytes, chunk_size: int, keep: int) -> bytes:
    """The same log (schemas, channels, metadata, in file order its first ``keep`` messages and every event) written
    with small chunks."""
    reader = make_reader(io.BytesIO(raw))
    summary = reader.get_summary()
    assert summary is not None
    out = io.BytesIO()
    w = Writer(out, chunk_size=chunk_size)
    w.start(profile="ros2", library="wmr-rt tests")
    sid = {s.id: w.register_schema(s.name, s.encoding, s.data) for s in summary.schemas.values()}
    cid = {c.id: w.register_channel(c.topic, c.message_encoding, sid[c.schema_id]) for c in summary.channels.values()}
    for m in reader.iter_metadata():
        w.add_metadata(m.name, dict(m.metadata))
    for i, (_, ch, msg) in enumerate(reader.iter_messages(log_time_order=False)):
        if i >= keep and ch.topic != "/wmr_rt/events":
            continue
        w.add_message(cid[ch.id], log_time=msg.log_time, publish_time=msg.publish_time, data=msg.data)
    w.finish()  # type: ignore[no-untyped-call]
    return out.getvalue()


def chunk_map(raw: bytes) -> list[tuple[int, int, int]]:
    """(offset of the compressed records, offset where the chunk record ends, CAN frames in it) for each chunk of
    the data section."""
    buf = io.BytesIO(raw)
    topics: dict[int, str] = {}
    out = []
    for rec in StreamReader(buf, emit_chunks=True).records:
        if isinstance(rec, DataEnd):
            break
        if isinstance(rec, Chunk):
            inner = breakup_chunk(rec)
            topics.update({r.id: r.topic for r in inner if isinstance(r, Channel)})
            n = sum(1 for r in inner if isinstance(r, Message) and topics[r.channel_id] in (TOPIC_RX, TOPIC_TX))
            out.append((buf.tell() - len(rec.data), buf.tell(), n))
    return out


def chunk_ends(raw: bytes) -> list[tuple[int, int]]:
    """(offset where the chunk record ends, CAN frames in it) for each chunk of the data section."""
    return [(end, n) for _, end, n in chunk_map(raw)]


@pytest.fixture(scope="module")
def flight_log(tmp_path_factory: pytest.TempPathFactory) -> bytes:
    """A real flight log (a lockstep run: bring-up, 20 steps, shutdown; every channel; its first 300 messages and
    every event), in ~2 kB chunks."""
    path = tmp_path_factory.mktemp("input") / "run.mcap"
    run_lockstep(load_scenario("paper-multi"), duration=0.02, log_path=path, buses=virtual_buses("wmr-rt-log-input"))
    raw = rechunk(path.read_bytes(), chunk_size=2048, keep=300)
    assert len(chunk_ends(raw)) >= 8
    return raw


@pytest.fixture(scope="module")
def frames(flight_log: bytes, tmp_path_factory: pytest.TempPathFactory) -> list[can.Message]:
    path = tmp_path_factory.mktemp("frames") / "whole.mcap"
    path.write_bytes(flight_log)
    out = list(can.LogReader(str(path)))
    assert len(out) > 200
    return out


def key(m: can.Message) -> tuple[Any, ...]:
    return (m.timestamp, m.arbitration_id, m.is_remote_frame, bytes(m.data), m.is_rx, m.channel)


def damage(raw: bytes, data: st.DataObject, max_flips: int = 3) -> tuple[bytes, int, int]:
    """The file cut at a drawn offset, then up to ``max_flips`` bytes XORed with drawn values."""
    cut = data.draw(st.integers(0, len(raw)), label="cut")
    out = bytearray(raw[:cut])
    flips = data.draw(st.integers(0, max_flips if out else 0), label="flips")
    for _ in range(flips):
        i = data.draw(st.integers(0, len(out) - 1), label="at")
        out[i] ^= data.draw(st.integers(1, 255), label="xor")
    return bytes(out), cut, flips


# --- the python-can plugin ------------------------------------------------------------------------------------------


@settings(suppress_health_check=FIXTURE)
@given(st.data())
def test_plugin_on_cut_and_damaged_logs(
    tmp_path: Path, flight_log: bytes, frames: list[can.Message], data: st.DataObject
) -> None:
    """A cut file yields exactly the frames of its complete chunks and ends; a damaged one yields frames and ends or
    raises can.CanOperationError; nothing else ever escapes."""
    raw, cut, flips = damage(flight_log, data)
    p = tmp_path / "x.mcap"
    p.write_bytes(raw)
    got: list[can.Message] = []
    try:
        for m in can.LogReader(str(p)):
            got.append(m)
    except can.CanOperationError as exc:
        assert str(exc).startswith(str(p)) and "\n" not in str(exc)
        assert flips or cut == 0  # a file that is only cut never raises, unless it holds no byte at all
        return
    if not flips:
        expected = sum(n for end, n in chunk_ends(flight_log) if end <= cut)
        assert [key(m) for m in got] == [key(m) for m in frames[:expected]]


@settings(suppress_health_check=FIXTURE)
@given(st.binary(max_size=300), st.booleans())
def test_plugin_on_random_bytes(tmp_path: Path, blob: bytes, magic: bool) -> None:
    p = tmp_path / "x.mcap"
    p.write_bytes((b"\x89MCAP0\r\n" if magic else b"") + blob)
    try:
        list(can.LogReader(str(p)))
    except can.CanOperationError as exc:
        assert str(exc).startswith(str(p))


FOREIGN = st.fixed_dictionaries(
    {
        "topic": st.sampled_from([TOPIC_RX, TOPIC_TX, "/chatter", "/can/rx/other"]),
        "schema": st.sampled_from(["can_msgs/msg/Frame", "std_msgs/msg/String", ""]),
        "schema_encoding": st.sampled_from(["ros2msg", "jsonschema", "ros2idl", ""]),
        "definition": st.sampled_from([FRAME_SCHEMA, "string data\n", "int32 id\n", "not a definition !!\n", ""]),
        "message_encoding": st.sampled_from(["cdr", "json", "protobuf", ""]),
        "messages": st.lists(st.binary(max_size=64), max_size=4),
    }
)


@settings(suppress_health_check=FIXTURE)
@given(FOREIGN)
def test_plugin_on_foreign_mcap(tmp_path: Path, spec: dict[str, Any]) -> None:
    """MCAP files of other schemas, schema encodings and message encodings, with random payloads: frames and an end,
    or can.CanOperationError."""
    p = tmp_path / "x.mcap"
    with p.open("wb") as fh:
        w = Writer(fh)
        w.start()
        sid = w.register_schema(spec["schema"], spec["schema_encoding"], spec["definition"].encode())
        cid = w.register_channel(spec["topic"], spec["message_encoding"], sid)
        for i, payload in enumerate(spec["messages"]):
            w.add_message(cid, log_time=i, publish_time=i, data=payload)
        w.finish()  # type: ignore[no-untyped-call]
    try:
        got = list(can.LogReader(str(p)))
    except can.CanOperationError as exc:
        assert str(exc).startswith(str(p))
    else:
        assert len(got) <= len(spec["messages"])


def write_foreign(path: Path, kind: str) -> None:
    """Files that are not CAN logs (or not MCAP)."""
    if kind == "zero-byte":
        path.write_bytes(b"")
    elif kind == "text":
        path.write_bytes(b"hello, not mcap\n")
    elif kind == "png":
        path.write_bytes(b"\x89PNG\r\n\x1a\n" + bytes(200))
    elif kind in ("ros2 bag", "foreign Frame definition"):
        with path.open("wb") as fh:
            ros = Ros2Writer(fh)
            if kind == "ros2 bag":
                s = ros.register_msgdef("std_msgs/msg/String", "string data\n")
                ros.write_message("/chatter", s, {"data": "hi"}, log_time=1, publish_time=1)
            else:
                s = ros.register_msgdef("can_msgs/msg/Frame", "string text\n")
                ros.write_message(TOPIC_RX, s, {"text": "hi"}, log_time=1, publish_time=1)
            ros.finish()  # type: ignore[no-untyped-call]
    elif kind in ("json on /can/rx", "json only", "no channels"):
        with path.open("wb") as fh:
            w = Writer(fh)
            w.start()
            if kind != "no channels":
                sid = w.register_schema("Foo", "jsonschema", b'{"type": "object"}')
                cid = w.register_channel(TOPIC_RX if kind == "json on /can/rx" else "/other", "json", sid)
                w.add_message(cid, log_time=1, publish_time=1, data=json.dumps({"a": 1}).encode())
            w.finish()  # type: ignore[no-untyped-call]
    else:  # pragma: no cover
        raise AssertionError(kind)


PLUGIN_FOREIGN = [
    ("zero-byte", "empty file"),
    ("text", "not an MCAP file"),
    ("png", "not an MCAP file"),
    ("ros2 bag", "without a /can/rx or /can/tx channel (its channels: /chatter)"),
    ("no channels", "without a /can/rx or /can/tx channel (its channels: none)"),
    ("json only", "without a /can/rx or /can/tx channel (its channels: /other)"),
    ("json on /can/rx", "channel /can/rx holds Foo (jsonschema) in json, not can_msgs/msg/Frame"),
    ("foreign Frame definition", "does not decode"),
]


@pytest.mark.parametrize(("kind", "message"), PLUGIN_FOREIGN)
def test_plugin_refuses_foreign_files(tmp_path: Path, kind: str, message: str) -> None:
    p = tmp_path / "x.mcap"
    write_foreign(p, kind)
    with pytest.raises(can.CanOperationError) as info:
        list(can.LogReader(str(p)))
    assert str(info.value).startswith(f"{p}: ") and message in str(info.value)


def test_plugin_cannot_open(tmp_path: Path) -> None:
    """A missing file or a directory: OSError at open, as python-can's own readers."""
    with pytest.raises(FileNotFoundError):
        can.LogReader(str(tmp_path / "missing.mcap"))
    (tmp_path / "dir.mcap").mkdir()
    with pytest.raises(IsADirectoryError):
        can.LogReader(str(tmp_path / "dir.mcap"))


def test_plugin_warns_at_a_cut_and_skips_a_damaged_chunk(
    tmp_path: Path, flight_log: bytes, frames: list[can.Message], caplog: pytest.LogCaptureFixture
) -> None:
    ends = chunk_ends(flight_log)
    (end3, _), (end4, n4) = ends[3], ends[4]
    p = tmp_path / "x.mcap"
    p.write_bytes(flight_log[: (end3 + end4) // 2])  # inside the fifth chunk
    with caplog.at_level(logging.WARNING, logger="can.io.mcap"):
        got = list(can.LogReader(str(p)))
    assert [key(m) for m in got] == [key(m) for m in frames[: sum(n for _, n in ends[:4])]]
    # The reader's own records only: another logger's (python-can's "... was not properly shut down" when a bus of
    # another test is collected meanwhile) is not this test's subject.
    (warning,) = [r.getMessage() for r in caplog.records if r.name == "can.io.mcap"]
    found = re.fullmatch(
        rf"{re.escape(str(p))}: cut at byte {(end3 + end4) // 2}, inside the record at byte (\d+) \(a killed run or "
        r"a copy in progress\): read the messages of its complete chunks",
        warning,
    )
    assert found and end3 <= int(found[1]) < (end3 + end4) // 2, warning  # the fifth chunk's record
    caplog.clear()
    # One byte flipped inside the fifth chunk's compressed data: that chunk is skipped, every other frame is read.
    raw = bytearray(flight_log)
    raw[end4 - 40] ^= 0xFF
    p.write_bytes(bytes(raw))
    with caplog.at_level(logging.WARNING, logger="can.io.mcap"):
        got = list(can.LogReader(str(p)))
    before = sum(n for _, n in ends[:4])
    assert [key(m) for m in got] == [key(m) for m in frames[:before] + frames[before + n4 :]]
    assert any("skipped a damaged chunk" in r.getMessage() for r in caplog.records if r.name == "can.io.mcap")


def test_can_player_replays_a_cut_file_and_names_a_foreign_one(tmp_path: Path, flight_log: bytes) -> None:
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(flight_log[: len(flight_log) // 2])
    player = [sys.executable, "-m", "can.player", "-i", "virtual", "-c", "wmr-rt-replay", "--ignore-timestamps"]
    proc = subprocess.run([*player, str(cut)], capture_output=True, text=True, timeout=60, check=False)
    assert proc.returncode == 0, proc.stderr
    assert "Traceback" not in proc.stderr and len(proc.stderr.strip().splitlines()) == 1
    assert f"{cut}: cut at byte {len(flight_log) // 2}, inside the record at byte " in proc.stderr
    # can_player itself catches no reader error: a foreign file ends in python-can's traceback, whose last line is
    # the documented error naming the file.
    foreign = tmp_path / "foreign.mcap"
    write_foreign(foreign, "ros2 bag")
    proc = subprocess.run([*player, str(foreign)], capture_output=True, text=True, timeout=60, check=False)
    assert proc.stderr.strip().splitlines()[-1].startswith(f"can.exceptions.CanOperationError: {foreign}: ")


# --- wmr-rt log -----------------------------------------------------------------------------------------------------


def run_log(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    code = main(argv)
    out, err = capsys.readouterr()
    return code, out, err


def commands(path: Path, tmp: Path) -> list[list[str]]:
    return [
        ["log", "info", str(path)],
        ["log", "frames", str(path)],
        ["log", "export", str(path), "--csv", str(tmp / "out.csv")],
        ["log", "plot", str(path), "--out", str(tmp / "figs")],
    ]


LOG_BAD = [
    ("zero-byte", "empty file, not an MCAP log"),
    ("text", "not an MCAP file (bad magic)"),
    ("png", "not an MCAP file (bad magic)"),
    ("ros2 bag", "not a wmr-rt flight log (an MCAP file without its channels; channels here: /chatter)"),
    ("no channels", "not a wmr-rt flight log (an MCAP file without its channels; channels here: none)"),
    ("json only", "not a wmr-rt flight log (an MCAP file without its channels; channels here: /other)"),
    ("json on /can/rx", "channel /can/rx holds Foo (jsonschema) in json, not can_msgs/msg/Frame"),
    ("foreign Frame definition", "does not decode as wmr-rt writes it"),
]


@pytest.mark.parametrize(("kind", "message"), LOG_BAD)
def test_log_commands_refuse_foreign_files_in_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], kind: str, message: str
) -> None:
    p = tmp_path / "x.mcap"
    write_foreign(p, kind)
    for argv in commands(p, tmp_path):
        code, out, err = run_log(argv, capsys)
        assert (code, out) == (2, ""), argv
        assert err.splitlines() == [f"wmr-rt: error: {p}: {err.split(': ', 3)[-1].strip()}"]
        assert message in err, (argv, err)


def test_log_commands_refuse_missing_directories_and_cut_files(
    tmp_path: Path, flight_log: bytes, capsys: pytest.CaptureFixture[str]
) -> None:
    (tmp_path / "dir.mcap").mkdir()
    first_chunk = chunk_ends(flight_log)[0][0]
    cases = {
        "missing.mcap": (None, "No such file or directory"),
        "dir.mcap": (None, "Is a directory"),
        "magic.mcap": (flight_log[:5], "truncated MCAP file, no readable messages"),
        "header.mcap": (flight_log[:40], "truncated MCAP file, no readable messages"),
        "chunk.mcap": (flight_log[: first_chunk - 10], "truncated MCAP file, no readable messages"),
    }
    for name, (content, message) in cases.items():
        p = tmp_path / name
        if content is not None:
            p.write_bytes(content)
        for argv in commands(p, tmp_path):
            code, out, err = run_log(argv, capsys)
            assert (code, out, err) == (2, "", f"wmr-rt: error: {p}: {message}\n"), argv


def test_a_cut_log_is_read_to_the_cut(tmp_path: Path, flight_log: bytes, capsys: pytest.CaptureFixture[str]) -> None:
    ends = chunk_ends(flight_log)
    p = tmp_path / "cut.mcap"
    p.write_bytes(flight_log[: ends[5][0] + 3])
    code, out, err = run_log(["log", "frames", str(p)], capsys)
    assert code == 0 and len(out.splitlines()) == sum(n for _, n in ends[:6])
    note = f"note: {p} was never finished (a crashed or killed run); read what it holds"
    assert err == f"{note} (cut at byte {ends[5][0] + 3}, inside the record at byte {ends[5][0]})\n"


def test_a_damaged_chunk_is_listed_and_skipped(
    tmp_path: Path, flight_log: bytes, capsys: pytest.CaptureFixture[str]
) -> None:
    """Exit 3 with the damage listed, the rest read, even when the damaged chunk held the channels' definitions
    (a finished file repeats them in its summary)."""
    ends = chunk_ends(flight_log)
    p = tmp_path / "damaged.mcap"
    for chunk in (0, 4):
        raw = bytearray(flight_log)
        raw[ends[chunk][0] - 40] ^= 0xFF
        p.write_bytes(bytes(raw))
        code, out, err = run_log(["log", "frames", str(p)], capsys)
        assert code == 3, err
        assert len(out.splitlines()) == sum(n for _, n in ends) - ends[chunk][1]
        (line,) = err.splitlines()
        assert line.startswith(f"damaged: {p}: the chunk with the messages logged from 2025-01-01 ")


@pytest.fixture(scope="module")
def sim_log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from hil.simulator import simulate

    path = tmp_path_factory.mktemp("sim") / "sim.mcap"
    simulate(load_scenario("line"), duration=0.2, log_path=path)
    return path


def test_info_does_not_count_a_completed_run_as_a_fault(
    sim_log: Path, flight_log: bytes, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from wmr_rt.cli.log import is_fault

    code, out, _ = run_log(["log", "info", str(sim_log)], capsys)  # the offline simulator's end: "offline run of ..."
    assert code == 0 and "faults: 0\n" in out
    p = tmp_path / "run.mcap"
    p.write_bytes(flight_log)
    code, out, _ = run_log(["log", "info", str(p)], capsys)  # the robot session's end: "end: completed"
    assert code == 0 and "faults: 0\n" in out
    assert not is_fault("end", "end: completed") and not is_fault("status", "status ok")
    for kind, text in [
        ("end", "end: safe stop: stale_feedback"),
        ("end", "end: stopped by SIGINT"),
        ("end", "end: bring-up failed"),
        ("status", "status stale_feedback"),
        ("fault", "safe stop at t = 1.000 s: ..."),
        ("error", "offline run of line blew up at t = 1 s: math range error"),
    ]:
        assert is_fault(kind, text)


def test_outputs_are_checked_before_reading(
    sim_log: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    import wmr_rt.cli.log as log_cli

    def no_reading(path: str) -> None:
        raise AssertionError("the log was read before its output was checked")

    monkeypatch.setattr(log_cli, "load", no_reading)
    (tmp_path / "a-file").write_text("")
    cases = [
        (["log", "export", str(sim_log), "--csv", str(tmp_path)], f"CSV {tmp_path}: is a directory"),
        (
            ["log", "export", str(sim_log), "--csv", str(tmp_path / "a-file" / "x.csv")],
            f"CSV {tmp_path / 'a-file' / 'x.csv'}: its folder {tmp_path / 'a-file'} is not a folder",
        ),
        (
            ["log", "plot", str(sim_log), "--out", str(tmp_path / "a-file")],
            f"figure folder {tmp_path / 'a-file'}: is a file, not a folder",
        ),
    ]
    for argv, message in cases:
        assert run_log(argv, capsys) == (2, "", f"wmr-rt: error: {message}\n"), argv


@pytest.mark.skipif(not Path("/dev/full").exists(), reason="no /dev/full here")
def test_a_failed_write_is_one_line(sim_log: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert run_log(["log", "export", str(sim_log), "--csv", "/dev/full"], capsys) == (
        2,
        "",
        "wmr-rt: error: CSV /dev/full: No space left on device\n",
    )


def test_a_failed_figure_write_is_one_line(
    sim_log: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    import hil.plots

    def full_disk(runs: Any, out_dir: Path) -> list[Path]:
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(out_dir / "fig03_trajectory.png"))

    monkeypatch.setattr(hil.plots, "write_figures", full_disk)
    out = tmp_path / "figs"
    assert run_log(["log", "plot", str(sim_log), "--out", str(out)], capsys) == (
        2,
        "",
        f"wmr-rt: error: figure folder {out}: No space left on device\n",
    )


@settings(suppress_health_check=FIXTURE)
@given(st.data())
def test_log_commands_on_cut_and_damaged_logs(
    tmp_path: Path, flight_log: bytes, capsys: pytest.CaptureFixture[str], data: st.DataObject
) -> None:
    """``wmr-rt log info|frames|export`` in-process: exit 0, 2 or 3, never an exception; exit 2 is one line."""
    raw, cut, flips = damage(flight_log, data)
    p = tmp_path / "x.mcap"
    p.write_bytes(raw)
    cmd = data.draw(st.sampled_from(["info", "frames", "export"]), label="command")
    extra = {"info": [], "frames": ["--limit", "5"], "export": ["--csv", str(tmp_path / "x.csv")]}[cmd]
    capsys.readouterr()
    code, _, err = run_log(["log", cmd, str(p), *extra], capsys)
    assert code in (0, 2, 3)
    lines = err.splitlines()
    if code == 2:
        assert len(lines) == 1 and lines[0].startswith(f"wmr-rt: error: {p}: ")
    else:
        assert all(ln.startswith((f"note: {p} ", f"damaged: {p}: ")) for ln in lines), lines
        assert (code == 3) == any(ln.startswith("damaged: ") for ln in lines)
        if not flips:  # only cut: read to the cut, and the note says where the file was cut
            notes = [ln for ln in lines if ln.startswith("note: ")]
            assert code == 0 and len(notes) == (cut < len(flight_log))
            assert all(f"read what it holds (cut at byte {cut}" in ln for ln in notes), notes


@settings(suppress_health_check=FIXTURE)
@given(st.data())
def test_reader_on_damaged_chunks(tmp_path: Path, flight_log: bytes, data: st.DataObject) -> None:
    """Bytes flipped inside chunks' compressed records of a finished log: each damaged chunk is reported and the
    frames of every other chunk read (all of them, if the flips changed nothing), never a LogError (``wmr-rt log``'s
    exit 2): messages after a damaged chunk that held their channels' definitions decode by the summary's."""
    chunks = chunk_map(flight_log)
    raw = bytearray(flight_log)
    hit = set()
    for _ in range(data.draw(st.integers(1, 3), label="flips")):
        c = data.draw(st.integers(0, len(chunks) - 1), label="chunk")
        start, end, _ = chunks[c]
        raw[data.draw(st.integers(start, end - 1), label="at")] ^= data.draw(st.integers(1, 255), label="xor")
        hit.add(c)
    p = tmp_path / "x.mcap"
    p.write_bytes(bytes(raw))
    log = load(p)
    assert log.finished and len(log.damaged) <= len(hit)
    total = sum(n for _, _, n in chunks)
    assert total - sum(chunks[c][2] for c in hit) <= len(log.frames) <= total
    assert log.damaged or len(log.frames) == total


def test_a_bad_frame_filter_is_the_only_line(
    tmp_path: Path, flight_log: bytes, capsys: pytest.CaptureFixture[str]
) -> None:
    p = tmp_path / "cut.mcap"
    p.write_bytes(flight_log[: len(flight_log) // 2])  # readable, with a note: the filter is refused before reading
    assert run_log(["log", "frames", str(p), "--filter", "zz"], capsys) == (
        2,
        "",
        "wmr-rt: error: --filter 'zz': expected hex ID:MASK, e.g. 00E:01F\n",
    )


@pytest.mark.parametrize("limit", ["-3", "x", "1.5"])
def test_a_bad_frame_limit_is_the_only_line(
    limit: str, tmp_path: Path, flight_log: bytes, capsys: pytest.CaptureFixture[str]
) -> None:
    p = tmp_path / "f.mcap"
    p.write_bytes(flight_log)
    with pytest.raises(SystemExit) as exc:
        main(["log", "frames", str(p), "--limit", limit])
    out, err = capsys.readouterr()
    assert (exc.value.code, out) == (2, "")
    assert err.count("\n") == 1 and "argument --limit: " in err and repr(limit) in err


DEVICE_CHECK = """
import resource, sys
resource.setrlimit(resource.RLIMIT_AS, (4 << 30, 4 << 30))  # a regression fails with MemoryError, not the machine
import can
from wmr_rt.cli.main import main
from wmr_rt.flightlog.plugin.mcap_can import McapReaderPlugin
code = main(["log", "info", "/dev/zero"])
try:
    McapReaderPlugin("/dev/zero")
except can.CanOperationError as exc:
    print(exc)
sys.exit(code)
"""


@pytest.mark.skipif(not Path("/dev/zero").exists(), reason="no /dev/zero here")
def test_a_device_is_refused_by_its_first_bytes() -> None:
    """Only the magic is read of a file that is not MCAP: /dev/zero is refused at once, not read until memory ends
    (in a child process with its address space limited)."""
    env = {**os.environ, "OPENBLAS_NUM_THREADS": "1"}
    proc = subprocess.run(
        [sys.executable, "-c", DEVICE_CHECK], capture_output=True, text=True, timeout=60, check=False, env=env
    )
    assert (proc.returncode, proc.stdout, proc.stderr) == (
        2,
        "/dev/zero: not an MCAP file (bad magic)\n",
        "wmr-rt: error: /dev/zero: not an MCAP file (bad magic)\n",
    )


@pytest.mark.parametrize(
    ("cmd", "data", "text"),
    [
        (0x0E, struct.pack("<f", -1.5), "node 1 Set_Input_Torque -1.500 Nm"),
        (0x0D, struct.pack("<ff", 2.25, 0.125), "node 1 Set_Input_Vel 2.2500 rev/s ff 0.125 Nm"),
        (0x0D, struct.pack("<f", 2.25), "node 1 Set_Input_Vel (malformed)"),
        (0x09, struct.pack("<ff", 0.5, -3.0), "node 1 Get_Encoder_Estimates pos 0.5000 rev vel -3.0000 rev/s"),
    ],
)
def test_frames_are_described_by_their_command(cmd: int, data: bytes, text: str) -> None:
    # What `wmr-rt log frames` prints after the id: both command kinds the loop sends, decoded.
    from wmr_rt.cli.log import describe

    assert describe((1 << 5) | cmd, data, "0.6") == text
