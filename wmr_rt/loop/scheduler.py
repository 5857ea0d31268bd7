"""Fixed-rate loop on absolute CLOCK_MONOTONIC deadlines.

Deadline k is ``t0 + k * period`` (k a float counter, exact to 2**53), so the loop does not drift however long
it runs. Each tick sleeps to ``deadline - spin`` and busy-waits the rest. Overrun policy: a tick that starts late
runs once; deadlines that passed entirely while it was late are skipped and counted (no burst of catch-up steps);
``max_consecutive_overruns`` overruns in a row end the loop with :attr:`LoopResult.OVERRUN_LIMIT`, and the caller runs
its safe-stop path.

With ``tick_on="feedback"`` (decision D85) a tick starts when its input has arrived instead of at its deadline:
:meth:`FixedRateScheduler.run` is given ``wait(opens, fallback)``, which blocks (on the bus, not spinning) from
``opens = deadline - period / 2`` until the cycle's feedback is complete and returns the instant it completed (the
receive time of its last frame; +inf when it came with more estimates than one a wheel, which give no phase), or
returns NaN at ``fallback = deadline + margin`` (or on a stop request), and the tick starts then. The deadlines follow
the feedback: each completion moves the whole grid by :data:`SLEW_GAIN` of its offset from its deadline (an offset
below minus half a period, feedback complete before the window opened, counts as minus half a period), so that drives
whose clocks drift against this one stay centred in the window, and a grid started at any phase converges to theirs.
Lateness is the start less the (moved) deadline and may be negative (early); overruns and missed periods are counted
against the moved deadlines as in deadline mode, ticks started at the fallback in ``stats.fallbacks``. ``spin`` is not
used in feedback mode.

The clock and the sleep are injected: ``time.monotonic``/``time.sleep`` on the robot, a :class:`SimulatedClock`
in tests and in lockstep simulation, where the same loop then runs in simulated time. The loop itself allocates
nothing per tick (floats only, preallocated accounting in :class:`~wmr_rt.loop.stats.LoopStats`).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from enum import IntEnum

from wmr_rt.loop.stats import RECENT_MAX, LoopStats

#: tick_on = "feedback": the fraction of a completion's offset from its deadline that moves the deadline grid (a
#: first-order loop: a drive's drift of d ppm leaves an offset of d / SLEW_GAIN ppm of a period, 0.4 us at 50 ppm and
#: 1 kHz; one tick's arbitration jitter moves the grid by an eighth of it).
SLEW_GAIN = 0.125
#: What starts a tick (``[loop] tick_on``).
TICK_ON = ("deadline", "feedback")

#: ``wait(opens, fallback) -> completed``: see the module's docstring.
WaitFn = Callable[[float, float], float]


class LoopResult(IntEnum):
    """How :meth:`FixedRateScheduler.run` ended (not a :class:`wmr_rt.status.Status`: the loop's own outcome)."""

    COMPLETED = 0  # the requested number of ticks ran
    STOPPED = 1  # request_stop() was called (signal handler, another thread)
    TICK_STATUS = 2  # the tick function returned a non-zero status (see ``last_status``)
    OVERRUN_LIMIT = 3  # too many consecutive overruns

    @property
    def text(self) -> str:
        """``completed``, ``stopped``, ``tick status``, ``overrun limit``."""
        return self.name.lower().replace("_", " ")


TickFn = Callable[[float], int]


class SimulatedClock:
    """A clock whose sleep advances simulated time; optional per-tick work time for overrun tests."""

    def __init__(self, start: float = 0.0) -> None:
        self.now = start

    def monotonic(self) -> float:
        """The current simulated time [s]."""
        return self.now

    def sleep(self, seconds: float) -> None:
        """Advance simulated time by ``seconds``."""
        if seconds > 0.0:
            self.now += seconds

    def advance(self, seconds: float) -> None:
        """Let ``seconds`` pass (work done inside a tick)."""
        self.now += seconds


class FixedRateScheduler:
    """Runs ``tick(t)`` every ``period`` seconds, t being the tick's deadline relative to the first one."""

    def __init__(
        self,
        period: float,
        *,
        spin: float = 0.0,
        max_consecutive_overruns: int = 10,
        clock: Callable[[], float] = time.monotonic,
        sleep: Callable[[float], None] = time.sleep,
        stats_capacity: int = RECENT_MAX,
        start_delay: float | None = None,
        tick_on: str = "deadline",
        margin: float = 0.0,
    ) -> None:
        """``tick_on``: ``"deadline"`` or ``"feedback"`` (then :meth:`run` needs a ``wait``); ``margin`` [s]: how
        long after its deadline a feedback-started tick still waits (the fallback), in [0, period / 2]."""
        if not period > 0.0:
            raise ValueError(f"period must be > 0, got {period}")
        if not 0.0 <= spin < period:
            raise ValueError(f"spin must be in [0, period), got {spin}")
        if max_consecutive_overruns < 1:
            raise ValueError(f"max_consecutive_overruns must be >= 1, got {max_consecutive_overruns}")
        if tick_on not in TICK_ON:
            raise ValueError(f'tick_on must be "deadline" or "feedback", got {tick_on!r}')
        if not 0.0 <= margin <= 0.5 * period:
            raise ValueError(f"margin must be in [0, period / 2] = [0, {0.5 * period:g}] s, got {margin}")
        self.tick_on = tick_on
        self.margin = margin
        self.period = period
        self.spin = spin
        self.max_consecutive_overruns = float(max_consecutive_overruns)
        self.clock = clock
        self.sleep = sleep
        self.start_delay = period if start_delay is None else start_delay
        self.stats = LoopStats(period, stats_capacity)
        self._stop = False
        self.last_status = 0
        #: called by :meth:`request_stop` (the bus's wake-up, so that a feedback wait ends at once); None: nothing
        self.wake: Callable[[], None] | None = None

    def request_stop(self) -> None:
        """Ask the loop to end after the current tick (safe from a signal handler or another thread)."""
        self._stop = True
        wake = self.wake
        if wake is not None:
            wake()

    @property
    def stop_requested(self) -> bool:
        """A stop was asked and the run has not returned yet (a feedback wait looks at it as it waits)."""
        return self._stop

    def run(
        self,
        tick: TickFn,
        max_ticks: float = float("inf"),
        until: float = float("inf"),
        wait: WaitFn | None = None,
    ) -> LoopResult:
        """Run ticks until ``max_ticks`` ticks ran, the last deadline at or before ``until`` [s, from the first
        tick] has passed, a stop request, a non-zero tick status or the overrun limit. ``until`` is time: deadlines
        skipped after a stall count, so a duration of 5 s is 5 s of the clock however many ticks ran.

        A stop requested before the run starts ends it before its first tick (a signal between bring-up and the
        loop is not lost); the request is spent when the run returns. Returns a :class:`LoopResult`.

        ``wait``: the feedback wait of ``tick_on="feedback"`` (required then, refused otherwise).
        """
        if (wait is None) != (self.tick_on == "deadline"):
            raise ValueError(f"tick_on={self.tick_on!r} " + ("needs a wait" if wait is None else "takes no wait"))
        try:
            if wait is not None:
                return self._run_feedback(tick, max_ticks, until, wait)
            return self._run(tick, max_ticks, until)
        finally:
            self._stop = False

    def _run(self, tick: TickFn, max_ticks: float, until: float) -> LoopResult:
        """:meth:`run`'s loop."""
        last = until + 0.5 * self.period  # the deadline k * period = until is the last one (float rounding)
        clock = self.clock
        sleep = self.sleep
        period = self.period
        spin = self.spin
        record = self.stats.record
        limit = self.max_consecutive_overruns
        self.last_status = 0
        t0 = clock() + self.start_delay
        k = 0.0  # index of the next deadline (float: exact, and allocation-free)
        ticks = 0.0
        consecutive = 0.0
        started = t0 - period  # start of the previous tick (the first tick's gap is one period + its lateness)
        while ticks < max_ticks:
            if self._stop:
                return LoopResult.STOPPED
            t = k * period  # the tick's time from the first deadline
            if t > last:
                return LoopResult.COMPLETED
            deadline = t0 + t
            remaining = deadline - clock() - spin
            if remaining > 0.0:
                sleep(remaining)
            now = clock()
            while now < deadline:
                now = clock()
            status = tick(t)
            end = clock()
            ticks += 1.0
            k += 1.0
            next_deadline = t0 + k * period
            missed = 0.0
            overrun = end > next_deadline
            if overrun:
                # The next tick runs once, late, for the latest deadline that has passed; the ones before it
                # are skipped and counted.
                missed = (end - next_deadline) // period
                k += missed
                consecutive += 1.0
            else:
                consecutive = 0.0
            record(now - deadline, end - now, missed, overrun, now - started)
            started = now
            if status != 0:
                self.last_status = status
                return LoopResult.TICK_STATUS
            if consecutive >= limit:
                return LoopResult.OVERRUN_LIMIT
        return LoopResult.COMPLETED

    def _run_feedback(self, tick: TickFn, max_ticks: float, until: float, wait: WaitFn) -> LoopResult:
        """:meth:`run`'s loop with ``tick_on="feedback"`` (see the module's docstring): :meth:`_run`'s, with the wait
        for the feedback in place of the sleep to the deadline, and the deadline grid moved by each completion."""
        last = until + 0.5 * self.period
        clock = self.clock
        period = self.period
        half = 0.5 * period
        margin = self.margin
        stats = self.stats
        record = stats.record
        limit = self.max_consecutive_overruns
        self.last_status = 0
        t0 = clock() + self.start_delay
        k = 0.0
        ticks = 0.0
        consecutive = 0.0
        started = t0 - period
        while ticks < max_ticks:
            if self._stop:
                return LoopResult.STOPPED
            t = k * period
            if t > last:
                return LoopResult.COMPLETED
            deadline = t0 + t
            completed = wait(deadline - half, deadline + margin)
            now = clock()
            if completed == completed:  # noqa: PLR0124 - not NaN: the feedback completed the cycle
                err = completed - deadline
                if err <= margin:  # a phase (+inf: complete, but no phase to follow): the grid follows it
                    if err < -half:  # noqa: PLR1730 - no max(): an argument tuple per tick
                        err = -half
                    shift = SLEW_GAIN * err
                    t0 += shift
                    deadline += shift
            elif self.stop_requested:  # the wait ended on a stop request
                return LoopResult.STOPPED
            else:
                stats.fallbacks += 1.0
            status = tick(t)
            end = clock()
            ticks += 1.0
            k += 1.0
            next_deadline = t0 + k * period
            missed = 0.0
            overrun = end > next_deadline
            if overrun:
                missed = (end - next_deadline) // period
                k += missed
                consecutive += 1.0
            else:
                consecutive = 0.0
            record(now - deadline, end - now, missed, overrun, now - started)
            started = now
            if status != 0:
                self.last_status = status
                return LoopResult.TICK_STATUS
            if consecutive >= limit:
                return LoopResult.OVERRUN_LIMIT
        return LoopResult.COMPLETED
