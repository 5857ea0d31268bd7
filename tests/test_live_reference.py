"""The live reference (wmr_rt/path/live_reference.py): packets, their checks, the reference they make (with the
derivatives the kinematic law needs), and the controlled stop of a stale or refused stream."""

from __future__ import annotations

import math
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from wmr_rt.path.live_reference import (
    AT_REST,
    FOLLOWING,
    MAGIC,
    PACKET,
    POSE,
    STOPPING,
    VELOCITY,
    WAITING,
    LiveReference,
    pack,
)

H = 0.001  # the control period [s]
A = 0.1  # P_a ahead of the axle [m]


def _run(ref: LiveReference, t0: float, n: int, feed: object = None) -> list[list[float]]:
    """``n`` steps from loop time ``t0``; ``feed(k, t)`` may offer packets before step k. Returns every output."""
    rows = []
    for k in range(n):
        t = t0 + k * H
        if callable(feed):
            feed(k, t)
        out = [0.0] * 6
        ref.eval_into(t, out)
        rows.append(out)
    return rows


def _velocity_ref(**kw: Any) -> LiveReference:
    ref = LiveReference("velocity", **kw)
    ref.start(1.0, 2.0, 0.5, A)
    return ref


def test_before_any_packet_the_reference_rests_where_the_robot_started() -> None:
    ref = _velocity_ref()
    rows = _run(ref, 0.0, 50)
    assert all(r == [1.0, 2.0, 0.0, 0.0, 0.0, 0.0] for r in rows) and ref.state == WAITING


def test_velocity_commands_drive_a_unicycle_within_the_accelerations_and_the_derivatives_agree() -> None:
    ref = _velocity_ref(max_accel=0.5, max_angular_accel=2.0)
    seq = [0]

    def feed(k: int, t: float) -> None:
        if k % 20 == 0:  # a 50 Hz sender
            seq[0] += 1
            assert ref.offer(pack(VELOCITY, seq[0], (0.4, 0.8)))

    rows = _run(ref, 0.0, 3000, feed)
    assert ref.state == FOLLOWING and ref.packets == 150
    # v reaches 0.4 m/s after 0.8 s at 0.5 m/s^2, omega 0.8 rad/s after 0.4 s.
    assert ref.v == pytest.approx(0.4) and ref.omega == pytest.approx(0.8)
    speed = [math.hypot(r[2], r[3]) for r in rows]
    assert max(speed) == pytest.approx(math.hypot(0.4, A * 0.8), rel=1e-9)
    # hdot is the derivative of h, hddot that of hdot (central differences, away from the acceleration's kinks).
    for k in range(1, len(rows) - 1):
        for i in (0, 1):
            fd = (rows[k + 1][i] - rows[k - 1][i]) / (2 * H)
            assert fd == pytest.approx(rows[k][i + 2], abs=2e-3)
    for k in (100, 1000, 2500):
        for i in (2, 3):
            fd = (rows[k + 1][i] - rows[k - 1][i]) / (2 * H)
            assert fd == pytest.approx(rows[k][i + 2], abs=5e-3)
    # hdot never jumps: at most max_accel-ish per step.
    for k in range(1, len(rows)):
        assert math.hypot(rows[k][2] - rows[k - 1][2], rows[k][3] - rows[k - 1][3]) < 0.5 * H + 2.0 * A * H + 1e-3


def test_a_stale_stream_brings_the_reference_smoothly_to_rest() -> None:
    ref = _velocity_ref(max_accel=1.0, timeout=0.2)

    def feed(k: int, t: float) -> None:
        if k < 1000 and k % 10 == 0:  # the sender stops at t = 1 s
            ref.offer(pack(VELOCITY, k + 1, (0.5, 0.0)))

    rows = _run(ref, 0.0, 3000, feed)
    assert ref.stale_stops == 1 and ref.state == AT_REST
    speed = [math.hypot(r[2], r[3]) for r in rows]
    assert speed[1150] == pytest.approx(0.5)  # still following within the timeout (last packet at 0.99 s)
    # Braking from 0.5 m/s at 1 m/s^2 takes 0.5 s, starting once the timeout passed.
    assert speed[1500] == pytest.approx(0.5 - 1.0 * (1.5 - 1.19), abs=2e-3)
    assert speed[1800] == 0.0 and rows[-1][:2] == rows[1800][:2]
    assert all(abs(speed[k] - speed[k - 1]) <= 1.0 * H + 1e-12 for k in range(1, len(speed)))


