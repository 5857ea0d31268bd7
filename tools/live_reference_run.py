"""A live reference in lockstep: the paper's robot and ten-model controller following a scripted stream, with its
tracking figures.

    python -m tools.live_reference_run [--mode velocity|pose] [--seconds 12]

The stream is what a joystick node or a planner would send at 50 Hz (velocity: v = 0.3 m/s, ω = 0.4 rad/s,
then a turn the other way; pose: a circle of P_a with its derivatives), with a malformed datagram and a NaN
packet every tenth; it stops at 60 % of the run, so the stale stream's controlled stop is in the figures. The
packets go through :meth:`~wmr_rt.path.live_reference.LiveReference.offer`, which is what the receiver thread does with
each datagram (the UDP path itself is tested in real time in tests/test_live_reference.py).
"""

from __future__ import annotations

import argparse
import math
from dataclasses import replace

import numpy as np

from hil.hil_run import run_lockstep
from hil.scenario import load_scenario
from wmr_rt.config.controller import InitialPose, LiveTrajectoryConfig
from wmr_rt.path.live_reference import POSE, VELOCITY, pack


def main() -> None:
    """Run and print the figures."""
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--mode", choices=("velocity", "pose"), default="velocity")
    ap.add_argument("--seconds", type=float, default=12.0)
    args = ap.parse_args()
    T = args.seconds
    quiet_at = 0.6 * T
    sc = load_scenario("paper-multi")
    traj = LiveTrajectoryConfig(
        kind="live", port=0, allow_unsigned=True, mode=args.mode, timeout=0.2, max_speed=0.6, max_accel=0.5
    )
    sc = replace(sc, trajectory=traj, initial=InitialPose(x=0.0, y=0.0, phi=0.0))
    seq = [0]
    radius, w = 1.0, 0.3  # pose mode: a circle of P_a through the start, 0.3 m/s

    def on_tick(t: float, emu: object, loop: object) -> None:
        ref = loop.controller.trajectory  # type: ignore[attr-defined]
        k = round(t * 1000)
        if k % 20 or t >= quiet_at:
            return
        seq[0] += 1
        if args.mode == "velocity":
            omega = 0.4 if t < 0.3 * T else -0.4
            ref.offer(pack(VELOCITY, seq[0], (0.3, omega)))
        else:
            a = w * t / radius
            c, s = math.cos(a), math.sin(a)
            v = w
            ref.offer(pack(POSE, seq[0], (radius * s, radius * (1 - c), v * c, v * s, -v * v * s, v * v * c)))
        if seq[0] % 10 == 0:
            ref.offer(b"not a packet")
            seq[0] += 1
            ref.offer(pack(VELOCITY if args.mode == "velocity" else POSE, seq[0], (math.nan,) * 6))

    res = run_lockstep(sc, duration=T, on_tick=on_tick)
    col = res.sim.col
    t = col("t")
    err = np.hypot(col("x_d") - col("x"), col("y_d") - col("y"))
    v = col("v")
    c = res.counters
    following = (t > 1.0) & (t < quiet_at)
    after = t > quiet_at + 0.2 + 0.6 / 0.5 + 0.5  # stale after the timeout, braking at max_accel, settling
    print(f"live reference ({args.mode}) in lockstep, {T:g} s, the stream quiet from {quiet_at:g} s: {res.result}")
    print(
        f"  packets {c['reference_packets']:.0f}, refused {c['reference_bad_packets']:.0f}, stale stops"
        f" {c['reference_stale_stops']:.0f}, refused stops {c['reference_refused_stops']:.0f}"
    )
    rms = float(np.sqrt(np.mean(err[following] ** 2)))
    print(
        f"  tracking |h_d - h| (true P_a) while following (1 s to {quiet_at:g} s): RMS {rms:.2e} m,"
        f" peak {err[following].max():.2e} m"
    )
    print(
        f"  through the controlled stop and after ({quiet_at:g} s to the end): peak |h_d - h|"
        f" {err[t > quiet_at].max():.2e} m; at rest: |v| < {abs(v[after]).max():.1e} m/s"
    )


if __name__ == "__main__":
    main()
