"""Property tests over the inputs a device or a user controls: nothing but the documented errors, never a hang.

CI runs a few hundred examples per target (hypothesis settings below); a longer campaign is
``HYPOTHESIS_PROFILE=long pytest tests/test_fuzz.py`` (10 000 examples each).
"""

from __future__ import annotations

import math
import os
import struct
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from hil.loopback_io import LoopbackIO
from hil.scenario import scenario_from_dict
from hil.slcan_server import SlcanPty
from tests.conftest import scenario_dict
from wmr_rt.config.controller import WheelConfig
from wmr_rt.config.loader import ConfigError, read_toml
from wmr_rt.drive.odrive_can import profile
from wmr_rt.drive.wheels import FRAME_BAD_DLC, FRAME_NONFINITE, FRAME_OTHER, FRAME_OUT_OF_RANGE, FRAME_USED, DriveIO
from wmr_rt.flightlog.reader.reader import LogError, load

settings.register_profile("ci", max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
settings.register_profile("long", max_examples=10_000, deadline=None, suppress_health_check=list(HealthCheck))
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))

DRIVE = DriveIO(
    LoopbackIO(),
    WheelConfig(node_id=0, direction=1, torque_limit=10.0),
    WheelConfig(node_id=1, direction=-1, torque_limit=10.0),
)


@given(st.integers(0, 63), st.integers(0, 31), st.binary(max_size=8), st.integers(0, 15))
def test_drive_decoder_returns_a_code(node: int, cmd: int, data: bytes, dlc: int) -> None:
    payload = data.ljust(8, b"\0")
    r = DRIVE.on_frame(node, cmd, payload, min(dlc, 8) if dlc <= 8 else dlc)
    assert r in (FRAME_USED, FRAME_OTHER, FRAME_BAD_DLC, FRAME_NONFINITE, FRAME_OUT_OF_RANGE)
    for w in (DRIVE.right, DRIVE.left):
        assert math.isfinite(w.angle) and math.isfinite(w.speed)
        assert abs(w.speed) <= w.speed_limit * abs(w.to_wheel)  # implausible speeds never reach the step


@given(st.sampled_from(["0.5", "0.6"]), st.binary(max_size=12))
def test_profile_decoders(version: str, data: bytes) -> None:
    p = profile(version)
    for decode in (p.decode_heartbeat, p.decode_error):
        try:
            decode(data)
        except struct.error:
            assert len(data) < 8  # only a short payload is refused


@pytest.fixture(scope="module")
def pty() -> Any:
    s = SlcanPty()
    s.sink = lambda can_id, data, remote: None
    yield s
    s.close()


@given(st.text(max_size=40))
def test_slcan_adapter_parser(pty: SlcanPty, line: str) -> None:
    pty._out.clear()
    pty._handle(line.replace("\r", "").replace("\n", ""))  # documented: never raises
    answer = bytes(pty._out)
    pty._out.clear()
    # Nothing (a frame), an acknowledgement, an error byte, or a query's answer line.
    assert answer in (b"", b"\r", b"\a", b"Z\r") or (answer.endswith(b"\r") and answer[:1] in b"VNF")


@settings(suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.binary(max_size=400))
def test_config_loader_on_random_bytes(tmp_path: Path, raw: bytes) -> None:
    p = tmp_path / "random.toml"
    p.write_bytes(raw)
    try:
        data = read_toml(p)
    except ConfigError:
        return
    with pytest.raises(ConfigError):
        scenario_from_dict(data, str(p))  # random TOML is never a complete scenario


LEAVES = st.one_of(
    st.integers(-5, 5),
    st.floats(allow_nan=True, allow_infinity=True),
    st.booleans(),
    st.text(max_size=5),
    st.lists(st.floats(-50, 50), max_size=4),
)


@given(st.data())
def test_config_values_get_config_errors(data: st.DataObject) -> None:
    d = scenario_dict("paper-multi")
    table = data.draw(st.sampled_from(["robot", "plant", "trajectory", "initial", "sim"]))
    key = data.draw(st.sampled_from(sorted(d[table])))
    d[table][key] = data.draw(LEAVES)
    try:
        scenario_from_dict(d, "fuzz.toml")
    except ConfigError as exc:
        assert str(exc).startswith("fuzz.toml")


FAULT_KEYS = ["kind", "start", "duration", "node", "direction", "rate", "delay", "jitter", "mode", "error", "factor"]


