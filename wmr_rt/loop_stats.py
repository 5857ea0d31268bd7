"""Per-tick accounting of the fixed-rate loop: preallocated arrays on the hot path, a summary afterwards.

The scheduler writes each tick's wake lateness, step duration and missed periods into ``array('d')`` rings
(an index taken from a preallocated list of int objects, so the write allocates nothing) and keeps running
counters over all ticks; :meth:`LoopStats.summary` turns them into percentiles and a histogram, off the hot path.
"""

from __future__ import annotations

from array import array
from dataclasses import dataclass
from typing import Any

import numpy as np

#: Lateness thresholds counted over every tick [s].
THRESHOLDS = (100e-6, 500e-6)


class LoopStats:
    """Rings of the last ``capacity`` ticks plus counters over all ticks. Times in seconds."""

    def __init__(self, period: float, capacity: int = 1 << 20) -> None:
        if capacity < 1:
            raise ValueError(f"capacity must be >= 1, got {capacity}")
        self.period = period
        self.capacity = capacity
        self.lateness = array("d", bytes(8 * capacity))  # wake time - deadline
        self.duration = array("d", bytes(8 * capacity))  # time spent in the tick function
        self.missed = array("d", bytes(8 * capacity))  # deadlines skipped after this tick
        # Preallocated int objects used as ring indices: indexing with them allocates nothing. The list
        # iterator is rewound in place before it is exhausted (itertools.cycle would copy the list as it goes).
        self._slots = list(range(capacity))
        self._last = self._slots[-1]
        self._it: Any = iter(self._slots)  # a list_iterator (its __setstate__ rewinds it)
        self.reset()

    def reset(self) -> None:
        """Forget everything recorded."""
        self._it.__setstate__(0)
        self.ticks = 0.0  # float counters: an int above 256 would allocate on every increment
        self.missed_total = 0.0
        self.overruns = 0.0  # ticks whose step ended after the next deadline
        self.over_100us = 0.0
        self.over_500us = 0.0
        self.over_period = 0.0
        self.max_lateness = 0.0
        self.max_duration = 0.0
        self.max_gap = 0.0  # the longest time between the starts of two consecutive ticks
        self.last_lateness = 0.0
        self.last_duration = 0.0
        self.last_missed = 0.0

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
        if overrun:
            self.overruns += 1.0
        if lateness > THRESHOLDS[0]:
            self.over_100us += 1.0
            if lateness > THRESHOLDS[1]:
                self.over_500us += 1.0
                if lateness > self.period:
                    self.over_period += 1.0
        # Plain comparisons: a builtin max() call would cost an argument tuple per tick.
        if lateness > self.max_lateness:  # noqa: PLR1730
            self.max_lateness = lateness
        if duration > self.max_duration:  # noqa: PLR1730
            self.max_duration = duration
        if gap > self.max_gap:  # noqa: PLR1730
            self.max_gap = gap

    def recorded(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(lateness, duration, missed) of the ticks still in the rings, oldest first."""
        n = int(self.ticks)
        cap = self.capacity
        arrays = [np.frombuffer(a, dtype=np.float64) for a in (self.lateness, self.duration, self.missed)]
        if n <= cap:
            return (arrays[0][:n].copy(), arrays[1][:n].copy(), arrays[2][:n].copy())
        start = n % cap
        out = [np.concatenate([a[start:], a[:start]]) for a in arrays]
        return (out[0], out[1], out[2])

    def summary(self) -> LoopSummary:
        """Percentiles over the rings, counters over every tick."""
        lat, dur, _ = self.recorded()
        if lat.size == 0:
            nan = float("nan")
            pct = (nan, nan, nan, nan)
            dpct = pct
            hist: tuple[tuple[float, int], ...] = ()
        else:
            q = np.percentile(lat, [50, 99, 99.9])
            pct = (float(q[0]), float(q[1]), float(q[2]), float(lat.max()))
            dq = np.percentile(dur, [50, 99, 99.9])
            dpct = (float(dq[0]), float(dq[1]), float(dq[2]), float(dur.max()))
            edges = np.array([0, 10, 20, 50, 100, 200, 500, 1000, 2000, 5000, 10000, np.inf]) * 1e-6
            counts, _ = np.histogram(np.clip(lat, 0.0, None), bins=edges)
            hist = tuple((float(e), int(c)) for e, c in zip(edges[:-1], counts, strict=True))
        return LoopSummary(
            period=self.period,
            ticks=int(self.ticks),
            missed=int(self.missed_total),
            overruns=int(self.overruns),
            lateness_median=pct[0],
            lateness_p99=pct[1],
            lateness_p999=pct[2],
            lateness_max=max(pct[3], self.max_lateness) if lat.size else float("nan"),
            duration_median=dpct[0],
            duration_p99=dpct[1],
            duration_p999=dpct[2],
            duration_max=max(dpct[3], self.max_duration) if dur.size else float("nan"),
            over_100us=int(self.over_100us),
            over_500us=int(self.over_500us),
            over_period=int(self.over_period),
            histogram=hist,
            gap_max=self.max_gap,
        )


@dataclass(frozen=True)
class LoopSummary:
    """What the loop's timing looked like. Times in seconds; the histogram is (lower edge, count) of lateness."""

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

    def format(self) -> str:
        """A few human-readable lines."""

        def us(x: float) -> str:
            return f"{x * 1e6:8.1f}"

        lines = [
            f"loop: {self.ticks} ticks at {1.0 / self.period:.0f} Hz, {self.missed} missed periods, "
            f"{self.overruns} overruns",
            f"  wake lateness [us]  median {us(self.lateness_median)}  p99 {us(self.lateness_p99)}  "
            f"p99.9 {us(self.lateness_p999)}  max {us(self.lateness_max)}",
            f"  step duration [us]  median {us(self.duration_median)}  p99 {us(self.duration_p99)}  "
            f"p99.9 {us(self.duration_p999)}  max {us(self.duration_max)}",
            f"  late ticks: > 100 us {self.over_100us}, > 500 us {self.over_500us}, > 1 period {self.over_period}"
            f"; longest gap between ticks {self.gap_max * 1e3:.1f} ms",
        ]
        if self.histogram:
            cells = [f"{edge * 1e6:g}+: {count}" for edge, count in self.histogram if count]
            lines.append("  lateness histogram [us]: " + ", ".join(cells))
        return "\n".join(lines)
