"""The MCAP flight log: written by a HIL run, read back field by field; unfinished and bad files."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from hil.hil_run import run_lockstep, virtual_buses
from hil.scenario import load_scenario
from wmr_rt.cli.main import main
from wmr_rt.flightlog.reader.reader import LogError, load

TAPPED: dict[tuple[int, bool], int] = {}  # (id, RTR) -> frames an independent tap on the bus saw


@pytest.fixture(scope="module")
def demo_log(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, object]:
    import can

    path = tmp_path_factory.mktemp("log") / "run.mcap"
    channel = "wmr-rt-flight-log-tap"
    tap = can.Bus(interface="virtual", channel=channel)  # a third node on the bus: sees both sides' frames
    try:
        res = run_lockstep(load_scenario("paper-multi"), duration=3.0, log_path=path, buses=virtual_buses(channel))
        while (msg := tap.recv(0.0)) is not None:
            key = (msg.arbitration_id, msg.is_remote_frame)
            TAPPED[key] = TAPPED.get(key, 0) + 1
    finally:
        tap.shutdown()
    return path, res


def test_log_holds_every_step_and_frame(demo_log: tuple[Path, object]) -> None:
    path, res = demo_log
    log = load(path)
    assert log.finished
    sim = res.sim  # type: ignore[attr-defined]
    tel = log.telemetry
    assert tel["t"].size == len(sim.data) == 3001
    np.testing.assert_array_equal(tel["e_v"], sim.col("e_v"))
    np.testing.assert_array_equal(tel["tau_right"], sim.col("tau_right"))
    np.testing.assert_array_equal(tel["x_odo"], sim.col("x_odo"))
    np.testing.assert_array_equal(log.truth["x"], sim.col("x"))
    assert log.n_models == 10 and log.cost.shape == (3001, 10) and log.theta_hat.shape == (3001, 30)
    # Frames: every frame of the session, from bring-up's first to shutdown's last: per id (and RTR flag), the log
    # holds exactly what an independent tap on the bus saw.
    logged: dict[tuple[int, bool], int] = {}
    for f in log.frames:
        logged[(f.can_id, f.rtr)] = logged.get((f.can_id, f.rtr), 0) + 1
    assert logged == TAPPED
    tx = [f for f in log.frames if f.tx]
    rx = [f for f in log.frames if not f.tx]
    torques = [f for f in tx if f.can_id & 0x1F == 0x0E]
    assert all(f.dlc == 4 for f in torques)
    assert len(torques) > 2 * 3001  # each step's two, and bring-up's and shutdown's zero torques
    assert sum(1 for f in rx if f.can_id & 0x1F == 0x09) >= 2 * 3000
    # Bring-up's first frame is a Get_Version request (after the heartbeats it waits for), shutdown's last an IDLE
    # request (Set_Axis_State, 0x07) or a zero torque; they lie before the first and after the last step.
    first_tx, last_tx = tx[0], tx[-1]
    assert first_tx.rtr and first_tx.can_id & 0x1F == 0x00
    assert last_tx.can_id & 0x1F in (0x07, 0x0E)
    stamps = log.telemetry["stamp"]
    assert first_tx.t < 1735689600.0 + stamps[0] < 1735689600.0 + stamps[-1] <= last_tx.t + 1e-6
    kinds = {k for _, k, _ in log.events}
    assert {"bring-up", "switch", "end", "shutdown"} <= kinds
    assert log.metadata["wmr_rt.dropped"] == {"telemetry": "0", "frames": "0"}
    assert "wmr-rt" in log.metadata["wmr_rt.versions"]
    assert "[controller.bank]" in log.metadata["config:paper-multi.toml"]["contents"]


def test_log_cli(demo_log: tuple[Path, object], tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path, _ = demo_log
    assert main(["log", "info", str(path)]) == 0
    out = capsys.readouterr().out
    assert "(finished)" in out and "/wmr_rt/telemetry" in out and "switching events" in out
    assert main(["log", "frames", str(path), "--filter", "00E:7FF", "--limit", "3"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert len(lines) == 3 and all("TX 00E [4]" in ln and "node 0 Set_Input_Torque" in ln for ln in lines)
    out_csv = tmp_path / "t.csv"
    assert main(["log", "export", str(path), "--csv", str(out_csv)]) == 0
    header = out_csv.read_text().splitlines()[0].split(",")
    assert header[:3] == ["t", "x", "y"] and header[-1] == "status" and "j_active" in header
    assert len(out_csv.read_text().splitlines()) == 3002


def test_unfinished_log_is_read_as_far_as_it_goes(demo_log: tuple[Path, object], tmp_path: Path) -> None:
    path, _ = demo_log
    raw = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(raw[: int(len(raw) * 0.8)])
    try:
        log = load(cut)
    except LogError as exc:  # the first chunk itself was cut: nothing readable, but still a clear error
        assert "truncated MCAP file" in str(exc)
        return
    assert not log.finished
    assert 0 < log.telemetry["t"].size <= 3001


@pytest.mark.parametrize(("content", "message"), [(b"", "empty file"), (b"hello, not mcap", "not an MCAP file")])
def test_bad_files_get_one_line(tmp_path: Path, content: bytes, message: str) -> None:
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(content)
    proc = subprocess.run(
        [sys.executable, "-m", "wmr_rt.cli", "log", "info", str(bad)], capture_output=True, text=True, check=False
    )
    assert proc.returncode == 2
    assert proc.stderr.strip() == f"wmr-rt: error: {bad}: {message}" + (
        ", not an MCAP log" if not content else " (bad magic)"
    )


def test_python_can_reads_and_writes_mcap(demo_log: tuple[Path, object], tmp_path: Path) -> None:
    import can

    path, _ = demo_log
    out = tmp_path / "capture.mcap"
    sent = [
        can.Message(
            timestamp=10.0 + i * 1e-3,
            arbitration_id=0x00E,
            data=bytes([i, 0, 0, 0]),
            is_extended_id=False,
            channel="vcan0",
            is_rx=i % 2 == 0,
        )
        for i in range(20)
    ]
    with can.Logger(str(out)) as logger:
        for m in sent:
            logger.on_message_received(m)
    back = list(can.LogReader(str(out)))
    assert [m.data for m in back] == [m.data for m in sent]
    assert [m.is_rx for m in back] == [m.is_rx for m in sent]
    assert all(abs(a.timestamp - b.timestamp) < 1e-9 and a.channel == "vcan0" for a, b in zip(back, sent, strict=True))
    # The same reader opens a flight log, and the flight-log reader opens the python-can capture.
    frames = list(can.LogReader(str(path)))
    assert len(frames) == len(load(path).frames)
    assert len(load(out).frames) == 20
    # can_player replays a flight log onto a bus.
    proc = subprocess.run(
        [sys.executable, "-m", "can.player", "-i", "virtual", "-c", "replay", "--ignore-timestamps", str(out)],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert proc.returncode == 0, proc.stderr


def test_offline_simulation_log(tmp_path: Path) -> None:
    from hil.simulator import simulate

    path = tmp_path / "sim.mcap"
    res = simulate(load_scenario("line"), duration=2.0, log_path=path)
    log = load(path)
    assert log.finished and log.telemetry["t"].size == len(res.data)
    np.testing.assert_array_equal(log.telemetry["e_omega"], res.col("e_omega"))
    np.testing.assert_array_equal(log.truth["y"], res.col("y"))


def test_standard_readers_decode_the_can_channel(demo_log: tuple[Path, object]) -> None:
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    path, _ = demo_log
    with path.open("rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        assert summary is not None
        schemas = {s.name for s in summary.schemas.values()}
        assert "can_msgs/msg/Frame" in schemas and "wmr_rt/msg/Telemetry" in schemas
        ids = [dec.id for _, _, _, dec in reader.iter_decoded_messages(topics=["/can/tx"])]
    assert ids.count(0x00E) > 3001 and ids.count(0x02E) > 3001  # the loop's commands, bring-up's and shutdown's
    assert {0x007, 0x027, 0x018, 0x038} <= set(ids)  # Set_Axis_State and Clear_Errors of both nodes


def test_info_counts(demo_log: tuple[Path, object], capsys: pytest.CaptureFixture[str]) -> None:
    path, _ = demo_log
    log = load(path)
    assert main(["log", "info", str(path)]) == 0
    out = capsys.readouterr().out
    assert "duration: 3.000 s of control (3001 steps)" in out
    for topic, n in (
        ("/wmr_rt/telemetry", 3001),
        ("/can/tx", log.counts["/can/tx"]),
        ("/can/rx", log.counts["/can/rx"]),
    ):
        assert f"{topic:<20} {n:8d} messages" in out
    assert f"switching events: {sum(1 for e in log.events if e[1] == 'switch')}" in out


def test_csv_export_equals_the_simulator_csv(tmp_path: Path) -> None:
    from hil.cli.sim import write_csv
    from hil.simulator import simulate

    mcap_path = tmp_path / "run.mcap"
    res = simulate(load_scenario("paper-multi"), duration=1.0, log_path=mcap_path)
    sim_csv = tmp_path / "sim.csv"
    write_csv(res, sim_csv)
    log_csv = tmp_path / "log.csv"
    assert main(["log", "export", str(mcap_path), "--csv", str(log_csv)]) == 0
    # One step record (wmr_rt.flightlog.producer.step_record): the log reproduces every column of the simulator's CSV,
    # byte for byte.
    assert log_csv.read_text() == sim_csv.read_text()


def test_a_log_from_before_the_feed_forward_field_still_reads(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A log whose telemetry schema has no ``tau_ff_right``/``tau_ff_left`` (written before the hybrid's feed-forward
    was recorded): a run's telemetry rewritten, message for message, under the schema without those two fields (the
    reference serializer, mcap-ros2-support's). Every other field reads as before, the two as NaN; ``log info --full``
    says it was not recorded and ``log export`` writes the same CSV."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory
    from mcap_ros2.writer import Writer

    from hil.simulator import simulate
    from wmr_rt.flightlog.recorder import TELEMETRY_SCHEMA

    new_path = tmp_path / "new.mcap"
    simulate(load_scenario("paper-multi"), duration=0.3, log_path=new_path)
    gone = ("tau_ff_right", "tau_ff_left")
    lines = TELEMETRY_SCHEMA.splitlines(keepends=True)
    # each field's line and the comment line before it
    drop = {i for i, ln in enumerate(lines) if ln.split()[-1:] in ([g] for g in gone)}
    old_schema = "".join(ln for i, ln in enumerate(lines) if i not in drop and i + 1 not in drop)
    assert old_schema.count("\n") == TELEMETRY_SCHEMA.count("\n") - 4 and "tau_ff" not in old_schema
    old_path = tmp_path / "old.mcap"
    with new_path.open("rb") as fh, old_path.open("wb") as out:
        w = Writer(out)
        schemas: dict[int, Any] = {}
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        n = 0
        for sch, ch, msg, dec in reader.iter_decoded_messages():  # every channel: the truth and events too
            assert sch is not None
            if sch.id not in schemas:
                text = old_schema if ch.topic == "/wmr_rt/telemetry" else sch.data.decode()
                schemas[sch.id] = w.register_msgdef(sch.name, text)
            fields = {name: getattr(dec, name) for name in dec.__slots__ if name not in gone}
            w.write_message(ch.topic, schemas[sch.id], fields, log_time=msg.log_time, publish_time=msg.log_time)
            n += ch.topic == "/wmr_rt/telemetry"
        w.finish()  # type: ignore[no-untyped-call]
    assert n == 301
    new, old = load(new_path), load(old_path)
    for name, col in new.telemetry.items():
        if name in gone:
            assert np.all(np.isnan(old.telemetry[name])) and col.size == n, name
        else:
            np.testing.assert_array_equal(old.telemetry[name], col, err_msg=name)
    np.testing.assert_array_equal(old.theta_hat, new.theta_hat)
    capsys.readouterr()
    assert main(["log", "info", "--full", str(old_path)]) == 0
    info = capsys.readouterr().out.splitlines()
    assert "torque feed-forward [N m]: not recorded (no drive, or a log from before the field)" in info
    assert main(["log", "export", str(old_path), "--csv", str(tmp_path / "old.csv")]) == 0
    assert main(["log", "export", str(new_path), "--csv", str(tmp_path / "new.csv")]) == 0
    assert (tmp_path / "old.csv").read_text() == (tmp_path / "new.csv").read_text()
    # and --telemetry writes every field the log's schema has, those it lacks as nan
    assert main(["log", "export", str(old_path), "--csv", str(tmp_path / "tel.csv"), "--telemetry"]) == 0
    header, *rows = (tmp_path / "tel.csv").read_text().splitlines()
    names = header.split(",")
    assert names == list(new.telemetry) and len(rows) == n
    at = names.index("tau_ff_right")
    assert all(r.split(",")[at] == "nan" for r in rows)
    assert [float(r.split(",")[names.index("e_v")]) for r in rows] == new.telemetry["e_v"].tolist()


def test_theta_hat_is_labelled_by_the_laws_parameter_names(tmp_path: Path) -> None:
    """The telemetry's theta_hat label comes from the law's names of theta (wmr_rt.law.dynamics.theta_names): the
    paper's 3 of (11), the friction extension's 7 (D83); in the log's schema (per run), the live view's topics and
    the Foxglove layout; and the configuration's and identification's names are the same ones."""
    from hil.simulator import simulate
    from tests.conftest import variant
    from tests.test_friction import _paper_with_friction
    from wmr_rt.config.controller import FRICTION_RANGES, THETA_RANGES
    from wmr_rt.flightlog import layout
    from wmr_rt.flightlog.reader.reader import LogFile
    from wmr_rt.flightlog.recorder import TELEMETRY_SCHEMA, TOPIC_TELEMETRY, log_topics, telemetry_schema
    from wmr_rt.ident import identify
    from wmr_rt.law.dynamics import THETA_PARAMS, theta_names

    paper = ("m", "I", "m_c d")
    friction = (*paper, "f_v,R", "f_v,L", "f_c,R", "f_c,L")
    assert theta_names(3) == THETA_PARAMS == paper and theta_names(7) == friction
    with pytest.raises(ValueError, match=r"theta has 3 or 7 entries \(D83\), not 5"):
        theta_names(5)
    assert tuple(name for (_, name), *_ in THETA_RANGES + FRICTION_RANGES) == friction
    assert identify.PARAMS is THETA_PARAMS
    plain_line = "# theta_hat: [m, I, m_c d] of each model, flattened.\n"
    friction_line = "# theta_hat: [m, I, m_c d, f_v,R, f_v,L, f_c,R, f_c,L] of each model, flattened.\n"
    assert plain_line in TELEMETRY_SCHEMA and friction_line not in TELEMETRY_SCHEMA
    assert friction_line in telemetry_schema(7)
    # Only the comment differs: the same fields in the same order.
    assert [ln for ln in telemetry_schema(7).splitlines() if not ln.startswith("#")] == [
        ln for ln in TELEMETRY_SCHEMA.splitlines() if not ln.startswith("#")
    ]
    assert dict((t, s) for t, _, s in log_topics(7))[TOPIC_TELEMETRY] == telemetry_schema(7)
    # Each run's log names its own entries.
    for sc, line in (
        (load_scenario("paper-multi"), plain_line),
        (variant("paper-multi", _paper_with_friction), friction_line),
    ):
        path = tmp_path / f"{len(line)}.mcap"
        simulate(sc, duration=0.05, log_path=path)
        with LogFile(path) as log:
            (schema,) = [s for s in log.schemas.values() if s.name == "wmr_rt/msg/Telemetry"]
        assert line in schema.data.decode()
    # The layout's panel of every model's theta_hat names both.
    (label,) = [title for title, path in layout.ARRAYS if path.endswith(".theta_hat")]
    assert "[m, I, m_c d] per model" in label and "[m, I, m_c d, f_v,R, f_v,L, f_c,R, f_c,L]" in label


@pytest.mark.parametrize("channel", ["frame", "telemetry N=1", "telemetry N=10", "event", "truth"])
def test_the_cdr_encoder_writes_the_reference_serializers_bytes(channel: str) -> None:
    """Every channel's compiled encoder (wmr_rt.flightlog.writer.cdr) against mcap-ros2-support's own writer (its public
    API), on 200 random messages each: byte for byte."""
    import io
    import random

    from mcap.reader import make_reader
    from mcap_ros2.writer import Writer

    from wmr_rt.flightlog.producer.step_record import INTEGER_FIELDS
    from wmr_rt.flightlog.producer.telemetry import SCALARS
    from wmr_rt.flightlog.recorder import EVENT_SCHEMA, FRAME_SCHEMA, TELEMETRY_SCHEMA, TRUTH_SCHEMA
    from wmr_rt.flightlog.writer.cdr import FixedLayout, encoder

    rng = random.Random(channel)

    def frame() -> dict[str, Any]:
        stamp = {"sec": rng.randrange(2**31), "nanosec": rng.randrange(10**9)}
        return {
            "header": {"stamp": stamp, "frame_id": rng.choice(["virtual", "can0", "", "slcan:/dev/pts/3"])},
            "id": rng.randrange(2048),
            "is_rtr": rng.random() < 0.5,
            "is_extended": False,
            "is_error": False,
            "dlc": rng.randrange(9),
            "data": [rng.randrange(256) for _ in range(8)],
        }

    def telemetry(n: int) -> dict[str, Any]:
        msg: dict[str, Any] = {k: rng.uniform(-1e3, 1e3) for k in SCALARS}
        msg.update({k: rng.randrange(1, 11) for k in INTEGER_FIELDS})
        msg["cost"] = [rng.random() for _ in range(n)]
        msg["theta_hat"] = [rng.random() for _ in range(3 * n)]
        return msg

    cases: dict[str, tuple[str, str, Any]] = {
        "frame": ("can_msgs/msg/Frame", FRAME_SCHEMA, frame),
        "telemetry N=1": ("wmr_rt/msg/Telemetry", TELEMETRY_SCHEMA, lambda: telemetry(1)),
        "telemetry N=10": ("wmr_rt/msg/Telemetry", TELEMETRY_SCHEMA, lambda: telemetry(10)),
        "event": ("wmr_rt/msg/Event", EVENT_SCHEMA, lambda: {"t": rng.random(), "kind": "end", "text": "é" * 3}),
        "truth": ("wmr_rt/msg/Pose", TRUTH_SCHEMA, lambda: {k: rng.random() for k in ("t", "x", "y", "phi")}),
    }
    name, text, make = cases[channel]
    msgs = [make() for _ in range(200)]
    buf = io.BytesIO()
    w = Writer(buf)
    schema = w.register_msgdef(name, text)
    for i, m in enumerate(msgs):
        w.write_message("/t", schema, m, log_time=i, publish_time=i)
    w.finish()  # type: ignore[no-untyped-call]
    buf.seek(0)
    reference = [m.data for _, _, m in make_reader(buf).iter_messages()]
    enc = encoder(name, text)
    assert [enc(m) for m in msgs] == reference
    if channel == "event":
        return  # variable-length strings: no fixed layout
    # The block encoder of the fixed-size channels (what the writer process uses): the same bytes, 200 at once
    # (frames: per frame_id, as a channel's frame_id is fixed).
    by_id: dict[str, list[int]] = {}
    for i, m in enumerate(msgs):
        by_id.setdefault(m["header"]["frame_id"] if channel == "frame" else "", []).append(i)
    for frame_id, idx in by_id.items():
        n = len(msgs[0]["cost"]) if channel.startswith("telemetry") else 0
        lay = FixedLayout(
            name,
            text,
            lengths={"cost": n, "theta_hat": 3 * n} if n else None,
            strings={"header.frame_id": frame_id} if channel == "frame" else None,
        )
        rec = lay.empty(len(idx))
        for f in lay.fields:
            if f == "header.frame_id":
                continue  # a constant of the layout
            path = f.split(".")
            values = []
            for i in idx:
                v: Any = msgs[i]
                for p in path:
                    v = v[p]
                values.append(v)
            rec[f] = values
        data = rec.tobytes()
        assert [data[j * lay.size : (j + 1) * lay.size] for j in range(len(idx))] == [reference[i] for i in idx]
        assert lay.decode(data)["id" if channel == "frame" else "t"].tolist() == [
            (msgs[i]["id"] if channel == "frame" else msgs[i]["t"]) for i in idx
        ]


def test_the_writer_never_keeps_the_loops_cpu_or_policy(tmp_path: Path) -> None:
    """A writer started by a process that is already pinned (after the real-time set-up) inherits the pinning and,
    with --rt, SCHED_FIFO; then it takes the loop's CPU whenever it drains (measured: p99.9 lateness 5.9 ms, 146
    missed periods in 20 s). It goes back to SCHED_OTHER, on every CPU but the ones it inherited; given the loop's
    CPU (``avoid_cpu``: a recorder started before the loop pins itself), on every CPU but that one."""
    import os

    from hil.rig import LoopbackRig
    from wmr_rt.flightlog.producer.telemetry import TelemetrySource
    from wmr_rt.flightlog.recorder import FlightRecorder

    if (os.cpu_count() or 1) < 2:
        pytest.skip("one CPU: nothing to leave")
    before = os.sched_getaffinity(0)
    os.sched_setaffinity(0, {0})
    try:
        src = TelemetrySource(LoopbackRig(load_scenario("line")).controller)
        rec = FlightRecorder(tmp_path / "w.mcap", src)  # returns once the writer runs
        try:
            writer = rec._proc.pid
            assert os.sched_getaffinity(writer) == set(range(os.cpu_count() or 1)) - {0}
            assert os.sched_getscheduler(writer) == os.SCHED_OTHER
        finally:
            rec.close()
    finally:
        os.sched_setaffinity(0, before)
    src = TelemetrySource(LoopbackRig(load_scenario("line")).controller)
    rec = FlightRecorder(tmp_path / "v.mcap", src, avoid_cpu=1)  # an unpinned parent whose loop will take CPU 1
    try:
        assert os.sched_getaffinity(rec._proc.pid) == set(range(os.cpu_count() or 1)) - {1}
    finally:
        rec.close()
