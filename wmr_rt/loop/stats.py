"""Per-tick accounting of the fixed-rate loop: fixed-size histograms on the hot path, a summary afterwards.

The scheduler hands each tick's wake lateness, step duration and missed periods to :meth:`LoopStats.record`,
which keeps, over every tick of the run:

- counters (ticks, missed periods, overruns, late ticks above 100 us, 500 us and one period), running maxima and
  sums (for the means), and the longest gap between two ticks' starts;
- a log-linear histogram each of lateness and of step duration (:class:`_Histogram`): 64 linear bins per octave
  above 1 us (and 64 below it), up to 2^27 us (134 s), so a percentile read from it is within 1/128 (0.8 %) of
  the exact order statistic (within 8 ns below 1 us);
- the exact counts of the summary's coarse lateness histogram (0, 10, 20, 50 ... 10000 us edges);
- the last ``min(capacity, RECENT_MAX)`` ticks' raw values in small rings, for :meth:`LoopStats.recorded`;
- the feedback's age per wheel (:meth:`LoopStats.record_age`, from the control loop: the step's start less the receive
  time of the encoder estimate it used) in two more histograms of the same bins, and the ticks that the scheduler's
  ``tick_on = "feedback"`` wait started at its fallback instead of on the feedback (``fallbacks``, decision D85).

Memory is fixed whatever the run's length: 0.29 MiB measured with tracemalloc (the histograms 29 KiB: 2 x 29 x 64
bins of 8 bytes; the recent rings of 4096 ticks 96 KiB and their 4096 index objects the rest), where per-tick
arrays sized for a long run (the scheduler's 2^20 ticks) took 65.5 MiB, every byte of it locked in RAM by
``mlockall`` (decision D45). Writes index preallocated arrays with small ints (or preallocated int objects) and
floats only, so :meth:`LoopStats.record` allocates nothing (about 0.4 to 0.6 us a tick on this machine for both
histograms); :meth:`LoopStats.summary` computes the percentiles from the histograms off the hot path.
"""

from __future__ import annotations

import math
from array import array
from dataclasses import dataclass
from typing import Any

import numpy as np

#: Lateness thresholds counted over every tick [s].
THRESHOLDS = (100e-6, 500e-6)
#: The longest window of raw per-tick values kept for :meth:`LoopStats.recorded` (a ``capacity`` above it is cut).
RECENT_MAX = 4096
#: Lower edges [s] of the summary's coarse lateness histogram (its last bin is open-ended).
COARSE_EDGES = (0.0, 10e-6, 20e-6, 50e-6, 100e-6, 200e-6, 500e-6, 1000e-6, 2000e-6, 5000e-6, 10000e-6)

_log2 = math.log2
_SUB = 64  # linear bins per octave
_BASE = 1e-6  # [s] the top of the first (linear) row
_ROWS = 29  # row 0: [0, 1 us); row r >= 1: [2^(r-1), 2^r) us; the top row also takes everything above it
_TOP = _ROWS - 1
_LOW = [0.0] + [_BASE * 2.0 ** (r - 1) for r in range(1, _ROWS)]  # each row's lower edge [s]
_SCALE = [_SUB / _BASE] + [_SUB / (_BASE * 2.0 ** (r - 1)) for r in range(1, _ROWS)]  # bins per second in a row
_INV_BASE = 1.0 / _BASE
_HIGH = _BASE * 2.0 ** (_ROWS - 1)  # [s] the top row's upper edge (134 s)
_LAST_BIN = _SUB - 1
_SCALE0 = _SCALE[0]  # row 0 (below 1 us; its lower edge is 0): bins per second
_OVER_100US, _OVER_500US = THRESHOLDS  # module constants: no tuple subscript per tick


