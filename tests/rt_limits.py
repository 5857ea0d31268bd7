"""Limits for the real-time tests, stated in time and derived from the stalls measured on the machine they run on.

A real-time test runs on a shared machine (CI's two cores, a CPU hog beside it) or in the CAN VM, whose single
guest CPU is a share of one host CPU running the controller and the emulator process together. Neither side is
scheduled on time there: a thread can lose the CPU for tens or hundreds of milliseconds. So a real-time test

- takes its limits (feedback freshness, the overrun limit, the emulated drives' watchdog, bring-up's waits) as
  times: a tolerance derived from this machine's stalls, measured once per session (:func:`machine_stalls`, in
  the guest's own clock inside the VM), never below a floor that suits the test's purpose;
- accepts a run that ended in a safe stop only when a stall that the run itself measured explains it
  (:func:`judge`), so a stop caused by the code still fails the test; and
- asserts what holds whatever the scheduler does: zero torque and IDLE at the drives, the frames exchanged, the
  log, the tracking over the part of the run that happened.

The limits in force are printed in the terminal summary and named in every assertion message.
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, TypeVar

from wmr_rt import status
from wmr_rt.config.robot import DriveConfig, LoopConfig
from wmr_rt.drive.bringup import Timeouts
from wmr_rt.status import Status

T = TypeVar("T")

# A stall of the measured size can recur at any time during a test: the tolerance is this many times the worst
# one seen by the probe (5: a probe of a second saw a 20 ms stall; a 10 s test may well see 80 ms).
FACTOR = 5.0
# Floors by purpose. Tracking tests want the loop to be strict enough to be a real-time test (250 ms of missing
# feedback is already far beyond a robot's tolerance); functional tests (signals, bus errors, logs) only need
# the run to reach the event they test.
TRACKING_FLOOR = 0.25
FUNCTIONAL_FLOOR = 1.0
CEILING = 5.0  # no limit in a test is looser than this, however bad the machine


@dataclass(frozen=True)
class Stalls:
    """What the probe measured [s]: the worst oversleep of 1 ms sleeps and the worst gap in a busy loop."""

    sleep_max: float
    spin_max: float
    seconds: float
    where: str

    @property
    def worst(self) -> float:
        return max(self.sleep_max, self.spin_max)

    def describe(self) -> str:
        return (
            f"{self.where}: worst stall {self.worst * 1e3:.1f} ms over a {self.seconds:.1f} s probe "
            f"(1 ms sleeps {self.sleep_max * 1e3:.1f} ms late at worst, busy loop gap {self.spin_max * 1e3:.1f} ms)"
        )


def measure(seconds: float = 1.0) -> Stalls:
    """Probe the machine for ``seconds``: half sleeping 1 ms at a time (wake lateness), half spinning on the clock
    (the longest the CPU was taken away)."""
    clock = time.monotonic
    sleep_max = 0.0
    end = clock() + seconds / 2
    while clock() < end:
        t = clock()
        time.sleep(0.001)
        sleep_max = max(sleep_max, clock() - t - 0.001)
    spin_max = 0.0
    last = clock()
    end = last + seconds / 2
    while last < end:
        now = clock()
        spin_max = max(spin_max, now - last)
        last = now
    where = os.environ.get("WMR_RT_VM") or "host"
    return Stalls(sleep_max=max(sleep_max, 0.0), spin_max=spin_max, seconds=seconds, where=where)


_measured: list[Stalls] = []


def machine_stalls() -> Stalls:
    """This machine's stalls, measured on first use and kept for the session."""
    if not _measured:
        _measured.append(measure())
    return _measured[0]


