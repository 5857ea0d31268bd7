"""The CAN checks of ``wmr-rt doctor --config``: the configured interface, its bit rate, its controller's state and
error counters, its transmit queue against the loop's frame rate, and the bus load of the loop's frames.

SocketCAN (``socketcan`` and ``raw``) is read from ``/sys/class/net/IFACE`` (presence, type, flags, operstate,
tx_queue_len) and ``ip -details -statistics -json link show dev IFACE`` (kind, bit timing, state, error counters,
qdisc). A virtual CAN (vcan, vxcan) has no bit timing, controller or bus time: those checks pass with a note. An
slcan channel is a serial device that must exist and be readable and writable; python-can sets its bit rate.
"""

from __future__ import annotations

import json
import math
import os
import socket
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from wmr_rt.config.robot import BusConfig, RobotConfig
from wmr_rt.doctor.common import (
    FAIL,
    PASS,
    WARN,
    AccessCheck,
    Check,
    Env,
    IpError,
    IpRunner,
    needs_config,
    read_text,
    under,
)
from wmr_rt.drive.family import make_drive
from wmr_rt.drive.frame_io import SEND_OK, FrameHandler, FrameIO, TxSlot

#: The drive families on a CAN bus (``[drive] protocol``): these checks are theirs.
CAN_FAMILIES = ("cansimple", "cia402")

ARPHRD_CAN = 280  # /sys/class/net/IFACE/type of a CAN interface
IFF_UP = 0x1
VIRTUAL_KINDS = ("vcan", "vxcan")
#: the loop's bus load above this share of the bit rate leaves little room (heartbeats, retransmissions)
BUS_LOAD_WARN = 0.8
#: transmit queue lengths a fix suggests: the smallest that holds the need (queued frames are stale commands)
QUEUE_STEPS = (10, 20, 50, 100, 200, 500, 1000, 2000, 5000, 10_000, 20_000, 50_000, 100_000)


@dataclass(frozen=True)
class Link:
    """A network interface as /sys and ``ip`` describe it."""

    name: str
    exists: bool
    arphrd: int | None = None
    flags: int | None = None
    operstate: str = ""
    tx_queue_len: int | None = None
    info: dict[str, Any] | None = None  # the interface's object of ``ip -details -statistics -json link show``
    ip_error: str = ""  # why ``ip`` gave nothing ("" when it answered)

    @property
    def kind(self) -> str | None:
        """``can``, ``vcan``, ``vxcan`` ... (``ip``'s linkinfo.info_kind); None when unknown."""
        linkinfo = (self.info or {}).get("linkinfo") or {}
        kind = linkinfo.get("info_kind")
        return kind if isinstance(kind, str) else None

    @property
    def virtual(self) -> bool:
        return self.kind in VIRTUAL_KINDS

    @property
    def data(self) -> dict[str, Any]:
        """linkinfo.info_data: state, berr_counter, bittiming, restart_ms (a real CAN controller's)."""
        linkinfo = (self.info or {}).get("linkinfo") or {}
        data = linkinfo.get("info_data")
        return data if isinstance(data, dict) else {}

    @property
    def up(self) -> bool:
        if self.flags is not None:
            return bool(self.flags & IFF_UP)
        return "UP" in ((self.info or {}).get("flags") or [])

    @property
    def queue_len(self) -> int | None:
        if self.tx_queue_len is not None:
            return self.tx_queue_len
        q = (self.info or {}).get("txqlen")
        return q if isinstance(q, int) else None


def _int(text: str | None, base: int = 10) -> int | None:
    try:
        return None if text is None else int(text, base)
    except ValueError:
        return None


def read_link(name: str, root: Path, ip: IpRunner) -> Link:
    """The interface ``name`` from /sys under ``root`` and from ``ip``."""
    sysdir = under(root, f"/sys/class/net/{name}")
    if not sysdir.is_dir():
        return Link(name, exists=False)
    info: dict[str, Any] | None = None
    error = ""
    try:
        parsed = json.loads(ip(["-details", "-statistics", "-json", "link", "show", "dev", name]))
        if isinstance(parsed, list) and parsed and isinstance(parsed[0], dict):
            info = parsed[0]
        else:
            error = "ip -json printed no interface"
    except IpError as exc:
        error = str(exc)
    except ValueError:
        error = "ip printed no JSON (iproute2 before 4.14 has no -json)"
    return Link(
        name,
        exists=True,
        arphrd=_int(read_text(sysdir / "type")),
        flags=_int(read_text(sysdir / "flags"), 16),
        operstate=(read_text(sysdir / "operstate") or "").lower(),
        tx_queue_len=_int(read_text(sysdir / "tx_queue_len")),
        info=info,
        ip_error=error,
    )