@given(st.text(max_size=60))
def test_fault_spec_parser_on_random_text(text: str) -> None:
    from hil.faults import FaultSpec, parse_fault

    try:
        f = parse_fault(text)
    except ConfigError as exc:
        assert str(exc).startswith("--fault")
    else:
        assert isinstance(f, FaultSpec)


@given(st.dictionaries(st.sampled_from(FAULT_KEYS), LEAVES, max_size=5))
def test_scenario_faults_tables_get_config_errors(entry: dict[str, Any]) -> None:
    d = scenario_dict("paper-multi")
    d["faults"] = [entry]
    try:
        sc = scenario_from_dict(d, "fuzz.toml")
    except ConfigError as exc:
        assert str(exc).startswith("fuzz.toml")
    else:
        assert len(sc.faults) == 1


@pytest.fixture(scope="module")
def small_log(tmp_path_factory: pytest.TempPathFactory) -> bytes:
    from hil.scenario import load_scenario
    from hil.simulator import simulate

    path = tmp_path_factory.mktemp("fuzzlog") / "a.mcap"
    simulate(load_scenario("line"), duration=0.3, log_path=path)
    return path.read_bytes()


@settings(suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.data())
def test_log_reader_on_cut_and_corrupted_files(tmp_path: Path, small_log: bytes, data: st.DataObject) -> None:
    raw = bytearray(small_log)
    cut = data.draw(st.integers(0, len(raw)))
    raw = raw[:cut]
    corrupt = bool(raw) and data.draw(st.booleans())
    if corrupt:
        i = data.draw(st.integers(0, len(raw) - 1))
        raw[i] ^= data.draw(st.integers(1, 255))
    p = tmp_path / "x.mcap"
    p.write_bytes(bytes(raw))
    try:
        log = load(p)
    except LogError as exc:
        assert str(exc).startswith(str(p))
        return
    t = log.telemetry["t"]
    if not corrupt:  # a cut file reads back as a clean prefix of the run (a flipped bit may change a value)
        assert t.size == 0 or bool(np.all(np.diff(t) > 0))


EXTREMES = st.one_of(
    st.sampled_from([0, -1, 1, 63, 64, 99, 100, 10**9, -(10**9), 2**63, 10**400]),
    st.sampled_from([0.0, -0.0, 1e-300, 5e-324, 1e-6, 1e30, -1e30, 1.7976931348623157e308, math.nan, math.inf]),
    st.floats(allow_nan=True, allow_infinity=True),
    st.integers(),
    LEAVES,
    st.lists(st.lists(st.floats(allow_nan=True), max_size=4), max_size=3),
)


def _robot_dict() -> dict[str, Any]:
    return read_toml(Path(__file__).parent.parent / "configs" / "robot.toml")


def _leaves(d: dict[str, Any], prefix: tuple[str, ...] = ()) -> list[tuple[str, ...]]:
    out: list[tuple[str, ...]] = []
    for k, v in d.items():
        if isinstance(v, dict):
            out.extend(_leaves(v, (*prefix, k)))
        else:
            out.append((*prefix, k))
    return out


ROBOT_KEYS = sorted(_leaves(_robot_dict()))


@given(st.lists(st.tuples(st.sampled_from(ROBOT_KEYS), EXTREMES), min_size=1, max_size=3))
@example([(("initial", "phi_deg"), 10**400)])  # found by this test: float() of the heading overflowed, a traceback
@example([(("initial", "phi"), -(10**30))])
def test_robot_config_at_the_extremes(edits: list[tuple[tuple[str, ...], Any]]) -> None:
    """Up to three keys of the robot file set to extreme numbers (or the wrong type): either a one-line ConfigError
    naming the file, or a configuration inside every range (check_robot_config passes on what the loader let in)."""
    from wmr_rt.config.robot import check_robot_config, robot_config_from_dict

    d = _robot_dict()
    for path, value in edits:
        t = d
        for k in path[:-1]:
            t = t[k]
        t[path[-1]] = value
    try:
        cfg = robot_config_from_dict(d, "fuzz.toml")
    except ConfigError as exc:
        msg = str(exc)
        assert msg.startswith("fuzz.toml") and "\n" not in msg
        return
    check_robot_config(cfg)
    assert 0.0 < cfg.wheels.right.torque_limit <= 100.0 and 0.0 < cfg.wheels.left.torque_limit <= 100.0
    assert cfg.drive.stale_periods * cfg.controller.period < cfg.drive.watchdog_timeout <= 10.0
    assert 1e-4 <= cfg.controller.period <= 0.1 and cfg.loop.command_gap < cfg.drive.watchdog_timeout
