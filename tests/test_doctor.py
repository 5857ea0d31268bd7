"""``wmr-rt doctor``: every check against fake /proc, /sys and /dev trees (pass, warn and fail), the command line
(exit 1 on a failure, 0 with warnings only, 2 for bad input), and, in the CAN VM, a real vcan interface."""

from __future__ import annotations

import copy
import dataclasses
import gzip
import json
import math
import os
import resource
import shutil
import subprocess
import sys
import tomllib
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import pytest

from wmr_rt.cli import doctor
from wmr_rt.cli.main import main
from wmr_rt.config.loader import ConfigError
from wmr_rt.config.robot import LoopConfig, RobotConfig, robot_config_from_dict
from wmr_rt.doctor.can import (
    BUS_LOAD_WARN,
    can_checks,
    can_frame_bits,
    check_bus_load,
    check_can_tx_queue,
    frames_per_tick,
    loop_frames,
    read_link,
)
from wmr_rt.doctor.common import FAIL, PASS, WARN, Check, Env, IpError, format_cpulist, parse_cpulist
from wmr_rt.doctor.machine import (
    MEMLOCK_HEADROOM,
    check_clocksource,
    check_cpu_isolation,
    check_dma_latency,
    check_governor,
    check_memlock,
    check_preemption,
    check_rt_priority,
    memlock_need,
    preemption_model,
)

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "configs" / "robot.toml"
MiB = 2**20
CAPS_NONE = "0000000000000000"
CAPS_NICE_LOCK = f"{(1 << 23) | (1 << 14):016x}"
INF = resource.RLIM_INFINITY


# --- fake machines --------------------------------------------------------------------------------------------


def write_tree(root: Path, files: dict[str, str | bytes]) -> Path:
    """Files under ``root`` (absolute machine paths as keys)."""
    for name, content in files.items():
        p = root / name.lstrip("/")
        p.parent.mkdir(parents=True, exist_ok=True)
        if isinstance(content, bytes):
            p.write_bytes(content)
        else:
            p.write_text(content)
    return root


def status(caps: str = CAPS_NONE, uid: int = 1000, vm_kb: int = 160_000) -> str:
    return f"Name:\tpython\nUid:\t{uid}\t{uid}\t{uid}\t{uid}\nVmSize:\t  {vm_kb} kB\nCapEff:\t{caps}\n"


def good_machine(root: Path, **over: str | bytes) -> Path:
    """A machine ready for the loop on cpu 3: PREEMPT_RT, isolated cpu 3, performance, tsc, can0 up at 1 Mbit/s."""
    files: dict[str, str | bytes] = {
        "/proc/self/status": status(),
        "/proc/cmdline": "root=/dev/sda1 isolcpus=3 nohz_full=3",
        "/proc/sys/kernel/version": "#1 SMP PREEMPT_RT Debian 6.12.57-1",
        "/proc/sys/kernel/osrelease": "6.12.57-rt-amd64",
        "/sys/kernel/realtime": "1",
        "/sys/devices/system/cpu/online": "0-3",
        "/sys/devices/system/cpu/isolated": "3",
        "/sys/devices/system/cpu/nohz_full": "3",
        "/sys/devices/system/clocksource/clocksource0/current_clocksource": "tsc",
        "/sys/devices/system/clocksource/clocksource0/available_clocksource": "tsc hpet acpi_pm",
        "/dev/cpu_dma_latency": "",
        "/sys/class/net/can0/type": "280",
        "/sys/class/net/can0/flags": "0x40081",
        "/sys/class/net/can0/operstate": "up",
        "/sys/class/net/can0/tx_queue_len": "1000",
        "/sys/class/net/eth0/type": "1",
        "/sys/class/net/eth0/flags": "0x1003",
        "/sys/class/net/eth0/operstate": "up",
        "/sys/class/net/eth0/tx_queue_len": "1000",
    }
    for c in range(4):
        files[f"/sys/devices/system/cpu/cpu{c}/cpufreq/scaling_governor"] = "performance"
    for k, v in over.items():
        files[k] = v
    return write_tree(root, files)


def ip_link(
    name: str = "can0",
    kind: str = "can",
    state: str | None = "ERROR-ACTIVE",
    bitrate: int | None = 1_000_000,
    tx: int = 0,
    rx: int = 0,
    up: bool = True,
    qdisc: str = "pfifo_fast",
    txqlen: int = 1000,
    restart_ms: int = 0,
    xstats: dict[str, int] | None = None,
) -> dict[str, Any]:
    """An interface as ``ip -details -statistics -json link show`` prints it (iproute2 6.x)."""
    flags = ["NOARP", "UP", "LOWER_UP", "ECHO"] if up else ["NOARP", "ECHO"]
    linkinfo: dict[str, Any] = {"info_kind": kind}
    if kind == "can":
        data: dict[str, Any] = {"ctrlmode": [], "restart_ms": restart_ms, "berr_counter": {"tx": tx, "rx": rx}}
        if state is not None:
            data["state"] = state
        if bitrate is not None:
            data["bittiming"] = {"bitrate": bitrate, "sample_point": "0.875", "tq": 62, "sjw": 1, "brp": 1}
        linkinfo["info_data"] = data
        linkinfo["info_xstats"] = xstats or {
            "restarts": 0,
            "bus_error": 0,
            "arbitration_lost": 0,
            "error_warning": 0,
            "error_passive": 0,
            "bus_off": 0,
        }
    return {
        "ifindex": 3,
        "ifname": name,
        "flags": flags,
        "mtu": 16,
        "qdisc": qdisc,
        "operstate": "UP" if up else "DOWN",
        "txqlen": txqlen,
        "link_type": "can",
        "linkinfo": linkinfo,
        "stats64": {"rx": {"packets": 0, "errors": 0}, "tx": {"packets": 0, "errors": 0}},
    }


