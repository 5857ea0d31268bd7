"""``wmr-rt log`` answers at once and streams: ``info`` from the summary and indexes (the same answers as a walk of
every message), ``frames --limit N`` stops after N, ``export`` streams with bounded memory and writes what a decode
of every message by mcap-ros2-support gives, byte for byte."""

from __future__ import annotations

import io
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer
from mcap_ros2.decoder import DecoderFactory

from hil.hil_run import run_lockstep, virtual_buses
from hil.scenario import load_scenario
from wmr_rt.cli.main import main
from wmr_rt.flightlog.producer.step_record import COLUMNS, write_csv
from wmr_rt.flightlog.producer.telemetry import SCALARS
from wmr_rt.flightlog.reader import reader as log_reader
from wmr_rt.flightlog.recorder import EVENT_SCHEMA, TELEMETRY_SCHEMA
from wmr_rt.flightlog.writer.cdr import FixedLayout, encoder

FULL_ONLY = ("bus load", "deadline misses", "feedback age", "torque feed-forward", "tracking error")


def rewrite(raw: bytes, chunk_size: int, data_crc: bool = False) -> bytes:
    """The same log (definitions, metadata, every message) with chunks of ``chunk_size`` bytes, the messages in
    (log time, topic) order, each channel's in its own order: the chunk layout is then the same however the writer
    process interleaved its blocks (which depends on the machine's load)."""
    reader = make_reader(io.BytesIO(raw))
    summary = reader.get_summary()
    assert summary is not None
    out = io.BytesIO()
    w = Writer(out, chunk_size=chunk_size, compression=CompressionType.ZSTD, enable_data_crcs=data_crc)
    w.start(profile="ros2", library="wmr-rt tests")
    sid = {s.id: w.register_schema(s.name, s.encoding, s.data) for s in summary.schemas.values()}
    cid = {c.id: w.register_channel(c.topic, c.message_encoding, sid[c.schema_id]) for c in summary.channels.values()}
    for m in reader.iter_metadata():
        w.add_metadata(m.name, dict(m.metadata))
    messages = [(msg.log_time, ch.topic, ch.id, msg) for _, ch, msg in reader.iter_messages(log_time_order=False)]
    messages.sort(key=lambda m: (m[0], m[1]))  # stable: a channel's messages keep their order
    for _, _, ch_id, msg in messages:
        w.add_message(cid[ch_id], log_time=msg.log_time, publish_time=msg.publish_time, data=msg.data)
    w.finish()  # type: ignore[no-untyped-call]
    return out.getvalue()


@pytest.fixture(scope="module")
def run_log(tmp_path_factory: pytest.TempPathFactory) -> bytes:
    """A lockstep run (bring-up, 1 s of control with switches, shutdown; every channel) in ~32 kB chunks."""
    path = tmp_path_factory.mktemp("tools") / "run.mcap"
    run_lockstep(load_scenario("paper-multi"), duration=1.0, log_path=path, buses=virtual_buses("wmr-rt-log-tools"))
    raw = rewrite(path.read_bytes(), chunk_size=32 * 1024)
    assert len(make_reader(io.BytesIO(raw)).get_summary().chunk_indexes) >= 20  # type: ignore[union-attr]
    return raw


def cli(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, list[str], str]:
    code = main(argv)
    out, err = capsys.readouterr()
    return code, out.splitlines(), err


def decoded(raw: bytes, topic: str) -> list[Any]:
    """Every message of ``topic``, decoded by mcap-ros2-support (the reference)."""
    reader = make_reader(io.BytesIO(raw), decoder_factories=[DecoderFactory()])
    return [d for _, _, _, d in reader.iter_decoded_messages(topics=[topic], log_time_order=False)]


