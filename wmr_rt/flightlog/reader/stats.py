"""Streaming estimators for the whole-run statistics of ``log info --full``: memory flat in the file's size.

:class:`LogHistogram` keeps a value's count, sum, minimum and maximum exactly and its distribution in fixed,
log-spaced bins (both signs, and a zero bin), so a percentile is read to a stated resolution: within
:data:`RELATIVE` (1 %) of the order statistic it estimates, or :data:`FLOOR` absolute for magnitudes below the
floor. The bins cover ``FLOOR`` to ``CEILING`` in the value's unit (µs for the times ``info --full`` prints);
beyond the ceiling a value falls into the last bin, which reads as the exact maximum (minimum): unresolved. About 2,800
int64 counters (22 kB) per estimator, whatever the run's length.
"""

from __future__ import annotations

import math

import numpy as np

#: The bins' ratio: a bin spans 2 %, so its geometric centre is within 1 % of any value in it.
RATIO = 1.02
#: The stated resolution of a percentile read from the bins (relative).
RELATIVE = math.sqrt(RATIO) - 1.0  # 0.995 %
#: Magnitudes below this fall into the zero bin (read as 0, or the exact minimum/maximum): absolute resolution.
FLOOR = 1e-2
#: The largest magnitude binned; larger ones fall into the last bin.
CEILING = 1e10
_N = math.ceil(math.log(CEILING / FLOOR) / math.log(RATIO))
_LOG_R = math.log(RATIO)


class LogHistogram:
    """A value's exact count, sum, min and max and its percentiles at bin resolution (see the module)."""

    def __init__(self) -> None:
        # Bins: 0.._N-1 negative (most negative first), _N the zero bin, _N+1..2_N positive (smallest first).
        self.counts = np.zeros(2 * _N + 1, np.int64)
        self.n = 0
        self.total = 0.0
        self.min = math.inf
        self.max = -math.inf

    def add(self, values: np.ndarray) -> None:
        """Add a batch of values (NaN and infinities are left out)."""
        v = np.asarray(values, dtype=np.float64)
        v = v[np.isfinite(v)]
        if not v.size:
            return
        self.n += int(v.size)
        self.total += float(v.sum())
        self.min = min(self.min, float(v.min()))
        self.max = max(self.max, float(v.max()))
        mag = np.abs(v)
        small = mag < FLOOR
        k = np.zeros(v.size, np.int64)
        big = ~small
        k[big] = np.minimum(np.floor(np.log(mag[big] / FLOOR) / _LOG_R).astype(np.int64), _N - 1)
        idx = np.where(small, _N, np.where(v > 0, _N + 1 + k, _N - 1 - k))
        self.counts += np.bincount(idx, minlength=self.counts.size)

    @property
    def mean(self) -> float:
        """The exact mean (NaN: no value)."""
        return self.total / self.n if self.n else math.nan

    def _center(self, b: int) -> float:
        if b == _N:
            return 0.0
        k = b - _N - 1 if b > _N else _N - 1 - b
        c = float(FLOOR * RATIO ** (k + 0.5))
        return c if b > _N else -c

    def percentile(self, p: float) -> float:
        """The ``p``-th percentile (0-100): the order statistic of rank ``floor(p/100 (n-1))`` (numpy's
        ``method="lower"``) to within :data:`RELATIVE`, or :data:`FLOOR` absolute below the floor; clamped to the
        exact min and max (so a constant value reads exactly). NaN: no value."""
        if not self.n:
            return math.nan
        rank = math.floor(p / 100.0 * (self.n - 1))
        b = int(np.searchsorted(np.cumsum(self.counts), rank, side="right"))
        if b in (0, self.counts.size - 1):  # beyond the ceiling: unresolved, read as the exact extreme
            return self.min if b == 0 else self.max
        return min(max(self._center(b), self.min), self.max)

    def count_above(self, threshold: float) -> int:
        """Values above ``threshold``, at bin resolution: exact but for values in the bin that holds the threshold
        (within 2 % of it), counted by the bin's centre."""
        if not self.n or threshold >= self.max:
            return 0
        if threshold < self.min:
            return self.n
        centers = np.array([self._center(b) for b in range(self.counts.size)])
        return int(self.counts[centers > threshold].sum())

    def steps_over(self, period: float) -> int:
        """``sum(max(round(v / period) - 1, 0))`` over the values (the periods a tick interval skipped), at bin
        resolution: exact but for intervals within 1 % of a half-period boundary."""
        if not self.n or period <= 0:
            return 0
        nz = np.flatnonzero(self.counts)
        centers = np.array([min(max(self._center(int(b)), self.min), self.max) for b in nz])
        skipped = np.maximum(np.round(centers / period) - 1, 0)
        return int((skipped * self.counts[nz]).sum())