def can_interfaces(root: Path) -> list[str]:
    """The CAN interfaces of the machine (type 280 under /sys/class/net)."""
    net = under(root, "/sys/class/net")
    try:
        names = sorted(p.name for p in net.iterdir())
    except OSError:
        return []
    return [n for n in names if _int(read_text(net / n / "type")) == ARPHRD_CAN]


class _CountingIO(FrameIO):
    """A bus that keeps the data length of each frame sent (to count the loop's frames from the code that sends
    them)."""

    def __init__(self) -> None:
        super().__init__()
        self.sent: list[int] = []

    def tx_slot(self, can_id: int, dlc: int) -> TxSlot:
        return TxSlot(can_id, bytearray(dlc), None)

    def _send(self, slot: TxSlot) -> int:
        self.sent.append(len(slot.data))
        return SEND_OK

    def _send_frame(self, can_id: int, data: bytes, remote: bool, dlc: int | None) -> int:
        self.sent.append(len(data) if dlc is None else dlc)
        return SEND_OK

    def _poll(self, handler: FrameHandler) -> int:
        return 0


def loop_frames(cfg: RobotConfig) -> tuple[list[int], tuple[int, ...]]:
    """The data lengths of the CAN frames the loop sends and expects each control period, from the configured
    family's own code (:func:`~wmr_rt.drive.family.make_drive`): what its ``send`` transmits in a steady tick
    (CAN Simple: a Set_Input_Torque or Set_Input_Vel per wheel; CiA 402: an RPDO per axis and the SYNC), and what
    it expects back (:meth:`~wmr_rt.drive.interface.Drive.feedback_frames`: CAN Simple's encoder estimates, CiA
    402's two TPDOs per axis); an older one counts as missed, ``stale_periods`` of them stop the robot. Heartbeats
    are not counted."""
    io = _CountingIO()
    drive = make_drive(io, cfg)
    drive.send()  # bring-up's first tick may carry a heartbeat: the steady tick is the next
    io.sent.clear()
    drive.send()
    return io.sent, drive.feedback_frames()


def frames_per_tick(cfg: RobotConfig) -> tuple[int, int]:
    """(sent, received) CAN frames per control period (:func:`loop_frames`)."""
    sent, received = loop_frames(cfg)
    return len(sent), len(received)


def can_frame_bits(dlc: int = 8) -> int:
    """Worst-case bits on the wire of a classic CAN data frame with an 11-bit id and ``dlc`` bytes: 44 + 8 dlc
    bits of frame, the most stuff bits the 34 + 8 dlc stuffed bits can carry, and the 3-bit intermission."""
    stuffed = 34 + 8 * dlc
    return 44 + 8 * dlc + (stuffed - 1) // 4 + 3


def _is_vcan(link: Link) -> bool:
    return link.virtual or (link.kind is None and link.name.startswith(("vcan", "vxcan")))


def _up_command(link: Link, bus: BusConfig) -> str:
    if _is_vcan(link):
        return f"sudo ip link set {link.name} up"
    return f"sudo ip link set {link.name} up type can bitrate {bus.bitrate}"


