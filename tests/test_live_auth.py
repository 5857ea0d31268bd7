"""The live reference's authentication (issue 25, item 4; docs/live.md "Who may steer"): signed packets after
MAVLink 2 message signing, the key file, per-link replay and sequence state, one owner per stream, the allowlists.
Each attack is a test: it steers nothing, it is counted by its cause, and the owner keeps control."""

from __future__ import annotations

import hashlib
import os
import socket
import struct
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import pytest

from wmr_rt.config.controller import LiveTrajectoryConfig, trajectory_from_table
from wmr_rt.config.loader import ConfigError, check_values
from wmr_rt.path.live_reference import (
    FOLLOWING,
    SIGNED_PACKET,
    VELOCITY,
    Drop,
    KeyFileError,
    LiveReference,
    load_key,
    new_key_file,
    pack,
    pack_signed,
    timestamp_now,
)

ROOT = Path(__file__).resolve().parent.parent
KEY = bytes(range(32))
OTHER_KEY = bytes(range(1, 33))
A = 0.1


class Clock:
    """The receiver's clock for the owner's stream, moved by hand (no test waits on the wall clock)."""

    def __init__(self) -> None:
        self.t = 1000.0

    def __call__(self) -> float:
        return self.t


def _ref(**kw: Any) -> tuple[LiveReference, Clock]:
    ref = LiveReference("velocity", timeout=0.2, key=KEY, **kw)
    ref.start(0.0, 0.0, 0.0, A)
    clock = Clock()
    ref.clock = clock
    return ref, clock


class Sender:
    """A signing sender: its link id, its key, its sequence and a timestamp that always moves on."""

    def __init__(self, link: int, key: bytes = KEY) -> None:
        self.link, self.key, self.seq = link, key, 0
        self.ts = timestamp_now()

    def __call__(self, v: float, omega: float = 0.0, seq: int | None = None, ts: int | None = None) -> bytes:
        """A packet: the next sequence number and timestamp unless given (a given timestamp is not kept)."""
        self.seq = self.seq + 1 if seq is None else seq
        if ts is None:
            self.ts += 1
        return pack_signed(self.key, self.link, self.ts if ts is None else ts, VELOCITY, self.seq, (v, omega))


def _step(ref: LiveReference, t: float = 0.0) -> None:
    ref.eval_into(t, [0.0] * 6)


# --- the format -------------------------------------------------------------------------------------------------


def _hmac_sha256_by_hand(key: bytes, msg: bytes) -> bytes:
    """RFC 2104 from hashlib.sha256 alone (not the hmac module the controller uses)."""
    k = key.ljust(64, b"\x00")
    inner = hashlib.sha256(bytes(b ^ 0x36 for b in k) + msg).digest()
    return hashlib.sha256(bytes(b ^ 0x5C for b in k) + inner).digest()


def test_the_signed_packet_is_the_documented_layout_a_literal_test_vector() -> None:
    """Key 00 01 .. 1f, link 7, timestamp 0x0123456789ab, velocity, sequence 42, v = 0.5, omega = -0.25: the 77
    bytes built field by field from docs/live.md's table, the MAC by hand (RFC 2104 over hashlib.sha256), and the
    same bytes as a literal."""
    body = b"WMRR" + bytes([1, VELOCITY, 0x01, 0]) + (42).to_bytes(4, "little") + bytes(4)
    body += struct.pack("<6d", 0.5, -0.25, 0.0, 0.0, 0.0, 0.0)
    body += bytes([7]) + (0x0123456789AB).to_bytes(6, "little")
    assert len(body) == 71
    expected = body + _hmac_sha256_by_hand(KEY, body)[:6]
    literal = bytes.fromhex(
        "574d5252010201002a00000000000000000000000000e03f000000000000d0bf"
        "0000000000000000000000000000000000000000000000000000000000000000"
        "07ab8967452301d7e9b4c0075e"
    )
    got = pack_signed(KEY, 7, 0x0123456789AB, VELOCITY, 42, (0.5, -0.25))
    assert got == expected == literal and SIGNED_PACKET.size == 77
    # The timestamp's epoch and unit: 2015-01-01T00:00:00Z, 10 us.
    assert timestamp_now(1420070400.0) == 0 and timestamp_now(1420070401.5) == 150_000


