"""``wmr-rt service install``: the systemd unit generated from a robot configuration (limits, affinity, CAN
bring-up, restart policy, journal), checked by ``systemd-analyze verify`` where it is installed; the flight logs'
disk budget (wmr_rt.flightlog.retention) and its call before a run; the command's bad input (one line, exit 2)."""

from __future__ import annotations

import contextlib
import io
import os
import re
import shutil
import subprocess
import sys
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

import pytest

from wmr_rt.cli.main import main
from wmr_rt.cli.service import ServiceOptions, device_unit, link_commands, unit_text
from wmr_rt.config.loader import ConfigError
from wmr_rt.config.robot import RobotConfig, load_robot_config, robot_config_from_dict
from wmr_rt.flightlog.retention import LogFile, plan, prune
from wmr_rt.loop.rt_setup import io_priority
from wmr_rt.session import ExitCode

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "configs" / "robot.toml"
CONFIG = "/etc/wmr-rt/robot.toml"
WMR_RT = "/opt/wmr-rt/bin/wmr-rt"


def _config(**edits: str) -> str:
    """configs/robot.toml with ``key = value`` lines replaced (each key once in the file)."""
    text = EXAMPLE.read_text()
    for key, value in edits.items():
        line = f"{key} = {value} ".replace("\\", "\\\\")  # a replacement template: backslashes doubled
        text, n = re.subn(rf"^{key} = [^#\n]*", line, text, flags=re.M)
        assert n == 1, key
    return text


def _load(tmp_path: Path, **edits: str) -> RobotConfig:
    p = tmp_path / "robot.toml"
    p.write_text(_config(**edits))
    return load_robot_config(p)


def _entries(text: str) -> list[tuple[str, str, str]]:
    """(section, key, value) of every setting of a unit, in order."""
    out: list[tuple[str, str, str]] = []
    section = ""
    for line in text.splitlines():
        if not line or line.startswith("#"):
            continue
        if line.startswith("["):
            section = line.strip("[]")
            continue
        key, _, value = line.partition("=")
        out.append((section, key, value))
    return out


def _values(text: str, section: str, key: str) -> list[str]:
    return [v for s, k, v in _entries(text) if s == section and k == key]


def _one(text: str, section: str, key: str) -> str:
    (value,) = _values(text, section, key)
    return value


def _opts(**kw: Any) -> ServiceOptions:
    return ServiceOptions(config_path=CONFIG, command=(WMR_RT,), **kw)


# --- the unit's text --------------------------------------------------------------------------------------------


def test_the_unit_for_a_robot_with_a_real_time_cpu(tmp_path: Path) -> None:
    cfg = _load(tmp_path, bitrate="500000", realtime="true", priority="70", cpu="1")
    text = unit_text(cfg, _opts(user="robot", txqueuelen=256))
    assert _values(text, "Service", "ExecStartPre") == [
        "+/usr/sbin/ip link set can0 down",
        "+/usr/sbin/ip link set can0 up type can bitrate 500000",
        "+/usr/sbin/ip link set can0 txqueuelen 256",
    ]
    assert _one(text, "Service", "ExecStart") == f"{WMR_RT} run --config {CONFIG}"
    assert _one(text, "Service", "User") == "robot"
    # SCHED_FIFO 70 for the control thread, 71 for its I/O threads (wmr_rt.loop.rt_setup), mlockall.
    assert _one(text, "Service", "LimitRTPRIO") == str(io_priority(70)) == "71"
    assert _one(text, "Service", "LimitMEMLOCK") == "infinity"
    assert _one(text, "Service", "CPUAffinity") == "1"
    assert _one(text, "Service", "Restart") == "no"
    prevent = {int(v) for v in _one(text, "Service", "RestartPreventExitStatus").split()}
    assert prevent == {ExitCode.REFUSED, ExitCode.SAFE_STOP, ExitCode.BRINGUP, ExitCode.OUTPUT} == {2, 3, 4, 5}
    assert _one(text, "Service", "SuccessExitStatus").split() == ["130", "143"]  # SIGINT, SIGTERM: stopped as asked
    assert _one(text, "Service", "StandardOutput") == _one(text, "Service", "StandardError") == "journal"
    assert _one(text, "Service", "SyslogIdentifier") == "wmr-rt"
    assert _one(text, "Service", "Environment") == "PYTHONUNBUFFERED=1"
    assert _one(text, "Service", "KillMode") == "mixed"
    assert _one(text, "Service", "StateDirectory") == "wmr-rt"
    assert _one(text, "Service", "WorkingDirectory") == "/var/lib/wmr-rt"
    device = "sys-subsystem-net-devices-can0.device"
    assert _one(text, "Unit", "Requires") == _one(text, "Unit", "After") == device
    assert _one(text, "Install", "WantedBy") == "multi-user.target"
    assert not _values(text, "Unit", "StartLimitBurst")  # Restart=no: nothing to limit