@needs_config("can interface", CAN_FAMILIES)
def check_can_interface(bus: BusConfig, link: Link, source: str, root: Path) -> Check:
    """The SocketCAN interface exists, is a CAN interface, and is up."""
    what = f"{bus.interface}:{bus.channel}"
    if getattr(socket, "AF_CAN", None) is None:
        return Check("can interface", FAIL, f"{what}: this Python has no AF_CAN (built without SocketCAN)")
    others = [n for n in can_interfaces(root) if n != link.name]
    elsewhere = (f'in {source}: [bus] channel = "{others[0]}"',) if others else ()
    listing = f" (CAN interfaces here: {', '.join(others)})" if others else " (no CAN interface here)"
    if not link.exists:
        if link.name.startswith("vcan"):
            fix: tuple[str, ...] = (
                f"sudo modprobe vcan && sudo ip link add dev {link.name} type vcan && sudo ip link set {link.name} up",
            )
        else:
            fix = ("dmesg | grep -i can   # is the adapter detected and its driver loaded?",)
        return Check("can interface", FAIL, f"{link.name}: no such network interface{listing}", fix + elsewhere)
    if link.arphrd is not None and link.arphrd != ARPHRD_CAN:
        return Check(
            "can interface", FAIL, f"{link.name} is not a CAN interface (type {link.arphrd}){listing}", elsewhere
        )
    kind = link.kind or "kind unknown: " + (link.ip_error or "ip said nothing")
    if not link.up:
        return Check("can interface", FAIL, f"{link.name} ({kind}) is down", (_up_command(link, bus),))
    return Check("can interface", PASS, f"{link.name} ({kind}) up, operstate {link.operstate or 'unknown'}")


def _ip_fix(link: Link) -> tuple[str, ...]:
    return ("sudo apt install iproute2",) if "not found" in link.ip_error else ()


@needs_config("can bitrate", CAN_FAMILIES)
def check_can_bitrate(bus: BusConfig, link: Link) -> Check:
    """The controller's bit rate is the config's ``[bus] bitrate`` (vcan has none: a note)."""
    if _is_vcan(link):
        return Check(
            "can bitrate", PASS, f"{link.name}: virtual CAN, no bit timing ([bus] bitrate {bus.bitrate} not checked)"
        )
    if link.info is None:
        return Check("can bitrate", WARN, f"{link.name}: bit timing unreadable ({link.ip_error})", _ip_fix(link))
    timing = link.data.get("bittiming") or {}
    rate = timing.get("bitrate") if isinstance(timing, dict) else None
    set_rate = (f"sudo ip link set {link.name} down && sudo ip link set {link.name} up type can bitrate {bus.bitrate}",)
    if not isinstance(rate, int) or rate <= 0:
        return Check("can bitrate", FAIL, f"{link.name}: no bit rate set ([bus] bitrate {bus.bitrate})", set_rate)
    if rate != bus.bitrate:
        return Check(
            "can bitrate",
            FAIL,
            f"{link.name} runs at {rate} bit/s but [bus] bitrate is {bus.bitrate}:"
            " a node at the other rate sees only errors",
            set_rate,
        )
    sample = timing.get("sample_point")
    return Check("can bitrate", PASS, f"{rate} bit/s" + (f", sample point {sample}" if sample else ""))


#: ``ip``'s CAN states -> (level, words)
CAN_STATES = {
    "ERROR-ACTIVE": (PASS, "error-active"),
    "ERROR-WARNING": (WARN, "error-warning: an error counter above 95"),
    "ERROR-PASSIVE": (WARN, "error-passive: an error counter above 127, e.g. no drive acknowledging the frames"),
    "BUS-OFF": (FAIL, "bus-off: the controller left the bus after 256 transmit errors"),
    "STOPPED": (FAIL, "stopped"),
    "SLEEPING": (WARN, "sleeping"),
}


