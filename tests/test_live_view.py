"""The live view (wmr_rt/flightlog/writer/live.py): the flight log's channels served to Foxglove from the writer
process, checked with a WebSocket client speaking Foxglove's protocol (tools/live_client.py); and the shipped layout."""

from __future__ import annotations

import asyncio
import json
import re
import socket
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from tools.live_client import collect
from wmr_rt.cli.args import live_arg
from wmr_rt.flightlog import layout
from wmr_rt.flightlog.recorder import TELEMETRY_SCHEMA, TOPIC_TELEMETRY, TOPIC_TX, log_topics
from wmr_rt.flightlog.writer import cdr
from wmr_rt.flightlog.writer.live import SUBPROTOCOL, LiveError, LiveView, exposure_warning, parse_address

ROOT = Path(__file__).resolve().parent.parent
N_MODELS = 10  # paper-multi's bank


def test_parse_address() -> None:
    assert parse_address("8765") == ("127.0.0.1", 8765)
    assert parse_address("0.0.0.0:0") == ("0.0.0.0", 0)
    assert parse_address("[::1]:9000") == ("[::1]", 9000)
    for bad, why in ((":80", "host"), ("x", "integer"), ("h:70000", "0..65535"), ("h:-1", "0..65535")):
        with pytest.raises(ValueError, match=why):
            parse_address(bad)
    assert live_arg("9000") == "127.0.0.1:9000"


def _telemetry_layout() -> cdr.FixedLayout:
    return cdr.FixedLayout(
        "wmr_rt/msg/Telemetry", TELEMETRY_SCHEMA, lengths={"cost": N_MODELS, "theta_hat": 3 * N_MODELS}
    )


def _frame_id(data: bytes) -> int:
    """can_msgs/msg/Frame's id from its CDR bytes: after the encapsulation (4), the stamp (8), frame_id (a string)."""
    n = int.from_bytes(data[12:16], "little")
    at = 16 + n
    at += -(at - 4) % 4  # CDR aligns to the field's size, counted from after the encapsulation header
    return int.from_bytes(data[at : at + 4], "little")


def test_a_viewer_receives_what_the_log_gets_while_the_robot_runs(tmp_path: Path) -> None:
    from tests.rt_limits import limits  # a real-time run (the demo's --realtime): its limits name this machine's stalls

    lim = limits("tracking")
    log = tmp_path / "live.mcap"
    cmd = [sys.executable, "-m", "wmr_rt.cli", "demo", "--realtime", "--duration", "4", "--no-progress"]
    cmd += ["--log", str(log), "--live", "127.0.0.1:0"]
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    assert proc.stdout is not None
    lines: list[str] = []
    url = ""
    for line in proc.stdout:  # the address comes before bring-up's first frame
        lines.append(line)
        m = re.match(r"live view: (ws://\S+)", line)
        if m:
            url = m.group(1)
            break
    assert url, "".join(lines)
    channels, got = asyncio.run(collect(url, [TOPIC_TELEMETRY, TOPIC_TX], seconds=2.5, max_messages=1500))
    rest, _ = proc.communicate(timeout=120)
    assert proc.returncode in (0, 3), "".join(lines) + rest + lim.describe()  # completed, or a stall's safe stop
    # The viewer was told every channel of the log, with the log's schemas.
    assert {t for t, _, _ in log_topics()} <= set(channels)
    assert channels[TOPIC_TELEMETRY]["schema"] == TELEMETRY_SCHEMA
    assert channels[TOPIC_TELEMETRY]["encoding"] == "cdr"
    tel = got[TOPIC_TELEMETRY]
    assert len(tel) >= 100, (len(tel), rest)
    # It decodes as the log's telemetry: the paper's bank, steps in order, a model of it active.
    rows = np.concatenate([_telemetry_layout().decode(data) for _, data in tel])
    assert np.all(np.diff(rows["stamp"]) > 0.0) and np.all(np.diff(rows["t"]) > 0.0)
    assert set(rows["active_model"].tolist()) <= set(range(1, N_MODELS + 1))
    assert rows["theta_hat"].shape == (len(tel), 3 * N_MODELS) and np.all(np.isfinite(rows["theta_hat"]))
    assert [ns for ns, _ in tel] == sorted(ns for ns, _ in tel)
    # Torque commands: Set_Input_Torque (cmd 0x0E) to nodes 0 and 1.
    ids = {_frame_id(data) for _, data in got[TOPIC_TX]}
    assert {0x00E, 0x02E} <= ids
    # The same bytes at the same log times as in the file.
    with log.open("rb") as f:
        in_file = {m.log_time: m.data for _, _, m in make_reader(f).iter_messages(topics=[TOPIC_TELEMETRY])}
    assert all(in_file.get(ns) == data for ns, data in tel)