def fake_ip(*links: dict[str, Any]) -> Callable[[Sequence[str]], str]:
    """``ip`` that knows ``links`` (and says what the real one says for any other name)."""
    by_name = {link["ifname"]: link for link in links}
    calls: list[list[str]] = []

    def ip(args: Sequence[str]) -> str:
        calls.append(list(args))
        assert list(args[:-1]) == ["-details", "-statistics", "-json", "link", "show", "dev"]
        name = args[-1]
        if name not in by_name:
            raise IpError(f'Device "{name}" does not exist.')
        return json.dumps([by_name[name]])

    return ip


def no_ip(args: Sequence[str]) -> str:
    raise IpError("ip not found (iproute2 is not installed)")


def limits(rtprio: tuple[int, int] = (0, 0), memlock: tuple[int, int] = (8 * MiB, 8 * MiB)) -> Any:
    table = {resource.RLIMIT_RTPRIO: rtprio, resource.RLIMIT_MEMLOCK: memlock, resource.RLIMIT_STACK: (8 * MiB, INF)}
    return lambda which: table[which]


def env(root: Path, ip: Callable[[Sequence[str]], str] | None = None, access: bool = True, **lim: Any) -> Env:
    return Env(root=root, ip=ip or fake_ip(ip_link()), getrlimit=limits(**lim), access=lambda p, m: access)


def config(edit: Callable[[dict[str, Any]], None] | None = None, source: str = "robot.toml") -> RobotConfig:
    """The example configuration (configs/robot.toml), edited."""
    with EXAMPLE.open("rb") as fh:
        data = tomllib.load(fh)
    data = copy.deepcopy(data)
    if edit is not None:
        edit(data)
    return robot_config_from_dict(data, source)


def with_bus(**bus: Any) -> Callable[[dict[str, Any]], None]:
    def edit(d: dict[str, Any]) -> None:
        d["bus"].update(bus)

    return edit


def by_name(checks: list[Check]) -> dict[str, Check]:
    names = [c.name for c in checks]
    assert len(names) == len(set(names)), names
    return {c.name: c for c in checks}


# --- helpers ----------------------------------------------------------------------------------------------------


def test_cpulists_parse_and_format() -> None:
    assert parse_cpulist("0-3,5,7-8") == {0, 1, 2, 3, 5, 7, 8}
    assert parse_cpulist("") == set()
    assert parse_cpulist("(null)") == set()
    assert parse_cpulist(None) == set()
    assert format_cpulist({0, 1, 2, 5, 7, 8}) == "0-2,5,7-8"


def test_check_levels_are_checked() -> None:
    with pytest.raises(ValueError, match="level"):
        Check("x", "ok", "y")


def test_frames_per_tick_counted_from_the_drive_code() -> None:
    # DriveIO.send() sends one Set_Input_Torque per wheel; one encoder estimate per wheel comes back each period.
    assert frames_per_tick(config()) == (2, 2)


def test_worst_case_can_frame_lengths() -> None:
    # Classic CAN, 11-bit id, worst-case stuffing, 3-bit intermission: 55 bits empty, 135 bits with 8 bytes.
    assert can_frame_bits(0) == 55
    assert can_frame_bits(8) == 135


# --- CAN: SocketCAN ---------------------------------------------------------------------------------------------


def test_can_all_pass_on_a_good_interface(tmp_path: Path) -> None:
    root = good_machine(tmp_path)
    checks = by_name(can_checks(config(), env(root)))
    assert {n: c.level for n, c in checks.items()} == {
        "can interface": PASS,
        "can bitrate": PASS,
        "can state": PASS,
        "can tx queue": PASS,
        "can bus load": PASS,
    }
    assert "can0 (can) up" in checks["can interface"].detail
    assert checks["can bitrate"].detail.startswith("1000000 bit/s")
    assert checks["can state"].detail == "error-active (tx 0, rx 0)"
    assert "txqueuelen 1000 holds 500.0 ms" in checks["can tx queue"].detail
    # 2 Set_Input_Torque (4 bytes: 95 bits at worst) + 2 encoder estimates (8 bytes: 135) per 1 ms
    assert "460 bits at worst: 46% of 1000000 bit/s" in checks["can bus load"].detail
    assert all(not c.fix for c in checks.values())


def test_can_missing_interface_fails_alone(tmp_path: Path) -> None:
    root = good_machine(tmp_path)
    shutil.rmtree(root / "sys/class/net/can0")
    checks = can_checks(config(), env(root, ip=fake_ip()))
    assert [(c.name, c.level) for c in checks] == [("can interface", FAIL)]
    assert "can0: no such network interface (no CAN interface here)" in checks[0].detail
    assert checks[0].fix[0].startswith("dmesg | grep -i can")


def test_can_missing_interface_names_the_ones_there(tmp_path: Path) -> None:
    root = good_machine(tmp_path)
    write_tree(root, {"/sys/class/net/can1/type": "280", "/sys/class/net/can1/flags": "0x1"})
    checks = can_checks(config(with_bus(channel="can7")), env(root))
    assert checks[0].level == FAIL
    assert "CAN interfaces here: can0, can1" in checks[0].detail
    assert 'in robot.toml: [bus] channel = "can0"' in checks[0].fix


def test_can_missing_vcan_fix_creates_it(tmp_path: Path) -> None:
    checks = can_checks(config(with_bus(channel="vcan0")), env(good_machine(tmp_path)))
    assert checks[0].level == FAIL
    assert checks[0].fix[0] == (
        "sudo modprobe vcan && sudo ip link add dev vcan0 type vcan && sudo ip link set vcan0 up"
    )


def test_can_not_a_can_interface(tmp_path: Path) -> None:
    checks = can_checks(config(with_bus(channel="eth0")), env(good_machine(tmp_path)))
    assert [(c.name, c.level) for c in checks] == [("can interface", FAIL)]
    assert "eth0 is not a CAN interface (type 1)" in checks[0].detail
    assert checks[0].fix == ('in robot.toml: [bus] channel = "can0"',)