@needs_config("can state", CAN_FAMILIES)
def check_can_state(link: Link) -> Check:
    """The controller's state (error-active, error-warning, error-passive, bus-off) and its error counters."""
    if _is_vcan(link):
        return Check("can state", PASS, f"{link.name}: virtual CAN, no controller and no error counters")
    watch = f"candump -e {link.name},0~0,#FFFFFFFF   # the error frames: wiring, 120 ohm at each end, drive power"
    if link.info is None:
        if link.operstate == "down":  # up, no carrier: a CAN controller off the bus
            return Check(
                "can state",
                FAIL,
                f"{link.name} is up without carrier (bus-off?); state unreadable ({link.ip_error})",
                (f"sudo ip link set {link.name} type can restart", watch, *_ip_fix(link)),
            )
        return Check("can state", WARN, f"{link.name}: state unreadable ({link.ip_error})", _ip_fix(link))
    data = link.data
    state = data.get("state")
    counters = data.get("berr_counter") or {}
    tx, rx = counters.get("tx"), counters.get("rx")
    counts = f" (tx {tx}, rx {rx})" if tx is not None and rx is not None else " (no error counters reported)"
    xstats = ((link.info or {}).get("linkinfo") or {}).get("info_xstats") or {}
    history = ", ".join(
        f"{xstats[k]} {words}"
        for k, words in (("bus_off", "bus-off"), ("error_passive", "error-passive"), ("restarts", "restarts"))
        if isinstance(xstats.get(k), int) and xstats[k] > 0
    )
    since = f"; since up: {history}" if history else ""
    if not isinstance(state, str):
        return Check("can state", PASS, f"{link.name}: the driver reports no state{counts}{since}")
    level, words = CAN_STATES.get(state, (WARN, state.lower()))
    if state == "BUS-OFF":
        restart = data.get("restart_ms")
        auto = isinstance(restart, int) and restart > 0
        if auto:
            fixes: tuple[str, ...] = (watch,)
        else:
            fixes = (
                f"sudo ip link set {link.name} type can restart",
                watch,
                f"sudo ip link set {link.name} type can restart-ms 100   # restart by itself after a bus-off",
            )
        note = f"; restart-ms {restart}: the kernel restarts it" if auto else "; restart-ms 0: it stays off"
        return Check("can state", FAIL, f"{words}{counts}{note}{since}", fixes)
    return Check("can state", level, f"{words}{counts}{since}", (watch,) if level != PASS else ())


@needs_config("can tx queue", CAN_FAMILIES)
def check_can_tx_queue(cfg: RobotConfig, link: Link) -> Check:
    """The transmit queue against the loop's frame rate: it must hold one period's frames (fail) and should hold
    a transmit stall as long as the drives' watchdog (warn): a full queue fails the send (ENOBUFS) and the loop
    stops with bus_error, where the drives would have ridden out the stall."""
    sent, _ = frames_per_tick(cfg)
    h = cfg.controller.period
    watchdog = cfg.drive.watchdog_timeout
    qdisc = (link.info or {}).get("qdisc")
    if _is_vcan(link) and (qdisc == "noqueue" or qdisc is None):
        return Check("can tx queue", PASS, f"{link.name}: virtual CAN without a queue: every frame is taken at once")
    qlen = link.queue_len
    if qlen is None:
        return Check("can tx queue", WARN, f"{link.name}: tx_queue_len unreadable", ())
    need = math.ceil(sent * watchdog / h - 1e-9)
    suggest = next((q for q in QUEUE_STEPS if q >= need), need)
    fix = (f"sudo ip link set {link.name} txqueuelen {suggest}",)
    held = qlen / sent * h
    rate = f"the loop sends {sent} frames per {h * 1e3:g} ms period"
    if qlen < sent:
        return Check("can tx queue", FAIL, f"txqueuelen {qlen} cannot hold one period's frames ({rate})", fix)
    if qlen < need:
        return Check(
            "can tx queue",
            WARN,
            f"txqueuelen {qlen} holds {held * 1e3:.1f} ms of frames ({rate}); a transmit stall as long as the"
            f" drives' watchdog ({watchdog * 1e3:g} ms) needs {need}",
            fix,
        )
    return Check(
        "can tx queue",
        PASS,
        f"txqueuelen {qlen} holds {held * 1e3:.1f} ms of frames ({rate}; the watchdog's {watchdog * 1e3:g} ms"
        f" needs {need})",
    )


