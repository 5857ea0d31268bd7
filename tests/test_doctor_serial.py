"""``wmr-rt doctor`` on a serial port (``[drive] protocol = "ascii"``, issue 29 item 3): a pty as the board's port
(a terminal, this user's access, the processes holding it, its baud rate, the ``--probe`` of ``r vbus_voltage``
against a thread playing the board) and a path with nothing there. Each failing check names the problem and the
fix."""

from __future__ import annotations

import json
import os
import subprocess
import threading
import tty
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path

import pytest

from wmr_rt.cli.doctor import run_checks
from wmr_rt.cli.main import main
from wmr_rt.config.robot import BusConfig, RobotConfig, load_robot_config
from wmr_rt.doctor import serial as doctor_serial
from wmr_rt.doctor.common import FAIL, PASS, Env, not_checked
from wmr_rt.doctor.serial import check_serial_access, check_serial_port, holders, serial_checks
from wmr_rt.drive import odrive_ascii as oa

ROBOT = Path(__file__).resolve().parents[1] / "configs" / "robot.toml"


def ascii_toml(tmp_path: Path, channel: str, baud: int = 921_600) -> Path:
    """configs/robot.toml on the ASCII family: [bus] serial on ``channel``, [drive] protocol "ascii"."""
    text = ROBOT.read_text()
    text = text.replace('protocol = "0.6"', 'protocol = "ascii"')
    text = text.replace('interface = "socketcan"', 'interface = "serial"').replace(
        'channel = "can0"', f'channel = "{channel}"'
    )
    text = text.replace("bitrate = 1000000", f"baud = {baud}")
    path = tmp_path / "robot.toml"
    path.write_text(text)
    return path


@pytest.fixture
def pty(tmp_path: Path) -> Iterator[tuple[int, str, RobotConfig]]:
    master, slave = os.openpty()
    tty.setraw(slave)
    name = os.ttyname(slave)  # the doctor opens it by name, as the run does; this process's own fd is not a holder
    cfg = load_robot_config(ascii_toml(tmp_path, name))
    yield master, name, cfg
    os.close(slave)
    os.close(master)


def _board(master: int, reply: bytes | None, raw: bool = False) -> threading.Thread:
    """A thread that reads one line from the robot and answers ``reply`` (checksummed unless ``raw``; None:
    nothing)."""
    got: list[bytes] = []

    def serve() -> None:
        data = b""
        while b"\n" not in data:
            data += os.read(master, 256)
        got.append(data)
        if reply is not None:
            os.write(master, reply if raw else b"%s*%d\r\n" % (reply, oa.checksum(reply)))

    th = threading.Thread(target=serve, daemon=True)
    th.got = got  # type: ignore[attr-defined]
    th.start()
    return th


@pytest.fixture
def patient(monkeypatch: pytest.MonkeyPatch) -> None:
    """A probe that waits 30 s for the board's reply (a busy machine's thread may take more than the 0.5 s)."""
    monkeypatch.setattr(doctor_serial, "PROBE_TIMEOUT", 30.0)


@pytest.mark.usefixtures("patient")
def test_a_free_pty_passes_and_the_probe_reads_the_voltage(pty: tuple[int, str, RobotConfig]) -> None:
    master, name, cfg = pty
    board = _board(master, b"24.125000")
    checks = {c.name: c for c in run_checks(cfg, Env(), probe=True)}
    board.join(30.0)
    assert board.got == [b"r vbus_voltage*%d\n" % oa.checksum(b"r vbus_voltage")]  # type: ignore[attr-defined]
    assert [n for n in checks if n.startswith("serial")] == [
        "serial port",
        "serial access",
        "serial holders",
        "serial baud",
        "serial probe",
    ]
    assert "can interface" not in checks  # no CAN checks on the ASCII family
    assert checks["serial port"].level == PASS and checks["serial port"].detail.startswith(f"{name}: a character")
    assert "pts" in checks["serial port"].detail  # /proc/devices names the pty's driver
    assert checks["serial access"].detail == f"{name}: readable and writable by this user"
    assert checks["serial baud"].detail == f"{name}: opens at 921600 baud 8N1, raw"
    assert checks["serial probe"].level == PASS
    assert checks["serial probe"].detail == f"the board on {name} answers: vbus_voltage 24.125 V"
    without = [c.name for c in serial_checks(cfg, Env())]
    assert "serial probe" not in without  # only when asked
    # What doctor without --config lists for the ASCII family is what this run added to the machine's checks.
    machine_only = {c.name for c in run_checks(None, Env())}
    added = [n for n in checks if n not in machine_only]
    assert sorted(added) == sorted(c.name for c in not_checked(None)["ascii"]) and len(added) == 7


