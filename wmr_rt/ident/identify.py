"""``wmr-rt identify``: theta = [m, I, m_c d] from a flight log by least squares on the filtered regressor.

The model is the law's identification model (36)-(38): filtering (10) by alpha/(s + alpha),

    tau_bar_f = Y1 theta,   Y1 = [[alpha (v - v_f), 0, (omega^2)_f], [0, alpha (omega - omega_f), -(omega v)_f]]

computed here by the law's own :class:`~wmr_rt.law.adaptive.IdentificationFilter` (same discretisation, same
zero-order hold of the torque, decision D14) from the logged measured v, omega and the torque applied over each period.
The torque is the telemetry's ``tau_v``/``tau_omega``: for the torque kinds, what was sent after the drives' limits and
the f32 rounding of the frame (``Controller.set_applied``); for ``kind = "velocity"``, the torques the drives reported
(0.6 Get_Torques). Both equations are stacked, the tau_omega one divided by b so both are in newtons.

Excluded (and counted): steps whose status is not ok (faults, stops), steps whose encoder estimate was older than
``stale_periods`` control periods, and saturated steps (the commanded wheel torque differs from the applied one).
Each excluded step resets the filter: it restarts exactly at the next usable step (its outputs start at zero with
v_f at the first v, which is exact), so a stretch never carries a fault's transient into the fit.

With ``friction=True`` (``--friction``; an extension of the paper's model, decision D80) each wheel i (R, L) also
carries viscous and smoothed Coulomb friction, linear in four more parameters,

    tau_f,i = f_v,i q'_i + f_c,i tanh(q'_i / w),   q'_R = (v + b omega) / r,   q'_L = (v - b omega) / r,

which enter tau_bar = [tau_v, tau_omega] through tau_v = (tau_R + tau_L) / r and tau_omega = b (tau_R - tau_L) / r,
filtered as the measured signals are: the tau_v row gains [q'_R, q'_L, s_R, s_L]_f / r and the tau_omega / b row
[q'_R, -q'_L, s_R, -s_L]_f / r (s_i = tanh(q'_i / w), w = ``coulomb_width`` rad/s). theta is then
[m, I, m_c d, f_v,R, f_v,L, f_c,R, f_c,L].

With ``scrub=True`` (``--scrub``; a further extension, decision D80) the chassis carries a scrub torque against
turning, the caster's swivel and the tyres' contact patches dragged round the vertical axis,

    tau_s = T_s tanh(omega / w_s),   w_s = ``scrub_width`` rad/s,

in the tau_omega row only: its / b row gains the column tanh(omega / w_s)_f / b and theta the last entry T_s [N m].
Without it a robot driven forward (v > 0) turning both ways sees T_s sgn(omega) ~ T_s sgn(omega v): the fit pins it
on the Coriolis column -(omega v)_f and m_c d takes it (on the hardware profiles, several times m_c d itself).
A caster's rolling drag (a force ~ C_rr,c N_c against v when driven forward) is carried by the wheels' Coulomb
terms in the tau_v row: f_c,R + f_c,L then hold it too.

Two options for measured velocities that are not the plant's (both opt-in, both exact on an exact log):
``delay`` [s] (``--delay``) pairs the v, omega measured at step k with the torque of round(delay / h) steps before:
the drive's encoder PLL reports velocity about 2 / bandwidth late and its current loop applies torque about
1 / bandwidth late (on the hoverboard's halls, 100 rad/s each: 30 ms), a lag the fit would otherwise take as
inertia. ``lowpass`` [rad/s] (``--lowpass``) passes every column of the rows and their torque through the same
``lowpass_order`` first-order stages wc/(s + wc), restarted with each stretch: a linear filter of both sides keeps
an exact row exact, and cuts the measurement noise (hall quantisation: a few hertz) above the excitation's band,
which errors in the regressor would otherwise turn into a bias towards zero (least squares with noisy regressors).

Memory is flat in the file's size: the log is read chunk by chunk (:meth:`LogFile.batches`), and the rows are
compressed as they come (the triangular factor R of [A | b] by QR, 4x4) and per block of ``block`` seconds the normal
equations (12 numbers) for the standard errors. ``numpy.linalg.lstsq`` solves R theta = Q^T b at the end.

Standard errors: the rows are strongly correlated in time (the filters), so (A^T A)^-1 s^2 would understate them by
the correlation time; they are the block (cluster) sandwich (A^T A)^-1 (sum_b g_b g_b^T) (A^T A)^-1 with
g_b = A_b^T e_b over blocks of ``block`` seconds, beside the plain s^2 (A^T A)^-1 figure (reported too).
"""