class _Histogram:
    """Counts of a non-negative quantity [s] in log-linear bins: allocation-free :meth:`add`, percentiles off it."""

    def __init__(self) -> None:
        self.rows = [array("d", bytes(8 * _SUB)) for _ in range(_ROWS)]

    def reset(self) -> None:
        for row in self.rows:
            row[:] = array("d", bytes(8 * _SUB))

    def add(self, x: float) -> None:
        """Count ``x`` (negative values count as 0, values beyond the top row in its last bin)."""
        if x < _BASE:
            r = 0
            if x < 0.0:  # noqa: PLR1730 - no max(): an argument tuple per call
                x = 0.0
        elif x < _HIGH:
            r = int(_log2(x * _INV_BASE)) + 1  # a small int (cached): 1 .. 28
        else:  # beyond the top row, infinite or NaN: its last bin
            self.rows[_TOP][_LAST_BIN] += 1.0
            return
        i = int((x - _LOW[r]) * _SCALE[r])  # a small int: 0 .. 63
        # log2 may round across an octave's edge: the bin index then falls just outside its row.
        if i > _LAST_BIN:
            i = _LAST_BIN
        elif i < 0:
            i = 0
        self.rows[r][i] += 1.0

    def counts(self) -> np.ndarray:
        """All bins in ascending order."""
        return np.concatenate([np.frombuffer(row, dtype=np.float64) for row in self.rows])

    @staticmethod
    def centres() -> np.ndarray:
        """The middle of every bin [s], in :meth:`counts` order."""
        return np.concatenate([_LOW[r] + (np.arange(_SUB) + 0.5) / _SCALE[r] for r in range(_ROWS)])

    def percentiles(self, qs: list[float], lo: float, hi: float) -> list[float]:
        """The ``qs`` percentiles (as numpy's default, the order statistic at rank q/100 (n-1)), each the middle
        of the bin holding it, kept within the exact extremes [lo, hi]."""
        counts = self.counts()
        cum = np.cumsum(counts)
        n = cum[-1]
        if n <= 0:
            return [float("nan")] * len(qs)
        mid = self.centres()
        out = []
        for q in qs:
            rank = math.floor(q / 100.0 * (n - 1.0))  # 0-based
            k = int(np.searchsorted(cum, rank + 1.0))  # first bin whose cumulative count exceeds the rank
            out.append(float(min(max(mid[min(k, mid.size - 1)], lo), hi)))
        return out