def test_no_affinity_without_an_rt_cpu_and_the_configured_priority(tmp_path: Path) -> None:
    text = unit_text(load_robot_config(EXAMPLE), _opts())
    assert not _values(text, "Service", "CPUAffinity")  # cpu = -1
    assert _one(text, "Service", "LimitRTPRIO") == "81"  # priority 80 and its I/O threads
    assert not _values(text, "Service", "User")
    assert "txqueuelen 128" in _values(text, "Service", "ExecStartPre")[-1]  # the default


def test_restart_on_failure_has_a_start_limit_and_still_never_restarts_a_stop(tmp_path: Path) -> None:
    text = unit_text(load_robot_config(EXAMPLE), _opts(restart="on-failure"))
    assert _one(text, "Service", "Restart") == "on-failure"
    assert _one(text, "Unit", "StartLimitBurst") == "3"
    assert _one(text, "Unit", "StartLimitIntervalSec") == "300"
    assert _one(text, "Service", "RestartSec") == "5"
    assert _one(text, "Service", "RestartPreventExitStatus") == "2 3 4 5"
    with pytest.raises(ValueError, match="restart"):
        unit_text(load_robot_config(EXAMPLE), _opts(restart="always"))


def test_slcan_and_vcan(tmp_path: Path) -> None:
    cfg = _load(tmp_path, interface='"slcan"', channel='"/dev/ttyACM0"')
    text = unit_text(cfg, _opts(user="robot"))
    assert not _values(text, "Service", "ExecStartPre")  # the adapter is a serial port wmr-rt opens itself
    assert not _values(text, "Unit", "Requires")
    assert _one(text, "Service", "SupplementaryGroups") == "dialout"
    vcan = replace(cfg, bus=replace(cfg.bus, interface="raw", channel="vcan0"))
    assert link_commands(vcan, 64, "/sbin/ip") == [
        ["/sbin/ip", "link", "set", "vcan0", "down"],
        ["/sbin/ip", "link", "set", "vcan0", "up"],  # no bit timing on a virtual interface
        ["/sbin/ip", "link", "set", "vcan0", "txqueuelen", "64"],
    ]


def test_command_lines_are_quoted_for_systemd() -> None:
    cfg = load_robot_config(EXAMPLE)
    opts = ServiceOptions(config_path="/etc/wmr rt/100%$robot.toml", command=("/opt/wmr-rt/bin/python", "-m", "x"))
    exec_start = _one(unit_text(cfg, opts), "Service", "ExecStart")
    assert exec_start == '/opt/wmr-rt/bin/python -m x run --config "/etc/wmr rt/100%%$$robot.toml"'


@pytest.mark.parametrize("name", ["can0", "can-1", "my can", "ü0", "x.y_z:1"])
def test_device_units_are_named_as_systemd_escape_names_them(name: str) -> None:
    expected = {"can0": "can0", "can-1": r"can\x2d1", "my can": r"my\x20can", "ü0": r"\xc3\xbc0", "x.y_z:1": "x.y_z:1"}
    assert device_unit(name) == f"sys-subsystem-net-devices-{expected[name]}.device"
    escape = shutil.which("systemd-escape")
    if escape is not None:
        done = subprocess.run(
            [escape, "--path", "--suffix=device", f"/sys/subsystem/net/devices/{name}"],
            capture_output=True,
            text=True,
            check=True,
        )
        assert done.stdout.strip() == device_unit(name)


# --- systemd-analyze verify -------------------------------------------------------------------------------------

SYSTEMD_ANALYZE = shutil.which("systemd-analyze")