# --- attacks: each steers nothing, is counted by its cause, and the owner keeps control -----------------------


def test_a_second_sender_without_the_key_or_with_a_wrong_key_is_ignored_and_the_owner_keeps_control() -> None:
    ref, _ = _ref()
    owner = Sender(1)
    assert ref.offer(owner(0.2), ("127.0.0.1", 5000))
    _step(ref)
    assert ref.state == FOLLOWING and ref.v_cmd == 0.2
    # No key: an unsigned packet (today's format); a wrong key, posing as the owner's link and as another.
    assert not ref.offer(pack(VELOCITY, 99, (0.5, 0.0)), ("127.0.0.1", 6000))
    assert not ref.offer(Sender(1, OTHER_KEY)(0.5, seq=2), ("127.0.0.1", 6000))
    assert not ref.offer(Sender(2, OTHER_KEY)(0.5), ("127.0.0.1", 6000))
    # An owner's packet altered on the way (its v).
    data = bytearray(owner(0.2))
    data[16:24] = struct.pack("<d", 0.5)
    assert not ref.offer(bytes(data), ("127.0.0.1", 5000))
    _step(ref, 0.001)
    assert ref.v_cmd == 0.2 and ref.owner == 1
    assert ref.drops[Drop.UNSIGNED] == 1 and ref.drops[Drop.BAD_MAC] == 3
    assert ref.offer(owner(0.3), ("127.0.0.1", 5000))  # the owner's next packet: taken
    _step(ref, 0.002)
    assert ref.v_cmd == 0.3
    c = ref.counters()
    assert c["reference_unsigned_packets"] == 1 and c["reference_bad_signatures"] == 3 and c["reference_packets"] == 2
    lines = ref.describe_drops()
    assert any("bad signature" in line and "127.0.0.1:6000 (link 1)" in line for line in lines), lines


def test_a_replayed_packet_is_dropped_and_counted() -> None:
    ref, _ = _ref()
    owner = Sender(1)
    first = owner(0.2)
    assert ref.offer(first)
    assert not ref.offer(first)  # the same datagram again
    second = owner(0.3)
    assert ref.offer(second)
    # A recorded packet of the owner's, older than the last taken (a new sequence number does not help: signed).
    assert not ref.offer(first)
    _step(ref)
    assert ref.v_cmd == 0.3 and ref.drops[Drop.REPLAY] == 2 and ref.counters()["reference_replayed_packets"] == 2


def test_a_stale_or_future_timestamp_is_dropped_and_counted() -> None:
    ref, _ = _ref()
    owner = Sender(1)
    assert ref.offer(owner(0.2))
    now = timestamp_now()
    assert not ref.offer(owner(0.5, ts=now - 61 * 100_000))  # 61 s old
    assert not ref.offer(owner(0.5, ts=now + 61 * 100_000))  # 61 s ahead: would lock the link out if taken
    _step(ref)
    assert ref.v_cmd == 0.2
    assert ref.drops[Drop.STALE] == 1 and ref.drops[Drop.FUTURE] == 1
    assert ref.offer(owner(0.3))  # the owner's stream goes on
    c = ref.counters()
    assert c["reference_stale_timestamps"] == 1 and c["reference_future_timestamps"] == 1


