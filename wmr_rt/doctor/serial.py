"""The serial checks of ``wmr-rt doctor --config`` for ``[drive] protocol = "ascii"`` (ODrive's ASCII protocol on
``[bus] interface = "serial"``): the port exists and is a terminal, this user may read and write it (and if not,
the group to join), no other process holds it open (``/proc/*/fd``, by pid and name: ModemManager, a serial
console, another robot), its baud rate can be set, and, with ``--probe``, whether a board answers ``r
vbus_voltage`` on it. Each check is a line with a fix.

The device is the configuration's path as seen under the doctor's root (a fake tree in the tests, ``/`` on the
robot); the baud-rate check and the probe open the real device (they need a terminal to talk to).
"""

from __future__ import annotations

import grp
import os
import stat
import time
from pathlib import Path

from wmr_rt.config.robot import BusConfig, RobotConfig
from wmr_rt.doctor.common import FAIL, PASS, WARN, AccessCheck, Check, Env, needs_config, read_text, under
from wmr_rt.drive import odrive_ascii as oa

#: The drive families on a serial port (``[drive] protocol``): these checks are theirs.
SERIAL_FAMILIES = ("ascii",)
#: [s] how long the probe waits for the board's reply to ``r vbus_voltage``.
PROBE_TIMEOUT = 0.5
#: Services that open serial ports they find (a fix names the command that stops each).
KNOWN_HOLDERS = {
    "ModemManager": "sudo systemctl stop ModemManager && sudo systemctl disable ModemManager",
    "brltty": "sudo systemctl stop brltty && sudo systemctl mask brltty",
    "gpsd": "sudo systemctl stop gpsd gpsd.socket",
    "agetty": "sudo systemctl stop serial-getty@{dev}.service",
}


def _path(bus: BusConfig, root: Path) -> Path:
    return under(root, bus.channel) if bus.channel.startswith("/") else Path(bus.channel)


@needs_config("serial port", SERIAL_FAMILIES)
def check_serial_port(bus: BusConfig, root: Path) -> Check:
    """The port exists and is a character device (a terminal: tty, USB CDC, a pty)."""
    path = _path(bus, root)
    try:
        st = path.stat()
    except FileNotFoundError:
        return Check(
            "serial port",
            FAIL,
            f"{bus.channel}: no such device",
            (
                "ls -l /dev/serial/by-id/   # the board's port when it is plugged in (ODrive: /dev/ttyACM*)",
                "dmesg | tail   # what the kernel said when it was plugged in",
            ),
        )
    except OSError as exc:
        return Check("serial port", FAIL, f"{bus.channel}: cannot be looked at ({exc.strerror or exc})")
    if not stat.S_ISCHR(st.st_mode):
        kind = "a directory" if stat.S_ISDIR(st.st_mode) else "a regular file" if stat.S_ISREG(st.st_mode) else "not"
        return Check(
            "serial port",
            FAIL,
            f"{bus.channel}: {kind} a character device, not a serial port",
            ("ls -l /dev/serial/by-id/   # the board's port, then [bus] channel = that path",),
        )
    return Check("serial port", PASS, f"{bus.channel}: a character device ({_major_name(st.st_rdev, root)})")


def _major_name(rdev: int, root: Path) -> str:
    """The driver of a character device's major number (``/proc/devices``), e.g. ``ttyACM``, ``pts``."""
    major = os.major(rdev)
    text = read_text(under(root, "/proc/devices")) or ""
    block = text.split("Block devices:", 1)[0]
    for line in block.splitlines():
        parts = line.split()
        if len(parts) == 2 and parts[0] == str(major):
            return f"major {major}, {parts[1]}"
    return f"major {major}"