@dataclass(frozen=True)
class Limits:
    """The limits of one real-time test, all derived from ``tolerance`` [s], the stall the run must ride through."""

    tolerance: float
    stalls: Stalls
    purpose: str

    def periods(self, period: float) -> int:
        """The tolerance in control periods (for the limits the loop counts in periods)."""
        return max(1, math.ceil(self.tolerance / period))

    @property
    def watchdog(self) -> float:
        """The emulated drives' watchdog [s]: beyond the controller's own stale limit, so the controller notices
        missing feedback before the drives notice missing commands."""
        return 2.0 * self.tolerance

    @property
    def heartbeat(self) -> float:
        """Bring-up's wait for heartbeats and state changes [s] (it returns as soon as they come)."""
        return max(2.0, 2.0 * self.tolerance)

    def timeouts(self) -> Timeouts:
        """Bring-up's waits (heartbeats, Get_Version, closed loop, IDLE at shutdown)."""
        hb = self.heartbeat
        return Timeouts(heartbeat=hb, version=hb, closed_loop=hb, shutdown=hb)

    def drive_config(self, period: float = 0.001, protocol: str = "0.6") -> DriveConfig:
        """``[drive]`` with these limits: stale feedback after the tolerance, bring-up's waits."""
        hb = self.heartbeat
        return DriveConfig(
            watchdog_timeout=self.watchdog,
            protocol=protocol,
            stale_periods=self.periods(period),
            heartbeat_timeout=hb,
            version_timeout=hb,
            closed_loop_timeout=hb,
        )

    def loop_config(self, duration: float, period: float = 0.001) -> LoopConfig:
        """``[loop]`` with these limits: the overrun limit and the command gap are the tolerance."""
        return LoopConfig(duration=duration, max_consecutive_overruns=self.periods(period), command_gap=self.tolerance)

    def describe(self) -> str:
        return (
            f"{self.purpose} limits: stall tolerance {self.tolerance * 1e3:.0f} ms (stale feedback and overrun "
            f"limits), drive watchdog {self.watchdog * 1e3:.0f} ms, bring-up waits {self.heartbeat:.1f} s; "
            f"from {self.stalls.describe()}"
        )


def limits(purpose: str = "tracking") -> Limits:
    """The limits for a test whose point is ``purpose``: ``tracking`` (floor 250 ms) or ``functional`` (1 s)."""
    floor = {"tracking": TRACKING_FLOOR, "functional": FUNCTIONAL_FLOOR}[purpose]
    st = machine_stalls()
    tolerance = min(CEILING, max(floor, FACTOR * st.worst))
    lim = Limits(tolerance=tolerance, stalls=st, purpose=purpose)
    _used.add(lim.describe())
    return lim


_used: set[str] = set()


def used() -> list[str]:
    """Every set of limits the session's tests used (for the terminal summary)."""
    return sorted(_used)


# --- judging how a real-time run ended ---------------------------------------------------------------------------

COMPLETED = "completed"
STALL_STOP = "stall stop"


def judge(
    lim: Limits,
    *,
    code: int,
    reason: str,
    period: float,
    loop_gap: float,
    peer_gap: float,
    step_median: float,
    record: bool = True,
) -> str:
    """:data:`COMPLETED` when the run ended without a safe stop (``code`` OK or NOT_ACTIVE); :data:`STALL_STOP`
    when it ended in a stop that a stall measured in the run explains; otherwise an AssertionError naming the stop,
    the stalls measured and the limits.

    ``loop_gap``: the controller loop's longest gap between ticks [s]; ``peer_gap``: the emulator's (its thread or
    process); ``step_median``: the controller's median step duration [s].

    - ``overrun_limit``: the loop measured its consecutive overruns itself; the machine explains them only if the
      step itself is fast (median under half a period), else the step is too slow for its period: a defect.
    - ``stale_feedback``: the emulator did not run for about the stale limit (its gap reaches the limit less two
      periods); the controller's own stalls skip ticks and cannot age feedback.
    - ``node_error`` (an emulated drive's watchdog): either side stalled for about the watchdog.
    - ``command_gap``: the loop itself stalled for about the tolerance (its own gap between ticks shows it) while
      its step is fast (median under half a period).
    """
    if code in (Status.OK, Status.NOT_ACTIVE):
        if record:
            _outcomes.append(COMPLETED)
        return COMPLETED
    name = status.name(code)
    seen = (
        f"loop gap {loop_gap * 1e3:.1f} ms, emulator gap {peer_gap * 1e3:.1f} ms, "
        f"step median {step_median * 1e6:.0f} us"
    )
    why = f"safe stop {reason or name!r} not explained by a measured stall ({seen}; {lim.describe()})"
    stale_limit = lim.periods(period) * period
    if code == Status.OVERRUN_LIMIT:
        assert step_median < 0.5 * period, why
    elif code == Status.STALE_FEEDBACK:
        assert peer_gap >= stale_limit - 2 * period, why
    elif code == Status.NODE_ERROR:
        assert max(loop_gap, peer_gap) >= lim.watchdog - 2 * period, why
    elif code == Status.COMMAND_GAP:
        assert loop_gap >= lim.tolerance - 2 * period and step_median < 0.5 * period, why
    else:
        raise AssertionError(why)
    if record:  # the session's summary lists the real runs' stops (not the judge's own unit tests)
        _outcomes.append(f"{STALL_STOP} ({reason or name}; {seen})")
        stalls = sum(o.startswith(STALL_STOP) for o in _outcomes)
        assert stalls <= SESSION_STALL_STOPS, (
            f"{stalls} real-time runs of this session stopped by a measured stall, more than {SESSION_STALL_STOPS}:"
            f" too few of them ran their subject to its end to call the session a pass (this one: {why})"
        )
    return STALL_STOP