def test_can_interface_down(tmp_path: Path) -> None:
    root = good_machine(tmp_path, **{"/sys/class/net/can0/flags": "0x80", "/sys/class/net/can0/operstate": "down"})
    checks = by_name(can_checks(config(), env(root, ip=fake_ip(ip_link(up=False, state="STOPPED")))))
    assert checks["can interface"].level == FAIL
    assert "is down" in checks["can interface"].detail
    assert checks["can interface"].fix == ("sudo ip link set can0 up type can bitrate 1000000",)
    assert "can state" not in checks  # nothing to say about a stopped controller beyond "down"
    assert checks["can bitrate"].level == PASS  # the bit timing set before it went down


def test_can_bitrate_mismatch_fails(tmp_path: Path) -> None:
    checks = by_name(can_checks(config(), env(good_machine(tmp_path), ip=fake_ip(ip_link(bitrate=500_000)))))
    c = checks["can bitrate"]
    assert c.level == FAIL
    assert "can0 runs at 500000 bit/s but [bus] bitrate is 1000000" in c.detail
    assert c.fix == ("sudo ip link set can0 down && sudo ip link set can0 up type can bitrate 1000000",)


def test_can_no_bitrate_set_fails(tmp_path: Path) -> None:
    checks = by_name(can_checks(config(), env(good_machine(tmp_path), ip=fake_ip(ip_link(bitrate=None)))))
    assert checks["can bitrate"].level == FAIL
    assert "no bit rate set" in checks["can bitrate"].detail


def test_can_bus_off_fails_with_restart(tmp_path: Path) -> None:
    link = ip_link(state="BUS-OFF", tx=256, rx=0, xstats={"bus_off": 2, "error_passive": 3, "restarts": 1})
    checks = by_name(can_checks(config(), env(good_machine(tmp_path), ip=fake_ip(link))))
    c = checks["can state"]
    assert c.level == FAIL
    assert c.detail.startswith("bus-off")
    assert "(tx 256, rx 0)" in c.detail
    assert "since up: 2 bus-off, 3 error-passive, 1 restarts" in c.detail
    assert "restart-ms 0: it stays off" in c.detail
    assert c.fix[0] == "sudo ip link set can0 type can restart"
    assert any(f.startswith("candump -e can0,0~0,#FFFFFFFF") for f in c.fix)


def test_can_bus_off_with_auto_restart_has_no_restart_command(tmp_path: Path) -> None:
    link = ip_link(state="BUS-OFF", tx=256, restart_ms=100)
    c = by_name(can_checks(config(), env(good_machine(tmp_path), ip=fake_ip(link))))["can state"]
    assert c.level == FAIL
    assert "restart-ms 100: the kernel restarts it" in c.detail
    assert not any("type can restart" in f for f in c.fix)


@pytest.mark.parametrize(
    ("state", "tx", "words"), [("ERROR-PASSIVE", 128, "error-passive"), ("ERROR-WARNING", 100, "error-warning")]
)
def test_can_error_states_warn(tmp_path: Path, state: str, tx: int, words: str) -> None:
    link = ip_link(state=state, tx=tx, rx=3)
    c = by_name(can_checks(config(), env(good_machine(tmp_path), ip=fake_ip(link))))["can state"]
    assert c.level == WARN
    assert c.detail.startswith(words)
    assert f"(tx {tx}, rx 3)" in c.detail
    assert c.fix and c.fix[0].startswith("candump -e can0")


def test_can_tx_queue_levels(tmp_path: Path) -> None:
    cfg = config()  # 1 ms period, 2 frames per tick, watchdog 0.1 s: the watchdog's worth is 200 frames
    root = good_machine(tmp_path)

    def queue(qlen: int) -> Check:
        write_tree(root, {"/sys/class/net/can0/tx_queue_len": str(qlen)})
        return check_can_tx_queue(cfg, read_link("can0", root, fake_ip(ip_link(txqlen=qlen))))

    short = queue(10)  # the kernel's default for CAN
    assert short.level == WARN
    assert "txqueuelen 10 holds 5.0 ms" in short.detail and "needs 200" in short.detail
    assert short.fix == ("sudo ip link set can0 txqueuelen 200",)
    assert queue(1).level == FAIL  # cannot hold one period's two frames
    assert "cannot hold one period's frames" in queue(1).detail
    assert queue(2).level == WARN
    assert queue(199).level == WARN
    assert queue(200).level == PASS


def test_can_tx_queue_need_follows_the_config(tmp_path: Path) -> None:
    def edit(d: dict[str, Any]) -> None:
        d["controller"]["period"] = 0.002
        d["controller"]["switching"]["T_min"] = 0.006
        d["drive"]["watchdog_timeout"] = 0.5
        d["loop"]["command_gap"] = 0.1

    cfg = config(edit)
    root = good_machine(tmp_path, **{"/sys/class/net/can0/tx_queue_len": "400"})
    c = check_can_tx_queue(cfg, read_link("can0", root, fake_ip(ip_link(txqlen=400))))
    need = math.ceil(2 * 0.5 / 0.002)
    assert c.level == WARN and f"needs {need}" in c.detail
    assert c.fix == ("sudo ip link set can0 txqueuelen 500",)


def test_bus_load_levels() -> None:
    assert check_bus_load(config()).level == PASS
    slow = check_bus_load(config(with_bus(bitrate=250_000)))  # 460 bits per ms at 250 kbit/s: 184 %
    assert slow.level == FAIL and "184%" in slow.detail
    assert slow.fix[0].startswith("in robot.toml: [bus] bitrate = 1000000")

    def fast(d: dict[str, Any]) -> None:
        d["controller"]["period"] = 0.0005
        d["controller"]["switching"]["T_min"] = 0.005

    tight = check_bus_load(config(fast))  # 460 bits per 0.5 ms at 1 Mbit/s: 92 %
    assert tight.level == WARN and "92%" in tight.detail
    period = float(tight.fix[0].split("=")[-1])
    assert 460 / period / 1e6 <= BUS_LOAD_WARN