@pytest.mark.skipif(SYSTEMD_ANALYZE is None, reason="systemd-analyze is not installed (Debian: package systemd)")
@pytest.mark.parametrize(
    ("edits", "extra"),
    [
        ({"realtime": "true", "cpu": "1"}, ["--restart", "on-failure"]),
        ({"interface": '"slcan"', "channel": '"/dev/ttyACM0"'}, []),
        ({}, ["--name", "robot-a", "--txqueuelen", "1000"]),
    ],
)
def test_systemd_analyze_verify_accepts_the_installed_unit(
    tmp_path: Path, edits: dict[str, str], extra: list[str]
) -> None:
    cfg = tmp_path / "robot.toml"
    cfg.write_text(_config(**edits))
    dest = tmp_path / "units"
    dest.mkdir()
    code, out, err = _call(["service", "install", "--config", str(cfg), "--dest", str(dest), *extra])
    assert code == 0, err
    (unit,) = dest.glob("*.service")
    assert f"wrote {unit}" in out
    assert SYSTEMD_ANALYZE is not None
    done = subprocess.run(
        [SYSTEMD_ANALYZE, "verify", str(unit)], capture_output=True, text=True, timeout=60, check=False
    )
    # verify resolves every Exec*= program (this venv's wmr-rt, ip) and every setting; any complaint about this
    # unit names it.
    complaints = [ln for ln in (done.stdout + done.stderr).splitlines() if unit.name in ln or str(unit) in ln]
    assert done.returncode == 0 and not complaints, done.stdout + done.stderr
    assert unit.read_text().startswith("# Written by `wmr-rt service install`")


# --- the command ------------------------------------------------------------------------------------------------