from __future__ import annotations

import contextlib
import math
import tomllib
from collections import deque
from collections.abc import Iterator, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from wmr_rt.config.controller import controller_config_from_table, robot_geometry_from_table
from wmr_rt.flightlog.reader.reader import LogError, LogFile, check_readable
from wmr_rt.flightlog.recorder import TOPIC_TELEMETRY
from wmr_rt.law.adaptive import IdentificationFilter
from wmr_rt.law.friction import COULOMB_WIDTH, FRICTION_PARAMS, FRICTION_UNITS, FrictionBasis
from wmr_rt.path.trajectory import Trajectory
from wmr_rt.status import Status

PARAMS = ("m", "I", "m_c d")
UNITS = ("kg", "kg m^2", "kg m")
# With the friction terms (``friction=True``): the law's per-wheel basis, FRICTION_PARAMS, FRICTION_UNITS and the
# Coulomb term's tanh width COULOMB_WIDTH, from wmr_rt.law.friction (one definition for the law and the fit, D83).
#: With the scrub term (``scrub=True``): the chassis' scrub torque against turning [N m].
SCRUB_PARAMS = ("T_s",)
SCRUB_UNITS = ("N m",)
#: The scrub term's tanh width w_s [rad/s of the body's turning rate] (a modelling choice, D80).
SCRUB_WIDTH = 0.05
#: A friction coefficient this close to zero [N m or N m s/rad] is zero, whatever its sign (far below any motor's).
FRICTION_ZERO = 1e-3
#: The least RMS of a regressor column for its parameter to count as excited: alpha (v - v_f) [m/s^2],
#: alpha (omega - omega_f) [rad/s^2], and the larger of (omega^2)_f, (omega v)_f [rad^2/s^2, m rad/s^2].
MIN_EXCITATION = 1e-3
#: What each parameter needs from the run, said when the run does not give it.
ADVICE = {
    "m": "accelerate and brake more (vary v)",
    "I": "turn more (vary omega)",
    "m_c d": "turn while driving (omega^2 and omega v)",
    "f_v,R": "drive at several speeds",
    "f_v,L": "drive at several speeds",
    "f_c,R": "drive both ways, slow and fast",
    "f_c,L": "drive both ways, slow and fast",
    "T_s": "turn both ways",
}


@dataclass
class LawSettings:
    """What the filter needs: alpha [1/s], the period h [s], the wheel geometry r, b [m]; where they came from."""

    alpha: float
    period: float
    r: float | None
    b: float | None
    kind: str
    source: str


@dataclass
class Identification:
    """The result of :func:`identify_log`."""

    path: str
    theta: list[float]  # m [kg], I [kg m^2], m_c d [kg m]; then FRICTION_PARAMS with ``friction``
    stderr: list[float]  # block sandwich (time-correlated rows)
    stderr_iid: list[float]  # s^2 (A^T A)^-1, for comparison
    condition: float  # of the column-equilibrated regressor
    condition_raw: float  # of the regressor in its units
    residual_rms_v: float  # [N]
    residual_rms_omega: float  # [N m]
    steps: int
    usable: int
    excluded: dict[str, int]
    torque_source: str
    settings: dict[str, Any]
    log_finished: bool
    log_problem: str
    damaged_chunks: list[tuple[float, float, str]]
    poor: list[str] = field(default_factory=list)  # parameters the run does not excite
    unphysical: list[str] = field(default_factory=list)  # m <= 0, I <= 0: the model misses an effect
    t_range: tuple[float, float] = (math.nan, math.nan)
    params: list[str] = field(default_factory=lambda: list(PARAMS))
    units: list[str] = field(default_factory=lambda: list(UNITS))

    @property
    def usable_fraction(self) -> float:
        return self.usable / self.steps if self.steps else 0.0

    def to_json(self) -> dict[str, Any]:
        d = asdict(self)
        d["usable_fraction"] = self.usable_fraction
        return d

    def excitation_lines(self) -> list[str]:
        """One line per parameter the run does not excite, and one if theta is not a robot's."""
        lines = [f"the run does not excite {p}: {ADVICE[p]}" for p in self.poor]
        if self.unphysical:
            lines.append(
                f"the fit is not a robot ({', '.join(self.unphysical)} < 0): the run holds an effect the model"
                " has not (friction and scrub: try --friction --scrub; slip, torque limits): do not build a bank on it"
            )
        return lines