def test_bus_load_counts_the_configured_familys_frames() -> None:
    # CiA 402, one dual-axis node: an RPDO per axis (controlword + target torque, 4 bytes: 95 bits at worst) and the
    # SYNC (0 bytes: 55) out; per axis a feedback TPDO (8 bytes: 135) and a state TPDO (6 bytes: 115) back.
    def cia402(d: dict[str, Any]) -> None:
        d["drive"]["protocol"] = "cia402"
        d["drive"]["cia402"] = {"node": 5, "axes": 2, "eds": "drive.eds"}
        d["wheels"]["right"]["node_id"] = 0
        d["wheels"]["left"]["node_id"] = 1

    cfg = config(cia402)
    assert loop_frames(cfg) == ([4, 4, 0], (8, 6, 8, 6))
    check = check_bus_load(cfg)
    assert "3 frames out + 4 feedback frames" in check.detail and "745 bits at worst: 74%" in check.detail

    def velocity(d: dict[str, Any]) -> None:  # CAN Simple's Set_Input_Vel carries 8 bytes
        d["controller"]["kind"] = "velocity"
        d["controller"]["velocity"] = {"vel_gain": 0.5, "vel_integrator_gain": 1.0, "vel_limit": 10.0}

    assert loop_frames(config(velocity))[0] == [8, 8]


def test_can_without_ip_falls_back_to_sys(tmp_path: Path) -> None:
    checks = by_name(can_checks(config(), env(good_machine(tmp_path), ip=no_ip)))
    assert checks["can interface"].level == PASS  # /sys: present, type 280, IFF_UP
    assert checks["can bitrate"].level == WARN
    assert checks["can bitrate"].fix == ("sudo apt install iproute2",)
    assert checks["can state"].level == WARN
    assert checks["can tx queue"].level == PASS  # /sys/class/net/can0/tx_queue_len


def test_can_without_ip_and_no_carrier_fails(tmp_path: Path) -> None:
    root = good_machine(tmp_path, **{"/sys/class/net/can0/operstate": "down"})  # IFF_UP set, carrier off
    c = by_name(can_checks(config(), env(root, ip=no_ip)))["can state"]
    assert c.level == FAIL and "without carrier" in c.detail
    assert c.fix[0] == "sudo ip link set can0 type can restart"


def test_can_vcan_has_no_bitrate_state_or_queue(tmp_path: Path) -> None:
    root = write_tree(
        tmp_path,
        {
            "/sys/class/net/vcan0/type": "280",
            "/sys/class/net/vcan0/flags": "0x81",
            "/sys/class/net/vcan0/operstate": "unknown",
            "/sys/class/net/vcan0/tx_queue_len": "1000",
        },
    )
    link = {**ip_link(name="vcan0", kind="vcan", qdisc="noqueue"), "operstate": "UNKNOWN"}
    checks = by_name(can_checks(config(with_bus(channel="vcan0")), env(root, ip=fake_ip(link))))
    assert set(checks) == {"can interface", "can bitrate", "can state", "can tx queue"}  # no bus time on vcan
    assert all(c.level == PASS for c in checks.values())
    assert "vcan0 (vcan) up, operstate unknown" in checks["can interface"].detail
    assert "virtual CAN, no bit timing ([bus] bitrate 1000000 not checked)" in checks["can bitrate"].detail


def test_can_raw_interface_is_checked_as_socketcan(tmp_path: Path) -> None:
    checks = by_name(can_checks(config(with_bus(interface="raw")), env(good_machine(tmp_path))))
    assert checks["can interface"].level == PASS
    assert "can state" in checks


# --- CAN: slcan and virtual -------------------------------------------------------------------------------------


def test_slcan_device_checks(tmp_path: Path) -> None:
    root = write_tree(tmp_path, {"/dev/ttyACM0": ""})
    ok = by_name(can_checks(config(with_bus(interface="slcan", channel="/dev/ttyACM0")), env(root)))
    assert {n: c.level for n, c in ok.items()} == {"can interface": PASS, "can bitrate": PASS, "can bus load": PASS}
    assert "(the adapter's S8, set at open)" in ok["can bitrate"].detail

    missing = can_checks(config(with_bus(interface="slcan", channel="/dev/ttyUSB3@115200")), env(root))
    assert missing[0].level == FAIL and "slcan:/dev/ttyUSB3: no such device" in missing[0].detail
    assert missing[0].fix[0].startswith("ls -l /dev/serial/by-id/")

    denied = can_checks(config(with_bus(interface="slcan", channel="/dev/ttyACM0")), env(root, access=False))
    assert denied[0].level == FAIL and "not readable and writable" in denied[0].detail
    assert denied[0].fix


def test_slcan_bitrate_python_can_cannot_open(tmp_path: Path) -> None:
    root = write_tree(tmp_path, {"/dev/ttyACM0": ""})
    # A configuration file refuses the rate ([bus] bitrate, wmr_rt.config.robot.SLCAN_BITRATES); one made in code
    # is still checked by the doctor against python-can's own table.
    with pytest.raises(ConfigError, match=r"\[bus\] bitrate: 400000 bit/s"):
        config(with_bus(interface="slcan", channel="/dev/ttyACM0", bitrate=400_000))
    cfg = config(with_bus(interface="slcan", channel="/dev/ttyACM0"))
    checks = by_name(can_checks(dataclasses.replace(cfg, bus=dataclasses.replace(cfg.bus, bitrate=400_000)), env(root)))
    assert checks["can bitrate"].level == FAIL
    assert checks["can bitrate"].fix == ("in robot.toml: [bus] bitrate = 500000",)


def test_slcan_url_is_not_a_device(tmp_path: Path) -> None:
    checks = can_checks(config(with_bus(interface="slcan", channel="socket://10.0.0.5:3333")), env(tmp_path))
    assert checks[0].level == PASS and "pyserial URL" in checks[0].detail


def test_virtual_bus_passes_with_a_note(tmp_path: Path) -> None:
    checks = can_checks(config(with_bus(interface="virtual")), env(tmp_path))
    assert [(c.name, c.level) for c in checks] == [("can interface", PASS)]
    assert "in-process bus" in checks[0].detail


# --- real-time limits -------------------------------------------------------------------------------------------


def realtime(on: bool = True, **loop: Any) -> Callable[[dict[str, Any]], None]:
    def edit(d: dict[str, Any]) -> None:
        d["loop"].update(realtime=on, **loop)

    return edit