def test_malformed_packets_are_counted_and_never_followed() -> None:
    ref = _velocity_ref()
    good = pack(VELOCITY, 5, (0.1, 0.0))
    bad = [
        good[:-1],  # short
        good + b"\x00",  # long
        b"XXXX" + good[4:],  # magic
        good[:4] + b"\x02" + good[5:],  # version
        pack(POSE, 6, (0.0,) * 6),  # the other kind
        pack(VELOCITY, 7, (math.nan, 0.0)),
        pack(VELOCITY, 8, (0.0, math.inf)),
    ]
    assert all(not ref.offer(b) for b in bad) and ref.bad_packets == len(bad)
    assert ref.offer(good)
    assert not ref.offer(good) and not ref.offer(pack(VELOCITY, 4, (0.1, 0.0)))  # not newer
    assert ref.bad_packets == len(bad) + 2 and ref.packets == 1


def test_a_command_beyond_the_limits_is_refused_and_starts_a_controlled_stop() -> None:
    ref = _velocity_ref(max_speed=1.0, timeout=2.0)
    ref.offer(pack(VELOCITY, 1, (0.5, 0.0)))
    _run(ref, 0.0, 1000)
    assert ref.state == FOLLOWING
    ref.offer(pack(VELOCITY, 2, (5.0, 0.0)))  # beyond max_speed: refused by the step
    _run(ref, 1.0, 10)
    assert ref.state == STOPPING and ref.refused == 1 and ref.refused_stops == 1
    assert ref.counters()["reference_bad_packets"] == 1
    _run(ref, 1.01, 1000)
    assert ref.state == AT_REST and ref.v == 0.0
    ref.offer(pack(VELOCITY, 3, (0.2, 0.0)))  # a valid command resumes, from rest
    _run(ref, 2.01, 1000)
    assert ref.state == FOLLOWING and ref.v == pytest.approx(0.2)


def test_pose_packets_are_extrapolated_and_a_jump_is_refused() -> None:
    ref = LiveReference("pose", max_jump=0.05, timeout=0.5)
    ref.start(0.0, 0.0, 0.0, A)
    ref.offer(pack(POSE, 1, (0.0, 0.0, 0.2, 0.1, 0.0, 0.04)))
    rows = _run(ref, 0.0, 101)
    tau = 0.1
    assert rows[-1] == pytest.approx([0.2 * tau, 0.1 * tau + 0.02 * tau * tau, 0.2, 0.1 + 0.04 * tau, 0.0, 0.04])
    ref.offer(pack(POSE, 2, (1.0, 1.0, 0.0, 0.0, 0.0, 0.0)))  # 1.4 m away
    _run(ref, 0.101, 1)
    assert ref.refused == 1 and ref.state == STOPPING
    rows = _run(ref, 0.102, 600)
    assert ref.state == AT_REST and rows[-1][2:] == [0.0, 0.0, 0.0, 0.0]


def test_a_torn_slot_is_not_taken() -> None:
    ref = _velocity_ref()
    ref.offer(pack(VELOCITY, 1, (0.3, 0.0)))
    ref._slot[0] += 1.0  # as if the receiver were halfway through its next write
    _run(ref, 0.0, 5)
    assert ref.state == WAITING  # nothing taken from an odd counter
    ref._slot[0] += 1.0
    _run(ref, 0.005, 1)
    assert ref.state == FOLLOWING


