"""``[trajectory] kind = "file"``: a reference path read from a CSV file of waypoints, fitted once at configure time.

Two kinds of file, told apart by their header row:

- ``t,x,y`` (timed waypoints, s and m): the reference passes through every (x, y) at its t. The curve is the
  rest-to-rest cubic spline of each coordinate in t (:func:`wmr_rt.path.spline.rest_to_rest_spline`): C2, zero velocity
  and acceleration at the first and the last row. A file whose spline exceeds ``max_speed`` (|h_d'|, sampled
  densely on each segment) or ``max_accel`` (|h_d''|, exact: it is linear on a segment) is refused, naming the row
  where the segment starts.
- ``x,y`` (untimed waypoints, m): the geometric path is the natural cubic spline of each coordinate in the chord
  length; a speed profile along its arc length (:func:`speed_profile`) respects ``max_speed``, a tangential
  acceleration of :data:`TANGENTIAL_SHARE` ``max_accel`` and a centripetal one (curvature x speed^2) of
  :data:`NORMAL_SHARE` ``max_accel`` (so |h_d''| <= max_accel), from rest to rest. The path is then sampled at the
  profile's times (every :data:`KNOT_DT`, and at every waypoint) and fitted by the same rest-to-rest spline in t
  as a timed file; if that fit still exceeds a limit somewhere, its time is stretched until it does not.

Before its first time the reference holds the first point, after its last time the last point, with zero
derivatives (C2 there too). Lines that are blank or start with ``#`` are skipped; rows are the file's line numbers.
Every refusal is a :class:`ConfigError` of one line naming the file and the row.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

from wmr_rt.config.loader import ConfigError, read_bounded
from wmr_rt.path.spline import (
    natural_spline,
    peak_accel_per_segment,
    peak_speed_per_segment,
    rest_to_rest_spline,
)

F64 = NDArray[np.float64]

MAX_CSV_BYTES = 1 << 20  # as a TOML configuration: 1 MiB, some 40 000 waypoints
MAX_ROWS = 50_000
MAX_COORDINATE = 1e6  # [m], as the positions of [trajectory] and [initial]
MAX_TIME = 1e6  # [s]
MIN_POINTS = 2  # the rest-to-rest spline needs two points (a straight rest-to-rest move); so does a path
DUPLICATE_DISTANCE = 1e-6  # [m]: consecutive untimed waypoints closer than this are the same point
#: Shares of max_accel the untimed profile gives the tangential and the centripetal acceleration
#: (0.6^2 + 0.8^2 = 1: together they stay within max_accel).
TANGENTIAL_SHARE = 0.6
NORMAL_SHARE = 0.8
PROFILE_MARGIN = 0.9  # the profile aims at this fraction of the limits, the fit's margin
RAMP_TIME = 0.5  # [s] from rest to the full tangential acceleration of an untimed path (constant jerk)
KNOT_DT = 0.1  # [s] between the knots of an untimed path's time-parametrised spline (besides its waypoints)
PROFILE_STEP = 0.01  # [m] of arc length between the profile's samples (coarser on a long path)
MAX_PROFILE_SAMPLES = 200_000
SPEED_SAMPLES = 32  # samples per segment where the speed of a spline is checked
_TOLERANCE = 1e-9  # relative, on the limits (rounding)


@dataclass(frozen=True)
class PathSpline:
    """A fitted file trajectory: knots ``t_0 < ... < t_S`` [s] and per-segment coefficients ``[a, b, c, d]`` of x
    and y (arrays (S, 4)): ``q(t) = a + b tau + c tau^2 + d tau^3``, ``tau = t - t_k``."""

    source: str  # the CSV file
    timed: bool
    knots: F64
    coef_x: F64
    coef_y: F64
    waypoints: F64  # (n, 2) [m]
    waypoint_times: F64  # (n,) [s]: when the reference passes each waypoint
    peak_speed: float  # [m/s], sampled
    peak_accel: float  # [m/s^2], exact

    @property
    def duration(self) -> float:
        """The time of the last point [s]: from then on the reference holds it."""
        return float(self.knots[-1])

    @property
    def coefficients(self) -> F64:
        """(S, 4, 2): the coefficients of x and y side by side."""
        return np.stack([self.coef_x, self.coef_y], axis=2)


def _lines(text: str) -> list[str]:
    """The file's lines as an editor numbers them: split at LF only (CR LF too), never at the other characters
    ``str.splitlines`` breaks at (a form feed, U+2028, ...), which would shift every row after them."""
    return [line[:-1] if line.endswith("\r") else line for line in text.split("\n")]


def _what(cells: list[str]) -> str:
    """A row that is not the header, described without quoting it (an error never shows a file's content)."""
    return f"a row of {len(cells)} cell{'s' if len(cells) != 1 else ''}, not that header"


def read_text(path: Path) -> str:
    """The file's text, bounded in size (:func:`~wmr_rt.config.loader.read_bounded`, as ``read_toml``); problems
    are a :class:`ConfigError` naming it."""
    raw = read_bounded(path, "a trajectory file", "a CSV file", MAX_CSV_BYTES)
    try:
        return raw.decode("utf-8-sig")  # a spreadsheet's byte-order mark is not a cell
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{path}: not UTF-8 text ({exc.reason})") from None


_HEADERS = {("t", "x", "y"): True, ("x", "y"): False}


def parse_waypoints(text: str, source: str) -> tuple[bool, F64, list[int]]:
    """The rows of a waypoint file: whether it is timed, the numbers (n, 3) ``t, x, y`` or (n, 2) ``x, y``, and each
    row's line number. Checks the header, the column count, the numbers and their ranges, and, for a timed file,
    that time strictly increases from t >= 0; refusals name ``source`` and the row."""
    header: tuple[str, ...] | None = None
    header_line = 0
    rows: list[list[float]] = []
    lines: list[int] = []
    for lineno, line in enumerate(_lines(text), start=1):
        stripped = line.strip()
        if not stripped or stripped.startswith("#"):
            continue
        cells = [c.strip() for c in stripped.split(",")]
        if header is None:
            key = tuple(c.lower() for c in cells)
            if key not in _HEADERS:
                raise ConfigError(
                    f"{source}: row {lineno}: expected the header 't,x,y' (timed waypoints) or 'x,y' (untimed), "
                    f"got {_what(cells)}"
                )
            header = key
            header_line = lineno
            continue
        if len(cells) != len(header):
            raise ConfigError(
                f"{source}: row {lineno}: expected {len(header)} columns ({', '.join(header)}), got {len(cells)}"
            )
        if len(rows) >= MAX_ROWS:
            raise ConfigError(f"{source}: row {lineno}: more than {MAX_ROWS} waypoints")
        values: list[float] = []
        for name, cell in zip(header, cells, strict=True):
            try:
                v = float(cell)
            except ValueError:
                why = "empty" if not cell else "not a number"  # never the cell itself: an error quotes no file content
                raise ConfigError(f"{source}: row {lineno}: column {name}: {why}") from None
            if not math.isfinite(v):
                raise ConfigError(f"{source}: row {lineno}: column {name}: must be finite, got {v!r}")
            limit = MAX_TIME if name == "t" else MAX_COORDINATE
            lo = 0.0 if name == "t" else -limit
            if not lo <= v <= limit:
                unit = "s" if name == "t" else "m"
                raise ConfigError(
                    f"{source}: row {lineno}: column {name}: must be in [{lo:g}, {limit:g}] {unit}, got {v:g}"
                )
            values.append(v)
        if header == ("t", "x", "y") and rows and not values[0] > rows[-1][0]:
            raise ConfigError(
                f"{source}: row {lineno}: time {values[0]:.15g} s is not after {rows[-1][0]:.15g} s (row {lines[-1]}): "
                "time must strictly increase"
            )
        rows.append(values)
        lines.append(lineno)
    if header is None:
        raise ConfigError(
            f"{source}: row 1: expected the header 't,x,y' (timed waypoints) or 'x,y' (untimed): the file has no rows"
        )
    timed = _HEADERS[header]
    if len(rows) < MIN_POINTS:
        last = lines[-1] if lines else header_line
        raise ConfigError(
            f"{source}: row {last}: {len(rows)} waypoint row{'s' if len(rows) != 1 else ''} up to the end of the file,"
            f" at least {MIN_POINTS} needed (the spline starts at rest at the first and ends at rest at the last)"
        )
    return timed, np.array(rows, dtype=np.float64), lines


def _segment_rows(n_points: int, lines: list[int]) -> list[int]:
    """The row each segment of a rest-to-rest spline over ``n_points`` points starts at (its free knots split the
    first and the last interval)."""
    if n_points == 2:
        return [lines[0]] * 3
    return [lines[0], lines[0], *lines[1:-1], lines[-2]]


def check_limits(
    sp_knots: F64, coef: F64, rows: list[int], max_speed: float, max_accel: float, source: str
) -> tuple[float, float]:
    """Refuse the first segment whose speed or acceleration exceeds the limits (naming its row); return the peaks."""
    speed = peak_speed_per_segment(sp_knots, coef, SPEED_SAMPLES)
    accel = peak_accel_per_segment(sp_knots, coef)
    bad_v = np.flatnonzero(speed > max_speed * (1.0 + _TOLERANCE))
    bad_a = np.flatnonzero(accel > max_accel * (1.0 + _TOLERANCE))
    first_v = int(bad_v[0]) if bad_v.size else len(rows)
    first_a = int(bad_a[0]) if bad_a.size else len(rows)
    first = min(first_v, first_a)
    if first < len(rows):
        what = (
            f"speed {speed[first]:.4g} m/s, above max_speed {max_speed:g} m/s"
            if first == first_v
            else f"acceleration {accel[first]:.4g} m/s^2, above max_accel {max_accel:g} m/s^2"
        )
        raise ConfigError(
            f"{source}: row {rows[first]}: the segment from this row to the next reaches {what} "
            "(the fitted spline starts and ends at rest: give more time)"
        )
    return float(np.max(speed)), float(np.max(accel))


def fit_timed(data: F64, lines: list[int], max_speed: float, max_accel: float, source: str) -> PathSpline:
    """The spline of a timed file, refused if it exceeds a limit."""
    t = data[:, 0]
    xy = data[:, 1:3]
    knots, coef = rest_to_rest_spline(t, xy)
    rows = _segment_rows(len(t), lines)
    v_pk, a_pk = check_limits(knots, coef, rows, max_speed, max_accel, source)
    return PathSpline(source, True, knots, coef[:, :, 0].copy(), coef[:, :, 1].copy(), xy.copy(), t.copy(), v_pk, a_pk)


@dataclass(frozen=True)
class Profile:
    """An untimed path sampled along its arc length: samples' chord parameter u, arc length s [m], speed v [m/s]
    and time t [s]."""

    u: F64
    s: F64
    v: F64
    t: F64


def speed_profile(u_knots: F64, coef: F64, max_speed: float, max_accel: float, step: float = PROFILE_STEP) -> Profile:
    """The speed along the path ``coef`` (natural spline in the chord length u, (S, 4, 2)): forward and backward
    passes of constant tangential acceleration between samples, capped by max_speed and by the curvature
    (v^2 kappa <= NORMAL_SHARE max_accel), from rest to rest."""
    chord = np.diff(u_knots)
    total = float(u_knots[-1] - u_knots[0])
    step = max(step, total / MAX_PROFILE_SAMPLES)
    per = np.maximum(8, np.ceil(chord / step).astype(np.int64))
    parts = [np.linspace(u_knots[k], u_knots[k + 1], int(per[k]) + 1)[:-1] for k in range(len(chord))]
    u = np.concatenate([*parts, u_knots[-1:]])
    seg = np.clip(np.searchsorted(u_knots, u, side="right") - 1, 0, len(chord) - 1)
    tau = u - u_knots[seg]
    b, c, d = coef[seg, 1, :], coef[seg, 2, :], coef[seg, 3, :]
    d1 = b + tau[:, None] * (2.0 * c + 3.0 * tau[:, None] * d)
    d2 = 2.0 * c + 6.0 * tau[:, None] * d
    norm1 = np.hypot(d1[:, 0], d1[:, 1])
    cross = np.abs(d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0])
    with np.errstate(divide="ignore", invalid="ignore"):
        kappa = np.where(norm1 > 0.0, cross / np.maximum(norm1, 1e-300) ** 3, np.inf)
    # Arc length by Simpson's rule on each sample interval (|P'| at both ends and at the middle).
    mid = 0.5 * (u[:-1] + u[1:])
    mseg = np.clip(np.searchsorted(u_knots, mid, side="right") - 1, 0, len(chord) - 1)
    mtau = mid - u_knots[mseg]
    md1 = coef[mseg, 1, :] + mtau[:, None] * (2.0 * coef[mseg, 2, :] + 3.0 * mtau[:, None] * coef[mseg, 3, :])
    mnorm = np.hypot(md1[:, 0], md1[:, 1])
    ds = np.diff(u) * (norm1[:-1] + 4.0 * mnorm + norm1[1:]) / 6.0
    s = np.concatenate([[0.0], np.cumsum(ds)])
    v_top = PROFILE_MARGIN * max_speed
    a_t = PROFILE_MARGIN * TANGENTIAL_SHARE * max_accel
    a_n = PROFILE_MARGIN * NORMAL_SHARE * max_accel
    with np.errstate(divide="ignore"):
        cap = np.minimum(v_top, np.sqrt(a_n / kappa))
    # Leave and reach rest at constant jerk j (a = j t, v = j t^2 / 2, s = j t^3 / 6: v = j^(1/3) (6 s)^(2/3) / 2), so
    # that the acceleration starts and ends at zero as the spline's does; full a_t after RAMP_TIME.
    ramp = 0.5 * (a_t / RAMP_TIME) ** (1.0 / 3.0)
    cap = np.minimum(cap, ramp * np.cbrt(6.0 * np.minimum(s, s[-1] - s)) ** 2)
    cap[0] = cap[-1] = 0.0
    vv = cap.tolist()
    dss = ds.tolist()
    n = len(vv)
    two_a = 2.0 * a_t
    for k in range(n - 1):  # accelerate from rest
        reach = math.sqrt(vv[k] * vv[k] + two_a * dss[k])
        vv[k + 1] = min(vv[k + 1], reach)
    for k in range(n - 2, -1, -1):  # decelerate to rest
        reach = math.sqrt(vv[k + 1] * vv[k + 1] + two_a * dss[k])
        vv[k] = min(vv[k], reach)
    v = np.array(vv)
    vsum = v[:-1] + v[1:]
    dt = np.where(vsum > 0.0, 2.0 * ds / np.where(vsum > 0.0, vsum, 1.0), 0.0)  # constant acceleration between
    t = np.concatenate([[0.0], np.cumsum(dt)])
    return Profile(u=u, s=s, v=v, t=t)


