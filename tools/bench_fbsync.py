"""Ticks on the deadline and on the feedback (``[loop] tick_on``, decision D85): the feedback's age and the tracking,
both ways, on every hardware profile, in one run.

    python -m tools.bench_fbsync [--duration 5] [--lockstep-duration 5] [--profiles ideal,hoverboard,geared]
                                 [--fifo 20] [--repeat 1] [--stale-periods 20] [--ascii 6] [--ascii-only]

For each profile (its own scenario, ``hil/scenarios/<name>.toml``; ``ideal``: paper-multi) it runs the scenario in
lockstep (the in-process bus and simulated clock) and in real time (hil's real-time emulator on its own thread, the
robot's session on the system's clock, a python-can virtual bus between them), with ``tick_on = "deadline"`` and
``"feedback"`` one after the other, and prints per run: the feedback's age per wheel (median and p99, from the loop's
stats: the step's start less the receive time of the estimate it used), the ticks started at the wait's fallback,
the wake lateness (median, p99), the overruns, and RMS ||h~|| over the whole run and after its first 2 s.

``--fifo P`` runs the whole process (the robot's loop and the emulator's thread, which inherits it) under SCHED_FIFO
at priority P where permitted, so that the rest of a shared machine does not decide the real-time figures (the
process's threads block between ticks: it takes no more CPU than without). ``--stale-periods``: the robot config's
``[drive] stale_periods`` for the real-time runs (the harness's default 5 ends a run at a 5 ms stall of a loaded
machine; 20 periods stay under the emulated drives' 0.1 s watchdog).

``--ascii SECONDS``: the ODrive ASCII family too (paper-multi), in real time only (hil.ascii_rig's board in its own
process, the UART's byte times at the baud rate), at 921,600 and 2,000,000 baud, both ways: the loop's own
feedback age (the tick's start less the receive time, which the ASCII family stamps at the poll that read the reply:
near 0 on the deadline, whose tick reads what waited), the true age (the tick's start less the instant the last
``f`` reply left the wire, the board's record), the fallbacks, the ticks without a reply, RMS ||h~|| after 5 s.

In lockstep the emulator steps its plant a period at a time and takes the robot's commands at its own period instants
(D76, D85), so the tick's start moves the ages, not the plant: the tracking is the deadline's. The real-time runs show
both; in one process the emulator's thread and the loop share the GIL, so the ages include the emulator's own work
after it sends (a robot's drives do not share its interpreter).
"""

from __future__ import annotations

import argparse
import os
from typing import Any

import numpy as np

from hil.hil_run import HilResult, run_lockstep, run_realtime
from hil.metrics import position_error
from hil.profiles import get_profile
from hil.scenario import Scenario, load_scenario

MODES = ("deadline", "feedback")


def scenario_of(profile: str) -> Scenario:
    """The profile's own scenario (``ideal``: the paper's multi-model one)."""
    return load_scenario("paper-multi" if profile == "ideal" else get_profile(profile).scenario)


def figures(res: HilResult) -> dict[str, Any]:
    """One run's row: ages [us], fallbacks, lateness [us], overruns, RMS ||h~|| [m] (all, and t >= 2 s)."""
    s = res.loop_summary
    t = res.sim.col("t")
    eh = position_error(res.sim)
    late = t >= 2.0
    return {
        "result": res.result if not res.stop_reason else res.stop_reason.split(":")[0],
        "ticks": s.ticks,
        "age_r": (s.age_right_median * 1e6, s.age_right_p99 * 1e6),
        "age_l": (s.age_left_median * 1e6, s.age_left_p99 * 1e6),
        "fallbacks": s.fallbacks,
        "late": (s.lateness_median * 1e6, s.lateness_p99 * 1e6),
        "overruns": s.overruns,
        "rms": float(np.sqrt(np.mean(eh * eh))),
        "rms_2": float(np.sqrt(np.mean(eh[late] ** 2))) if np.any(late) else float("nan"),
    }


def run(profile: str, mode: str, kind: str, duration: float, stale: int) -> dict[str, Any]:
    """One run of ``profile``'s scenario, ``kind`` "lockstep" or "realtime", ``tick_on = mode``."""
    sc = scenario_of(profile)
    if kind == "lockstep":
        return figures(run_lockstep(sc, duration=duration, tick_on=mode))
    return figures(run_realtime(sc, duration, tick_on=mode, stale_periods=stale, max_consecutive_overruns=100_000))


def line(profile: str, kind: str, mode: str, f: dict[str, Any]) -> str:
    """A row of the table."""
    return (
        f"{profile:<11}{kind:<9}{mode:<9}{f['age_r'][0]:7.0f}{f['age_r'][1]:7.0f}{f['age_l'][0]:7.0f}"
        f"{f['age_l'][1]:7.0f}{f['fallbacks']:6d}/{f['ticks']:<6d}{f['late'][0]:7.1f}{f['late'][1]:7.1f}"
        f"{f['overruns']:6d}{f['rms']:10.4f}{f['rms_2']:10.4f}  {f['result']}"
    )