def test_sequence_ffffffff_from_a_foreign_link_does_not_lock_out_the_owner() -> None:
    """Today one packet with sequence 0xFFFFFFFF makes every later packet "not newer" until restart. A link not in
    the allowlist is dropped; another allowed link is not the owner while the owner's stream is live; and a jump on
    the owner's own link is dropped, not taken as the new baseline."""
    ref, clock = _ref(links=(1, 2))
    owner = Sender(1)
    assert ref.offer(owner(0.2))
    assert not ref.offer(Sender(9)(0.5, seq=0xFFFFFFFF))  # foreign link, signed with the key
    assert not ref.offer(Sender(2)(0.5, seq=0xFFFFFFFF))  # an allowed link, not the owner
    assert not ref.offer(owner(0.5, seq=0xFFFFFFFF))  # the owner's link itself, jumping
    owner.seq = 1
    for k in range(5):
        clock.t += 0.02
        assert ref.offer(owner(0.2 + 0.01 * k))
    _step(ref)
    assert ref.v_cmd == pytest.approx(0.24) and ref.owner == 1
    assert ref.drops[Drop.FOREIGN] == 1 and ref.drops[Drop.NOT_OWNER] == 1 and ref.drops[Drop.SEQ_JUMP] == 1
    c = ref.counters()
    assert c["reference_foreign_senders"] == 1 and c["reference_not_owner_packets"] == 1
    assert c["reference_sequence_jumps"] == 1


def test_another_allowed_link_takes_over_only_once_the_owners_stream_has_gone_quiet() -> None:
    ref, clock = _ref()
    owner, other = Sender(1), Sender(2)
    assert ref.offer(owner(0.2))
    clock.t += 0.1
    assert not ref.offer(other(0.4))  # within timeout (0.2 s) of the owner's last packet
    clock.t += 0.15
    assert ref.offer(other(0.4)) and ref.owner == 2  # 0.25 s quiet: the stream is the other's now
    clock.t += 0.01
    assert not ref.offer(owner(0.2))  # and the first owner waits in turn
    # A signed sender that restarts its sequence after a pause is taken (its timestamps order it).
    clock.t += 1.0
    assert ref.offer(other(0.1, seq=1))


def test_unsigned_senders_on_loopback_one_owner_by_source_address() -> None:
    """allow_unsigned (loopback): a second source is not the owner while the owner's stream is live, so its
    0xFFFFFFFF locks nobody out either; the owner's own sequence is checked as before."""
    ref = LiveReference("velocity", timeout=0.2, allow_unsigned=True)
    ref.start(0.0, 0.0, 0.0, A)
    clock = Clock()
    ref.clock = clock
    me, them = ("127.0.0.1", 5000), ("127.0.0.1", 6000)
    assert ref.offer(pack(VELOCITY, 1, (0.2, 0.0)), me)
    assert not ref.offer(pack(VELOCITY, 0xFFFFFFFF, (0.5, 0.0)), them)
    assert not ref.offer(pack(VELOCITY, 1, (0.5, 0.0)), me)  # not newer
    assert ref.offer(pack(VELOCITY, 2, (0.3, 0.0)), me)
    _step(ref)
    assert ref.v_cmd == 0.3 and ref.drops[Drop.NOT_OWNER] == 1 and ref.drops[Drop.MALFORMED] == 1


# --- configuration: the key file, loopback, unsigned ----------------------------------------------------------


def _live(tmp_path: Path, **kw: Any) -> Any:
    return trajectory_from_table({"kind": "live", "port": 0, **kw}, str(tmp_path / "robot.toml"))


def test_a_key_file_readable_by_others_is_refused_with_a_line_naming_it(tmp_path: Path) -> None:
    key = tmp_path / "live.key"
    new_key_file(key)
    assert os.stat(key).st_mode & 0o777 == 0o600 and len(load_key(key)) == 32
    with pytest.raises(FileExistsError):
        new_key_file(key)  # never over a key
    assert _live(tmp_path, key_file="live.key").key_file == str(key)  # relative to the configuration file
    for mode in (0o644, 0o640, 0o602):
        os.chmod(key, mode)
        with pytest.raises(KeyFileError) as err:
            load_key(key)
        assert str(key) in str(err.value) and f"mode {mode:04o}" in str(err.value) and "\n" not in str(err.value)
        with pytest.raises(ConfigError, match=f"key_file: live reference key file {key}: mode {mode:04o}"):
            _live(tmp_path, key_file="live.key")
    os.chmod(key, 0o600)
    key.write_text("not a key: its content is never quoted\n")
    with pytest.raises(KeyFileError, match="64 hexadecimal digits") as err:
        load_key(key)
    assert "never quoted" not in str(err.value)
    with pytest.raises(KeyFileError, match="No such file"):
        load_key(tmp_path / "missing.key")