def _position_at(prof: Profile, u_knots: F64, coef: F64, times: F64) -> F64:
    """The path's points at the profile's ``times`` (constant acceleration between the profile's samples)."""
    k = np.clip(np.searchsorted(prof.t, times, side="right") - 1, 0, len(prof.t) - 2)
    sigma = times - prof.t[k]
    ds = prof.s[k + 1] - prof.s[k]
    v0, v1 = prof.v[k], prof.v[k + 1]
    acc = np.where(ds > 0.0, (v1 * v1 - v0 * v0) / np.where(ds > 0.0, 2.0 * ds, 1.0), 0.0)
    s = np.minimum(prof.s[k] + v0 * sigma + 0.5 * acc * sigma * sigma, prof.s[k + 1])
    u = np.interp(s, prof.s, prof.u)
    seg = np.clip(np.searchsorted(u_knots, u, side="right") - 1, 0, coef.shape[0] - 1)
    tau = (u - u_knots[seg])[:, None]
    out: F64 = coef[seg, 0, :] + tau * (coef[seg, 1, :] + tau * (coef[seg, 2, :] + tau * coef[seg, 3, :]))
    return out


def fit_untimed(data: F64, lines: list[int], max_speed: float, max_accel: float, source: str) -> PathSpline:
    """Time-parametrise an untimed path within the limits (see the module's description)."""
    xy = data[:, 0:2]
    step = np.hypot(np.diff(xy[:, 0]), np.diff(xy[:, 1]))
    same = np.flatnonzero(step < DUPLICATE_DISTANCE)
    if same.size:
        i = int(same[0])
        raise ConfigError(
            f"{source}: row {lines[i + 1]}: the same point as row {lines[i]} (consecutive waypoints must differ)"
        )
    u_knots = np.concatenate([[0.0], np.cumsum(step)])
    geo = natural_spline(u_knots, xy)
    prof = speed_profile(u_knots, geo, max_speed, max_accel)
    # The waypoints' times: each waypoint is a sample of the profile (the samples include every u_k).
    wp_t = np.interp(u_knots, prof.u, prof.t)
    total = float(prof.t[-1])
    grid = np.arange(1, max(1, math.ceil(total / KNOT_DT))) * (total / max(1, math.ceil(total / KNOT_DT)))
    # Grid times closer than 0.3 KNOT_DT to a waypoint's (sorted: the path's times increase) give way to it.
    j = np.clip(np.searchsorted(wp_t, grid), 1, len(wp_t) - 1)
    near = np.minimum(np.abs(grid - wp_t[j - 1]), np.abs(wp_t[j] - grid)) < 0.3 * KNOT_DT
    grid = grid[~near]
    times = np.concatenate([wp_t, grid])
    points = np.concatenate([xy, _position_at(prof, u_knots, geo, grid)])
    order = np.argsort(times, kind="stable")
    times, points = times[order], points[order]
    knots, coef = rest_to_rest_spline(times, points)
    v_pk = float(np.max(peak_speed_per_segment(knots, coef, SPEED_SAMPLES)))
    a_pk = float(np.max(peak_accel_per_segment(knots, coef)))
    # A stretch of time by c divides speeds by c and accelerations by c^2 (the fit is covariant with it).
    c = max(1.0, v_pk / max_speed, math.sqrt(a_pk / max_accel)) * (1.0 + 1e-6)
    if c > 1.0 + 1e-6:
        knots = knots * c
        scale = np.array([1.0, 1.0 / c, 1.0 / (c * c), 1.0 / (c * c * c)])[None, :, None]
        coef = coef * scale
        wp_t = wp_t * c
        v_pk, a_pk = v_pk / c, a_pk / (c * c)
    return PathSpline(source, False, knots, coef[:, :, 0].copy(), coef[:, :, 1].copy(), xy.copy(), wp_t, v_pk, a_pk)