def _call(argv: Sequence[str]) -> tuple[int, str, str]:
    """``wmr-rt ARGV`` in this process: exit status, stdout, stderr."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            code: Any = main(list(argv))
        except SystemExit as exc:
            code = exc.code
    return (0 if code is None else int(code)), out.getvalue(), err.getvalue()


def test_dry_run_prints_the_unit_and_writes_nothing(tmp_path: Path) -> None:
    dest = tmp_path / "units"
    dest.mkdir()
    code, out, _ = _call(["service", "install", "--config", str(EXAMPLE), "--dest", str(dest), "--dry-run"])
    assert code == 0
    first, _, text = out.partition("\n")
    assert first == f"# {dest / 'wmr-rt.service'} (dry run: nothing written)"
    assert list(dest.iterdir()) == []
    assert _one(text, "Service", "ExecStart").endswith(f"run --config {EXAMPLE}")
    assert Path(_one(text, "Service", "ExecStart").split()[0]).is_absolute()


def test_install_writes_the_unit_text(tmp_path: Path) -> None:
    code, out, _ = _call(["service", "install", "--config", str(EXAMPLE), "--dest", str(tmp_path)])
    assert code == 0
    written = (tmp_path / "wmr-rt.service").read_text()
    assert _one(written, "Service", "ExecStart").endswith(f"run --config {EXAMPLE}")
    assert "systemctl daemon-reload" in out


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["--config", "/nonexistent/robot.toml"], "no such file"),
        (["--config", "{bad_key}"], "wattchdog"),
        (["--config", "{virtual}"], 'interface "virtual"'),
        (["--config", "{ok}", "--user", "no-such-user-wmr"], "--user 'no-such-user-wmr': no such user"),
        (["--config", "{ok}", "--dest", "/nonexistent/units"], "--dest /nonexistent/units: no such folder"),
        (["--config", "{ok}", "--dest", "{ok}"], "ok.toml: not a folder"),
        (["--config", "{ok}", "--name", "../evil"], "--name '../evil'"),
        (["--config", "{ok}", "--txqueuelen", "0"], "txqueuelen must be in 1..100000"),
        (["--config", "{ok}", "--txqueuelen", "many"], "expected an integer txqueuelen"),
        (["--config", "{ok}", "--restart", "always"], "--restart: invalid choice"),
        ([], "--config"),
    ],
)
def test_bad_input_is_one_line_and_exit_2(tmp_path: Path, argv: list[str], needle: str) -> None:
    ok = tmp_path / "ok.toml"
    ok.write_text(EXAMPLE.read_text())
    bad_key = tmp_path / "bad.toml"
    bad_key.write_text(EXAMPLE.read_text().replace("[drive]\n", "[drive]\nwattchdog = 1\n"))
    virtual = tmp_path / "virtual.toml"
    virtual.write_text(_config(interface='"virtual"'))
    paths = {"ok": str(ok), "bad_key": str(bad_key), "virtual": str(virtual)}
    argv = [a.format(**paths) for a in argv]
    code, _, err = _call(["service", "install", "--dest", str(tmp_path), *argv, "--dry-run"])
    assert code == 2, err
    assert "Traceback" not in err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert "error: " in lines[0] and needle in lines[0], lines[0]


# --- the flight logs' disk budget -------------------------------------------------------------------------------


def _logs(folder: Path, sizes: Sequence[int], t0: float = 1_700_000_000.0) -> list[Path]:
    """Logs named as wmr-rt run names them, the i-th of ``sizes[i]`` bytes and modified at t0 + 60 i."""
    folder.mkdir(parents=True, exist_ok=True)
    out = []
    for i, size in enumerate(sizes):
        p = folder / f"wmr-rt-20250101-{i:06d}.mcap"
        p.write_bytes(b"\0" * size)
        os.utime(p, (t0 + 60 * i, t0 + 60 * i))
        out.append(p)
    return out


def test_plan_deletes_the_oldest_until_the_rest_fit() -> None:
    files = [LogFile("c", 300, 3.0), LogFile("a", 100, 1.0), LogFile("b", 200, 2.0), LogFile("d", 400, 4.0)]
    assert [f.name for f in plan(files, 1000)] == []
    assert [f.name for f in plan(files, 999)] == ["a"]
    assert [f.name for f in plan(files, 700)] == ["a", "b"]
    assert [f.name for f in plan(files, 0)] == ["a", "b", "c"]  # the newest is kept, over the budget or not
    assert [f.name for f in plan(files, 0, keep_newest=0)] == ["a", "b", "c", "d"]
    assert [f.name for f in plan(files, 0, keep_newest=3)] == ["a"]
    same_time = [LogFile("y", 10, 5.0), LogFile("x", 10, 5.0)]
    assert [f.name for f in plan(same_time, 10)] == ["x"]  # ties: by name, the time-stamped names' order
    with pytest.raises(ValueError):
        plan(files, -1)


def test_prune_removes_the_oldest_logs_only(tmp_path: Path) -> None:
    logs = _logs(tmp_path, [1000, 2000, 3000, 4000])
    other = tmp_path / "mine.mcap"  # a log named on the command line: never the budget's
    other.write_bytes(b"\0" * 50_000)
    os.utime(other, (1.0, 1.0))
    (tmp_path / "wmr-rt-folder.mcap").mkdir()  # matches the pattern, is not a file
    rep = prune(tmp_path, 7500)
    assert rep.removed == [logs[0].name, logs[1].name]
    assert rep.freed == 3000 and rep.kept == 7000 and rep.failed == []
    assert [p.exists() for p in logs] == [False, False, True, True]
    assert other.exists() and (tmp_path / "wmr-rt-folder.mcap").is_dir()
    again = prune(tmp_path, 7500)
    assert again.removed == [] and again.kept == 7000
    assert prune(tmp_path / "missing", 0).removed == []


def test_prune_keeps_the_newest_even_over_the_budget(tmp_path: Path) -> None:
    logs = _logs(tmp_path, [10, 20, 5000])
    rep = prune(tmp_path, 100)
    assert rep.removed == [logs[0].name, logs[1].name] and rep.kept == 5000
    assert logs[2].exists()


def test_the_budget_is_a_log_key_with_a_range(tmp_path: Path) -> None:
    import tomllib

    data = tomllib.loads(EXAMPLE.read_text())
    assert robot_config_from_dict(data, "robot.toml").log.disk_budget_mb == 0.0  # no limit by default
    data["log"] = {"disk_budget_mb": 250}
    assert robot_config_from_dict(data, "robot.toml").log.disk_budget_bytes == 250_000_000
    data["log"] = {"disk_budget_mb": -1}
    with pytest.raises(ConfigError, match=r"\[log\] disk_budget_mb"):
        robot_config_from_dict(data, "robot.toml")


def test_run_prunes_the_log_folder_before_it_opens_its_log(tmp_path: Path) -> None:
    """``wmr-rt run`` with ``[log] disk_budget_mb``: the old logs over the budget are gone before the run's own
    log is opened (here bring-up then fails at once: nothing answers on the virtual bus)."""
    folder = tmp_path / "logs"
    logs = _logs(folder, [400_000, 400_000, 400_000])
    cfg = tmp_path / "robot.toml"
    timeouts = {"heartbeat_timeout": "0.05", "version_timeout": "0.05", "closed_loop_timeout": "0.05"}
    cfg.write_text(_config(interface='"virtual"', **timeouts) + "\n[log]\ndisk_budget_mb = 0.5\n")
    new = folder / "wmr-rt-20990101-000000.mcap"
    proc = subprocess.run(
        [sys.executable, "-m", "wmr_rt.cli", "run", "--config", str(cfg), "--log", str(new)],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
        cwd=tmp_path,
    )
    assert proc.returncode == ExitCode.BRINGUP, proc.stderr
    assert [p.exists() for p in logs] == [False, False, True]
    assert "flight logs: removed the 2 oldest" in proc.stderr and "disk_budget_mb = 0.5" in proc.stderr


# --- hostile input: nothing reaches the unit that was not meant (issue 25, item 6) -----------------------------

#: ``[bus] channel`` values a unit must never get (socketcan: a network interface's name by the kernel's rules).
HOSTILE_IFNAMES = [
    "can0\nExecStartPre=+/bin/sh -c id",  # a newline: a new setting, run as root
    "can0\rExecStartPre=+/bin/true",
    "can 0",
    "can\t0",
    "can/0",
    "can:0",
    ".",
    "..",
    "",
    "c" * 16,  # IFNAMSIZ is 16 with the NUL: 15 bytes at most
    "ü" * 8,  # 16 bytes in UTF-8
    "can0\x00",
]
#: slcan channels: a device path (or a pyserial URL), never a line break or a relative path.
HOSTILE_DEVICES = [
    "/dev/ttyACM0\nExecStartPre=+/bin/sh -c id",
    "ttyACM0",
    "/dev/../etc/shadow",
    "/dev//ttyACM0",
    "/dev/tty ACM0",
    "/dev/ttyACM0@fast",
    "",
]


@pytest.mark.parametrize("channel", HOSTILE_IFNAMES)
def test_a_hostile_interface_name_is_refused_by_the_configuration(tmp_path: Path, channel: str) -> None:
    with pytest.raises(ConfigError, match=r"\[bus\] channel: .*network interface") as err:
        _load(tmp_path, channel=_toml_string(channel))
    assert "\n" not in str(err.value) and "\r" not in str(err.value)


@pytest.mark.parametrize("channel", HOSTILE_DEVICES)
def test_a_hostile_slcan_device_is_refused_by_the_configuration(tmp_path: Path, channel: str) -> None:
    with pytest.raises(ConfigError, match=r"\[bus\] channel: .*serial device") as err:
        _load(tmp_path, interface='"slcan"', channel=_toml_string(channel), bitrate="500000")
    assert "\n" not in str(err.value)


@pytest.mark.parametrize("channel", ["can0", "vcan1", "can-usb.0", "c" * 15, "ü" * 7])
def test_the_kernels_interface_names_are_accepted(tmp_path: Path, channel: str) -> None:
    assert _load(tmp_path, channel=_toml_string(channel)).bus.channel == channel


def _toml_string(text: str) -> str:
    """A TOML basic string of ``text`` (every control character escaped)."""
    return '"' + "".join(c if c.isprintable() and c not in '"\\' else f"\\u{ord(c):04x}" for c in text) + '"'


def test_unit_text_refuses_a_channel_set_in_code_and_a_hostile_config_path(tmp_path: Path) -> None:
    """A configuration made in code (dataclasses.replace) or an option: each field is checked again when the unit
    is written."""
    cfg = load_robot_config(EXAMPLE)
    evil = replace(cfg, bus=replace(cfg.bus, channel="can0\nExecStartPre=+/bin/sh -c id"))
    with pytest.raises(ValueError, match="channel"):
        unit_text(evil, _opts())
    for path in ("/etc/robot.toml\nExecStartPre=+/bin/sh -c id", "robot.toml", "/etc/r\x7f.toml"):
        with pytest.raises(ValueError, match="--config"):
            unit_text(cfg, ServiceOptions(config_path=path, command=(WMR_RT,)))
    with pytest.raises(ValueError, match="--user"):
        unit_text(cfg, _opts(user="robot\nExecStartPre=+/bin/sh"))
    with pytest.raises(ValueError, match="wmr-rt command"):
        unit_text(cfg, ServiceOptions(config_path=CONFIG, command=(WMR_RT, "-m\nExecStartPre=+/bin/sh")))


HOSTILE_USERS = ["root\nExecStartPre=+/bin/sh -c id", "Robot", "-robot", "1robot", "ro bot", "r" * 33, "", "ro/bot"]
HOSTILE_NAMES = ["../evil", "a/b", "x\nExecStartPre=+/bin/sh", ".hidden", "-x", "x" * 65, "", "x.service.service"]


@pytest.mark.parametrize(
    ("flag", "value", "needle"),
    [*[("--user", u, "--user") for u in HOSTILE_USERS], *[("--name", n, "--name") for n in HOSTILE_NAMES]],
)
def test_a_hostile_user_or_unit_name_is_one_line_and_exit_2(tmp_path: Path, flag: str, value: str, needle: str) -> None:
    code, out, err = _call(["service", "install", "--config", str(EXAMPLE), "--dest", str(tmp_path), flag, value])
    assert code == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0], err
    assert list(tmp_path.iterdir()) == [] and out == ""


def test_a_config_path_with_a_newline_is_refused(tmp_path: Path) -> None:
    folder = tmp_path / "etc\nExecStartPre=+"
    folder.mkdir()
    cfg = folder / "robot.toml"
    cfg.write_text(EXAMPLE.read_text())
    dest = tmp_path / "units"
    dest.mkdir()
    code, _, err = _call(["service", "install", "--config", str(cfg), "--dest", str(dest)])
    assert code == 2 and "--config" in err and "U+000A" in err, err
    assert len(err.strip().splitlines()) == 1
    assert list(dest.iterdir()) == []


def test_name_dot_service_is_the_name(tmp_path: Path) -> None:
    code, _out, err = _call(
        ["service", "install", "--config", str(EXAMPLE), "--dest", str(tmp_path), "--name", "x.service"]
    )
    assert code == 0, err
    assert [p.name for p in tmp_path.iterdir()] == ["x.service"]
    assert _one((tmp_path / "x.service").read_text(), "Service", "StateDirectory") == "x"


def _systemd_words(line: str) -> list[str]:
    """A command line split as systemd does (systemd.syntax "Quoting"; specifiers and variables unescaped)."""
    words, i, n = [], 0, len(line)
    while i < n:
        while i < n and line[i] == " ":
            i += 1
        if i >= n:
            break
        word = []
        quote = line[i] if line[i] in "\"'" else ""
        i += bool(quote)
        while i < n and (line[i] != quote if quote else line[i] != " "):
            if line[i] == "\\":
                i += 1
            word.append(line[i])
            i += 1
        i += bool(quote)
        words.append("".join(word).replace("%%", "%").replace("$$", "$"))
    return words


#: Config paths that are hostile to a unit's quoting but legal: each must reach ExecStart as one word, unchanged.
HOSTILE_CONFIG_NAMES = [
    "my robot.toml",
    "100%h.toml",
    "$USER.toml",
    '"quoted".toml',
    "it's.toml",
    "back\\slash.toml",
    "semi;colon.toml",
    "${HOME}%%.toml",
    "trailing\\",
]


@pytest.mark.parametrize("name", HOSTILE_CONFIG_NAMES)
def test_a_hostile_but_legal_config_path_is_one_word_of_execstart(tmp_path: Path, name: str) -> None:
    cfg = tmp_path / name
    cfg.write_text(EXAMPLE.read_text())
    dest = tmp_path / "units"
    dest.mkdir()
    code, _, err = _call(["service", "install", "--config", str(cfg), "--dest", str(dest)])
    assert code == 0, err
    unit = dest / "wmr-rt.service"
    text = unit.read_text()
    assert _systemd_words(_one(text, "Service", "ExecStart"))[-3:] == ["run", "--config", str(cfg)]
    assert len(_values(text, "Service", "ExecStartPre")) == 3
    _verify(unit)


def _verify(unit: Path) -> None:
    """``systemd-analyze verify`` finds nothing to say about ``unit`` (skipped, saying why, without systemd)."""
    if SYSTEMD_ANALYZE is None:
        pytest.skip("systemd-analyze is not installed (Debian: apt-get install systemd)")
    done = subprocess.run(
        [SYSTEMD_ANALYZE, "verify", str(unit)], capture_output=True, text=True, timeout=60, check=False
    )
    complaints = [ln for ln in (done.stdout + done.stderr).splitlines() if unit.name in ln or str(unit) in ln]
    assert done.returncode == 0 and not complaints, done.stdout + done.stderr