def test_info_answers_from_the_summary_what_a_walk_of_every_message_does(
    run_log: bytes, tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    p = tmp_path / "run.mcap"
    p.write_bytes(run_log)
    decodes: list[int] = []
    original = log_reader.LogFile._decode_chunk

    def counting(self: log_reader.LogFile, *args: object) -> log_reader.Batch:
        decodes.append(1)
        return original(self, *args)  # type: ignore[arg-type]

    monkeypatch.setattr(log_reader.LogFile, "_decode_chunk", counting)
    code, fast, _ = cli(["log", "info", str(p)], capsys)
    summary = make_reader(io.BytesIO(run_log)).get_summary()
    assert summary is not None
    n_chunks = len(summary.chunk_indexes)
    ev = {cid for cid, c in summary.channels.items() if c.topic == "/wmr_rt/events"}
    event_chunks = sum(1 for ci in summary.chunk_indexes if ev & set(ci.message_index_offsets))
    assert code == 0 and fast[-1].startswith("(from the summary and indexes; checked: the summary's CRC and every")
    # Decoded: only the chunks of the events, of each channel's first message and of the last step.
    assert 0 < len(decodes) <= event_chunks + 2 and len(decodes) < n_chunks
    decodes.clear()
    code, full, _ = cli(["log", "info", "--full", str(p)], capsys)
    assert code == 0 and len(decodes) == n_chunks
    assert fast[:-1] == [ln for ln in full if not ln.startswith(FULL_ONLY)]
    assert any(ln.startswith("tracking error |h~| (true pose)") for ln in full)
    # And both say what a decode of every message gives.
    tel = decoded(run_log, "/wmr_rt/telemetry")
    events = decoded(run_log, "/wmr_rt/events")
    t = [m.t for m in tel]
    assert f"duration: {t[-1] - t[0]:.3f} s of control ({len(t)} steps)" in fast
    assert f"switching events: {sum(1 for e in events if e.kind == 'switch')}" in fast
    assert sum(1 for e in events if e.kind == "switch") > 0
    for topic in ("/can/rx", "/can/tx", "/wmr_rt/telemetry", "/wmr_rt/events", "/hil/truth"):
        assert any(ln.startswith(f"  {topic:<20} {len(decoded(run_log, topic)):8d} messages") for ln in fast), topic
    last = tel[-1]
    th = np.asarray(last.theta_hat).reshape(-1, 3)[last.active_model - 1]
    assert f"final theta_hat (model {last.active_model}): [{', '.join(f'{v:.4f}' for v in th)}]" in fast


def test_info_of_a_cut_file_walks_it(run_log: bytes, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    p = tmp_path / "cut.mcap"
    p.write_bytes(run_log[: len(run_log) * 2 // 3])
    code, lines, err = cli(["log", "info", str(p)], capsys)
    assert code == 0 and "(NOT finished)" in lines[0] and err.startswith(f"note: {p} was never finished")
    log = log_reader.load(p)
    assert f"duration: {log.telemetry['t'][-1] - log.telemetry['t'][0]:.3f} s of control" in lines[1]
    for topic, n in log.counts.items():
        assert any(ln.startswith(f"  {topic:<20} {n:8d} messages") for ln in lines)


def test_info_checks_every_chunk_by_the_data_section_crc_when_there_is_one(
    run_log: bytes, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    raw = rewrite(run_log, chunk_size=32 * 1024, data_crc=True)
    p = tmp_path / "crc.mcap"
    p.write_bytes(raw)
    code, lines, _ = cli(["log", "info", str(p)], capsys)
    assert code == 0 and lines[-1].endswith("checked: the summary's and the data section's CRCs)")
    # One byte flipped in a chunk that info does not decode: found by the data section's CRC, then its chunk named.
    summary = make_reader(io.BytesIO(raw)).get_summary()
    assert summary is not None
    events = {cid for cid, c in summary.channels.items() if c.topic == "/wmr_rt/events"}
    cis = sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)
    victim = next(ci for ci in cis[1:-1] if not events & set(ci.message_index_offsets))
    bad = bytearray(raw)
    bad[victim.chunk_start_offset + victim.chunk_length - 100] ^= 0x10
    p.write_bytes(bytes(bad))
    code, _, err = cli(["log", "info", str(p)], capsys)
    assert code == 3 and err.startswith(f"damaged: {p}: the chunk with the messages logged from ")
    # --no-verify trusts the file: the damage in a chunk it does not read goes unseen, and it says so.
    code, lines, err = cli(["log", "info", "--no-verify", str(p)], capsys)
    assert (code, err) == (0, "") and lines[-1].endswith("the chunks' CRCs not checked (--no-verify))")


def test_frames_limit_stops_after_n(
    run_log: bytes, tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    p = tmp_path / "run.mcap"
    p.write_bytes(run_log)
    chunks: list[int] = []
    original = log_reader.LogFile._decode_chunk

    def counting(self: log_reader.LogFile, *args: object) -> log_reader.Batch:
        chunks.append(1)
        return original(self, *args)  # type: ignore[arg-type]

    monkeypatch.setattr(log_reader.LogFile, "_decode_chunk", counting)
    code, every, _ = cli(["log", "frames", str(p)], capsys)
    n_chunks = len(chunks)
    assert code == 0 and len(every) == len(decoded(run_log, "/can/rx")) + len(decoded(run_log, "/can/tx"))
    chunks.clear()
    code, first, _ = cli(["log", "frames", str(p), "--limit", "7"], capsys)
    assert code == 0 and first == every[:7] and len(chunks) == 1 < n_chunks
    code, torques, _ = cli(["log", "frames", str(p), "--filter", "0x0E:0x1F", "--limit", "100"], capsys)
    expected = [ln for ln in every if " 00E [4] " in ln or " 02E [4] " in ln][:100]
    assert code == 0 and torques == expected and len(torques) == 100


def reference_csv(raw: bytes, path: Path) -> None:
    """The simulator's CSV from a decode of every message by mcap-ros2-support (the reader before the change did
    exactly this): the true pose when there is one per step."""
    tel = decoded(raw, "/wmr_rt/telemetry")
    truth = decoded(raw, "/hil/truth")
    rows = []
    for i, m in enumerate(tel):
        row = []
        for c in COLUMNS:
            if c in ("x", "y", "phi"):
                row.append(getattr(truth[i], c) if len(truth) == len(tel) else getattr(m, f"{c}_odo"))
            else:
                row.append(float(getattr(m, c)))
        rows.append(row)
    write_csv(path, rows)


def test_export_streams_the_same_csv(run_log: bytes, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    p = tmp_path / "run.mcap"
    p.write_bytes(run_log)
    out = tmp_path / "log.csv"
    assert cli(["log", "export", str(p), "--csv", str(out)], capsys)[0] == 0
    ref = tmp_path / "ref.csv"
    reference_csv(run_log, ref)
    assert out.read_bytes() == ref.read_bytes()
    # Cut: the complete chunks' steps (the pose from odometry unless the truth has as many), a note.
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(run_log[: len(run_log) // 2])
    code, lines, err = cli(["log", "export", str(cut), "--csv", str(out)], capsys)
    n = log_reader.load(cut).telemetry["t"].size
    assert code == 0 and lines == [f"wrote {n} rows to {out}"] and err.startswith(f"note: {cut} was never finished")
    pose = [COLUMNS.index(c) for c in ("x", "y", "phi")]

    def controller(lines: list[str]) -> list[list[str]]:
        return [[v for i, v in enumerate(ln.split(",")) if i not in pose] for ln in lines]

    got = out.read_text().splitlines()
    assert len(got) == n + 1 and controller(got[1:]) == controller(ref.read_text().splitlines()[1 : n + 1])


def synthetic_log(path: Path, steps: int) -> None:
    """A flight log of ``steps`` telemetry messages of a 10-model bank (written at once through FixedLayout)."""
    layout = FixedLayout("wmr_rt/msg/Telemetry", TELEMETRY_SCHEMA, lengths={"cost": 10, "theta_hat": 30})
    recs = layout.empty(steps)
    rng = np.random.default_rng(1)
    for name in SCALARS:
        recs[name] = rng.integers(1, 10, steps) if name in ("active_model", "status") else rng.random(steps)
    recs["t"] = np.arange(steps) * 1e-3
    recs["cost"] = rng.random((steps, 10))
    recs["theta_hat"] = rng.random((steps, 30))
    data = recs.tobytes()
    with path.open("wb") as fh:
        w = Writer(fh, compression=CompressionType.ZSTD)
        w.start(profile="ros2", library="wmr-rt tests")
        tel = w.register_channel(
            "/wmr_rt/telemetry", "cdr", w.register_schema("wmr_rt/msg/Telemetry", "ros2msg", TELEMETRY_SCHEMA.encode())
        )
        ev = w.register_channel(
            "/wmr_rt/events", "cdr", w.register_schema("wmr_rt/msg/Event", "ros2msg", EVENT_SCHEMA.encode())
        )
        w.add_metadata("wmr_rt.models", {"n_models": "10"})
        size = layout.size
        for i in range(steps):
            ns = 1_735_689_600_000_000_000 + i * 1_000_000
            w.add_message(tel, log_time=ns, publish_time=ns, data=data[i * size : (i + 1) * size])
        end = encoder("wmr_rt/msg/Event", EVENT_SCHEMA)({"t": steps * 1e-3, "kind": "end", "text": "end: completed"})
        w.add_message(ev, log_time=ns, publish_time=ns, data=end)
        w.finish()  # type: ignore[no-untyped-call]


PEAK_RSS = """
import resource, subprocess, sys
proc = subprocess.run(sys.argv[1:], stdout=subprocess.DEVNULL, check=False)
print(proc.returncode, resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss)
"""


def test_export_memory_does_not_grow_with_the_log(tmp_path: Path) -> None:
    """Peak RSS of ``log export`` as a child process: a log of 8x the steps (~100 MB of decoded telemetry, which
    the whole-file reader held several times over) costs no more than a few MB more."""
    peaks = {}
    for steps in (6_000, 48_000):
        log = tmp_path / f"s{steps}.mcap"
        synthetic_log(log, steps)
        cmd = [sys.executable, "-m", "wmr_rt.cli", "log", "export", str(log), "--csv", str(tmp_path / "o.csv")]
        out = subprocess.run([sys.executable, "-c", PEAK_RSS, *cmd], capture_output=True, text=True, check=True)
        code, kb = map(int, out.stdout.split())
        assert code == 0
        assert len((tmp_path / "o.csv").read_text().splitlines()) == steps + 1
        peaks[steps] = kb / 1024
    assert peaks[48_000] - peaks[6_000] < 15, peaks
    assert peaks[48_000] < 150, peaks


# --- info --full's streaming estimators (memory flat in the file's size) ------------------------------------------


@pytest.mark.parametrize("seed", range(4))
def test_histogram_percentiles_within_the_stated_resolution(seed: int) -> None:
    from wmr_rt.flightlog.reader.stats import FLOOR, RELATIVE, LogHistogram

    rng = np.random.default_rng(seed)
    data = np.concatenate(
        [
            rng.lognormal(mean=3.0, sigma=1.5, size=20_000),  # step durations, latenesses [us]
            rng.normal(0.0, 50.0, size=5_000),  # both signs
            np.zeros(300),
            [1e12, np.nan, np.inf],  # beyond the ceiling; not finite: left out
        ]
    )
    h = LogHistogram()
    for part in np.array_split(data, 37):  # batch by batch, as chunks come
        h.add(part)
    finite = data[np.isfinite(data)]
    assert h.n == finite.size and h.max == finite.max() and h.min == finite.min()
    assert h.mean == pytest.approx(finite.mean(), rel=1e-12)
    for p in (0.0, 1.0, 50.0, 90.0, 99.0, 99.9, 100.0):
        exact = float(np.percentile(finite, p, method="lower"))
        assert abs(h.percentile(p) - exact) <= max(RELATIVE * abs(exact), FLOOR) * (1 + 1e-9), p


def test_histogram_reads_a_constant_exactly_and_counts_periods() -> None:
    from wmr_rt.flightlog.reader.stats import LogHistogram

    h = LogHistogram()
    h.add(np.full(1000, 250.0))
    assert h.percentile(50.0) == h.percentile(99.0) == 250.0
    iv = LogHistogram()
    iv.add(np.array([1000.0] * 500 + [2000.0, 3010.0, 1003.0, 997.0]))
    period = iv.percentile(50.0)
    assert period == pytest.approx(1000.0, rel=0.01)
    assert iv.steps_over(period) == 1 + 2  # an interval of two periods skips one, of three two
    late = LogHistogram()
    late.add(np.array([10.0] * 100 + [1500.0, 5000.0]))
    assert late.count_above(period) == 2


# --- log plot: streamed, memory flat in the file's size -----------------------------------------------------------


@pytest.fixture(scope="module")
def sim_logs(tmp_path_factory: pytest.TempPathFactory) -> dict[float, Path]:
    """Offline simulations' flight logs of 20 s (20,001 steps: under the plot's cap) and 160 s (the paper's run)."""
    from hil.scenario import load_scenario
    from hil.simulator import simulate

    out = {}
    for seconds in (20.0, 160.0):
        path = tmp_path_factory.mktemp("plotlogs") / f"sim{seconds:.0f}.mcap"
        simulate(load_scenario("paper-multi"), duration=seconds, log_path=path)
        out[seconds] = path
    return out


def test_a_short_logs_plot_data_are_every_step(sim_logs: dict[float, Path]) -> None:
    from hil.cli.log_plot import PLOT_COLUMNS, read_for_plot
    from wmr_rt.cli.log import LogRun
    from wmr_rt.flightlog.reader.reader import load

    run = read_for_plot(str(sim_logs[20.0]))
    whole = LogRun(load(sim_logs[20.0], frames=False))
    for c in PLOT_COLUMNS:
        assert np.array_equal(run.col(c), whole.col(c), equal_nan=True), c


def test_a_long_logs_plot_data_keep_the_curves(sim_logs: dict[float, Path]) -> None:
    from hil.cli.log_plot import MAX_ROWS, PLOT_COLUMNS, ZOOM_T, read_for_plot
    from wmr_rt.cli.log import LogRun
    from wmr_rt.flightlog.reader.reader import load

    run = read_for_plot(str(sim_logs[160.0]))
    whole = LogRun(load(sim_logs[160.0], frames=False))
    t, t_all = run.col("t"), whole.col("t")
    zoom = int(np.count_nonzero(t_all <= ZOOM_T))
    assert len(t) <= MAX_ROWS + zoom and len(t) < len(t_all)
    assert np.all(np.diff(t) > 0) and t[0] == t_all[0] and t[-1] == t_all[-1]
    rows = np.searchsorted(t_all, t)
    assert np.array_equal(t_all[rows], t)  # the rows kept are steps of the log, unchanged
    assert np.array_equal(t[:zoom], t_all[:zoom])  # every step of the zoomed figures' windows
    for c in PLOT_COLUMNS:
        assert np.array_equal(run.col(c), whole.col(c)[rows], equal_nan=True), c
        # the envelope keeps every curve's extremes, so the figures span the same ranges
        assert np.nanmin(run.col(c)) == np.nanmin(whole.col(c)) and np.nanmax(run.col(c)) == np.nanmax(whole.col(c))
    switches = np.flatnonzero(np.diff(whole.col("active_model")) != 0)
    kept_switches = np.flatnonzero(np.diff(run.col("active_model")) != 0)
    assert len(kept_switches) == len(switches)  # no switch of the active model lost


_PLOT_RSS = """
import resource, sys
from wmr_rt.cli.main import main
code = main(["log", "plot", sys.argv[1], "--out", sys.argv[2]])
print(code, resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)
"""


def test_plot_memory_is_flat_in_the_logs_length(sim_logs: dict[float, Path], tmp_path: Path) -> None:
    rss = {}
    for seconds, path in sim_logs.items():
        out = subprocess.run(
            [sys.executable, "-c", _PLOT_RSS, str(path), str(tmp_path / f"figs{seconds:.0f}")],
            capture_output=True,
            text=True,
            check=True,
        ).stdout.split()
        assert out[-2] == "0"
        rss[seconds] = int(out[-1]) / 1024  # [MB]
    # Eight times the steps (the whole log in memory took ~150 MB more): within 15 MB of the short log's.
    assert rss[160.0] < rss[20.0] + 15.0, rss