def load_path_file(path: str | Path, max_speed: float, max_accel: float) -> PathSpline:
    """Read, check and fit a waypoint file (see the module's description)."""
    p = Path(path)
    source = str(p)
    timed, data, lines = parse_waypoints(read_text(p), source)
    if timed:
        return fit_timed(data, lines, max_speed, max_accel, source)
    return fit_untimed(data, lines, max_speed, max_accel, source)


class WaypointFile(Protocol):
    """What :func:`fit_config` reads (:class:`~wmr_rt.config.controller.FileTrajectoryConfig` has it): the path
    unit knows nothing of the configuration's classes (tests/test_layout.py)."""

    @property
    def path(self) -> str: ...
    @property
    def max_speed(self) -> float: ...
    @property
    def max_accel(self) -> float: ...


_FITTED = "_fitted_path"  # the attribute of a FileTrajectoryConfig that keeps its fit (not a field: not a key)


def fit_config(cfg: WaypointFile, where: str) -> PathSpline:
    """Read and fit ``cfg``'s file once (its ``validate``, at load time); a refusal is one line that starts with
    ``where`` (the configuration file and table) and names the CSV file and row."""
    fitted = cfg.__dict__.get(_FITTED)
    if isinstance(fitted, PathSpline):
        return fitted
    try:
        fitted = load_path_file(cfg.path, cfg.max_speed, cfg.max_accel)
    except ConfigError as exc:
        raise ConfigError(f"{where} path: {exc}") from None
    object.__setattr__(cfg, _FITTED, fitted)  # a cache on a frozen configuration: computed from its fields
    return fitted


def spline_of(cfg: WaypointFile) -> PathSpline:
    """The fitted path of a configuration (fitted now if it was made in code rather than loaded)."""
    return fit_config(cfg, "[trajectory]")