def ascii_rows(duration: float, stale: int) -> None:
    """The ASCII family's rows (``--ascii``): per baud rate and tick_on, one real-time run over the pty."""
    from hil.ascii_rig import run_ascii_realtime

    sc = load_scenario("paper-multi")
    print(
        f"ODrive ASCII, paper-multi, real time {duration:g} s (the board in its own process, 8N1 byte times):\n"
        f"{'baud':>9} {'tick_on':<9}{'loop age R [us]':>16}{'true age [us]':>15}{'fallb/ticks':>14}"
        f"{'no reply':>9}{'late [us]':>14}{'RMS|h~| m':>11}  result"
    )
    print(f"{'':<19}{'med':>8}{'p99':>8}{'med':>8}{'p99':>7}{'':>23}{'med':>7}{'p99':>7}")
    for baud in (921_600, 2_000_000):
        for mode in MODES:
            r = run_ascii_realtime(
                sc, duration, baud=baud, tick_on=mode, stale_periods=stale, max_consecutive_overruns=100_000
            )
            s = r.report.loop
            assert s is not None
            age = r.feedback_age[~np.isnan(r.feedback_age)] * 1e6
            true = (float(np.median(age)), float(np.percentile(age, 99))) if age.size else (np.nan, np.nan)
            c = r.report.counters
            print(
                f"{baud:>9} {mode:<9}{s.age_right_median * 1e6:8.0f}{s.age_right_p99 * 1e6:8.0f}{true[0]:8.0f}"
                f"{true[1]:7.0f}{s.fallbacks:7d}/{s.ticks:<6d}{c.get('missed_feedback', 0.0):9.0f}"
                f"{s.lateness_median * 1e6:7.1f}{s.lateness_p99 * 1e6:7.1f}{r.rms_error:11.4f}  {r.report.result}",
                flush=True,
            )


def main(argv: list[str] | None = None) -> int:
    """Print the table."""
    ap = argparse.ArgumentParser(prog="python -m tools.bench_fbsync", description=__doc__.split("\n\n")[0])
    ap.add_argument("--duration", type=float, default=5.0, help="real-time runs' length [s] (default 5)")
    ap.add_argument("--lockstep-duration", type=float, default=5.0, help="lockstep runs' robot time [s] (default 5)")
    ap.add_argument("--profiles", default="ideal,hoverboard,geared", help="comma-separated (default: all three)")
    ap.add_argument("--fifo", type=int, default=0, help="SCHED_FIFO priority for the process (default 0: none)")
    ap.add_argument("--repeat", type=int, default=1, help="real-time runs per profile and mode (default 1)")
    ap.add_argument("--stale-periods", type=int, default=20, help="real-time runs' [drive] stale_periods (20)")
    ap.add_argument("--no-realtime", action="store_true", help="lockstep only")
    ap.add_argument("--ascii", type=float, default=0.0, metavar="SECONDS", help="the ASCII family's rows too (0: no)")
    ap.add_argument("--ascii-only", action="store_true", help="only the ASCII family's rows")
    args = ap.parse_args(argv)
    names = [n for n in args.profiles.split(",") if n]
    for n in names:
        get_profile(n)  # an unknown name fails here, naming the known ones
    policy = "none"
    if args.fifo:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(args.fifo))
            policy = f"SCHED_FIFO {args.fifo}"
        except (OSError, AttributeError) as exc:
            policy = f"none (SCHED_FIFO refused: {exc})"
    print(f"load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} CPUs; real-time policy: {policy}")
    if args.ascii_only:
        ascii_rows(args.ascii or args.duration, args.stale_periods)
        return 0
    print(
        f"{'profile':<11}{'run':<9}{'tick_on':<9}{'age R [us]':>14}{'age L [us]':>14}{'fallb/ticks':>13}"
        f"{'late [us]':>14}{'overr':>6}{'RMS|h~| m':>10}{'t>=2s':>10}"
    )
    print(f"{'':<29}{'med':>7}{'p99':>7}{'med':>7}{'p99':>7}{'':>13}{'med':>7}{'p99':>7}")
    for name in names:
        for mode in MODES:
            print(line(name, "lockstep", mode, run(name, mode, "lockstep", args.lockstep_duration, 5)), flush=True)
        if args.no_realtime:
            continue
        for _ in range(args.repeat):
            for mode in MODES:
                f = run(name, mode, "realtime", args.duration, args.stale_periods)
                print(line(name, "realtime", mode, f), flush=True)
    if args.ascii > 0.0:
        ascii_rows(args.ascii, args.stale_periods)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
