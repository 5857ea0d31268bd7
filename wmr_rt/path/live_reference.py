"""A live reference: another process on the robot (a planner, a joystick node) streams the reference of P_a to the
running controller over UDP; the control step reads the latest without allocating.

The packet (UDP, one per datagram, 64 bytes, little-endian; :data:`PACKET`):

====== ======= =====================================================================================
offset type    field
====== ======= =====================================================================================
0      4 bytes magic ``b"WMRR"``
4      u8      version (1)
5      u8      kind: 1 pose (the reference of P_a with its derivatives), 2 velocity (v, ω of the robot)
6      u16     reserved (0)
8      u32     sequence number, increasing (a packet not newer than the last accepted one is refused)
12     u32     reserved (0)
16     6 f64   pose: x_d, y_d [m], ẋ_d, ẏ_d [m/s], ẍ_d, ÿ_d [m/s²] (h_d, ḣ_d, ḧ_d of the kinematic law (17));
               velocity: v [m/s], ω [rad/s], then four zeros
====== ======= =====================================================================================

Pose packets are extrapolated between arrivals (h_d + ḣ_d τ + ½ ḧ_d τ², τ the loop time since the packet
arrived). Velocity packets drive a reference unicycle whose point P_a (at the robot's ``a`` ahead of the axle)
starts where the robot's P_a is at activation; v and ω move toward the command at most at the configured
accelerations, so ḣ_d is continuous and ḧ_d bounded (the law's v̇_d needs ḧ_d).

A packet that is malformed (size, magic, version, kind), not finite or not newer than the last is dropped by the
receiver and counted: the reference goes on from the last valid packet, and a stream of nothing else goes stale.
A packet beyond the limits (speed, acceleration, a pose more than ``max_jump`` from where the reference is now) is
refused by the step and counted; the first packet too (the reference then rests at the robot's P_a, so a pose far
from the robot is refused). A pose that starts or resumes the stream (waiting, at rest) must also lie within
``max_jump`` of the robot's own P_a (its odometry, :meth:`LiveReference.watch`). A refused packet, in any state, or
no valid packet for ``timeout`` seconds of loop time, brings the reference smoothly to rest from wherever it is: a
controlled stop at ``max_accel`` (the controller keeps tracking it; the torques are not cut). The session reports a
run with a refused packet as a stop (status ``reference_refused``, an event at the first refusal). Valid packets
after that resume the stream (velocity: from rest, within the accelerations; pose: only within ``max_jump``).

Signed packets (77 bytes: the 64 above with flags bit 0 set, then a link id, a 48-bit timestamp in 10 us units since
2015-01-01 and the first 6 bytes of HMAC-SHA256 under a 32-byte shared key, after MAVLink 2 message signing;
:func:`pack_signed`) are checked by the receiver for their MAC, their link id and source address (the allowlists),
their timestamp (within a minute of the wall clock, newer than the link's last) and their sender (one owner per
stream; another takes over only once the owner's stream has gone quiet for ``timeout``). Unsigned packets are taken
only when allowed (loopback only). Every drop is counted by its cause (:data:`DROP_COUNTERS`) and changes nothing
else; docs/live.md has the format, the key file and the threat model.

Threads: a receiver thread takes the datagrams (``recv_into`` a preallocated buffer), checks what a packet alone
can show, and publishes it in a seqlock (an ``array('d')``: the sequence counter odd while it writes); the step
copies the latest under the seqlock into its own preallocated state. Tests and the lockstep harness call
:meth:`LiveReference.offer` with a packet's bytes, which is what the receiver does with each datagram.
"""

from __future__ import annotations

import hmac
import ipaddress
import math
import os
import socket
import stat
import struct
import threading
import time
from array import array
from collections.abc import Callable, Sequence
from enum import IntEnum
from typing import Any

from wmr_rt.errors import WmrRtError
from wmr_rt.path.trajectory import Trajectory