class LoopStats:
    """Fixed-size accounting of every tick (see the module's docstring for what and how much). Times in seconds.

    ``capacity`` is the window of raw per-tick values :meth:`recorded` returns, at most :data:`RECENT_MAX`; the
    figures of :meth:`summary` cover every tick whatever it is.
    """

    def __init__(self, period: float, capacity: int = RECENT_MAX) -> None:
        if capacity < 1:
            raise ValueError(f"capacity must be >= 1, got {capacity}")
        self.period = period
        self.capacity = min(capacity, RECENT_MAX)
        cap = self.capacity
        self.lateness = array("d", bytes(8 * cap))  # wake time - deadline (the last `capacity` ticks)
        self.duration = array("d", bytes(8 * cap))  # time spent in the tick function
        self.missed = array("d", bytes(8 * cap))  # deadlines skipped after this tick
        # Preallocated int objects used as ring indices: indexing with them allocates nothing. The list
        # iterator is rewound in place before it is exhausted (itertools.cycle would copy the list as it goes).
        self._slots = list(range(cap))
        self._last = self._slots[-1]
        self._it: Any = iter(self._slots)  # a list_iterator (its __setstate__ rewinds it)
        self._lat_hist = _Histogram()
        self._dur_hist = _Histogram()
        self._lat_rows = self._lat_hist.rows
        self._dur_rows = self._dur_hist.rows
        self._age_right = _Histogram()  # the feedback's age, per wheel (record_age)
        self._age_left = _Histogram()
        self._add_age_right = self._age_right.add  # bound once: no method object per tick
        self._add_age_left = self._age_left.add
        self._coarse = array("d", bytes(8 * len(COARSE_EDGES)))
        self.reset()

    def reset(self) -> None:
        """Forget everything recorded."""
        self._it.__setstate__(0)
        self._lat_hist.reset()
        self._dur_hist.reset()
        self._age_right.reset()
        self._age_left.reset()
        self._coarse[:] = array("d", bytes(8 * len(COARSE_EDGES)))
        self.ticks = 0.0  # float counters: an int above 256 would allocate on every increment
        self.missed_total = 0.0
        self.overruns = 0.0  # ticks whose step ended after the next deadline
        self.over_100us = 0.0
        self.over_500us = 0.0
        self.over_period = 0.0
        self.max_lateness = 0.0
        self.max_duration = 0.0
        self.min_lateness = math.inf
        self.min_duration = math.inf
        self.sum_lateness = 0.0
        self.sum_duration = 0.0
        self.max_gap = 0.0  # the longest time between the starts of two consecutive ticks
        self.last_lateness = 0.0
        self.last_duration = 0.0
        self.last_missed = 0.0
        self.fallbacks = 0.0  # tick_on = "feedback": ticks started at the fallback, the feedback not complete (D85)
        self.ages = 0.0  # ticks whose feedback age was recorded
        self.max_age_right = self.max_age_left = 0.0
        self.min_age_right = self.min_age_left = math.inf

    def record(self, lateness: float, duration: float, missed: float, overrun: bool, gap: float = 0.0) -> None:
        """Account one tick (hot path: no allocation); ``gap`` is the time since the previous tick started."""
        it = self._it
        i = next(it)
        if i is self._last:
            it.__setstate__(0)
        self.lateness[i] = lateness
        self.duration[i] = duration
        self.missed[i] = missed
        self.last_lateness = lateness
        self.last_duration = duration
        self.last_missed = missed
        self.ticks += 1.0
        self.missed_total += missed
        self.sum_lateness += lateness
        self.sum_duration += duration
        if overrun:
            self.overruns += 1.0
        if lateness > _OVER_100US:
            self.over_100us += 1.0
            if lateness > _OVER_500US:
                self.over_500us += 1.0
                if lateness > self.period:
                    self.over_period += 1.0
        # Plain comparisons: a builtin max() call would cost an argument tuple per tick.
        if lateness > self.max_lateness:  # noqa: PLR1730
            self.max_lateness = lateness
        if lateness < self.min_lateness:  # noqa: PLR1730
            self.min_lateness = lateness
        if duration > self.max_duration:  # noqa: PLR1730
            self.max_duration = duration
        if duration < self.min_duration:  # noqa: PLR1730
            self.min_duration = duration
        if gap > self.max_gap:  # noqa: PLR1730
            self.max_gap = gap
        # Both histograms' bins, inline (a method call per value would double the cost of this function); the
        # same bins as _Histogram.add. Row 0 starts at 0 s, so its bin is x * scale (0 for x <= 0, and NaN falls
        # through both comparisons to the top row's last bin).
        x = lateness
        if x < _BASE:
            j = int(x * _SCALE0) if x > 0.0 else 0
            if j > _LAST_BIN:  # noqa: PLR1730
                j = _LAST_BIN
            self._lat_rows[0][j] += 1.0
        elif x < _HIGH:
            r = int(_log2(x * _INV_BASE)) + 1  # a small int (cached): 1 .. 28
            j = int((x - _LOW[r]) * _SCALE[r])
            # log2 may round across an octave's edge: the bin index then falls just outside its row.
            if j > _LAST_BIN:
                j = _LAST_BIN
            elif j < 0:
                j = 0
            self._lat_rows[r][j] += 1.0
        else:  # beyond the top row, infinite or NaN
            self._lat_rows[_TOP][_LAST_BIN] += 1.0
        x = duration
        if x < _BASE:
            j = int(x * _SCALE0) if x > 0.0 else 0
            if j > _LAST_BIN:  # noqa: PLR1730
                j = _LAST_BIN
            self._dur_rows[0][j] += 1.0
        elif x < _HIGH:
            r = int(_log2(x * _INV_BASE)) + 1
            j = int((x - _LOW[r]) * _SCALE[r])
            if j > _LAST_BIN:
                j = _LAST_BIN
            elif j < 0:
                j = 0
            self._dur_rows[r][j] += 1.0
        else:
            self._dur_rows[_TOP][_LAST_BIN] += 1.0
        # The coarse histogram's bin, by comparisons from the bottom (a normal tick takes one to four).
        if lateness < 10e-6:
            b = 0
        elif lateness < 20e-6:
            b = 1
        elif lateness < 50e-6:
            b = 2
        elif lateness < 100e-6:
            b = 3
        elif lateness < 200e-6:
            b = 4
        elif lateness < 500e-6:
            b = 5
        elif lateness < 1000e-6:
            b = 6
        elif lateness < 2000e-6:
            b = 7
        elif lateness < 5000e-6:
            b = 8
        elif lateness < 10000e-6:
            b = 9
        else:
            b = 10
        self._coarse[b] += 1.0

    def record_age(self, right: float, left: float) -> None:
        """Account one step's feedback age per wheel [s] (hot path: no allocation; NaN, no estimate yet: not
        counted). A frame received between the tick's start and its poll has a small negative age (counted as 0 in
        the histograms; the minimum keeps it)."""
        if right != right or left != left:  # noqa: PLR0124 - NaN (math.isnan: a call per value)
            return
        self.ages += 1.0
        self._add_age_right(right)
        self._add_age_left(left)
        if right > self.max_age_right:  # noqa: PLR1730 - no max(): an argument tuple per call
            self.max_age_right = right
        if right < self.min_age_right:  # noqa: PLR1730
            self.min_age_right = right
        if left > self.max_age_left:  # noqa: PLR1730
            self.max_age_left = left
        if left < self.min_age_left:  # noqa: PLR1730
            self.min_age_left = left

    def recorded(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(lateness, duration, missed) of the last ``capacity`` ticks (at most :data:`RECENT_MAX`), oldest
        first. For every tick's figures use :meth:`summary`, or the flight log's telemetry."""
        n = int(self.ticks)
        cap = self.capacity
        arrays = [np.frombuffer(a, dtype=np.float64) for a in (self.lateness, self.duration, self.missed)]
        if n <= cap:
            return (arrays[0][:n].copy(), arrays[1][:n].copy(), arrays[2][:n].copy())
        start = n % cap
        out = [np.concatenate([a[start:], a[:start]]) for a in arrays]
        return (out[0], out[1], out[2])

    def summary(self) -> LoopSummary:
        """Percentiles from the histograms, counters, extremes and means over every tick."""
        nan = float("nan")
        n = self.ticks
        hist: tuple[tuple[float, int], ...] = ()
        if n == 0.0:
            pct = dpct = [nan, nan, nan]
            lat_max = dur_max = lat_mean = dur_mean = nan
        else:
            pct = self._lat_hist.percentiles([50, 99, 99.9], self.min_lateness, self.max_lateness)
            dpct = self._dur_hist.percentiles([50, 99, 99.9], self.min_duration, self.max_duration)
            lat_max, dur_max = self.max_lateness, self.max_duration
            lat_mean, dur_mean = self.sum_lateness / n, self.sum_duration / n
            hist = tuple((e, int(c)) for e, c in zip(COARSE_EDGES, self._coarse, strict=True))
        age_r = age_l = [nan, nan]
        if self.ages > 0.0:
            age_r = self._age_right.percentiles([50, 99], max(self.min_age_right, 0.0), self.max_age_right)
            age_l = self._age_left.percentiles([50, 99], max(self.min_age_left, 0.0), self.max_age_left)
        return LoopSummary(
            period=self.period,
            ticks=int(n),
            missed=int(self.missed_total),
            overruns=int(self.overruns),
            lateness_median=pct[0],
            lateness_p99=pct[1],
            lateness_p999=pct[2],
            lateness_max=lat_max,
            duration_median=dpct[0],
            duration_p99=dpct[1],
            duration_p999=dpct[2],
            duration_max=dur_max,
            over_100us=int(self.over_100us),
            over_500us=int(self.over_500us),
            over_period=int(self.over_period),
            histogram=hist,
            gap_max=self.max_gap,
            lateness_mean=lat_mean,
            duration_mean=dur_mean,
            fallbacks=int(self.fallbacks),
            age_right_median=age_r[0],
            age_right_p99=age_r[1],
            age_right_max=self.max_age_right if self.ages > 0.0 else nan,
            age_left_median=age_l[0],
            age_left_p99=age_l[1],
            age_left_max=self.max_age_left if self.ages > 0.0 else nan,
        )


@dataclass(frozen=True)
class LoopSummary:
    """What the loop's timing looked like over every tick. Times in seconds; the histogram is (lower edge, count)
    of lateness. Percentiles come from the log-linear histograms (within 0.8 % of the exact order statistic),
    extremes and means are exact."""

    period: float
    ticks: int
    missed: int
    overruns: int
    lateness_median: float
    lateness_p99: float
    lateness_p999: float
    lateness_max: float
    duration_median: float
    duration_p99: float
    duration_p999: float
    duration_max: float
    over_100us: int
    over_500us: int
    over_period: int
    histogram: tuple[tuple[float, int], ...]
    gap_max: float = 0.0  # the longest time between two consecutive ticks' starts: the loop's worst stall + 1 period
    lateness_mean: float = float("nan")
    duration_mean: float = float("nan")
    fallbacks: int = 0  # tick_on = "feedback": ticks started at the fallback (the feedback incomplete), D85
    # The feedback's age per wheel [s]: the step's start less the receive time of the estimate it used (negative
    # ages, a frame received during the tick's poll, count as 0 in the percentiles). NaN: not measured.
    age_right_median: float = float("nan")
    age_right_p99: float = float("nan")
    age_right_max: float = float("nan")
    age_left_median: float = float("nan")
    age_left_p99: float = float("nan")
    age_left_max: float = float("nan")

    def format(self) -> str:
        """A few human-readable lines."""

        def us(x: float) -> str:
            return f"{x * 1e6:8.1f}"

        lines = [
            f"loop: {self.ticks} ticks at {1.0 / self.period:.0f} Hz, {self.missed} missed periods, "
            f"{self.overruns} overruns",
            f"  wake lateness [us]  median {us(self.lateness_median)}  p99 {us(self.lateness_p99)}  "
            f"p99.9 {us(self.lateness_p999)}  max {us(self.lateness_max)}  mean {us(self.lateness_mean)}",
            f"  step duration [us]  median {us(self.duration_median)}  p99 {us(self.duration_p99)}  "
            f"p99.9 {us(self.duration_p999)}  max {us(self.duration_max)}  mean {us(self.duration_mean)}",
            f"  late ticks: > 100 us {self.over_100us}, > 500 us {self.over_500us}, > 1 period {self.over_period}"
            f"; longest gap between ticks {self.gap_max * 1e3:.1f} ms",
        ]
        if self.age_right_median == self.age_right_median:  # measured (not NaN)
            lines.append(
                f"  feedback age [us]   right median {us(self.age_right_median)}  p99 {us(self.age_right_p99)}  "
                f"max {us(self.age_right_max)}; left median {us(self.age_left_median)}  p99 {us(self.age_left_p99)}"
                f"  max {us(self.age_left_max)}"
                + (f"; {self.fallbacks} ticks at the feedback wait's fallback" if self.fallbacks else "")
            )
        if self.histogram:
            cells = [f"{edge * 1e6:g}+: {count}" for edge, count in self.histogram if count]
            lines.append("  lateness histogram [us]: " + ", ".join(cells))
        return "\n".join(lines)