@pytest.mark.skipif(os.geteuid() != 0, reason="giving a file to another user needs root")
def test_a_key_file_of_another_user_is_refused(tmp_path: Path) -> None:
    key = tmp_path / "live.key"
    new_key_file(key)
    os.chown(key, 65534, -1)
    with pytest.raises(KeyFileError, match=f"{key}: owned by uid 65534, not by the running user"):
        load_key(key)


def test_a_non_loopback_bind_needs_a_key_and_unsigned_packets_need_the_flag(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"0\.0\.0\.0 is not a loopback address.*key_file is required"):
        _live(tmp_path, host="0.0.0.0", allow_unsigned=True)
    with pytest.raises(ConfigError, match=r"needs a key_file .* or allow_unsigned = true"):
        _live(tmp_path)  # loopback, no key, no flag: nothing would be taken
    assert _live(tmp_path, allow_unsigned=True).allow_unsigned  # loopback with the flag
    key = tmp_path / "live.key"
    new_key_file(key)
    cfg = _live(tmp_path, host="0.0.0.0", key_file="live.key")
    assert not cfg.allow_unsigned
    with pytest.raises(ConfigError, match="allow_unsigned: unsigned packets are taken on a loopback host only"):
        _live(tmp_path, host="0.0.0.0", key_file="live.key", allow_unsigned=True)
    with pytest.raises(ConfigError, match="links"):
        _live(tmp_path, key_file="live.key", links=[256])
    with pytest.raises(ConfigError, match=r"sources: 'robot\.local' is not an IP address"):
        _live(tmp_path, key_file="live.key", sources=["robot.local"])
    # A configuration made in code is checked as a file's.
    with pytest.raises(ConfigError, match="key_file is required"):
        check_values(replace(cfg, key_file=""), "code", "trajectory")
    # The receiver itself never takes unsigned packets on another address.
    with pytest.raises(ValueError, match="loopback address only"):
        LiveReference("velocity", allow_unsigned=True).listen("0.0.0.0", 0)


def test_unsigned_packets_are_taken_only_when_allowed() -> None:
    signed_only, _ = _ref()
    assert not signed_only.offer(pack(VELOCITY, 1, (0.2, 0.0))) and signed_only.drops[Drop.UNSIGNED] == 1
    both, _ = _ref(allow_unsigned=True)
    assert both.offer(pack(VELOCITY, 1, (0.2, 0.0)))
    no_key = LiveReference("velocity", allow_unsigned=False)
    assert not no_key.offer(pack(VELOCITY, 1, (0.2, 0.0)))
    assert not no_key.offer(Sender(1)(0.2))  # signed, but no key to check it against
    assert no_key.drops[Drop.UNSIGNED] == 1 and no_key.drops[Drop.BAD_MAC] == 1


# --- end to end -----------------------------------------------------------------------------------------------


def _wait(cond: Any, what: str, seconds: float = 30.0) -> None:
    deadline = time.monotonic() + seconds
    while not cond():
        assert time.monotonic() < deadline, what
        time.sleep(0.01)