def test_rt_priority_by_capability(tmp_path: Path) -> None:
    root = write_tree(tmp_path, {"/proc/self/status": status(CAPS_NICE_LOCK, uid=0)})
    c = check_rt_priority(config(realtime()).loop, "socketcan", root, limits())
    assert c.level == PASS and c.detail.startswith("root with CAP_SYS_NICE")


def test_rt_priority_by_rlimit(tmp_path: Path) -> None:
    root = write_tree(tmp_path, {"/proc/self/status": status()})
    assert check_rt_priority(config(realtime()).loop, "socketcan", root, limits(rtprio=(99, 99))).level == PASS
    assert check_rt_priority(config(realtime()).loop, "socketcan", root, limits(rtprio=(INF, INF))).level == PASS


def test_no_rt_permission_fails_when_realtime_is_asked(tmp_path: Path) -> None:
    root = write_tree(tmp_path, {"/proc/self/status": status()})
    c = check_rt_priority(config(realtime()).loop, "socketcan", root, limits(rtprio=(0, 0)))
    assert c.level == FAIL
    assert "RLIMIT_RTPRIO 0 (hard 0) < 80 and no CAP_SYS_NICE" in c.detail
    assert (
        c.fix[0] == 'echo "$USER - rtprio 99" | sudo tee -a /etc/security/limits.d/99-wmr-rt.conf   # then log in again'
    )
    assert "LimitRTPRIO=99" in c.fix[1]
    # Not asked for (realtime = false, or no config): a warning, since `wmr-rt run --rt` would need it.
    assert check_rt_priority(config(realtime(False)).loop, "socketcan", root, limits()).level == WARN
    assert check_rt_priority(None, None, root, limits()).level == WARN


def test_rt_priority_counts_the_raw_receiver_thread(tmp_path: Path) -> None:
    root = write_tree(tmp_path, {"/proc/self/status": status()})
    loop = config(realtime(priority=80)).loop
    assert check_rt_priority(loop, "socketcan", root, limits(rtprio=(80, 80))).level == PASS
    raw = check_rt_priority(loop, "raw", root, limits(rtprio=(80, 80)))
    assert raw.level == FAIL and "CAN receiver 81" in raw.detail


def test_rt_priority_soft_limit_below_hard_fix_is_ulimit(tmp_path: Path) -> None:
    root = write_tree(tmp_path, {"/proc/self/status": status()})
    c = check_rt_priority(config(realtime()).loop, "socketcan", root, limits(rtprio=(0, 99)))
    assert c.level == FAIL and c.fix[0].startswith("ulimit -r 80")


def test_memlock_need_is_measured_from_this_process(tmp_path: Path) -> None:
    cfg = config(realtime())
    small = write_tree(tmp_path / "a", {"/proc/self/status": status(vm_kb=100_000)})
    big = write_tree(tmp_path / "b", {"/proc/self/status": status(vm_kb=300_000)})
    a = memlock_need(cfg, small, limits())
    b = memlock_need(cfg, big, limits())
    assert a is not None and b is not None
    assert b[0] - a[0] == pytest.approx(200_000 * 1024 * MEMLOCK_HEADROOM, abs=2)
    assert a[0] > 100_000 * 1024 * MEMLOCK_HEADROOM  # plus the run's threads and telemetry
    raw = memlock_need(config(with_bus(interface="raw")), small, limits())
    assert raw is not None and raw[0] > a[0] and "2 thread(s)" in raw[1]
    assert memlock_need(cfg, write_tree(tmp_path / "c", {"/proc/self/status": "Name:\tx\n"}), limits()) is None


def test_memlock_levels(tmp_path: Path) -> None:
    root = write_tree(tmp_path, {"/proc/self/status": status(vm_kb=160_000)})
    cfg = config(realtime())
    est = memlock_need(cfg, root, limits())
    assert est is not None
    need = est[0]
    assert check_memlock(cfg, root, limits(memlock=(need, need))).level == PASS
    assert check_memlock(cfg, root, limits(memlock=(INF, INF))).level == PASS
    short = check_memlock(cfg, root, limits(memlock=(8 * MiB, 8 * MiB)))
    assert short.level == FAIL
    assert "RLIMIT_MEMLOCK 8.0 MiB <" in short.detail and "no CAP_IPC_LOCK" in short.detail
    assert short.fix[0].startswith('echo "$USER - memlock unlimited" | sudo tee -a')
    assert check_memlock(cfg, root, limits(memlock=(need - 1, need - 1))).level == FAIL
    assert check_memlock(cfg, root, limits(memlock=(8 * MiB, INF))).fix[0].startswith("ulimit -l unlimited")
    assert check_memlock(None, root, limits()).level == WARN
    capped = write_tree(tmp_path / "cap", {"/proc/self/status": status(CAPS_NICE_LOCK)})
    assert check_memlock(cfg, capped, limits()).level == PASS


# --- CPU, kernel --------------------------------------------------------------------------------------------------


def test_cpu_isolation(tmp_path: Path) -> None:
    root = good_machine(tmp_path)
    on3 = check_cpu_isolation(LoopConfig(realtime=True, cpu=3), "robot.toml", root)
    assert on3.level == PASS and on3.detail == "cpu 3 isolated, nohz_full"
    on2 = check_cpu_isolation(LoopConfig(realtime=True, cpu=2), "robot.toml", root)
    assert on2.level == WARN and "cpu 2 not isolated (isolated: 3)" in on2.detail
    assert on2.fix == (
        "add isolcpus=2 nohz_full=2 to the kernel command line in the boot loader's configuration (no"
        " /etc/default/grub, cmdline.txt or grubby found here), then reboot",
    )
    offline = check_cpu_isolation(LoopConfig(realtime=True, cpu=7), "robot.toml", root)
    assert offline.level == FAIL and "not online (online: 0-3)" in offline.detail
    assert offline.fix == ("in robot.toml: [loop] cpu = 3",)
    unpinned = check_cpu_isolation(LoopConfig(realtime=True, cpu=-1), "robot.toml", root)
    assert unpinned.level == WARN and unpinned.fix == ("in robot.toml: [loop] cpu = 3",)