def law_settings(metadata: dict[str, dict[str, str]], alpha: float | None, period: float | None) -> LawSettings:
    """alpha, h, r, b from the log's recorded configuration (a robot configuration, or a scenario and the robot
    configuration it names), overridden by ``alpha``/``period`` when given."""
    found: dict[str, Any] = {}
    source = "defaults"
    for name, rec in metadata.items():
        if not name.startswith("config:") or "contents" not in rec:
            continue
        try:
            table = tomllib.loads(rec["contents"])
        except tomllib.TOMLDecodeError:
            continue
        tables = [(table, name)]
        robot_ref = table.get("robot_config")
        if isinstance(robot_ref, str) and "path" in rec:
            ref = (Path(rec["path"]).parent / robot_ref).resolve()
            if ref.is_file():
                with contextlib.suppress(OSError, tomllib.TOMLDecodeError):
                    tables.append((tomllib.loads(ref.read_text()), str(ref)))
        for tab, where in tables:
            try:
                if "controller" in tab and "alpha" not in found:
                    cfg = controller_config_from_table(tab["controller"], where)
                    found.update(alpha=cfg.dynamic.alpha, period=cfg.period, kind=cfg.kind)
                    source = where
                if "robot" in tab and "b" not in found:
                    geo = robot_geometry_from_table(tab["robot"], where)
                    found.update(r=geo.r, b=geo.b)
            except ValueError:
                continue
    return LawSettings(
        alpha=alpha if alpha is not None else float(found.get("alpha", 1.0)),
        period=period if period is not None else float(found.get("period", math.nan)),
        r=found.get("r"),
        b=found.get("b"),
        kind=str(found.get("kind", "adaptive")),
        source=source,
    )