def test_the_receiver_takes_datagrams_from_a_sender_process() -> None:
    ref = LiveReference("velocity", timeout=0.3)
    ref.start(0.0, 0.0, 0.0, A)
    port = ref.listen("127.0.0.1", 0)
    try:
        sender = (
            "import socket, sys, time\n"
            "from wmr_rt.path.live_reference import pack, VELOCITY\n"
            "s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)\n"
            "for k in range(1, 41):\n"
            f"    s.sendto(pack(VELOCITY, k, (0.2, 0.1)), ('127.0.0.1', {port}))\n"
            f"    s.sendto(b'garbage', ('127.0.0.1', {port}))\n"
            "    time.sleep(0.005)\n"
        )
        subprocess.run([sys.executable, "-c", sender], check=True, timeout=60)
        deadline = time.monotonic() + 10.0
        while ref.packets + ref.bad_packets < 80 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert ref.packets == 40 and ref.bad_packets == 40 and ref.last_seq == 40
        out = [0.0] * 6
        ref.eval_into(0.0, out)
        assert ref.state == FOLLOWING and ref.v_cmd == 0.2 and ref.omega_cmd == 0.1
    finally:
        ref.close()
    assert not ref._thread or not ref._thread.is_alive()


def test_packet_layout() -> None:
    assert PACKET.size == 64
    data = pack(VELOCITY, 7, (1.5, -0.5))
    assert data[:4] == MAGIC and data[4] == 1 and data[5] == VELOCITY
    assert int.from_bytes(data[8:12], "little") == 7
    assert PACKET.unpack(data)[6:8] == (1.5, -0.5)
    with pytest.raises(ValueError, match="mode"):
        LiveReference("joystick")
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:  # the port is a plain UDP one
        s.bind(("127.0.0.1", 0))


def _live_scenario(**kw: object) -> object:
    from dataclasses import replace

    from hil.scenario import load_scenario
    from wmr_rt.config.controller import InitialPose, LiveTrajectoryConfig

    sc = load_scenario("paper-multi")
    traj = LiveTrajectoryConfig(kind="live", port=0, allow_unsigned=True, **kw)  # type: ignore[arg-type]
    return replace(sc, trajectory=traj, initial=InitialPose(x=0.0, y=0.0, phi=0.0))


def test_lockstep_tracks_a_live_velocity_stream_and_stops_under_control_when_it_goes_stale() -> None:
    from hil.hil_run import run_lockstep

    sc = _live_scenario(timeout=0.2, max_accel=0.5, max_speed=0.5)
    sent = [0]

    def on_tick(t: float, emu: object, loop: object) -> None:
        ref = loop.controller.trajectory  # type: ignore[attr-defined]
        k = round(t * 1000)
        if k % 20 == 0 and t < 4.0:  # 50 Hz for 4 s, then the sender goes quiet
            sent[0] += 1
            ref.offer(pack(VELOCITY, sent[0], (0.3, 0.4)))
            if sent[0] % 10 == 0:
                ref.offer(b"not a packet")
                ref.offer(pack(VELOCITY, sent[0] + 1, (math.nan, 0.0)))

    res = run_lockstep(sc, duration=7.0, on_tick=on_tick)  # type: ignore[arg-type]
    assert res.result == "completed", res.stop_reason
    c = res.counters
    assert c["reference_packets"] == sent[0] == 200 and c["reference_bad_packets"] == 40
    assert c["reference_stale_stops"] == 1 and c["reference_refused_stops"] == 0
    col = res.sim.col
    t = col("t")
    err = np.hypot(col("x_d") - col("x"), col("y_d") - col("y"))
    v = col("v")
    following = (t > 1.5) & (t < 4.0)
    assert err[following].max() < 0.02  # the robot tracks the streamed reference
    assert v[(t > 2.5) & (t < 4.0)].min() > 0.25  # and drives
    assert abs(v[t > 6.0]).max() < 0.01  # at rest after the controlled stop (stale at 4.2 s, 0.6 s of braking)
    assert err[t > 4.0].max() < 0.05  # tracked all the way down: the torques were never cut


SENDER = """
import socket, sys, time
from wmr_rt.path.live_reference import VELOCITY, pack
port, seconds = int(sys.argv[1]), float(sys.argv[2])
s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
seq, end = 0, time.monotonic() + seconds
while time.monotonic() < end:
    seq += 1
    s.sendto(pack(VELOCITY, seq, (0.2, 0.3)), ("127.0.0.1", port))
    if seq % 10 == 0:
        s.sendto(b"WMRR-garbage", ("127.0.0.1", port))
    time.sleep(0.02)
print(seq)
"""