@needs_config("can bus load", CAN_FAMILIES)
def check_bus_load(cfg: RobotConfig) -> Check:
    """The loop's own frames (commands out, encoder estimates in) against the configured bit rate."""
    out, back = loop_frames(cfg)
    h = cfg.controller.period
    rate = cfg.bus.bitrate
    bits = sum(can_frame_bits(n) for n in out) + sum(can_frame_bits(n) for n in back)
    load = bits / h / rate
    what = (
        f"{len(out)} frames out + {len(back)} feedback frames per {h * 1e3:g} ms period, {bits} bits at worst:"
        f" {load:.0%} of {rate} bit/s, before heartbeats"
    )
    if load < BUS_LOAD_WARN:
        return Check("can bus load", PASS, what)
    src = cfg.source
    period = math.ceil(bits / (BUS_LOAD_WARN * rate) * 1e4) / 1e4  # [s] in 0.1 ms steps
    fixes = [f"in {src}: [controller] period = {period:g}"]
    if rate < 1_000_000 and bits / h / 1_000_000 < BUS_LOAD_WARN:
        fixes.insert(0, f"in {src}: [bus] bitrate = 1000000 (and the drives' CAN bit rate with it)")
    level = FAIL if load >= 1.0 else WARN
    tail = ": the loop's frames do not fit in a period" if level == FAIL else ": little room for anything else"
    return Check("can bus load", level, what + tail, tuple(fixes))


@needs_config("can interface", CAN_FAMILIES)
def check_serial_device(bus: BusConfig, root: Path, access: AccessCheck = os.access) -> Check:
    """An slcan channel: the serial device exists and this user may read and write it."""
    channel = bus.channel.split("@", 1)[0]  # python-can's slcan takes DEVICE@BAUD
    if "://" in channel:
        return Check("can interface", PASS, f"slcan:{channel}: a pyserial URL, not a device (not checked)")
    path = under(root, channel) if channel.startswith("/") else Path(channel)
    if not path.exists():
        return Check(
            "can interface",
            FAIL,
            f"slcan:{channel}: no such device",
            ("ls -l /dev/serial/by-id/   # the adapter's device, when it is plugged in",),
        )
    if not access(path, os.R_OK | os.W_OK):
        group = _group_of(path)
        fix = (
            (f"sudo usermod -aG {group} $USER   # then log in again",)
            if group
            else (f"sudo chmod a+rw {channel}   # until the next plug-in",)
        )
        return Check("can interface", FAIL, f"slcan:{channel}: not readable and writable by this user", fix)
    return Check("can interface", PASS, f"slcan:{channel}: readable and writable")


def _group_of(path: Path) -> str | None:
    try:
        import grp

        gid = path.stat().st_gid
        return None if gid == 0 else grp.getgrgid(gid).gr_name
    except (OSError, KeyError):
        return None


@needs_config("can bitrate", CAN_FAMILIES)
def check_slcan_bitrate(bus: BusConfig, source: str) -> Check:
    """python-can's slcan opens only at the bit rates of the adapter's S commands."""
    from can.interfaces.slcan import slcanBus

    table: dict[int, str] = dict(getattr(slcanBus, "_BITRATES", {}))
    if not table:
        return Check("can bitrate", WARN, "python-can's slcan bit-rate table not found: not checked")
    if bus.bitrate in table:
        return Check("can bitrate", PASS, f"{bus.bitrate} bit/s (the adapter's {table[bus.bitrate]}, set at open)")
    rates = ", ".join(str(r) for r in sorted(table))
    return Check(
        "can bitrate",
        FAIL,
        f"[bus] bitrate {bus.bitrate}: python-can's slcan cannot open at it (it knows {rates})",
        (f"in {source}: [bus] bitrate = {min(table, key=lambda r: abs(r - bus.bitrate))}",),
    )


def can_checks(cfg: RobotConfig, env: Env) -> list[Check]:
    """Every CAN check for the configured bus."""
    bus = cfg.bus
    if bus.interface == "virtual":
        return [Check("can interface", PASS, f"virtual:{bus.channel}: python-can's in-process bus, no hardware")]
    if bus.interface == "slcan":
        return [
            check_serial_device(bus, env.root, env.access),
            check_slcan_bitrate(bus, cfg.source),
            check_bus_load(cfg),
        ]
    link = read_link(bus.channel, env.root, env.ip)
    first = check_can_interface(bus, link, cfg.source, env.root)
    if not link.exists or link.arphrd not in (None, ARPHRD_CAN):
        return [first]  # nothing more to read
    out = [first, check_can_bitrate(bus, link)]
    if link.up:
        out.append(check_can_state(link))
    out.append(check_can_tx_queue(cfg, link))
    if not _is_vcan(link):
        out.append(check_bus_load(cfg))
    return out