@needs_config("serial access", SERIAL_FAMILIES)
def check_serial_access(bus: BusConfig, root: Path, access: AccessCheck = os.access) -> Check:
    """This user may open the port for reading and writing; if not, the group that may (dialout on Debian)."""
    path = _path(bus, root)
    if access(path, os.R_OK | os.W_OK):
        return Check("serial access", PASS, f"{bus.channel}: readable and writable by this user")
    try:
        st = path.stat()
    except OSError as exc:
        return Check("serial access", FAIL, f"{bus.channel}: cannot be looked at ({exc.strerror or exc})")
    try:
        group = grp.getgrgid(st.st_gid).gr_name
    except KeyError:
        group = str(st.st_gid)
    mode = stat.filemode(st.st_mode)
    if st.st_gid == 0:
        detail = f"{bus.channel} ({mode}, owned by root): not readable and writable by this user"
        fix: tuple[str, ...] = (
            f"sudo chmod a+rw {bus.channel}   # until the next plug-in",
            'echo \'SUBSYSTEM=="tty", ATTRS{idVendor}=="1209", ATTRS{idProduct}=="0d32", MODE="0666"\''
            " | sudo tee /etc/udev/rules.d/91-odrive.rules && sudo udevadm control --reload   # ODrive's USB ids",
        )
    elif st.st_gid in os.getgroups() or st.st_gid == os.getegid():
        detail = f"{bus.channel} ({mode}, group {group}): not readable and writable, though this user is in {group}"
        fix = (f"sudo chmod g+rw {bus.channel}   # until the next plug-in; a udev rule keeps it",)
    elif _listed_member(group):
        detail = (
            f"{bus.channel} ({mode}, group {group}): not readable and writable: this user was added to {group}"
            " but this session started before"
        )
        fix = ("log out and in again (or: newgrp " + group + ")",)
    else:
        detail = f"{bus.channel} ({mode}, group {group}): not readable and writable by this user"
        fix = (f"sudo usermod -aG {group} $USER   # then log out and in again",)
    return Check("serial access", FAIL, detail, fix)


def _listed_member(group: str) -> bool:
    """Whether /etc/group lists this user in ``group`` (added, maybe after this session began)."""
    try:
        members = grp.getgrnam(group).gr_mem
    except KeyError:
        return False
    import pwd

    try:
        me = pwd.getpwuid(os.getuid()).pw_name
    except KeyError:
        return False
    return me in members


def holders(device: Path, root: Path, me: int | None = None) -> tuple[list[tuple[int, str]], int]:
    """The processes (pid, name) with ``device`` open, from ``root/proc/*/fd``, this one (``me``) left out; and how
    many processes could not be looked at (another user's, without root)."""
    me = os.getpid() if me is None else me
    try:
        target = os.path.realpath(device)
    except OSError:
        target = str(device)
    found: list[tuple[int, str]] = []
    hidden = 0
    proc = under(root, "/proc")
    try:
        entries = list(os.scandir(proc))
    except OSError:
        return found, 0
    for entry in entries:
        if not entry.name.isdigit() or int(entry.name) == me:
            continue
        fd_dir = os.path.join(entry.path, "fd")
        try:
            fds = os.listdir(fd_dir)
        except PermissionError:
            hidden += 1
            continue
        except OSError:  # gone meanwhile
            continue
        for fd in fds:
            try:
                link = os.readlink(os.path.join(fd_dir, fd))
            except OSError:
                continue
            if link == target or (root != Path("/") and str(under(root, link)) == target):
                name = read_text(Path(entry.path) / "comm") or "?"
                found.append((int(entry.name), name))
                break
    return sorted(found), hidden


@needs_config("serial holders", SERIAL_FAMILIES)
def check_serial_holders(bus: BusConfig, root: Path, me: int | None = None) -> Check:
    """No other process holds the port open (it would read the board's replies, or write to it)."""
    path = _path(bus, root)
    found, hidden = holders(path, root, me)
    dev = os.path.basename(bus.channel)
    if found:
        shown = ", ".join(f"pid {pid} ({name})" for pid, name in found)
        fix = tuple(
            KNOWN_HOLDERS[name].format(dev=dev) if name in KNOWN_HOLDERS else f"kill {pid}   # or stop what runs {name}"
            for pid, name in found
        )
        return Check("serial holders", FAIL, f"{bus.channel} is open in {shown}", fix)
    if hidden:
        return Check(
            "serial holders",
            WARN,
            f"{bus.channel}: open in no process this user can see ({hidden} other users' processes not looked at)",
            ("sudo wmr-rt doctor --config ...   # as root: every process's open files",),
        )
    return Check("serial holders", PASS, f"{bus.channel}: open in no other process")