PACKET = struct.Struct("<4sBBHII6d")
#: A signed packet: the 64 bytes of :data:`PACKET` (flags, byte 6, with :data:`FLAG_SIGNED`), then the link id (u8),
#: the timestamp (u48 as u16 + u32: 10 us units since 2015-01-01T00:00:00Z) and the MAC's first 6 bytes.
SIGNED_PACKET = struct.Struct("<4sBBBBII6dBHI6s")
SIGNED_BODY = SIGNED_PACKET.size - 6  # what the MAC covers: every byte before it (71)
MAGIC = b"WMRR"
VERSION = 1
POSE = 1
VELOCITY = 2
FLAG_SIGNED = 0x01
KEY_BYTES = 32
MAC_BYTES = 6  # the HMAC-SHA256's first 6 bytes, as MAVLink 2 truncates its signature
EPOCH_2015 = 1420070400.0  # 2015-01-01T00:00:00Z, MAVLink 2's signing epoch [Unix s]
TICKS_PER_S = 100_000.0  # timestamp units: 10 us
MAX_SKEW = 60.0  # [s]: a timestamp further than this from the controller's wall clock is dropped
SEQ_WINDOW = 1 << 16  # a live stream's sequence may jump ahead by at most this much
_LINKS = 256  # link ids 0..255; index 256: the unsigned stream


class Drop(IntEnum):
    """Why the receiver dropped a packet: the index of the ``drops`` counters and of ``first_drop``, whose names in
    the report are :data:`DROP_COUNTERS`."""

    MALFORMED = 0  # size, magic, version, kind, flags, not finite, not newer (reference_bad_packets)
    UNSIGNED = 1  # an unsigned packet where signatures are required
    BAD_MAC = 2  # a wrong key, or a packet altered on the way
    FOREIGN = 3  # a link id or a source address not in the allowlist
    REPLAY = 4  # a timestamp not newer than the last accepted from that link
    STALE = 5  # a timestamp more than MAX_SKEW older than the wall clock
    FUTURE = 6  # a timestamp more than MAX_SKEW ahead of the wall clock
    SEQ_JUMP = 7  # a live stream's sequence jumping ahead by more than SEQ_WINDOW
    NOT_OWNER = 8  # another sender while the owner's stream is live


DROP_COUNTERS = (
    "reference_malformed_packets",
    "reference_unsigned_packets",
    "reference_bad_signatures",
    "reference_foreign_senders",
    "reference_replayed_packets",
    "reference_stale_timestamps",
    "reference_future_timestamps",
    "reference_sequence_jumps",
    "reference_not_owner_packets",
)
DROP_NAMES = (
    "malformed or not newer",
    "unsigned (a key is required)",
    "with a bad signature (a wrong key, or altered)",
    "from a link id or address not allowed",
    "replayed (a timestamp not newer than the link's last)",
    "with a timestamp more than 60 s old",
    "with a timestamp more than 60 s ahead",
    "with a sequence number jumping ahead",
    "from another sender while the owner's stream was live",
)


class KeyFileError(WmrRtError, ValueError):
    """A key file that cannot be used (missing, readable by others, not the user's, not a key); one line naming
    the file, never quoting its content."""


def timestamp_now(wall: float | None = None) -> int:
    """The signing timestamp of the wall clock now (or of ``wall`` [Unix s]): 10 us units since 2015-01-01."""
    return int(((time.time() if wall is None else wall) - EPOCH_2015) * TICKS_PER_S)