def test_a_port_that_cannot_be_served_refuses_the_start_in_one_line(tmp_path: Path) -> None:
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        log = tmp_path / "x.mcap"
        r = subprocess.run(
            [sys.executable, "-m", "wmr_rt.cli", "demo", "--duration", "1", "--log", str(log), "--live", str(port)],
            cwd=ROOT,
            check=False,
            capture_output=True,
            text=True,
            timeout=120,
        )
    assert r.returncode == 2, r.stderr
    assert r.stderr.count("\n") == 1 and f"127.0.0.1:{port}" in r.stderr, r.stderr
    assert "Traceback" not in r.stderr
    with socket.socket() as again:
        again.bind(("127.0.0.1", 0))
        again.listen()
        other = again.getsockname()[1]
        with pytest.raises(LiveError, match=f"127.0.0.1:{other}: .*in use"):
            LiveView("127.0.0.1", other, log_topics())


def test_live_needs_a_log() -> None:
    r = subprocess.run(
        [sys.executable, "-m", "wmr_rt.cli", "demo", "--duration", "1", "--log", "", "--live", "0"],
        cwd=ROOT,
        check=False,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 2 and "needs a flight log" in r.stderr and r.stderr.count("\n") == 1, r.stderr


def test_a_viewer_that_subscribes_nothing_costs_no_messages() -> None:
    view = LiveView("127.0.0.1", 0, log_topics())
    try:
        assert not view.wants(TOPIC_TELEMETRY)
        ready = threading.Event()
        out: list[dict[str, list[tuple[int, bytes]]]] = []
        client = threading.Thread(
            target=lambda: out.append(asyncio.run(collect(f"ws://{view.address}", [TOPIC_TX], 3.0, 1, ready))[1])
        )
        client.start()
        assert ready.wait(10.0)
        for _ in range(100):  # until the server has seen the subscription
            if view.wants(TOPIC_TX):
                break
            threading.Event().wait(0.02)
        assert view.wants(TOPIC_TX) and not view.wants(TOPIC_TELEMETRY)
        view.log(TOPIC_TX, b"\x00\x01\x00\x00" + bytes(28), 123)
        client.join(10.0)
        assert out and out[0][TOPIC_TX] == [(123, b"\x00\x01\x00\x00" + bytes(28))]
    finally:
        view.close()


def test_the_shipped_layout_is_the_generated_one_and_every_path_names_a_field() -> None:
    text = (ROOT / "docs" / "foxglove-layout.json").read_text()
    assert text == layout.render(), "regenerate: python -m wmr_rt.flightlog.layout > docs/foxglove-layout.json"
    data = json.loads(text)
    fields = {
        topic: {line.split()[1] for line in schema.split("\n=")[0].splitlines() if line and not line.startswith("#")}
        for topic, _, schema in log_topics()
    }
    fields[layout.ERROR_TOPIC] = {"t", "odometry", "truth"}  # the layout's own user script
    paths = layout.message_paths(data)
    assert len(paths) >= 18
    for path in paths:
        topic, _, field = path.partition(".")
        assert field in fields.get(topic, set()), path
    script = data["userScripts"]["tracking-error"]["sourceCode"]
    for name in ("x_d", "y_d", "x_odo", "y_odo"):
        assert name in fields[TOPIC_TELEMETRY] and f"m.{name}" in script


def test_wmr_rt_run_serves_its_log_live(tmp_path: Path) -> None:
    """``wmr-rt run --live`` against the emulator process over an slcan pty: a viewer receives the robot's telemetry
    while it runs."""
    from hil.emulator_main import spawned
    from tests.rt_limits import limits
    from tests.test_install import _robot_toml

    lim = limits("functional")
    args = ("--scenario", "paper-multi", "--slcan-pty", "--watchdog", str(lim.watchdog))
    with spawned(*args, ready="SLCAN_PTY ") as (_, line):
        cfg = tmp_path / "robot.toml"
        cfg.write_text(_robot_toml(line.split()[1]))
        cmd = [sys.executable, "-m", "wmr_rt.cli", "run", "--config", str(cfg), "--duration", "4"]
        cmd += ["--log", str(tmp_path / "run.mcap"), "--live", "127.0.0.1:0", "--json"]
        proc = subprocess.Popen(cmd, cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        assert proc.stderr is not None
        url = ""
        said = []
        for err_line in proc.stderr:  # the session's lines go to stderr under wmr-rt run
            said.append(err_line)
            m = re.match(r"live view: (ws://\S+)", err_line)
            if m:
                url = m.group(1)
                break
        assert url, "".join(said)
        _, got = asyncio.run(collect(url, [TOPIC_TELEMETRY], seconds=2.0, max_messages=300))
        out, err = proc.communicate(timeout=120)
    assert proc.returncode == 0, "".join(said) + err
    assert json.loads(out.strip().splitlines()[-1])["result"] == "completed"
    tel = got[TOPIC_TELEMETRY]
    assert len(tel) >= 100, len(tel)
    rows = np.concatenate([_telemetry_layout().decode(data) for _, data in tel])
    assert np.all(np.diff(rows["t"]) > 0.0) and np.all(rows["status"] == 0)


# --- issue 25, item 5: the live view not open to the network by accident ------------------------------------------


def _listening_hosts(port: int) -> set[str]:
    """The local addresses a TCP socket listens on at ``port`` (Linux: /proc/net/tcp and tcp6)."""
    hosts = set()
    for name, width in (("tcp", 8), ("tcp6", 32)):
        path = Path("/proc/net") / name
        if not path.exists():
            continue
        for line in path.read_text().splitlines()[1:]:
            fields = line.split()
            local, state = fields[1], fields[3]
            addr, _, hexport = local.partition(":")
            if state == "0A" and int(hexport, 16) == port and len(addr) == width:  # 0A: LISTEN
                raw = bytes.fromhex(addr)
                if width == 8:
                    hosts.add(socket.inet_ntop(socket.AF_INET, raw[::-1]))
                else:
                    words = b"".join(raw[i : i + 4][::-1] for i in range(0, 16, 4))
                    hosts.add(socket.inet_ntop(socket.AF_INET6, words))
    return hosts


@pytest.mark.skipif(not Path("/proc/net/tcp").exists(), reason="reads the listening sockets from /proc/net/tcp")
def test_the_live_view_listens_on_loopback_unless_a_host_is_given() -> None:
    host, port = parse_address("0")
    view = LiveView(host, port, log_topics())
    try:
        assert view.address == f"127.0.0.1:{view.port}"
        assert _listening_hosts(view.port) == {"127.0.0.1"}
    finally:
        view.close()
    assert exposure_warning("127.0.0.1:8765") == "" and exposure_warning("[::1]:8765") == ""
    warning = exposure_warning("0.0.0.0:8765")
    assert (
        warning.startswith("warning: the live view listens on 0.0.0.0:8765") and "ssh -L 8765:localhost:8765" in warning
    )


DEMO = [sys.executable, "-m", "wmr_rt.cli", "demo", "--duration", "0.2", "--no-progress"]


def test_an_explicit_host_off_loopback_prints_a_warning_line(tmp_path: Path) -> None:
    r = subprocess.run(
        [*DEMO, "--log", str(tmp_path / "x.mcap"), "--live", "0.0.0.0:0"],
        cwd=ROOT,
        check=False,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 0, r.stdout + r.stderr
    lines = [line for line in (r.stdout + r.stderr).splitlines() if line.startswith("warning: the live view")]
    assert len(lines) == 1 and "0.0.0.0:" in lines[0] and "ssh -L" in lines[0], r.stdout + r.stderr
    r = subprocess.run(
        [*DEMO, "--log", str(tmp_path / "y.mcap"), "--live", "0"],
        cwd=ROOT,
        check=False,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 0 and "live view: ws://127.0.0.1:" in r.stdout and "warning: the live" not in r.stdout


def _handshake(port: int, protocols: str) -> bytes:
    """A raw WebSocket upgrade request offering ``protocols`` (""): the server's answer up to its first bytes."""
    with socket.create_connection(("127.0.0.1", port), timeout=10.0) as s:
        req = (
            "GET / HTTP/1.1\r\nHost: 127.0.0.1\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
            "Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n"
        )
        if protocols:
            req += f"Sec-WebSocket-Protocol: {protocols}\r\n"
        s.sendall((req + "\r\n").encode())
        data = b""
        while b"\r\n\r\n" not in data or (data.startswith(b"HTTP/1.1 400") and b"header" not in data):
            chunk = s.recv(4096)
            if not chunk:
                break
            data += chunk
        return data


def test_the_subprotocol_is_foxglove_sdk_v1_and_the_older_one_is_refused_in_the_handshake() -> None:
    """What foxglove-sdk 0.30.3 does (docs/live.md): foxglove.sdk.v1 is accepted and echoed; a client offering only
    foxglove.websocket.v1, or no subprotocol, gets HTTP 400 with the SDK's body "Missing expected
    sec-websocket-protocol header" (the SDK has no hook to word it better) and no WebSocket."""
    view = LiveView("127.0.0.1", 0, log_topics())
    try:
        ok = _handshake(view.port, SUBPROTOCOL)
        assert ok.startswith(b"HTTP/1.1 101 ") and b"sec-websocket-protocol: foxglove.sdk.v1\r\n" in ok.lower()
        both = _handshake(view.port, "foxglove.websocket.v1, foxglove.sdk.v1")
        assert both.startswith(b"HTTP/1.1 101 ") and b"foxglove.sdk.v1" in both
        for offered in ("foxglove.websocket.v1", ""):
            old = _handshake(view.port, offered)
            assert old.startswith(b"HTTP/1.1 400 Bad Request\r\n"), old
            assert old.endswith(b"Missing expected sec-websocket-protocol header"), old
    finally:
        view.close()