def test_cpu_isolation_fix_uses_the_boot_loader(tmp_path: Path) -> None:
    grub = good_machine(tmp_path / "grub", **{"/etc/default/grub": 'GRUB_CMDLINE_LINUX_DEFAULT="quiet"\n'})
    c = check_cpu_isolation(LoopConfig(cpu=1), "robot.toml", grub)
    assert c.fix == (
        "sudo sed -i 's/^GRUB_CMDLINE_LINUX_DEFAULT=\"/&isolcpus=1 nohz_full=1 /' /etc/default/grub"
        " && sudo update-grub && sudo reboot",
    )
    assert "pinned only under --rt" in c.detail
    pi = good_machine(tmp_path / "pi", **{"/boot/firmware/cmdline.txt": "console=serial0 root=PARTUUID=1\n"})
    (pi / "sys/devices/system/cpu/nohz_full").unlink()  # a kernel without NO_HZ_FULL
    (pi / "sys/devices/system/cpu/isolated").write_text("")
    c = check_cpu_isolation(LoopConfig(cpu=-1), "robot.toml", pi)
    assert c.level == WARN
    assert c.fix == (
        "in robot.toml: [loop] cpu = 3",
        "sudo sed -i '1s/$/ isolcpus=3/' /boot/firmware/cmdline.txt && sudo reboot",
    )


def test_governor(tmp_path: Path) -> None:
    root = good_machine(tmp_path)
    assert check_governor(3, root).detail == "performance on cpu 3"
    assert check_governor(None, root).detail == "performance on CPUs 0-3"
    write_tree(root, {"/sys/devices/system/cpu/cpu3/cpufreq/scaling_governor": "powersave"})
    c = check_governor(3, root)
    assert c.level == WARN and c.detail.startswith("powersave on cpu 3")
    assert c.fix == ("echo performance | sudo tee /sys/devices/system/cpu/cpu3/cpufreq/scaling_governor",)
    assert check_governor(2, root).level == PASS
    all_cpus = check_governor(None, root)
    assert all_cpus.level == WARN
    assert all_cpus.fix == ("echo performance | sudo tee /sys/devices/system/cpu/cpu*/cpufreq/scaling_governor",)


def test_governor_without_cpufreq_passes_with_a_note(tmp_path: Path) -> None:
    root = write_tree(tmp_path, {"/sys/devices/system/cpu/online": "0-1"})
    c = check_governor(None, root)
    assert c.level == PASS and "no cpufreq" in c.detail


def kernel(tmp_path: Path, version: str, **files: str | bytes) -> Path:
    tree: dict[str, str | bytes] = {
        "/proc/sys/kernel/version": version,
        "/proc/sys/kernel/osrelease": "6.8.0-test",
        "/proc/cmdline": "quiet",
    }
    return write_tree(tmp_path, tree | files)


def test_preemption_models(tmp_path: Path) -> None:
    rt = kernel(tmp_path / "rt", "#1 SMP PREEMPT_RT Debian", **{"/sys/kernel/realtime": "1"})
    assert check_preemption(rt).level == PASS and check_preemption(rt).detail.startswith("PREEMPT_RT")
    old_rt = kernel(tmp_path / "old", "#1 SMP PREEMPT RT Mon Jan 1")
    assert preemption_model(old_rt)[0] == "rt"
    full = kernel(tmp_path / "full", "#1 SMP PREEMPT Mon Jan 1")
    assert check_preemption(full).level == PASS and "full preemption" in check_preemption(full).detail
    dyn_debugfs = kernel(
        tmp_path / "dd", "#1 SMP PREEMPT_DYNAMIC", **{"/sys/kernel/debug/sched/preempt": "none voluntary (full) lazy"}
    )
    assert preemption_model(dyn_debugfs)[0] == "full"
    lazy = kernel(tmp_path / "lz", "#1 SMP PREEMPT_DYNAMIC", **{"/sys/kernel/debug/sched/preempt": "none (lazy)"})
    assert check_preemption(lazy).level == PASS


def test_preemption_dynamic_default_from_the_kernel_config(tmp_path: Path) -> None:
    cfg_text = "CONFIG_PREEMPT_DYNAMIC=y\nCONFIG_PREEMPT_VOLUNTARY=y\n# CONFIG_PREEMPT is not set\n"
    boot = kernel(tmp_path / "boot", "#1 SMP PREEMPT_DYNAMIC", **{"/boot/config-6.8.0-test": cfg_text})
    c = check_preemption(boot)
    assert c.level == WARN and c.detail.startswith("voluntary preemption")
    assert c.fix[0].startswith("add preempt=full to the kernel command line")
    gz = kernel(
        tmp_path / "gz",
        "#1 SMP PREEMPT_DYNAMIC",
        **{"/proc/config.gz": gzip.compress(b"CONFIG_PREEMPT_DYNAMIC=y\nCONFIG_PREEMPT_NONE=y\n")},
    )
    assert preemption_model(gz)[0] == "none"
    booted_full = kernel(
        tmp_path / "cmd",
        "#1 SMP PREEMPT_DYNAMIC",
        **{"/proc/cmdline": "quiet preempt=full", "/boot/config-6.8.0-test": cfg_text},
    )
    assert check_preemption(booted_full).level == PASS


def test_preemption_voluntary_kernel_warns(tmp_path: Path) -> None:
    plain = kernel(tmp_path, "#1 SMP Mon Jan 1", **{"/etc/os-release": 'ID=debian\nVERSION_ID="13"\n'})
    c = check_preemption(plain)
    assert c.level == WARN and "uname -v has no PREEMPT" in c.detail
    assert len(c.fix) == 1 and c.fix[0].startswith("sudo apt install linux-image-rt-")  # no preempt= on a static one
    ubuntu = kernel(tmp_path / "u", "#1 SMP Mon Jan 1", **{"/etc/os-release": "ID=ubuntu\nID_LIKE=debian\n"})
    assert check_preemption(ubuntu).fix == ("sudo pro enable realtime-kernel && sudo reboot",)


