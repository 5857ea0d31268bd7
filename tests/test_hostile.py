"""Hostile input (issue 25, items 6 to 8): names stay names and paths stay where they belong, no data is lost or
silently wrong, every input is checked against what it means. Each class's cases are lists in this file (and in
tests/test_service.py, tests/test_trajectory_file.py); the count of each is what the issue's Figures ask."""

from __future__ import annotations

import contextlib
import io
import os
import re
import subprocess
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import pytest

from hil.campaign.spec import plan, spec_from_dict
from wmr_rt.cli.main import main
from wmr_rt.cli.run import new_log_name
from wmr_rt.config.loader import ConfigError

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "configs" / "robot.toml"


def _call(argv: Sequence[str]) -> tuple[int, str, str]:
    """``wmr-rt ARGV`` in this process: exit status, stdout, stderr."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            code: Any = main(list(argv))
        except SystemExit as exc:
            code = exc.code
    return (0 if code is None else int(code)), out.getvalue(), err.getvalue()


def _one_line(err: str, *needles: str) -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err
    for n in needles:
        assert n in lines[0], lines[0]
    return lines[0]


# --- item 6: names are names, paths stay where they belong --------------------------------------------------------

#: Campaign names that are not one file name in out/campaigns/.
HOSTILE_CAMPAIGN_NAMES = ["../../escape", "/tmp/abs", "a/b", "..", ".hidden", "x\ny", "-rf", "a" * 101]


@pytest.mark.parametrize("name", HOSTILE_CAMPAIGN_NAMES)
def test_a_campaign_name_is_a_name(tmp_path: Path, name: str) -> None:
    data = {"name": name, "controllers": ["paper-single"], "scenarios": [{"name": "s"}]}
    with pytest.raises(ConfigError, match=r"name: .* must be a plain name") as exc:
        spec_from_dict(data, str(tmp_path / "spec.toml"))
    assert "\n" not in str(exc.value)


def test_the_campaign_command_writes_nothing_outside_its_folder(tmp_path: Path) -> None:
    spec = tmp_path / "work" / "c.toml"
    spec.parent.mkdir()
    spec.write_text('name = "../../escape"\ncontrollers = ["paper-single"]\n[[scenarios]]\nname = "s"\n')
    proc = subprocess.run(
        [sys.executable, "-m", "wmr_rt.cli", "campaign", str(spec), "--duration", "0.1", "--no-progress"],
        capture_output=True,
        text=True,
        cwd=spec.parent,
        timeout=300,
        check=False,
    )
    assert proc.returncode == 2, proc.stderr
    _one_line(proc.stderr, "name: '../../escape'")
    assert sorted(p.name for p in tmp_path.rglob("*")) == ["c.toml", "work"]


#: ``--log`` paths whose folder does not exist: refused with one line, nothing created.
MISSING_FOLDERS = ["no-such/x.mcap", "a/b/c/x.mcap", "typo-logs/run.mcap"]


@pytest.mark.parametrize("log", MISSING_FOLDERS)
def test_run_refuses_a_log_in_a_missing_folder_and_creates_nothing(tmp_path: Path, log: str) -> None:
    cfg = tmp_path / "robot.toml"
    cfg.write_text(EXAMPLE.read_text().replace('interface = "socketcan"', 'interface = "virtual"'))
    proc = subprocess.run(
        [sys.executable, "-m", "wmr_rt.cli", "run", "--config", str(cfg), "--log", log],
        capture_output=True,
        text=True,
        cwd=tmp_path,
        timeout=120,
        check=False,
    )
    assert proc.returncode == 2, proc.stderr
    _one_line(proc.stderr, "flight log", "does not exist")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["robot.toml"]


@pytest.mark.parametrize("log", MISSING_FOLDERS)
def test_demo_refuses_a_log_in_a_missing_folder(tmp_path: Path, log: str) -> None:
    code, _, err = _call(["demo", "--duration", "0.1", "--log", str(tmp_path / log)])
    assert code == 2
    _one_line(err, "flight log", "does not exist")
    assert list(tmp_path.iterdir()) == []


# --- item 7: no data lost ----------------------------------------------------------------------------------------


def test_default_log_names_in_the_same_second_are_unique(tmp_path: Path) -> None:
    """The default name is reserved with O_EXCL: the same second gives -1, -2, ... (here the same instant, 50
    times; processes racing for it see the same since the kernel's O_EXCL decides)."""
    folder = tmp_path / "logs"
    now = 1_750_000_000.0
    names = [new_log_name(folder, now) for _ in range(50)]
    assert len(set(names)) == 50 and all(p.is_file() for p in names)
    assert re.fullmatch(r"wmr-rt-\d{8}-\d{6}\.mcap", names[0].name)
    assert [p.name.rsplit("-", 1)[1] for p in names[1:4]] == ["1.mcap", "2.mcap", "3.mcap"]
    from wmr_rt.flightlog.retention import PATTERN

    assert all(p.match(PATTERN) for p in names)  # the disk budget still finds them


def test_two_runs_in_the_same_second_keep_both_logs(tmp_path: Path) -> None:
    """Two ``wmr-rt run`` started together in one folder (here: both refused at bring-up, nothing answers on
    the virtual bus, after their writers opened the logs): two logs."""
    cfg = tmp_path / "robot.toml"
    text = EXAMPLE.read_text().replace('interface = "socketcan"', 'interface = "virtual"')
    for key in ("heartbeat_timeout", "version_timeout", "closed_loop_timeout"):
        text = re.sub(rf"^{key} = [^#\n]*", f"{key} = 0.05 ", text, flags=re.M)
    cfg.write_text(text)
    env = {**os.environ, "TZ": "UTC"}
    cmd = [sys.executable, "-m", "wmr_rt.cli", "run", "--config", str(cfg)]
    procs = [
        subprocess.Popen(cmd, cwd=tmp_path, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE) for _ in range(3)
    ]
    for p in procs:
        p.communicate(timeout=120)
        assert p.returncode == 4
    logs = sorted((tmp_path / "logs").iterdir())
    assert len(logs) == 3 and all(p.stat().st_size > 0 for p in logs), logs


@pytest.fixture(scope="module")
def sim_log(tmp_path_factory: pytest.TempPathFactory) -> bytes:
    """A simulation's log (a true pose per step), with its data section's CRC, in ~16 kB chunks."""
    from tests.test_log_tools import rewrite

    path = tmp_path_factory.mktemp("hostile") / "sim.mcap"
    code, _, err = _call(["sim", "paper-single", "--duration", "3", "--log", str(path), "--no-progress"])
    assert code == 0, err
    return rewrite(path.read_bytes(), chunk_size=16 * 1024, data_crc=True)


@pytest.fixture(scope="module")
def sim_log_as_written(tmp_path_factory: pytest.TempPathFactory) -> bytes:
    """A simulation's log as the recorder writes it (its channels in blocks of their own: a chunk may hold the
    true poses of steps whose telemetry is in another)."""
    path = tmp_path_factory.mktemp("hostile") / "sim.mcap"
    code, _, err = _call(["sim", "paper-single", "--duration", "20", "--log", str(path), "--no-progress"])
    assert code == 0, err
    return path.read_bytes()


def _chunks(raw: bytes) -> list[tuple[int, int]]:
    from mcap.reader import make_reader

    summary = make_reader(io.BytesIO(raw)).get_summary()
    assert summary is not None
    return [(ci.chunk_start_offset, ci.chunk_length) for ci in summary.chunk_indexes]


def _export(path: Path, tmp_path: Path) -> tuple[int, list[dict[str, str]], str]:
    import csv

    out = tmp_path / f"{path.stem}.csv"
    code, _, err = _call(["log", "export", str(path), "--csv", str(out)])
    with out.open() as fh:
        return code, list(csv.DictReader(fh)), err


#: Damaged copies of a simulation's log: a byte flipped in the k-th chunk's body (k of 8 spread over the file).
DAMAGED_CHUNKS = list(range(8))


@pytest.mark.parametrize("k", DAMAGED_CHUNKS)
def test_export_of_a_damaged_log_never_gives_the_odometry_as_the_true_pose(
    sim_log_as_written: bytes, tmp_path: Path, k: int
) -> None:
    sim_log = sim_log_as_written
    clean = tmp_path / "clean.mcap"
    clean.write_bytes(sim_log)
    code, rows, _ = _export(clean, tmp_path)
    assert code == 0
    truth = {r["t"]: (r["x"], r["y"], r["phi"]) for r in rows}
    assert sum(r["x"] != r["x_odo"] for r in rows) > len(rows) // 2  # the two differ: the test can tell them
    chunks = _chunks(sim_log)
    offset, length = chunks[k * (len(chunks) - 1) // 7]
    raw = bytearray(sim_log)
    raw[offset + length // 2] ^= 0xFF
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(raw))
    code, rows, err = _export(bad, tmp_path)
    assert code == 3 and "damaged" in err, err
    assert rows, err
    for r in rows:
        pose = (r["x"], r["y"], r["phi"])
        assert pose == ("nan", "nan", "nan") or pose == truth[r["t"]], r  # the true pose or nothing


def _index_damaged(sim_log: bytes, tmp_path: Path) -> Path:
    """The log with a byte flipped in a message index (in the data section, outside every chunk)."""
    from mcap.reader import make_reader

    summary = make_reader(io.BytesIO(sim_log)).get_summary()
    assert summary is not None
    at = next(iter(summary.chunk_indexes[1].message_index_offsets.values()))
    raw = bytearray(sim_log)
    raw[at + 20] ^= 0x01  # a record's time in the index: the chunks all decode
    bad = tmp_path / "index.mcap"
    bad.write_bytes(bytes(raw))
    return bad


#: Each log tool on a log whose data section fails its CRC outside the chunks: each says so, exit 3.
CRC_TOOLS = [["info"], ["info", "--full"], ["export", "--csv", "{tmp}/x.csv"], ["plot", "--out", "{tmp}/figs"]]


@pytest.mark.parametrize("tool", CRC_TOOLS)
def test_every_log_tool_reports_a_data_section_crc_failure(sim_log: bytes, tmp_path: Path, tool: list[str]) -> None:
    if tool[0] == "plot":
        pytest.importorskip("matplotlib")
    bad = _index_damaged(sim_log, tmp_path)
    argv = ["log", tool[0], str(bad), *(a.format(tmp=tmp_path) for a in tool[1:])]
    code, _, err = _call(argv)
    assert code == 3, err
    assert "failed its CRC" in err, err


# --- item 8: every input checked against what it means ----------------------------------------------------------

#: Faults on a node no drive has (the emulated drives are nodes 0 and 1): each would never fire.
GHOST_NODES = [2, 5, 63]


@pytest.mark.parametrize("node", GHOST_NODES)
def test_a_fault_on_a_node_that_does_not_exist_is_refused(tmp_path: Path, node: int) -> None:
    code, _, err = _call(["demo", "--duration", "0.1", "--log", "none", "--fault", f"silent:node={node}"])
    assert code == 2
    _one_line(err, f"node id {node}", "nodes 0, 1")


def test_a_scenario_fault_on_a_ghost_node_is_refused(tmp_path: Path) -> None:
    from hil.scenario import load_scenario, scenario_dir

    sc = tmp_path / "s.toml"
    sc.write_text((scenario_dir() / "paper-single.toml").read_text() + '\n[[faults]]\nkind = "silent"\nnode = 7\n')
    with pytest.raises(ConfigError, match=r"faults\[0\] node: no drive has node id 7 \(the drives are nodes 0, 1"):
        load_scenario(str(sc))


#: Fault times no run reaches.
HUGE_FAULT_TIMES = ["start=1e300", "duration=1e300", "start=1e8", "delay=1e300", "jitter=100"]


@pytest.mark.parametrize("spec", HUGE_FAULT_TIMES)
def test_fault_times_beyond_any_run_are_refused(spec: str) -> None:
    kind = "latency" if spec.startswith(("delay", "jitter")) else "loss"
    code, _, err = _call(["demo", "--duration", "0.1", "--log", "none", "--fault", f"{kind}:{spec}"])
    assert code == 2
    _one_line(err, spec.split("=", maxsplit=1)[0], "at most")


#: (table, key, value): subnormal numbers as limits and gains, refused naming the key.
DENORMALS = [
    ("controller", "period", "1e-320"),
    ("wheels.right", "torque_limit", "4e-310"),
    ("drive", "watchdog_timeout", "1e-320"),
    ("loop", "command_gap", "5e-324"),
]


@pytest.mark.parametrize(("table", "key", "value"), DENORMALS)
def test_a_subnormal_limit_or_gain_is_refused(tmp_path: Path, table: str, key: str, value: str) -> None:
    import tomllib

    from wmr_rt.config.robot import robot_config_from_dict

    data = tomllib.loads(EXAMPLE.read_text())
    t = data
    for part in table.split("."):
        t = t.setdefault(part, {})
    t[key] = float(value)
    with pytest.raises(ConfigError, match=rf"\[{re.escape(table)}\] {key}: .*subnormal"):
        robot_config_from_dict(data, "robot.toml")


#: CPU numbers this machine does not have.
def _ghost_cpus() -> list[int]:
    n = os.cpu_count() or 1
    return [n, n + 1, 4095]


@pytest.mark.parametrize("cpu", _ghost_cpus())
def test_a_cpu_the_machine_does_not_have_is_refused(cpu: int) -> None:
    import tomllib

    from wmr_rt.config.robot import check_on_this_machine, robot_config_from_dict

    data = tomllib.loads(EXAMPLE.read_text())
    data["loop"]["cpu"] = cpu
    cfg = robot_config_from_dict(data, "robot.toml")  # the doctor checks it against another machine's root
    with pytest.raises(ConfigError, match=rf"\[loop\] cpu: CPU {cpu} does not exist on this machine"):
        check_on_this_machine(cfg)


def test_run_and_service_install_refuse_a_cpu_the_machine_does_not_have(tmp_path: Path) -> None:
    cfg = tmp_path / "robot.toml"
    cfg.write_text(EXAMPLE.read_text().replace("cpu = -1", f"cpu = {os.cpu_count() or 1}"))
    for argv in (
        ["run", "--config", str(cfg), "--log", "none"],
        ["service", "install", "--config", str(cfg), "--dry-run"],
    ):
        code, _, err = _call(argv)
        assert code == 2, err
        _one_line(err, "[loop] cpu", "does not exist on this machine")


#: Campaigns too large to plan: (scenarios, controllers, seeds).
HUGE_CAMPAIGNS = [(4, 3, 100_000), (300, 4, 100), (1, 2, 60_000)]


@pytest.mark.parametrize(("n_scen", "n_ctrl", "seeds"), HUGE_CAMPAIGNS)
def test_a_campaign_beyond_the_run_cap_is_refused_before_planning(
    tmp_path: Path, n_scen: int, n_ctrl: int, seeds: int
) -> None:
    ctrls = ["paper-single", "paper-multi", "paper-adaptive", "paper-fixed"][:n_ctrl]
    data = {"seeds": seeds, "controllers": ctrls, "scenarios": [{"name": f"s{i}"} for i in range(n_scen)]}
    with pytest.raises(ConfigError, match=r"seeds: .* runs, at most 100000"):
        plan(spec_from_dict(data, str(tmp_path / "spec.toml")))


#: [bus] values an interface cannot take: (interface, channel, bitrate).
BAD_BUS = [
    ("slcan", "/dev/ttyACM0", 400_000),
    ("slcan", "/dev/ttyACM0", 800_000),
    ("socketcan", "can0", 123_456),
    ("raw", "can0", 600_000),
]


@pytest.mark.parametrize(("interface", "channel", "bitrate"), BAD_BUS)
def test_a_bitrate_the_interface_cannot_do_is_refused(interface: str, channel: str, bitrate: int) -> None:
    import tomllib

    from wmr_rt.config.robot import robot_config_from_dict

    data = tomllib.loads(EXAMPLE.read_text())
    data["bus"].update(interface=interface, channel=channel, bitrate=bitrate)
    with pytest.raises(ConfigError, match=rf"\[bus\] bitrate: {bitrate} bit/s is not a rate"):
        robot_config_from_dict(data, "robot.toml")


def test_the_slcan_rates_are_python_cans() -> None:
    from can.interfaces.slcan import slcanBus

    from wmr_rt.config.robot import SLCAN_BITRATES

    assert set(SLCAN_BITRATES) == set(slcanBus._BITRATES)


#: Paths that exist but are no scenario file: the message says what they are, not "no such file".
NOT_FILES = ["/dev/zero", "/dev/null", "/"]


@pytest.mark.parametrize("path", NOT_FILES)
def test_demo_names_the_real_problem_of_a_path_that_exists(path: str) -> None:
    code, _, err = _call(["demo", path, "--duration", "0.1", "--log", "none"])
    assert code == 2
    line = _one_line(err)
    assert "no such file" not in line and ("not a regular file" in line or "is a directory" in line), line


def test_a_live_view_port_in_use_is_not_blamed_on_the_flight_log(tmp_path: Path) -> None:
    import socket

    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        r = subprocess.run(
            [
                sys.executable,
                "-m",
                "wmr_rt.cli",
                "demo",
                "--duration",
                "1",
                "--log",
                str(tmp_path / "x.mcap"),
                "--live",
                str(port),
            ],
            cwd=ROOT,
            check=False,
            capture_output=True,
            text=True,
            timeout=120,
        )
    assert r.returncode == 2, r.stderr
    line = _one_line(r.stderr, f"127.0.0.1:{port}")
    assert "live view" in line and "flight log" not in line, line