def test_realtime_follows_a_sender_process_and_stops_under_control_when_it_quits() -> None:
    """In real time against a sender process over UDP (50 Hz for 2 s, a malformed datagram every tenth): the robot
    drives while the stream lasts, then the stale stream brings it to rest; the run itself goes on to its end."""
    from hil.hil_run import run_realtime
    from tests.rt_limits import limits, until_completed
    from tests.test_hil import judge_hil

    lim = limits("tracking")
    h = 0.001

    def attempt() -> tuple[Any, str]:
        """One run against a fresh sender and what holds on every run, stopped by a stall or not; how it ended."""
        sender: list[subprocess.Popen[str]] = []

        def log(line: str) -> None:
            if line.startswith("live reference: listening on udp "):
                port = line.split("udp ", 1)[1].split(maxsplit=1)[0].rsplit(":", 1)[1]
                sender.append(
                    subprocess.Popen([sys.executable, "-c", SENDER, port, "2.0"], stdout=subprocess.PIPE, text=True)
                )

        res = run_realtime(
            _live_scenario(timeout=0.3, max_accel=0.5),  # type: ignore[arg-type]
            duration=5.0,
            stale_periods=lim.periods(h),
            watchdog_timeout=lim.watchdog,
            max_consecutive_overruns=lim.periods(h),
            timeouts=lim.timeouts(),
            log=log,
        )
        assert sender, "the session never said where it listens"
        out, _ = sender[0].communicate(timeout=60)
        sent = int(out)
        ended = judge_hil(lim, res)
        c = res.counters
        # Everything the sender sent before the loop ended was taken or counted (UDP on loopback loses nothing).
        assert 0 < c["reference_packets"] <= sent and c["reference_bad_packets"] >= c["reference_packets"] // 10 - 1
        return res, ended

    # A run a measured stall stopped is run again (at most STALL_RETRIES times): the one judged here completed.
    res, _ = until_completed(attempt, lambda r: r[1], "the live-reference real-time run")
    c = res.counters
    t = res.sim.col("t")
    v = res.sim.col("v")
    assert c["reference_stale_stops"] == 1, c
    assert v[(t > 1.0) & (t < 1.8)].mean() > 0.1  # it drove while the stream lasted
    assert abs(v[t > t[-1] - 0.5]).max() < 0.02  # and ended at rest, the loop still running
    assert all("IDLE" in s for s in res.axis_states)


def test_a_live_reference_file_loads_and_the_offline_simulator_refuses_it(tmp_path: Path) -> None:
    from hil.scenario import load_scenario
    from wmr_rt.config.loader import ConfigError

    base = (Path(__file__).resolve().parent.parent / "hil" / "scenarios" / "paper-multi.toml").read_text()
    start = base.index("[trajectory]")
    end = base.index("\n[", start + 1)
    live = '[trajectory]\nkind = "live"\nallow_unsigned = true\nport = 47811\nmode = "pose"\nmax_jump = 0.1\n'
    path = tmp_path / "live.toml"
    path.write_text(base[:start] + live + base[end:])
    sc = load_scenario(str(path))
    assert sc.trajectory.kind == "live" and sc.trajectory.mode == "pose"  # type: ignore[union-attr]
    r = subprocess.run(
        [sys.executable, "-m", "wmr_rt.cli", "sim", str(path)], check=False, capture_output=True, text=True
    )
    assert r.returncode == 2 and "has no stream" in r.stderr and r.stderr.count("\n") == 1, r.stderr
    path.write_text(base[:start] + live.replace('"pose"', '"joystick"') + base[end:])
    with pytest.raises(ConfigError, match="mode: must be"):
        load_scenario(str(path))
    path.write_text(base[:start] + live.replace("47811", "70000") + base[end:])
    with pytest.raises(ConfigError, match="port"):
        load_scenario(str(path))