class _Accumulator:
    """Rows compressed as they come: R of [A | y] (QR), and per block A_b^T A_b, A_b^T y_b for the sandwich."""

    def __init__(self, p: int = 3) -> None:
        self.p = p
        self.R = np.zeros((0, p + 1))
        self.n = 0
        self.blocks: list[tuple[np.ndarray, np.ndarray]] = []
        # Per equation (0: tau_v rows, 1: tau_omega rows): A^T A, A^T y, y^T y, for its residual RMS.
        self.eq = [(np.zeros((p, p)), np.zeros(p), np.zeros(1)) for _ in range(2)]

    def add(self, rows: np.ndarray) -> None:
        """Rows [a_1 .. a_p, y] of one block (any count)."""
        if rows.shape[0] == 0:
            return
        p = self.p
        self.n += rows.shape[0]
        r_factor: np.ndarray = np.linalg.qr(np.vstack([self.R, rows]), mode="r")  # type: ignore[assignment]
        self.R = r_factor
        a = rows[:, :p]
        self.blocks.append((a.T @ a, a.T @ rows[:, p]))
        for j in range(2):
            part = rows[j::2]
            ata, aty, yy = self.eq[j]
            ata += part[:, :p].T @ part[:, :p]
            aty += part[:, :p].T @ part[:, p]
            yy += part[:, p] @ part[:, p]

    def rms(self, j: int, theta: np.ndarray) -> float:
        """Residual RMS of equation ``j`` at ``theta``."""
        ata, aty, yy = self.eq[j]
        rss = float(yy[0] - 2.0 * aty @ theta + theta @ ata @ theta)
        return math.sqrt(max(rss, 0.0) / max(self.n // 2, 1))


class _FrictionFilter:
    """The friction basis through alpha/(s + alpha), discretised as the law's filter treats measured signals
    (first-order hold, :class:`IdentificationFilter`'s weights), and the rows' friction columns (the module's
    docstring): with ``wheels``, [q'_R, q'_L, tanh(q'_R / w), tanh(q'_L / w)]; with ``scrub_width``, then
    tanh(omega / w_s)."""

    def __init__(
        self,
        f: IdentificationFilter,
        r: float,
        b: float,
        width: float,
        wheels: bool = True,
        scrub_width: float | None = None,
    ) -> None:
        self.f = f
        self.r = r
        self.b = b
        self.basis = FrictionBasis(r, b, width)  # the law's basis (wmr_rt.law.friction)
        self.wheels = wheels
        self.scrub = scrub_width is not None
        self.inv_ws = 1.0 / scrub_width if scrub_width is not None else 0.0
        #: the number of columns it adds
        self.n = (4 if wheels else 0) + (1 if self.scrub else 0)
        self.x = [0.0] * self.n
        self.x_f = [0.0] * self.n
        self.x_prev = [0.0] * self.n

    def update(self, v: float, w: float, started: bool) -> None:
        """Advance with the measured v, omega (``started``: the law's filter ran before this step)."""
        x = self.x
        j = 0
        if self.wheels:
            fb = self.basis
            fb.update(v, w)
            x[0] = fb.q_R
            x[1] = fb.q_L
            x[2] = fb.s_R
            x[3] = fb.s_L
            j = 4
        if self.scrub:
            x[j] = math.tanh(w * self.inv_ws)
        f = self.f
        for j in range(self.n):
            self.x_f[j] = f.beta * self.x_f[j] + f.c_prev * self.x_prev[j] + f.c_now * x[j] if started else 0.0
            self.x_prev[j] = x[j]

    def write(self, out: np.ndarray, k: int) -> None:
        """The friction columns of rows k (tau_v) and k + 1 (tau_omega / b), from column 3 on."""
        inv_r = 1.0 / self.r
        xf = self.x_f
        c = 3
        if self.wheels:
            out[k, 3] = xf[0] * inv_r
            out[k, 4] = xf[1] * inv_r
            out[k, 5] = xf[2] * inv_r
            out[k, 6] = xf[3] * inv_r
            out[k + 1, 3] = xf[0] * inv_r
            out[k + 1, 4] = -xf[1] * inv_r
            out[k + 1, 5] = xf[2] * inv_r
            out[k + 1, 6] = -xf[3] * inv_r
            c = 7
        if self.scrub:
            out[k, c] = 0.0
            out[k + 1, c] = xf[c - 3] / self.b


class _RowLowpass:
    """The rows' low-pass: ``order`` first-order stages wc/(s + wc) over each column of the rows [Y | tau_bar_f],
    the same on every column and on the torque (so an exact row stays exact), discretised as z += g (x - z),
    g = 1 - exp(-wc h); the state starts at zero with each stretch, as the law's filter does."""

    def __init__(self, wc: float, h: float, order: int, cols: int) -> None:
        self.g = 1.0 - math.exp(-wc * h)
        self.order = order
        self.z = [[0.0] * (2 * cols) for _ in range(order)]
        self.cols = cols

    def reset(self) -> None:
        for z in self.z:
            for j in range(len(z)):
                z[j] = 0.0

    def apply(self, out: np.ndarray, k: int) -> None:
        """Filter rows k and k + 1 in place."""
        g = self.g
        cols = self.cols
        row0 = out[k].tolist()
        row1 = out[k + 1].tolist()
        x = row0 + row1
        for z in self.z:
            for j in range(2 * cols):
                z[j] += g * (x[j] - z[j])
            x = z
        out[k, :] = x[:cols]
        out[k + 1, :] = x[cols:]


def _rows(
    f: IdentificationFilter,
    tel: np.ndarray,
    usable: np.ndarray,
    restart: np.ndarray,
    prev: list[float],
    inv_b: float,
    fric: _FrictionFilter | None = None,
    lowpass: _RowLowpass | None = None,
    delayed: deque[tuple[float, float]] | None = None,
) -> np.ndarray:
    """The filter run over a batch's steps (v, omega, tau_v, tau_omega columns of ``tel``); the rows of the usable
    steps, two per step ([y11, 0, y13 | tau_v_f], [0, y22, y23 | tau_w_f] / b). A step with ``restart`` set follows a
    gap in time (steps missing from the file, a damaged chunk): the filter starts again there, as after an excluded
    step. ``prev`` carries the torque applied over the last period and whether the filter runs, across batches.
    With ``fric``, its friction columns sit between Y1's and the torque's: rows [Y1 | friction | tau_bar_f]; with
    ``lowpass``, the rows pass through it. With ``delayed`` (the torques of the last L + 1 steps, oldest first), the
    step's measured v, omega are paired with the torque of L steps before (the feedback's delay)."""
    n = tel.shape[0]
    last = 3 if fric is None else 3 + fric.n  # the torque's column
    out = np.empty((2 * n, last + 1))
    k = 0
    update = f.update
    v_col = tel[:, 0].tolist()
    w_col = tel[:, 1].tolist()
    tv_col = tel[:, 2].tolist()
    tw_col = tel[:, 3].tolist()
    ok_col = usable.tolist()
    restart_col = restart.tolist()
    tv_prev, tw_prev, running = prev
    for i in range(n):
        if delayed is not None:
            tv_prev, tw_prev = delayed[0]
            delayed.append((tv_col[i], tw_col[i]))
        if restart_col[i] and running:
            f.reset()
            running = 0.0
        if not ok_col[i]:
            if running:
                f.reset()
                running = 0.0
            tv_prev = tv_col[i]
            tw_prev = tw_col[i]
            continue
        update(v_col[i], w_col[i], tv_prev, tw_prev)
        if fric is not None:
            fric.update(v_col[i], w_col[i], bool(running))
        if running:  # the first step of a stretch only starts the filter: its rows are zero
            out[k, 0] = f.y11
            out[k, 1] = 0.0
            out[k, 2] = f.y13
            out[k, last] = f.tau_v_f
            out[k + 1, 0] = 0.0
            out[k + 1, 1] = f.y22 * inv_b
            out[k + 1, 2] = f.y23 * inv_b
            out[k + 1, last] = f.tau_w_f * inv_b
            if fric is not None:
                fric.write(out, k)
            if lowpass is not None:
                lowpass.apply(out, k)
            k += 2
        elif lowpass is not None:
            lowpass.reset()
        running = 1.0
        tv_prev = tv_col[i]
        tw_prev = tw_col[i]
    prev[0], prev[1], prev[2] = tv_prev, tw_prev, running
    return out[:k]


def _telemetry(log: LogFile) -> Iterator[np.ndarray]:
    """The telemetry's needed columns, chunk by chunk: t, v, omega, tau_v, tau_omega, tau_right, tau_left, status,
    feedback ages."""
    cols = ("t", "v", "omega", "tau_v", "tau_omega", "tau_right", "tau_left", "status")
    for b in log.batches([TOPIC_TELEMETRY]):
        if b.telemetry is None or len(b.telemetry) == 0:
            continue
        tel = b.telemetry
        yield np.column_stack(
            [tel.col(c) for c in cols] + [tel.col("feedback_age_right"), tel.col("feedback_age_left")]
        )


def identify_log(
    path: str | Path,
    alpha: float | None = None,
    period: float | None = None,
    stale_periods: float = 2.0,
    block: float = 2.0,
    t_start: float = -math.inf,
    t_end: float = math.inf,
    poor_rel: float = 0.2,
    friction: bool = False,
    coulomb_width: float = COULOMB_WIDTH,
    scrub: bool = False,
    scrub_width: float = SCRUB_WIDTH,
    lowpass: float = 0.0,
    lowpass_order: int = 2,
    delay: float = 0.0,
) -> Identification:
    """Identify theta from the flight log at ``path`` (the steps with ``t_start <= t < t_end``); see the module.
    ``friction``: the per-wheel friction terms too; ``scrub``: the chassis' scrub torque T_s (both need r and b
    from the log's configuration)."""
    if not (coulomb_width > 0.0 and math.isfinite(coulomb_width)):
        raise ValueError(f"coulomb_width: must be finite and > 0 rad/s, got {coulomb_width!r}")
    if not (scrub_width > 0.0 and math.isfinite(scrub_width)):
        raise ValueError(f"scrub_width: must be finite and > 0 rad/s, got {scrub_width!r}")
    if not (lowpass >= 0.0 and math.isfinite(lowpass)):
        raise ValueError(f"lowpass: must be finite and >= 0 rad/s (0: none), got {lowpass!r}")
    if not (delay >= 0.0 and math.isfinite(delay)):
        raise ValueError(f"delay: must be finite and >= 0 s (0: none), got {delay!r}")
    if not (isinstance(lowpass_order, int) and lowpass_order >= 1):
        raise ValueError(f"lowpass_order: must be an integer >= 1, got {lowpass_order!r}")
    with LogFile(path) as log:
        # An unfinished file's metadata is met as it is walked: the settings are read at the first telemetry.
        s = law_settings(log.metadata, alpha, period)
        inv_b = 1.0
        f: IdentificationFilter | None = None
        fric: _FrictionFilter | None = None
        lp: _RowLowpass | None = None
        delayed: deque[tuple[float, float]] | None = None
        acc = _Accumulator(3 + (4 if friction else 0) + (1 if scrub else 0))
        excluded = {
            "status": 0,
            "stale_feedback": 0,
            "saturation": 0,
            "outside_window": 0,
            "nonfinite": 0,
        }
        steps = 0
        usable_n = 0
        prev = [0.0, 0.0, 0.0]
        t_last = math.nan  # the last step's t, across batches: a jump of more than 1.5 periods is a gap
        t_lo, t_hi = math.inf, -math.inf
        pending: list[np.ndarray] = []
        block_start = math.nan
        for tel in _telemetry(log):
            t = tel[:, 0]
            if f is None:
                s = law_settings(log.metadata, alpha, period)
                inv_b = 1.0 / s.b if s.b else 1.0
                h = s.period
                if not math.isfinite(h):
                    dt = np.diff(t)
                    h = float(np.median(dt)) if dt.size else 1e-3
                    s.period = h
                f = IdentificationFilter(s.alpha, h)
                if friction or scrub:
                    if s.r is None or s.b is None:
                        raise LogError(
                            f"{path}: friction terms need the wheel radius r and half-track b, and the log's"
                            " configuration has no [robot] table"
                        )
                    fric = _FrictionFilter(f, s.r, s.b, coulomb_width, friction, scrub_width if scrub else None)
                if lowpass > 0.0:
                    lp = _RowLowpass(lowpass, h, lowpass_order, acc.p + 1)
                lag = round(delay / h)
                if lag > 0:
                    delayed = deque([(0.0, 0.0)] * (lag + 1), maxlen=lag + 1)
            steps += t.size
            ok = np.ones(t.size, bool)
            bad_status = tel[:, 7] != Status.OK
            excluded["status"] += int(bad_status.sum())
            ok &= ~bad_status
            age = np.fmax(tel[:, 8], tel[:, 9])  # NaN (no bus) is not stale
            stale = ok & (age > stale_periods * s.period * 1e6)
            excluded["stale_feedback"] += int(stale.sum())
            ok &= ~stale
            if s.r is not None and s.b is not None and s.kind != "velocity":
                half_r = 0.5 * s.r
                t_r = half_r * (tel[:, 3] + tel[:, 4] / s.b)
                t_l = half_r * (tel[:, 3] - tel[:, 4] / s.b)
                tol = 1e-5 * (np.abs(tel[:, 5]) + np.abs(tel[:, 6])) + 1e-6
                sat = ok & ((np.abs(t_r - tel[:, 5]) > tol) | (np.abs(t_l - tel[:, 6]) > tol))
                excluded["saturation"] += int(sat.sum())
                ok &= ~sat
            fin = np.isfinite(tel[:, 1:5]).all(axis=1)
            excluded["nonfinite"] += int((ok & ~fin).sum())
            ok &= fin
            win = (t >= t_start) & (t < t_end)
            excluded["outside_window"] += int((ok & ~win).sum())
            ok &= win
            usable_n += int(ok.sum())
            if ok.any():
                t_lo = min(t_lo, float(t[ok][0]))
                t_hi = max(t_hi, float(t[ok][-1]))
            restart = np.diff(t, prepend=t_last if math.isfinite(t_last) else t[0]) > 1.5 * s.period
            t_last = float(t[-1])
            rows = _rows(f, tel[:, 1:5], ok, restart, prev, inv_b, fric, lp, delayed)
            # Blocks of ``block`` seconds of steps for the sandwich (a chunk holds about a second).
            if not math.isfinite(block_start):
                block_start = float(t[0])
            pending.append(rows)
            if float(t[-1]) - block_start >= block:
                acc.add(np.vstack(pending))
                pending = []
                block_start = float(t[-1])
        if pending:
            acc.add(np.vstack(pending))
        check_readable(log, log.summary_counts() or {TOPIC_TELEMETRY: steps})
        widths = (coulomb_width if friction else None, scrub_width if scrub else None)
        res = _solve(acc, log, s, steps, usable_n, excluded, (t_lo, t_hi), poor_rel, str(path), widths)
        res.settings["lowpass"] = lowpass
        res.settings["lowpass_order"] = lowpass_order if lowpass > 0.0 else None
        res.settings["delay"] = round(delay / s.period) * s.period if math.isfinite(s.period) else delay
        return res


def _solve(
    acc: _Accumulator,
    log: LogFile,
    s: LawSettings,
    steps: int,
    usable: int,
    excluded: dict[str, int],
    t_range: tuple[float, float],
    poor_rel: float,
    path: str,
    widths: tuple[float | None, float | None],
) -> Identification:
    p = acc.p
    coulomb_width, scrub_width = widths
    params = list(PARAMS) + (list(FRICTION_PARAMS) if coulomb_width is not None else [])
    units = list(UNITS) + (list(FRICTION_UNITS) if coulomb_width is not None else [])
    if scrub_width is not None:
        params += SCRUB_PARAMS
        units += SCRUB_UNITS
    nan_p = [math.nan] * p
    if s.kind == "velocity":
        source = "the drives' reported torques (Get_Torques Torque_Target, kind = velocity)"
    else:
        source = "the torques commanded, as sent after the drives' limits (the log has no applied-torque reports)"
    base: dict[str, Any] = dict(
        path=path,
        steps=steps,
        usable=usable,
        excluded=excluded,
        torque_source=source,
        settings={
            "alpha": s.alpha,
            "period": s.period,
            "r": s.r,
            "b": s.b,
            "kind": s.kind,
            "from": s.source,
            "friction": coulomb_width is not None,
            "coulomb_width": coulomb_width,
            "scrub": scrub_width is not None,
            "scrub_width": scrub_width,
        },
        log_finished=log.finished,
        log_problem=log.problem,
        damaged_chunks=[(float(a), float(b), w) for a, b, w in log.damaged],
        t_range=t_range,
        params=params,
        units=units,
    )
    R = acc.R
    if acc.n < 2 * p + 2 or R.shape[0] < p + 1:
        return Identification(
            theta=nan_p, stderr=nan_p, stderr_iid=nan_p, condition=math.inf, condition_raw=math.inf,
            residual_rms_v=math.nan, residual_rms_omega=math.nan, poor=params, **base,
        )  # fmt: skip
    Ra = R[:p, :p]
    rhs = R[:p, p]
    theta, _, _, sv = np.linalg.lstsq(Ra, rhs, rcond=None)
    cond_raw = float(sv[0] / sv[-1]) if sv[-1] > 0 else math.inf
    colnorm = np.linalg.norm(Ra, axis=0)
    colnorm[colnorm == 0] = 1.0
    sv_eq = np.linalg.svd(Ra / colnorm, compute_uv=False)
    cond = float(sv_eq[0] / sv_eq[-1]) if sv_eq[-1] > 0 else math.inf
    AtA = Ra.T @ Ra
    try:
        inv = np.linalg.inv(AtA)
    except np.linalg.LinAlgError:
        inv = np.full((p, p), math.inf)
    rss = float(R[p, p] ** 2) if R.shape[0] > p else 0.0
    dof = max(acc.n - p, 1)
    s2 = rss / dof
    se_iid = np.sqrt(np.abs(np.diag(inv)) * s2)
    meat = np.zeros((p, p))
    for ata, aty in acc.blocks:
        g = aty - ata @ theta
        meat += np.outer(g, g)
    nb = len(acc.blocks)
    corr = nb / (nb - 1) if nb > 1 else 1.0  # small-sample factor of the cluster sandwich
    se = np.sqrt(np.abs(np.diag(inv @ meat @ inv)) * corr)
    b = s.b or 1.0
    # Not excited: its standard error above ``poor_rel`` of its value, or its regressor column's RMS below
    # :data:`MIN_EXCITATION` (a noise-free run would fit an unexcited parameter with a tiny standard error).
    scale = np.ones(p)
    scale[1:3] = b
    if scrub_width is not None:
        scale[-1] = b  # tanh(omega / w_s)_f / b
    col_rms = colnorm / math.sqrt(max(acc.n // 2, 1)) * scale  # in the regressor's own units
    # A friction coefficient is poorly excited only by its column: a small one (a good bearing) is no failure.
    poor = [
        name
        for i, (name, th, e, c) in enumerate(zip(params, theta, se, col_rms, strict=True))
        if (i < 3 and not (abs(e) < poor_rel * abs(th))) or c < MIN_EXCITATION
    ]
    # m and I must be positive, and a friction coefficient must not be negative beyond 3 standard errors (and
    # beyond FRICTION_ZERO: a noise-free run's standard errors are tiny).
    unphysical = [name for name, th in zip(params[:2], theta[:2], strict=True) if not th > 0.0]
    unphysical += [
        name for name, th, e in zip(params[3:], theta[3:], se[3:], strict=True) if th < -3.0 * e - FRICTION_ZERO
    ]
    return Identification(
        unphysical=unphysical,
        theta=[float(x) for x in theta],
        stderr=[float(x) for x in se],
        stderr_iid=[float(x) for x in se_iid],
        condition=cond,
        condition_raw=cond_raw,
        residual_rms_v=acc.rms(0, theta),
        residual_rms_omega=acc.rms(1, theta) * b,
        poor=poor,
        **base,
    )


def reference_condition(
    traj: Trajectory, duration: float, alpha: float, period: float, b: float, theta: Sequence[float]
) -> tuple[float, float]:
    """Two condition numbers of the filtered regressor a robot tracking ``traj`` perfectly would give over
    ``duration`` [s] (v = |h_d'|, omega = the tangent's turning rate (x' y'' - y' x'') / |h_d'|^2, through the law's
    filter): with the columns equilibrated (as :func:`identify_log` reports it: how independent the columns are), and
    with each column scaled by ``theta``'s entry (Y1 diag(theta): how evenly the parameters share the torque, the
    figure that says whether a parameter is drowned by the others)."""
    n = round(duration / period) + 1
    tel = np.zeros((n, 4))
    out = [0.0] * 6
    for i in range(n):
        traj.eval_into(i * period, out)
        sp2 = out[2] * out[2] + out[3] * out[3]
        tel[i, 0] = math.sqrt(sp2)
        tel[i, 1] = (out[2] * out[5] - out[3] * out[4]) / sp2 if sp2 > 1e-12 else 0.0
    f = IdentificationFilter(alpha, period)
    rows = _rows(f, tel, np.ones(n, bool), np.zeros(n, bool), [0.0, 0.0, 0.0], 1.0 / b)
    a = rows[:, :3]
    colnorm = np.linalg.norm(a, axis=0)
    colnorm[colnorm == 0] = 1.0

    def cond(m: np.ndarray) -> float:
        sv = np.linalg.svd(m, compute_uv=False)
        return float(sv[0] / sv[-1]) if sv[-1] > 0 else math.inf

    return cond(a / colnorm), cond(a * np.abs(np.asarray(theta, dtype=float)))