def clocks(tmp_path: Path, current: str, available: str) -> Path:
    base = "/sys/devices/system/clocksource/clocksource0"
    return write_tree(tmp_path, {f"{base}/current_clocksource": current, f"{base}/available_clocksource": available})


def test_clocksource(tmp_path: Path) -> None:
    assert check_clocksource(clocks(tmp_path / "a", "tsc", "tsc hpet")).level == PASS
    jiffies = check_clocksource(clocks(tmp_path / "b", "jiffies", "tsc jiffies"))
    assert jiffies.level == WARN and "no high-resolution timers" in jiffies.detail
    assert jiffies.fix == ("echo tsc | sudo tee /sys/devices/system/clocksource/clocksource0/current_clocksource",)
    hpet = check_clocksource(clocks(tmp_path / "c", "hpet", "hpet acpi_pm"))
    assert hpet.level == WARN and hpet.fix[0].startswith("dmesg | grep -i clocksource")
    other = check_clocksource(clocks(tmp_path / "d", "timer", "timer"))
    assert other.level == PASS and "not one doctor knows to be slow" in other.detail


def test_dma_latency(tmp_path: Path) -> None:
    assert check_dma_latency(tmp_path, lambda p, m: True).level == PASS  # absent
    write_tree(tmp_path, {"/dev/cpu_dma_latency": ""})
    assert check_dma_latency(tmp_path, lambda p, m: True).level == PASS
    c = check_dma_latency(tmp_path, lambda p, m: False)
    assert c.level == WARN and "udevadm" in c.fix[0]


# --- the command --------------------------------------------------------------------------------------------------


def write_config(path: Path, edit: Callable[[str], str] = lambda s: s) -> Path:
    path.write_text(edit(EXAMPLE.read_text()))
    return path


def rt_config(text: str) -> str:
    return text.replace("realtime = false", "realtime = true").replace("cpu = -1 ", "cpu = 3  ")