@needs_config("serial baud", SERIAL_FAMILIES)
def check_serial_baud(bus: BusConfig) -> Check:
    """The port opens with pyserial at ``[bus] baud`` 8N1, raw (what the run does), and the rate reads back."""
    try:
        import serial  # type: ignore[import-untyped]  # pyserial ships no types
    except ImportError:
        return Check("serial baud", FAIL, "pyserial is not installed", ("pip install pyserial",))
    try:
        port = serial.Serial(bus.channel, baudrate=bus.baud, timeout=0, write_timeout=0, exclusive=True)
    except (serial.SerialException, OSError, ValueError) as exc:
        return Check(
            "serial baud",
            FAIL,
            f"{bus.channel}: cannot be opened at {bus.baud} baud ({exc})",
            ("[bus] baud = 921600   # or another rate the port's driver has (115200 ... 2000000)",),
        )
    try:
        got = port.baudrate
    finally:
        port.close()
    if got != bus.baud:
        return Check("serial baud", FAIL, f"{bus.channel}: asked for {bus.baud} baud, the port says {got}")
    return Check("serial baud", PASS, f"{bus.channel}: opens at {bus.baud} baud 8N1, raw")


@needs_config("serial probe", SERIAL_FAMILIES, option="--probe")
def check_serial_probe(bus: BusConfig, timeout: float = PROBE_TIMEOUT) -> Check:
    """Ask the board ``r vbus_voltage`` (checksummed) and wait up to ``timeout`` [s] for its reply."""
    import serial

    try:
        port = serial.Serial(bus.channel, baudrate=bus.baud, timeout=0, write_timeout=1.0, exclusive=True)
    except (serial.SerialException, OSError, ValueError) as exc:
        return Check("serial probe", FAIL, f"{bus.channel}: cannot be opened ({exc})")
    body = b"r vbus_voltage"
    got = b""
    try:
        port.reset_input_buffer()
        port.write(oa.command(body, with_checksum=True))
        end = time.monotonic() + timeout
        while b"\n" not in got and time.monotonic() < end:
            got += port.read(256)
            time.sleep(0.005)
    except (serial.SerialException, OSError) as exc:
        return Check("serial probe", FAIL, f"{bus.channel}: the probe failed ({exc})")
    finally:
        port.close()
    line = got.split(b"\n", 1)[0]
    if not line:
        return Check(
            "serial probe",
            FAIL,
            f"no reply to 'r vbus_voltage' on {bus.channel} at {bus.baud} baud within {timeout:g} s",
            (
                "is the board powered and on this port? odrivetool: odrv0.config.enable_uart_a = True for a UART,"
                f" odrv0.config.uart_a_baudrate = {bus.baud}; USB: the CDC port's 'ASCII' protocol",
            ),
        )
    text, had, ok = oa.split_reply(line + b"\n")
    shown = text.decode("ascii", "backslashreplace")
    try:
        volts = float(shown)
    except ValueError:
        volts = None
    if not (had and ok) or volts is None:
        return Check(
            "serial probe",
            FAIL,
            f"'r vbus_voltage' on {bus.channel} answered {line!r}: not ODrive's ASCII protocol at {bus.baud} baud",
            ("check [bus] baud against the board's uart baud rate (odrivetool: odrv0.config.uart_a_baudrate)",),
        )
    return Check("serial probe", PASS, f"the board on {bus.channel} answers: vbus_voltage {volts:g} V")


def serial_checks(cfg: RobotConfig, env: Env, probe: bool = False) -> list[Check]:
    """Every serial check for the configured port (``probe``: ask the board too)."""
    bus = cfg.bus
    first = check_serial_port(bus, env.root)
    if first.level == FAIL:
        return [first]
    out = [first, check_serial_access(bus, env.root, env.access), check_serial_holders(bus, env.root)]
    if out[1].level == FAIL:
        return out  # it cannot be opened: no baud rate to set
    out.append(check_serial_baud(bus))
    if probe and out[-1].level != FAIL:
        out.append(check_serial_probe(bus, PROBE_TIMEOUT))
    return out