def test_without_probe_the_doctor_says_the_probe_was_not_run(
    pty: tuple[int, str, RobotConfig], capsys: pytest.CaptureFixture[str]
) -> None:
    _, _, cfg = pty
    main(["doctor", "--config", cfg.source])
    assert capsys.readouterr().out.splitlines()[-1] == "not checked without --probe: serial probe"
    main(["doctor", "--config", cfg.source, "--json"])
    doc = json.loads(capsys.readouterr().out)
    assert doc["not_checked"] == ["serial probe"] and doc["not_checked_by_family"] == {"ascii": ["serial probe"]}


def test_a_silent_or_foreign_board_fails_the_probe(pty: tuple[int, str, RobotConfig]) -> None:
    master, name, cfg = pty
    board = _board(master, None)
    probe = serial_checks(cfg, Env(), probe=True)[-1]
    board.join(30.0)
    assert probe.name == "serial probe" and probe.level == FAIL
    assert probe.detail == f"no reply to 'r vbus_voltage' on {name} at 921600 baud within 0.5 s"
    assert "uart_a_baudrate = 921600" in probe.fix[0]
    board = _board(master, b"OK\r\n", raw=True)  # something else on the port, or the wrong baud rate
    probe = doctor_serial.check_serial_probe(cfg.bus, 30.0)
    board.join(30.0)
    assert probe.level == FAIL and probe.detail.endswith(
        "answered b'OK\\r': not ODrive's ASCII protocol at 921600 baud"
    )


def test_a_process_holding_the_port_is_named(pty: tuple[int, str, RobotConfig]) -> None:
    _, name, cfg = pty
    fd = os.open(name, os.O_RDWR | os.O_NOCTTY)
    holder = subprocess.Popen(["sleep", "600"], stdin=fd)  # another process with the port open (ModemManager...)
    os.close(fd)
    try:
        found, _ = holders(Path(name), Path("/"))
        assert found == [(holder.pid, "sleep")]
        check = {c.name: c for c in serial_checks(cfg, Env())}["serial holders"]
        assert check.level == FAIL and check.detail == f"{name} is open in pid {holder.pid} (sleep)"
        assert check.fix == (f"kill {holder.pid}   # or stop what runs sleep",)
    finally:
        holder.kill()
        holder.wait()
    assert holders(Path(name), Path("/"))[0] == []


def test_a_missing_path_fails_with_where_to_look(tmp_path: Path) -> None:
    cfg = load_robot_config(ascii_toml(tmp_path, "/dev/ttyACM9"))
    checks = run_checks(cfg, Env(root=tmp_path / "root"))
    assert checks[0].name == "serial port" and checks[0].level == FAIL
    assert checks[0].detail == "/dev/ttyACM9: no such device"
    assert checks[0].fix[0].startswith("ls -l /dev/serial/by-id/")
    assert checks[1].name != "serial access"  # nothing more to look at on that port
    (tmp_path / "root" / "dev").mkdir(parents=True)
    (tmp_path / "root" / "dev" / "ttyACM9").write_text("")  # a file where the device should be
    port = check_serial_port(cfg.bus, tmp_path / "root")
    assert port.level == FAIL and port.detail == "/dev/ttyACM9: a regular file a character device, not a serial port"


def test_no_access_names_the_group_to_join(pty: tuple[int, str, RobotConfig]) -> None:
    import grp

    _, name, cfg = pty
    st = os.stat(name)
    group = grp.getgrgid(st.st_gid).gr_name
    check = check_serial_access(cfg.bus, Path("/"), access=lambda p, m: False)
    assert check.level == FAIL and check.detail.startswith(f"{name} (crw")
    if st.st_gid == 0:
        assert "owned by root" in check.detail and check.fix[0] == f"sudo chmod a+rw {name}   # until the next plug-in"
    elif st.st_gid in os.getgroups() or st.st_gid == os.getegid():
        assert check.fix[0].startswith(f"sudo chmod g+rw {name}")
    else:  # the pty's group (tty) is not this user's: the group to join
        assert f"group {group}" in check.detail
        assert check.fix[0] in (
            f"sudo usermod -aG {group} $USER   # then log out and in again",
            f"log out and in again (or: newgrp {group})",
        )


@pytest.mark.usefixtures("patient")
def test_the_cli_runs_the_serial_checks(
    pty: tuple[int, str, RobotConfig], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    master, name, cfg = pty
    board = _board(master, b"12.000000")
    code = main(["doctor", "--config", str(ascii_toml(tmp_path, name)), "--probe"])
    board.join(30.0)
    out = capsys.readouterr().out.splitlines()
    serial = [line for line in out if line[6:12] == "serial"]
    assert [line[6:].split("  ")[0] for line in serial] == [
        "serial port",
        "serial access",
        "serial holders",
        "serial baud",
        "serial probe",
    ]
    assert serial[-1].startswith("pass  serial probe") and serial[-1].endswith(
        f"the board on {name} answers: vbus_voltage 12 V"
    )
    assert code in (0, 1)  # the machine's own checks (rt priority...) decide the exit status here
    bad = replace(cfg, bus=BusConfig(interface="serial", channel="/dev/ttyNOPE0", baud=921_600))
    assert [c.level for c in run_checks(bad, Env())][:1] == [FAIL]