#: How many more runs a real-time test makes when a measured stall stopped its run (:func:`until_completed`):
#: past that the test fails, so a pass means the subject ran to its end.
STALL_RETRIES = 2
#: How many runs of a whole session may end in a stall stop (those that skip what a stall cut short, and the
#: retries): a machine stalling more than this cannot pass the real-time tests.
SESSION_STALL_STOPS = 8


def until_completed(run: Callable[[], T], ended: Callable[[T], str], what: str) -> T:
    """``run()`` until :func:`judge` (``ended``) says :data:`COMPLETED`, at most 1 + :data:`STALL_RETRIES` times:
    an AssertionError when each of them was stopped by a stall (or by a defect: ``ended`` raises)."""
    for _ in range(1 + STALL_RETRIES):
        result = run()
        if ended(result) == COMPLETED:
            return result
    raise AssertionError(
        f"{what}: {1 + STALL_RETRIES} runs in a row stopped by a measured stall: the subject never ran to its end"
        f" ({outcomes()[-1]})"
    )


_outcomes: list[str] = []


def outcomes() -> list[str]:
    """How each judged run of the session ended."""
    return list(_outcomes)


def judge_report(lim: Limits, rep: Any, peer_gap: float, step_median: float | None = None) -> str:
    """:func:`judge` of a robot session's :class:`~wmr_rt.session.RunReport` (``peer_gap``: the emulator's)."""
    assert rep.loop is not None, rep.result
    return judge(
        lim,
        code=rep.status,
        reason=rep.stop_reason,
        period=rep.loop.period,
        loop_gap=rep.loop.gap_max,
        peer_gap=peer_gap,
        step_median=rep.loop.duration_median if step_median is None else step_median,
    )


def judge_printed(lim: Limits, out: str, stop_text: str) -> str:
    """:func:`judge` of a run known only by what a command printed: ``out`` holds the loop summary
    (``LoopSummary.format``) and the emulator thread's gap; ``stop_text`` names the stop (``safe stop: NAME``)."""
    import re

    def number(pattern: str) -> float:
        found = re.search(pattern, out)
        assert found is not None, (pattern, out)
        return float(found.group(1))

    code = next((c for c in Status if f"safe stop: {status.name(c)}" in stop_text), Status.OK)
    return judge(
        lim,
        code=code,
        reason=stop_text.strip(),
        period=0.001,
        loop_gap=number(r"longest gap between ticks ([0-9.]+) ms") * 1e-3,
        peer_gap=number(r"emulator thread: longest gap between its ticks ([0-9.]+) ms") * 1e-3,
        step_median=number(r"step duration \[us\]\s+median\s+([0-9.]+)") * 1e-6,
    )


# --- /dev/shm: the names this project's processes could leave there ----------------------------------------------

#: What every name the project gives a shared-memory object or semaphore starts with (its memfds are named so too,
#: though a memfd never appears in /dev/shm). Other processes of the machine create ``sem.mp-*`` and ``psm_*``
#: there at any time: a test that compared the whole folder tested the machine, not its subject.
SHM_PREFIX = "wmr-rt"


def project_shm() -> set[str]:
    """The names in /dev/shm that this project's processes could have made (:data:`SHM_PREFIX`, as a POSIX
    semaphore's ``sem.`` name too)."""
    try:
        names = os.listdir("/dev/shm")
    except FileNotFoundError:
        return set()
    return {n for n in names if n.startswith((SHM_PREFIX, f"sem.{SHM_PREFIX}"))}