def test_over_udp_live_send_is_followed_and_an_attacker_socket_is_not(tmp_path: Path) -> None:
    key = tmp_path / "live.key"
    r = subprocess.run(
        [sys.executable, "-m", "wmr_rt.cli", "live-key", str(key)],
        check=False,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 0 and os.stat(key).st_mode & 0o777 == 0o600, r.stderr
    ref = LiveReference("velocity", timeout=5.0, key=load_key(key), links=(3,))
    ref.start(0.0, 0.0, 0.0, A)
    port = ref.listen("127.0.0.1", 0)
    try:
        lines = "".join(f"0.2 {0.01 * k:.2f}\n" for k in range(20))
        r = subprocess.run(
            [sys.executable, "-m", "wmr_rt.cli", "live-send", "--key", str(key), "--link", "3", "--port", str(port)],
            input=lines,
            check=False,
            capture_output=True,
            text=True,
            timeout=60,
        )
        assert r.returncode == 0 and "20 packet(s)" in r.stderr, r.stderr
        _wait(lambda: ref.packets == 20, "the 20 signed packets")
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as attacker:
            attacker.bind(("127.0.0.1", 0))
            attacker.sendto(pack(VELOCITY, 0xFFFFFFFF, (1.0, 0.0)), ("127.0.0.1", port))
            attacker.sendto(Sender(3, OTHER_KEY)(1.0), ("127.0.0.1", port))
            attacker.sendto(Sender(4, load_key(key))(1.0), ("127.0.0.1", port))  # the key, a link not allowed
            _wait(lambda: sum(ref.drops) == 3, "the attacker's three packets")
            where = f"127.0.0.1:{attacker.getsockname()[1]}"
        _step(ref)
        assert ref.v_cmd == 0.2 and ref.omega_cmd == pytest.approx(0.19) and ref.owner == 3
        assert ref.drops[Drop.UNSIGNED] == ref.drops[Drop.BAD_MAC] == ref.drops[Drop.FOREIGN] == 1
        assert all(where in line for line in ref.describe_drops()) and len(ref.describe_drops()) == 3
    finally:
        ref.close()


def test_a_lockstep_run_counts_each_attack_in_its_report_and_its_flight_log(tmp_path: Path) -> None:
    from hil.hil_run import run_lockstep
    from hil.scenario import load_scenario
    from wmr_rt.config.controller import InitialPose
    from wmr_rt.flightlog.reader.reader import load

    key = tmp_path / "live.key"
    new_key_file(key)
    sc = load_scenario("paper-multi")
    traj = LiveTrajectoryConfig(kind="live", port=0, key_file=str(key), links=(1,), timeout=0.5)
    sc = replace(sc, trajectory=traj, initial=InitialPose(x=0.0, y=0.0, phi=0.0))
    secret = load_key(key)
    owner = Sender(1, secret)
    sent = [0]

    def on_tick(t: float, emu: object, loop: Any) -> None:
        ref = loop.controller.trajectory
        k = round(t * 1000)
        if k % 20 == 0 and t < 1.0:
            sent[0] += 1
            data = owner(0.2)
            assert ref.offer(data)
            if sent[0] == 10:
                ref.offer(data)  # replay
                ref.offer(pack(VELOCITY, 0xFFFFFFFF, (1.0, 0.0)))  # unsigned
                ref.offer(Sender(1, OTHER_KEY)(1.0))  # a wrong key
                ref.offer(Sender(5, secret)(1.0, seq=0xFFFFFFFF))  # a foreign link
                ref.offer(owner(1.0, ts=timestamp_now() - 100 * 100_000))  # stale

    log_path = tmp_path / "run.mcap"
    res = run_lockstep(sc, duration=1.5, on_tick=on_tick, log_path=log_path)
    assert res.result == "completed", res.result
    c = res.counters
    assert c["reference_packets"] == sent[0] == 50
    assert c["reference_replayed_packets"] == c["reference_unsigned_packets"] == c["reference_bad_signatures"] == 1
    assert c["reference_foreign_senders"] == c["reference_stale_timestamps"] == 1
    assert c["reference_bad_packets"] == 0 and c["reference_refused_stops"] == 0
    assert res.sim.col("v").max() < 0.25  # the robot followed the owner's 0.2 m/s, never the attacker's 1 m/s
    events = [text for _, _, text in load(log_path).events]
    counters = next(e for e in events if e.startswith("counters: "))
    assert "reference_bad_signatures 1" in counters and "reference_replayed_packets 1" in counters
    assert sum(e.startswith("live reference: dropped 1 packet(s) ") for e in events) == 5, events