def load_key(path: str | os.PathLike[str]) -> bytes:
    """The 32-byte key from ``path``: a regular file owned by the running user, neither readable nor writable by
    group or others (mode 0600 or 0400), holding 64 hexadecimal digits. Raises :class:`KeyFileError`."""
    name = str(path)
    try:
        fd = os.open(name, os.O_RDONLY | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_NONBLOCK", 0))
    except OSError as exc:
        raise KeyFileError(f"live reference key file {name}: {exc.strerror or exc}") from None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise KeyFileError(f"live reference key file {name}: not a regular file")
        if st.st_uid != os.geteuid():
            raise KeyFileError(
                f"live reference key file {name}: owned by uid {st.st_uid}, not by the running user (uid"
                f" {os.geteuid()})"
            )
        mode = stat.S_IMODE(st.st_mode)
        if mode & 0o077:
            raise KeyFileError(
                f"live reference key file {name}: mode {mode:04o} lets group or others read or write it; it must be"
                f" readable by its owner only (chmod 600 {name})"
            )
        data = os.read(fd, 256)
    finally:
        os.close(fd)
    text = data.strip()
    try:
        key = bytes.fromhex(text.decode("ascii"))
    except (UnicodeDecodeError, ValueError):
        key = b""
    if len(key) != KEY_BYTES or len(text) != 2 * KEY_BYTES:
        raise KeyFileError(f"live reference key file {name}: must hold {2 * KEY_BYTES} hexadecimal digits (32 bytes)")
    return key


def new_key_file(path: str | os.PathLike[str]) -> None:
    """Create ``path`` with a fresh random key, mode 0600 (never over an existing file)."""
    fd = os.open(str(path), os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_NOFOLLOW", 0), 0o600)
    try:
        os.fchmod(fd, 0o600)  # whatever the umask
        os.write(fd, os.urandom(KEY_BYTES).hex().encode() + b"\n")
    finally:
        os.close(fd)


def is_loopback(host: str) -> bool:
    """Whether ``host`` is a loopback address ("localhost", 127.0.0.0/8, ::1)."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


# The published slot: [counter, kind, seq, f0 .. f5]; counter odd while the receiver writes.
_N_SLOT = 9

# What the reference is doing (``state``).
WAITING = 0  # no valid packet yet: at rest where it started
FOLLOWING = 1
STOPPING = 2  # a controlled stop (stale or refused stream)
AT_REST = 3  # stopped after a stale or refused stream; valid packets resume

STATE_NAMES = {WAITING: "waiting", FOLLOWING: "following", STOPPING: "stopping", AT_REST: "at rest"}


class Refusal(IntEnum):
    """Why the step refused a packet (``first_refused_why``; 0 while none was)."""

    SPEED = 1  # velocity: |v| or |omega| beyond max_speed or max_angular_speed; pose: |hdot| beyond max_speed
    ACCEL = 2  # pose: |hddot| beyond max_accel
    JUMP = 3  # pose: more than max_jump from the reference now
    ROBOT = 4  # pose, starting or resuming the stream: more than max_jump from the robot's P_a


REFUSED_NAMES: dict[int, str] = {
    Refusal.SPEED: "a speed beyond the limit",
    Refusal.ACCEL: "an acceleration beyond max_accel",
    Refusal.JUMP: "a pose beyond max_jump from the reference",
    Refusal.ROBOT: "a pose beyond max_jump from the robot's P_a",
}


def pack(kind: int, seq: int, values: tuple[float, ...] | list[float]) -> bytes:
    """One unsigned packet (for senders and tests): ``values`` the six floats of its kind (velocity: v, ω and
    zeros)."""
    vals = list(values) + [0.0] * (6 - len(values))
    return PACKET.pack(MAGIC, VERSION, kind, 0, seq, 0, *vals)


def mac(key: bytes, body: Any) -> bytes:
    """The signature of a signed packet's first :data:`SIGNED_BODY` bytes: HMAC-SHA256 under ``key``, its first
    :data:`MAC_BYTES` bytes."""
    return hmac.digest(key, body, "sha256")[:MAC_BYTES]


def pack_signed(
    key: bytes, link: int, timestamp: int, kind: int, seq: int, values: tuple[float, ...] | list[float]
) -> bytes:
    """One signed packet: ``link`` the sender's link id (0..255), ``timestamp`` in 10 us units since 2015-01-01
    (:func:`timestamp_now`), ``seq`` its sequence number; ``values`` as for :func:`pack`."""
    vals = list(values) + [0.0] * (6 - len(values))
    ts = timestamp & 0xFFFFFFFFFFFF
    body = SIGNED_PACKET.pack(MAGIC, VERSION, kind, FLAG_SIGNED, 0, seq, 0, *vals, link, ts & 0xFFFF, ts >> 16, b"")
    return body[:SIGNED_BODY] + mac(key, body[:SIGNED_BODY])


class LiveReference(Trajectory):
    """The reference of P_a from a stream of packets (see the module's docstring). ``mode``: the packets' kind this
    controller accepts ("pose" or "velocity"); limits in SI units; ``timeout`` [s] of loop time."""

    def __init__(
        self,
        mode: str = "velocity",
        timeout: float = 0.2,
        max_speed: float = 1.0,
        max_accel: float = 1.0,
        max_angular_speed: float = 2.0,
        max_angular_accel: float = 4.0,
        max_jump: float = 0.05,
        key: bytes | None = None,
        allow_unsigned: bool | None = None,
        links: Sequence[int] = (),
        sources: Sequence[str] = (),
        host: str = "127.0.0.1",
        port: int = 0,
        key_file: str = "",
    ) -> None:
        """``host``, ``port``: where :meth:`open` listens (port 0: any free one); ``key_file``: where ``key`` came
        from (for the lines that name it)."""
        if mode not in ("pose", "velocity"):
            raise ValueError(f"mode must be 'pose' or 'velocity', got {mode!r}")
        if key is not None and len(key) != KEY_BYTES:
            raise ValueError(f"the key must be {KEY_BYTES} bytes, got {len(key)}")
        # The receiver's policy: signed packets under ``key``; unsigned ones only when allowed (the default: only
        # without a key); the allowlists (empty: any link id, any source address).
        self.key = key
        self.mode = mode
        self.host = host
        self.port = port
        self.key_file = key_file
        self.links = tuple(links)
        self.allow_unsigned = key is None if allow_unsigned is None else allow_unsigned
        self._links_ok = array("b", [1 if not links or i in links else 0 for i in range(_LINKS)])
        self.sources = frozenset(sources)
        self.wall: Callable[[], float] = time.time  # the timestamps' clock [Unix s]
        self.clock: Callable[[], float] = time.monotonic  # the receiver's clock for the owner's stream [s]
        # Per link (0..255, then 256 for the unsigned stream): the last accepted timestamp, sequence number and
        # receive time (receiver clock); -1: none yet.
        self._link_ts = array("d", [-1.0] * (_LINKS + 1))
        self._link_seq = array("d", [-1.0] * (_LINKS + 1))
        self._link_rx = array("d", [-math.inf] * (_LINKS + 1))
        self.owner = -1  # the link whose stream is followed (-1: none yet; 256: the unsigned stream)
        self._owner_source: Any = None  # the unsigned stream's owner: its source address
        self.drops = array("d", bytes(8 * len(Drop)))  # dropped by the receiver, by Drop
        # The first drop of each cause, for the report: (wall time [Unix s], source address, link id or -1).
        self.first_drop: list[tuple[float, Any, int] | None] = [None] * len(Drop)
        self.kind = POSE if mode == "pose" else VELOCITY
        self.timeout = timeout
        self.max_speed = max_speed
        self.max_accel = max_accel
        self.max_angular_speed = max_angular_speed
        self.max_angular_accel = max_angular_accel
        self.max_jump = max_jump
        self.a = 0.0  # distance of P_a ahead of the axle [m] (start())
        # The receiver's side.
        self._slot = array("d", bytes(8 * _N_SLOT))
        self._rx = bytearray(SIGNED_PACKET.size + 1)  # one more: a longer datagram shows as too long
        self._wlock = threading.Lock()  # offer() from the receiver thread and from a harness alike
        self.last_seq = -1.0  # the newest sequence number published
        self.bad_packets = 0.0  # refused by the receiver (size, magic, version, kind, not finite, not newer)
        self.packets = 0.0  # published
        # The step's side: its copy of the slot, and the reference's state.
        self._copy = [0.0] * _N_SLOT
        self._seen = 0.0  # the last slot counter the step took
        self.refused = 0.0  # refused by the step (beyond a limit)
        self.stale_stops = 0.0  # controlled stops for a stale stream
        self.refused_stops = 0.0  # controlled stops for a refused packet
        # The first refusal, for the session's report (set once, in the step: floats and a small int only).
        self.first_refused_t = math.nan  # loop time [s]
        self.first_refused_why = 0  # a Refusal (0: none)
        self.first_refused_value = 0.0  # what was beyond the limit: a speed, an acceleration or a distance
        self._robot: Any = None  # the robot's odometry (x, y of its P_a), when watched
        self.state = WAITING
        self._t = 0.0  # loop time of the last eval
        self._t_rx = 0.0  # loop time the current packet was taken
        self._p = [0.0] * 6  # pose packet: h, ḣ, ḧ as received
        self._h = [0.0] * 6  # the reference now: x, y, ẋ, ẏ, ẍ, ÿ
        self.phi = 0.0  # velocity mode: heading of the reference unicycle [rad]
        self.v = 0.0  # its v [m/s] and ω [rad/s] now
        self.omega = 0.0
        self.v_cmd = 0.0  # the command being followed
        self.omega_cmd = 0.0
        self._sock: socket.socket | None = None
        self._thread: threading.Thread | None = None
        self._closing = False

    # --- set-up (not the step) -------------------------------------------------------------------------------

    def open(self) -> str:
        """The session's hook before the bus opens: listen on ``host:port`` (a port that cannot be bound refuses the
        start: OSError naming it). Returns the line saying where and for what."""
        try:
            port = self.listen(self.host, self.port)
        except OSError as exc:
            raise OSError(f"cannot listen for the live reference on udp {self.host}:{self.port}: {exc}") from None
        how = "signed" if self.key is not None else "unsigned"
        if self.key is not None and self.allow_unsigned:
            how = "signed or unsigned"
        if self.key is not None:
            how += f" (key {self.key_file}, links {list(self.links) if self.links else 'any'})"
        return f"live reference: listening on udp {self.host}:{port} for {how} {self.mode} packets (docs/live.md)"

    def start(self, x_a: float, y_a: float, phi: float, a: float, odometry: Any = None) -> None:
        """At activation: the reference starts at rest at the robot's P_a (x_a, y_a) [m], heading ``phi`` [rad];
        with ``odometry``, a stream starts or resumes where the robot is (:meth:`watch`)."""
        self.a = a
        h = self._h
        h[0], h[1] = x_a, y_a
        h[2] = h[3] = h[4] = h[5] = 0.0
        self.phi = phi
        self.v = self.omega = self.v_cmd = self.omega_cmd = 0.0
        self.state = WAITING
        self._t = 0.0
        if odometry is not None:
            self.watch(odometry)

    def watch(self, odometry: Any) -> None:
        """The robot's odometry (its ``x``, ``y`` are P_a, updated by the step before the reference is read): a
        pose that starts or resumes the stream is checked against where the robot is, not only the reference."""
        self._robot = odometry

    def describe_refusal(self) -> str:
        """The first refused packet in words ("" if none; not for the step)."""
        why = self.first_refused_why
        if not why:
            return ""
        units: dict[int, str] = {Refusal.SPEED: "m/s or rad/s", Refusal.ACCEL: "m/s^2"}
        unit = units.get(why, "m")
        limits: dict[int, str] = {
            Refusal.ACCEL: f"max_accel {self.max_accel:g}",
            Refusal.JUMP: f"max_jump {self.max_jump:g}",
            Refusal.ROBOT: f"max_jump {self.max_jump:g}",
        }
        limit = limits.get(why, f"max_speed {self.max_speed:g}, max_angular_speed {self.max_angular_speed:g}")
        return f"{REFUSED_NAMES[why]} ({self.first_refused_value:.3f} {unit}; {limit})"

    def listen(self, host: str = "127.0.0.1", port: int = 0) -> int:
        """Bind the UDP socket and start the receiver thread; returns the port bound. Unsigned packets are never
        taken on an address other than loopback (ValueError)."""
        if self.allow_unsigned and not is_loopback(host):
            raise ValueError(f"unsigned live reference packets are accepted on a loopback address only, not {host}")
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.bind((host, port))
        sock.settimeout(0.1)  # the receiver looks at ``_closing`` this often
        self._sock = sock
        self._thread = threading.Thread(target=self._receive, name="wmr-rt-live-reference", daemon=True)
        self._thread.start()
        return int(sock.getsockname()[1])

    def close(self) -> None:
        """Stop the receiver thread and close the socket."""
        self._closing = True
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        if self._sock is not None:
            self._sock.close()

    def own_threads(self) -> list[tuple[str, int]]:
        """(name, native id) of the receiver thread, for the real-time set-up."""
        t = self._thread
        return [] if t is None or t.native_id is None else [(t.name, t.native_id)]

    def _receive(self) -> None:
        sock = self._sock
        assert sock is not None
        buf = self._rx
        view = memoryview(buf)
        while not self._closing:
            try:
                n, source = sock.recvfrom_into(view)
            except OSError:  # the receive timeout (TimeoutError), or the socket closed under it: look at _closing
                continue
            self.offer(view[:n], source)

    # --- the receiver's check and publication ------------------------------------------------------------------

    def offer(self, data: Any, source: Any = None) -> bool:
        """One datagram's bytes (``source``: the sender's address, as ``recvfrom`` gives it): checked (what a packet
        alone can show: its form, its signature, its sender, its freshness) and published for the step; returns
        whether it was published. A dropped packet is counted by its cause and changes nothing else."""
        n = len(data)
        if n == PACKET.size:
            magic, version, kind, flags, seq, _, f0, f1, f2, f3, f4, f5 = PACKET.unpack_from(data)
            signed = False
            link = _LINKS
            ts = 0
        elif n == SIGNED_PACKET.size:
            magic, version, kind, flags, _, seq, _, f0, f1, f2, f3, f4, f5, link, ts_lo, ts_hi, sig = (
                SIGNED_PACKET.unpack_from(data)
            )
            signed = True
            ts = ts_lo | (ts_hi << 16)
        else:
            return self._drop(Drop.MALFORMED, source, -1)
        if magic != MAGIC or version != VERSION or kind != self.kind or (flags & FLAG_SIGNED) != signed:
            return self._drop(Drop.MALFORMED, source, -1)
        if self.sources and (source is None or source[0] not in self.sources):
            return self._drop(Drop.FOREIGN, source, link if signed else -1)
        if not signed:
            if not self.allow_unsigned:
                return self._drop(Drop.UNSIGNED, source, -1)
        else:
            key = self.key
            if key is None or not hmac.compare_digest(hmac.digest(key, data[:SIGNED_BODY], "sha256")[:MAC_BYTES], sig):
                return self._drop(Drop.BAD_MAC, source, link)
            if not self._links_ok[link]:
                return self._drop(Drop.FOREIGN, source, link)
            now = timestamp_now(self.wall())
            if ts < now - _SKEW_TICKS:
                return self._drop(Drop.STALE, source, link)
            if ts > now + _SKEW_TICKS:
                return self._drop(Drop.FUTURE, source, link)
            if ts <= self._link_ts[link]:
                return self._drop(Drop.REPLAY, source, link)
        if not (
            math.isfinite(f0)
            and math.isfinite(f1)
            and math.isfinite(f2)
            and math.isfinite(f3)
            and math.isfinite(f4)
            and math.isfinite(f5)
        ):
            return self._drop(Drop.MALFORMED, source, link if signed else -1)
        # The sender: the owner, or one that takes the stream over (none yet, or the owner's stream not live).
        rx = self.clock()
        owner = self.owner
        new_sender = owner != link or (not signed and source != self._owner_source)
        if new_sender and owner >= 0 and rx - self._link_rx[owner] <= self.timeout:
            return self._drop(Drop.NOT_OWNER, source, link if signed else -1)
        if not new_sender:
            # The owner's own stream. Signed: ordered by its timestamps, so after a pause (not live) a restarted
            # sender may begin its sequence anew; live, its sequence must not jump. Unsigned: its sequence is its
            # only order, always checked.
            last = self._link_seq[link]
            if seq > last + SEQ_WINDOW and (not signed or rx - self._link_rx[link] <= self.timeout):
                return self._drop(Drop.SEQ_JUMP, source, link if signed else -1)
            if not signed and seq <= last:
                return self._drop(Drop.MALFORMED, source, -1)
        with self._wlock:
            slot = self._slot
            slot[0] += 1.0  # odd: being written
            slot[1] = kind
            slot[2] = seq
            slot[3], slot[4], slot[5], slot[6], slot[7], slot[8] = f0, f1, f2, f3, f4, f5
            slot[0] += 1.0  # even: complete
            self.last_seq = float(seq)
            self.packets += 1.0
        if new_sender:
            self.owner = link
            self._owner_source = source
        self._link_seq[link] = seq
        self._link_ts[link] = ts
        self._link_rx[link] = rx
        return True

    def _drop(self, why: int, source: Any, link: int) -> bool:
        """Count a dropped packet by its cause (the first of each kept for the report); returns False."""
        self.drops[why] += 1.0
        if why == Drop.MALFORMED:
            self.bad_packets += 1.0
        if self.first_drop[why] is None:
            self.first_drop[why] = (self.wall(), source, link)
        return False

    def describe_drops(self) -> list[str]:
        """One line per cause of the receiver's drops beyond malformed packets (not for the step)."""
        out = []
        for why in range(1, len(Drop)):
            first = self.first_drop[why]
            if first is None:
                continue
            wall, source, link = first
            who = "an unknown sender" if source is None else f"{source[0]}:{source[1]}"
            if link >= 0:
                who += f" (link {link})"
            when = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(wall))
            out.append(
                f"live reference: dropped {self.drops[why]:.0f} packet(s) {DROP_NAMES[why]}; the first from {who}"
                f" at {when}"
            )
        return out

    # --- the step (allocation-free) -----------------------------------------------------------------------------

    def _take(self) -> bool:
        """Copy a newly published slot; True if there was one (a torn read is retried at the next step)."""
        slot = self._slot
        c0 = slot[0]
        if c0 == self._seen:
            return False
        copy = self._copy
        i = 1
        while i < _N_SLOT:
            copy[i] = slot[i]
            i += 1
        if slot[0] != c0 or c0 % 2.0 != 0.0:
            return False
        self._seen = c0
        return True

    def eval_into(self, t: float, out: list[float]) -> None:
        """h_d, ḣ_d, ḧ_d at loop time ``t`` [s] into ``out[0:6]`` (see the module's docstring)."""
        dt = t - self._t
        if dt < 0.0:  # noqa: PLR1730 - max() builds an argument tuple: an allocation per step
            dt = 0.0
        self._t = t
        if self._take():
            if self._accept(t):
                self.state = FOLLOWING
                self._t_rx = t
            else:
                self.refused += 1.0
                if self.first_refused_t != self.first_refused_t:  # NaN: the first refusal
                    self.first_refused_t = t
                # Waiting too: a first packet beyond the limits is a stop (the reference rests where it is).
                if self.state == FOLLOWING or self.state == WAITING:  # noqa: PLR1714 - a tuple would be built
                    self.state = STOPPING
                    self.refused_stops += 1.0
        if self.state == FOLLOWING and t - self._t_rx > self.timeout:
            self.state = STOPPING
            self.stale_stops += 1.0
        if self.kind == VELOCITY:
            self._unicycle(dt)
        elif self.state == FOLLOWING:
            self._extrapolate(t - self._t_rx)
        else:
            self._brake(dt)
        h = self._h
        out[0] = h[0]
        out[1] = h[1]
        out[2] = h[2]
        out[3] = h[3]
        out[4] = h[4]
        out[5] = h[5]

    def _accept(self, t: float) -> bool:
        """The new packet within the limits (speed, acceleration; a pose within ``max_jump`` of the reference)."""
        c = self._copy
        if self.kind == VELOCITY:
            if abs(c[3]) > self.max_speed:
                return self._refuse(Refusal.SPEED, abs(c[3]))
            if abs(c[4]) > self.max_angular_speed:
                return self._refuse(Refusal.SPEED, abs(c[4]))
            self.v_cmd = c[3]
            self.omega_cmd = c[4]
            return True
        d = math.hypot(c[5], c[6])
        if d > self.max_speed:
            return self._refuse(Refusal.SPEED, d)
        d = math.hypot(c[7], c[8])
        if d > self.max_accel:
            return self._refuse(Refusal.ACCEL, d)
        h = self._h
        # Every packet, the first included: the reference rests at the robot's P_a until the stream starts.
        d = math.hypot(c[3] - h[0], c[4] - h[1])
        if d > self.max_jump:
            return self._refuse(Refusal.JUMP, d)
        robot = self._robot
        if robot is not None and self.state != FOLLOWING and self.state != STOPPING:  # noqa: PLR1714 - no tuple
            d = math.hypot(c[3] - robot.x, c[4] - robot.y)
            if d > self.max_jump:  # starting or resuming: where the robot is, not only the reference
                return self._refuse(Refusal.ROBOT, d)
        p = self._p
        i = 0
        while i < 6:
            p[i] = c[3 + i]
            i += 1
        return True

    def _refuse(self, why: int, value: float) -> bool:
        """Note the first refusal's cause (the step's caller counts it); returns False."""
        if not self.first_refused_why:
            self.first_refused_why = why
            self.first_refused_value = value
        return False

    def _extrapolate(self, tau: float) -> None:
        """Pose mode, following: the packet's h_d carried forward by its ḣ_d and ḧ_d."""
        p = self._p
        h = self._h
        h[0] = p[0] + p[2] * tau + 0.5 * p[4] * tau * tau
        h[1] = p[1] + p[3] * tau + 0.5 * p[5] * tau * tau
        h[2] = p[2] + p[4] * tau
        h[3] = p[3] + p[5] * tau
        h[4] = p[4]
        h[5] = p[5]

    def _brake(self, dt: float) -> None:
        """Pose mode, a controlled stop: the reference's speed falls at ``max_accel`` along its direction."""
        h = self._h
        speed = math.hypot(h[2], h[3])
        if speed <= 0.0:
            h[2] = h[3] = h[4] = h[5] = 0.0
            if self.state == STOPPING:
                self.state = AT_REST
            return
        ux = h[2] / speed
        uy = h[3] / speed
        new = speed - self.max_accel * dt
        if new <= 0.0:  # noqa: PLR1730 - as above
            new = 0.0
        mean = 0.5 * (speed + new)
        h[0] += ux * mean * dt
        h[1] += uy * mean * dt
        h[2] = ux * new
        h[3] = uy * new
        decel = -self.max_accel if new > 0.0 else 0.0
        h[4] = ux * decel
        h[5] = uy * decel

    def _unicycle(self, dt: float) -> None:
        """Velocity mode: v, ω toward the command (or to 0 when stopping) within the accelerations, then P_a of the
        reference unicycle: ḣ = [v cos φ - a ω sin φ, v sin φ + a ω cos φ], ḧ its derivative."""
        following = self.state == FOLLOWING
        v_target = self.v_cmd if following else 0.0
        w_target = self.omega_cmd if following else 0.0
        dv = _toward(self.v, v_target, self.max_accel * dt)
        dw = _toward(self.omega, w_target, self.max_angular_accel * dt)
        v_dot = dv / dt if dt > 0.0 else 0.0
        w_dot = dw / dt if dt > 0.0 else 0.0
        v = self.v + dv
        w = self.omega + dw
        a = self.a
        h = self._h
        # Integrate with the mean of the old and new velocities of P_a (second order in dt).
        c0 = math.cos(self.phi)
        s0 = math.sin(self.phi)
        xd0 = self.v * c0 - a * self.omega * s0
        yd0 = self.v * s0 + a * self.omega * c0
        self.phi += 0.5 * (self.omega + w) * dt
        c = math.cos(self.phi)
        s = math.sin(self.phi)
        xd = v * c - a * w * s
        yd = v * s + a * w * c
        h[0] += 0.5 * (xd0 + xd) * dt
        h[1] += 0.5 * (yd0 + yd) * dt
        h[2] = xd
        h[3] = yd
        h[4] = v_dot * c - v * w * s - a * w_dot * s - a * w * w * c
        h[5] = v_dot * s + v * w * c + a * w_dot * c - a * w * w * s
        self.v = v
        self.omega = w
        if self.state == STOPPING and v == 0.0 and w == 0.0:
            self.state = AT_REST

    def warnings(self) -> list[str]:
        """After the run: each cause of the receiver's drops, with its first sender (:meth:`describe_drops`)."""
        return self.describe_drops()

    def refusal(self) -> tuple[float, str] | None:
        """After the run: a packet beyond the limits is a stop of the reference, never a "completed" run: the
        first refusal's loop time [s] and the line saying how many, the first when, and why."""
        if self.refused <= 0.0:
            return None
        return self.first_refused_t, (
            f"live reference: refused {self.refused:.0f} packet(s) beyond the limits, the first at t ="
            f" {self.first_refused_t:.3f} s: {self.describe_refusal()}; the reference was brought to rest"
        )

    def counters(self) -> dict[str, float]:
        """The stream's counters, for the run's report and log."""
        return {
            "reference_packets": self.packets,
            "reference_bad_packets": self.bad_packets + self.refused,
            "reference_stale_stops": self.stale_stops,
            "reference_refused_stops": self.refused_stops,
            **{name: self.drops[i] for i, name in enumerate(DROP_COUNTERS) if i != Drop.MALFORMED},
        }


_SKEW_TICKS = MAX_SKEW * TICKS_PER_S


def _toward(x: float, target: float, step: float) -> float:
    """The change that moves ``x`` toward ``target`` by at most ``step``."""
    d = target - x
    if d > step:
        return step
    if d < -step:
        return -step
    return d