@pytest.fixture
def machine(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    root = good_machine(tmp_path / "root", **{"/proc/self/status": status(CAPS_NICE_LOCK)})
    monkeypatch.setattr(doctor, "ENV", env(root))
    return root


def test_cli_all_pass(machine: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    cfg = write_config(tmp_path / "robot.toml", rt_config)
    assert main(["doctor", "--config", str(cfg)]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[-1] == "0 failed, 0 warned, 13 passed: the robot can run"
    assert out[0].startswith("pass  can interface    can0 (can) up")
    rows = [line for line in out if line[:6] in ("pass  ", "warn  ", "fail  ")]
    assert len(rows) == 13
    columns = {len(line) - len(line[6:].split("  ", 1)[1].lstrip(" ")) for line in rows}
    assert columns == {6 + len("cpu_dma_latency") + 2}  # the details line up after the longest name


def test_cli_fail_exits_1(machine: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    cfg = write_config(tmp_path / "robot.toml", lambda s: rt_config(s).replace('channel = "can0"', 'channel = "can9"'))
    assert main(["doctor", "--config", str(cfg)]) == 1
    out = capsys.readouterr().out.splitlines()
    assert out[0].startswith("fail  can interface    can9: no such network interface")
    assert out[1] == "      fix: dmesg | grep -i can   # is the adapter detected and its driver loaded?"
    assert out[-1].startswith("1 failed") and out[-1].endswith("the robot cannot run as it is")


def test_cli_warnings_only_exit_0(
    machine: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    write_tree(machine, {"/sys/devices/system/cpu/cpu3/cpufreq/scaling_governor": "ondemand"})
    monkeypatch.setattr(doctor, "ENV", env(machine, ip=fake_ip(ip_link(state="ERROR-PASSIVE", tx=128))))
    cfg = write_config(tmp_path / "robot.toml", rt_config)
    assert main(["doctor", "--config", str(cfg)]) == 0
    out = capsys.readouterr().out
    assert "warn  cpu governor" in out and "warn  can state" in out
    assert "fix: echo performance | sudo tee /sys/devices/system/cpu/cpu3/cpufreq/scaling_governor" in out
    assert out.splitlines()[-1] == "0 failed, 2 warned, 11 passed: the robot can run (see the warnings)"


def test_cli_json(machine: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    cfg = write_config(tmp_path / "robot.toml", lambda s: s.replace("bitrate = 1000000", "bitrate = 500000"))
    assert main(["doctor", "--config", str(cfg), "--json"]) == 1
    out = capsys.readouterr().out
    assert out.count("\n") == 1
    doc = json.loads(out)
    assert doc["result"] == FAIL and doc["config"] == str(cfg) and doc["not_checked"] == []
    checks = {c["name"]: c for c in doc["checks"]}
    assert checks["can bitrate"]["level"] == FAIL
    assert checks["can bitrate"]["fix"] == [
        "sudo ip link set can0 down && sudo ip link set can0 up type can bitrate 500000"
    ]
    assert checks["realtime"]["level"] == WARN


def test_cli_without_config_checks_the_machine_only(machine: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["doctor"]) == 0
    out = capsys.readouterr().out.splitlines()
    names = [line[6:].split("  ")[0].strip() for line in out if line[:4] in ("pass", "warn", "fail")]
    assert names == ["rt priority", "locked memory", "cpu_dma_latency", "cpu governor", "preemption", "clock source"]
    assert out[-1] == (
        'not checked without --config ROBOT.toml: protocol "cansimple" or "cia402": can interface, can bitrate,'
        ' can state, can tx queue, can bus load; protocol "ascii": serial port, serial access, serial holders,'
        " serial baud, serial probe (with --probe); every protocol: cpu isolation, realtime"
    )
    assert main(["doctor", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert "cpu isolation" in doc["not_checked"] and "serial port" in doc["not_checked"]
    can = ["can interface", "can bitrate", "can state", "can tx queue", "can bus load", "cpu isolation", "realtime"]
    assert doc["not_checked_by_family"] == {
        "cansimple": can,
        "cia402": can,
        "ascii": ["serial port", "serial access", "serial holders", "serial baud", "serial probe", *can[-2:]],
    }


def test_what_is_not_checked_without_a_config_is_what_a_can_config_checks(machine: Path, tmp_path: Path) -> None:
    """The list is derived from the checks themselves (@needs_config): on a CAN family's configuration, every check
    the run adds to the machine's is listed for that family without one, and nothing else (the socketcan path runs
    all the CAN checks); CiA 402 takes the same path (it is on CAN)."""
    from wmr_rt.config.robot import load_robot_config
    from wmr_rt.doctor.common import not_checked

    cfg = load_robot_config(write_config(tmp_path / "robot.toml", rt_config))
    assert cfg.drive.family == "cansimple"
    e = env(machine)
    machine_only = {c.name for c in doctor.run_checks(None, e)}
    added = [c.name for c in doctor.run_checks(cfg, e) if c.name not in machine_only]
    listed = [c.name for c in not_checked(None)["cansimple"]]
    assert sorted(added) == sorted(listed) and len(added) == 7
    assert not_checked(None)["cia402"] == not_checked(None)["cansimple"]
    assert not_checked("cansimple") == {} and not_checked("cia402", ()) == {}  # nothing a CAN run leaves out


def test_a_check_must_report_the_name_it_is_listed_under() -> None:
    from wmr_rt.doctor.common import CONFIG_CHECKS, needs_config

    before = list(CONFIG_CHECKS)
    try:

        @needs_config("test widget", ("ascii",))
        def check_widget(name: str) -> Check:
            return Check(name, PASS, "fine")

        assert CONFIG_CHECKS[-1].name == "test widget" and CONFIG_CHECKS[-1].families == ("ascii",)
        assert check_widget("test widget").level == PASS
        with pytest.raises(RuntimeError, match="check_widget returned the check 'test gadget', registered as"):
            check_widget("test gadget")
        with pytest.raises(ValueError, match=r"no drive family \['odrive'\]"):
            needs_config("x", ("odrive",))
    finally:
        CONFIG_CHECKS[:] = before


def test_cli_no_rt_permission_fails(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    root = good_machine(tmp_path / "root")  # CapEff 0, RLIMIT_RTPRIO 0, memlock 8 MiB
    monkeypatch.setattr(doctor, "ENV", env(root))
    cfg = write_config(tmp_path / "robot.toml", rt_config)
    assert main(["doctor", "--config", str(cfg)]) == 1
    out = capsys.readouterr().out
    assert "fail  rt priority" in out and "fail  locked memory" in out


@pytest.mark.parametrize(
    ("content", "message"),
    [
        (None, "no such file"),
        ("[robot\n", "invalid TOML"),
        (EXAMPLE.read_text().replace("bitrate = 1000000", "bitrate = 5"), "bitrate"),
    ],
    ids=["missing", "syntax", "range"],
)
def test_cli_bad_config_one_line_exit_2(
    machine: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str], content: str | None, message: str
) -> None:
    path = tmp_path / "bad.toml"
    if content is not None:
        path.write_text(content)
    assert main(["doctor", "--config", str(path)]) == 2
    captured = capsys.readouterr()
    assert captured.out == ""
    lines = captured.err.splitlines()
    assert len(lines) == 1 and lines[0].startswith("wmr-rt: error: ") and message in lines[0]


def test_cli_bad_key_one_line_exit_2(machine: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = write_config(tmp_path / "bad.toml", lambda s: s.replace("[loop]\n", "[loop]\nspeed = 3\n"))
    assert main(["doctor", "--config", str(path)]) == 2
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 1 and err[0].startswith("wmr-rt: error: ") and "speed" in err[0]


def test_console_script_runs_on_this_machine() -> None:
    """The installed command, for real: whatever this machine is, it answers with check lines and 0 or 1."""
    exe = Path(sys.executable).with_name("wmr-rt")
    r = subprocess.run([str(exe), "doctor", "--json"], capture_output=True, text=True, timeout=60, check=False)
    assert r.returncode in (0, 1), r.stderr
    doc = json.loads(r.stdout)
    assert doc["result"] in (PASS, WARN, FAIL)
    assert {c["name"] for c in doc["checks"]} >= {"rt priority", "locked memory", "preemption", "clock source"}


# --- a real vcan (inside the CAN VM) -------------------------------------------------------------------------------


@pytest.mark.socketcan
def test_doctor_on_a_real_vcan(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """The real kernel's vcan0 through /sys and the real ``ip``: up, no bit timing, no controller, no queue. vcan1
    taken down reads as down (and is brought up again)."""
    for interface in ("socketcan", "raw"):
        text = EXAMPLE.read_text().replace('channel = "can0"', 'channel = "vcan0"')
        cfg = tmp_path / f"{interface}.toml"
        cfg.write_text(text.replace('interface = "socketcan"', f'interface = "{interface}"'))
        code = main(["doctor", "--config", str(cfg), "--json"])
        doc = json.loads(capsys.readouterr().out)
        checks = {c["name"]: c for c in doc["checks"]}
        can = {n: c["level"] for n, c in checks.items() if n.startswith("can ")}
        assert can == {"can interface": PASS, "can bitrate": PASS, "can state": PASS, "can tx queue": PASS}, checks
        assert "vcan0 (vcan) up" in checks["can interface"]["detail"]
        assert "no bit timing" in checks["can bitrate"]["detail"]
        assert code == (1 if doc["result"] == FAIL else 0)
        assert all(c["level"] != FAIL for n, c in checks.items() if n.startswith("can "))

    cfg1 = write_config(tmp_path / "vcan1.toml", lambda s: s.replace('channel = "can0"', 'channel = "vcan1"'))
    subprocess.run(["ip", "link", "set", "vcan1", "down"], check=True)
    try:
        assert main(["doctor", "--config", str(cfg1)]) == 1
        out = capsys.readouterr().out.splitlines()
        assert out[0].startswith("fail  can interface") and "vcan1 (vcan) is down" in out[0]
        assert out[1] == "      fix: sudo ip link set vcan1 up"
    finally:
        subprocess.run(["ip", "link", "set", "vcan1", "up"], check=True)
    assert os.path.exists("/sys/class/net/vcan1")
