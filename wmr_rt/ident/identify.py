"""``wmr-rt identify``: theta = [m, I, m_c d] from a flight log by least squares on the filtered regressor.

The model is the law's identification model (36)-(38): filtering (10) by alpha/(s + alpha),

    tau_bar_f = Y1 theta,   Y1 = [[alpha (v - v_f), 0, (omega^2)_f], [0, alpha (omega - omega_f), -(omega v)_f]]

computed here by the law's own :class:`~wmr_rt.law.adaptive.IdentificationFilter` (same discretisation, same
zero-order hold of the torque, decision D14) from the logged measured v, omega and the torque applied over each period.
The torque is the telemetry's ``tau_v``/``tau_omega``: for the torque kinds, what was sent after the drives' limits and
the f32 rounding of the frame (``Controller.set_applied``); for ``kind = "velocity"`` and ``"hybrid"``, the torques the
drives reported (0.6 Get_Torques). Both equations are stacked, the tau_omega one divided by b so both are in newtons.

What the drives reported applying (decision D87): an ODrive 0.6 sends Get_Torques (Torque_Target, Torque_Estimate) at
its ``torques_msg_rate_ms``, and the flight log holds every received frame. ``torque="target"`` (``auto``'s choice when
both wheels report) checks each report against the command it reports (matched by the lag the reports agree with)
and leaves out the steps next to a report off the command (``drive_clamp``: the drive applied something else, and
between reports its torque is not known); ``torque="estimate"`` adds the Torque_Estimate's difference from the
command, interpolated between reports, to every step's command (the drive's measured current: exact at the control
rate, at a slower rate its current loop's lag aliases). Steps with no report within :data:`REPORT_GAP` before them
are ``stale_torque``.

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
from collections.abc import Callable, Iterator, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from wmr_rt.config.controller import (
    EMULATED_WHEELS,
    VELOCITY_LOOP_KINDS,
    WheelsConfig,
    controller_config_from_table,
    robot_geometry_from_table,
)
from wmr_rt.config.loader import build
from wmr_rt.drive.odrive_can import GET_TORQUES_06, Cmd
from wmr_rt.flightlog.reader.reader import Frames, LogError, LogFile, check_readable
from wmr_rt.flightlog.recorder import TOPIC_RX, TOPIC_TELEMETRY
from wmr_rt.law.adaptive import IdentificationFilter
from wmr_rt.law.dynamics import THETA_PARAMS, THETA_UNITS
from wmr_rt.law.friction import COULOMB_WIDTH, FRICTION_PARAMS, FRICTION_UNITS, FrictionBasis
from wmr_rt.path.trajectory import Trajectory
from wmr_rt.status import Status

PARAMS = THETA_PARAMS  # the law's names of theta (11) and their units
UNITS = THETA_UNITS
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


#: A step is flagged as slip (excluded, counted) when its wheels' speeds are off the kinematic law's wheel speed
#: setpoints w_right_d, w_left_d by more than this in all, at the tyres: r (|q'_R - w_R,d| + |q'_L - w_L,d|) [m/s]
#: (decision D87: a wheel that slips spins away from the speed the motion asks of it, which no encoder-only robot
#: sees otherwise. On the HIL's geared robot on a mu = 0.3 floor: 97.5 % of the slipping steps flagged; none on the
#: healthy geared and ideal runs once on the path. Hall sensors' noise and tracking error reach 0.5 m/s: 0.6 there).
SLIP_SPEED = 0.2

#: Where the fit's torque comes from (``torque=``, ``--torque``): ``auto`` takes the drives' Torque_Estimate when
#: the log holds their Get_Torques reports (0.6) from both wheels, else what was commanded.
TORQUE_SOURCES = ("auto", "commanded", "target", "estimate")
#: A step whose wheels' last Get_Torques report is older than this [s] has no applied torque (``stale_torque``).
REPORT_GAP = 0.05
#: A report departs from the command in effect by more than DEPART_REL of it + DEPART_ABS [N m at the wheel]: the
#: drive applied something else (its own clamps; f32 rounding is 6e-8 of it).
DEPART_REL = 0.01
DEPART_ABS = 1e-3
#: The reports' lag behind the commands is found per chunk from its reports (at least LAG_REPORTS of them), among
#: 0 .. MAX_REPORT_LAG steps.
LAG_REPORTS = 20
MAX_REPORT_LAG = 5


@dataclass
class LawSettings:
    """What the filter needs: alpha [1/s], the period h [s], the wheel geometry r, b [m]; where they came from; the
    wheels' drives (their node ids and motor-to-wheel torque factors, for the drives' torque reports)."""

    alpha: float
    period: float
    r: float | None
    b: float | None
    kind: str
    source: str
    wheels: WheelsConfig = EMULATED_WHEELS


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
                if isinstance(tab.get("wheels"), dict) and "wheels" not in found:
                    found["wheels"] = build(WheelsConfig, tab["wheels"], where, "wheels")
            except ValueError:  # ConfigError too
                continue
    return LawSettings(
        alpha=alpha if alpha is not None else float(found.get("alpha", 1.0)),
        period=period if period is not None else float(found.get("period", math.nan)),
        r=found.get("r"),
        b=found.get("b"),
        kind=str(found.get("kind", "adaptive")),
        source=source,
        wheels=found.get("wheels", EMULATED_WHEELS),
    )


class _Accumulator:
    """Rows compressed as they come: R of [A | y] (QR), and per block A_b^T A_b, A_b^T y_b for the sandwich."""

    def __init__(self, p: int = 3, iv: bool = False) -> None:
        self.p = p
        self.R = np.zeros((0, p + 1))
        self.n = 0
        self.blocks: list[tuple[np.ndarray, np.ndarray]] = []
        #: instrumental variables (``iv``): Z^T A, Z^T y, Z^T Z, and per block Z_b^T A_b, Z_b^T y_b in ``blocks``
        self.iv = iv
        self.za = np.zeros((p, p))
        self.zy = np.zeros(p)
        self.zz = np.zeros((p, p))
        # Per equation (0: tau_v rows, 1: tau_omega rows): A^T A, A^T y, y^T y, for its residual RMS.
        self.eq = [(np.zeros((p, p)), np.zeros(p), np.zeros(1)) for _ in range(2)]

    def add(self, rows: np.ndarray, inst: np.ndarray | None = None) -> None:
        """Rows [a_1 .. a_p, y] of one block (any count); with ``iv``, their instruments ``inst`` [z_1 .. z_p, *]."""
        if rows.shape[0] == 0:
            return
        p = self.p
        self.n += rows.shape[0]
        r_factor: np.ndarray = np.linalg.qr(np.vstack([self.R, rows]), mode="r")  # type: ignore[assignment]
        self.R = r_factor
        a = rows[:, :p]
        if self.iv:
            assert inst is not None and inst.shape[0] == rows.shape[0]
            z = inst[:, :p]
            za, zy = z.T @ a, z.T @ rows[:, p]
            self.za += za
            self.zy += zy
            self.zz += z.T @ z
            self.blocks.append((za, zy))
        else:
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
    step's measured v, omega are paired with the torque of L steps before (the feedback's delay). With fifth and sixth
    columns in ``tel``, the friction columns are built from them (``smooth``: centred averages of v, omega) instead."""
    n = tel.shape[0]
    last = 3 if fric is None else 3 + fric.n  # the torque's column
    out = np.empty((2 * n, last + 1))
    k = 0
    update = f.update
    v_col = tel[:, 0].tolist()
    w_col = tel[:, 1].tolist()
    tv_col = tel[:, 2].tolist()
    tw_col = tel[:, 3].tolist()
    fv_col, fw_col = (tel[:, 4].tolist(), tel[:, 5].tolist()) if tel.shape[1] > 5 else (v_col, w_col)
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
            fric.update(fv_col[i], fw_col[i], bool(running))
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


def _telemetry(log: LogFile, frames: bool = False) -> Iterator[tuple[np.ndarray, Frames | None]]:
    """The telemetry's needed columns, chunk by chunk: t, v, omega, tau_v, tau_omega, tau_right, tau_left, status,
    feedback ages, log time [s since the epoch], v_d, omega_d (the kinematic law's (17)), the wheel speed setpoints
    w_right_d, w_left_d; with ``frames``, the chunk's received CAN frames beside them."""
    cols = ("t", "v", "omega", "tau_v", "tau_omega", "tau_right", "tau_left", "status")
    for b in log.batches([TOPIC_TELEMETRY, TOPIC_RX] if frames else [TOPIC_TELEMETRY]):
        if b.telemetry is None or len(b.telemetry) == 0:
            if b.frames is not None:
                yield np.zeros((0, 15)), b.frames
            continue
        tel = b.telemetry
        yield (
            np.column_stack(
                [tel.col(c) for c in cols]
                + [tel.col("feedback_age_right"), tel.col("feedback_age_left"), tel.log_time]
                + [tel.col("v_d"), tel.col("omega_d"), tel.col("w_right_d"), tel.col("w_left_d")]
            ),
            b.frames,
        )


def slip_flags(
    v: np.ndarray,
    omega: np.ndarray,
    w_right_d: np.ndarray,
    w_left_d: np.ndarray,
    r: float,
    b: float,
    slip_speed: float = SLIP_SPEED,
) -> np.ndarray:
    """The steps flagged as slip (:data:`SLIP_SPEED`): the wheels' speeds q'_R = (v + b omega) / r,
    q'_L = (v - b omega) / r off the kinematic law's setpoints by more than ``slip_speed`` at the tyres,
    r (|q'_R - w_right_d| + |q'_L - w_left_d|) > slip_speed (a NaN is no flag)."""
    q_r = (v + b * omega) / r
    q_l = (v - b * omega) / r
    off: np.ndarray = r * (np.abs(q_r - w_right_d) + np.abs(q_l - w_left_d)) > slip_speed
    return off


def _with_reports(
    log: LogFile, torque: str, holder: list[_TorqueReports | None], wheels: Callable[[], WheelsConfig]
) -> Iterator[np.ndarray]:
    """The telemetry of :func:`_telemetry`, chunk by chunk; unless ``torque`` is ``commanded``, one chunk late, once
    the next chunk's frames have gone into the :class:`_TorqueReports` in ``holder`` (made at the first chunk on the
    ``wheels`` of the log's metadata, which is written before it): so each step has the reports after it, which
    its own chunk may not hold (the recorder writes frames and telemetry in separate blocks). ``holder[0] = None``
    stops the reports."""
    if torque == "commanded":
        for tel, _ in _telemetry(log):
            if tel.shape[0]:
                yield tel
        return
    held: np.ndarray | None = None
    for tel, frames in _telemetry(log, frames=True):
        if not holder:
            holder.append(_TorqueReports(wheels(), int(torque == "estimate")))
        rep = holder[0]
        if rep is not None:
            rep.add(frames, tel[:, 10], tel[:, 5:7])
        if held is not None:
            yield held
            held = None
        if tel.shape[0]:
            if rep is None:
                yield tel
            else:
                held = tel
    if held is not None:
        yield held


def _smoothed(chunks: Iterator[np.ndarray], half: int) -> Iterator[np.ndarray]:
    """The chunks with two more columns, v and omega averaged over the ``2 half + 1`` steps centred on each step
    (fewer at the log's ends): one chunk late, so each step has the ``half`` steps after it (``half`` = 0: as they
    are, no columns added). A centred average has no lag: the friction columns' sign-like tanh terms see the speeds'
    noise averaged out without a delay that would shift their zero crossings."""
    if half <= 0:
        yield from chunks
        return
    kernel = np.ones(2 * half + 1)
    tail = np.zeros((0, 2))  # the last ``half`` steps' v, omega before the held chunk
    held: np.ndarray | None = None
    for tel in chunks:
        if held is not None:
            yield _centred(held, tail, tel[:half, 1:3], kernel, half)
            tail = np.vstack([tail, held[:, 1:3]])[-half:]
        held = tel
    if held is not None:
        yield _centred(held, tail, np.zeros((0, 2)), kernel, half)


def _centred(tel: np.ndarray, before: np.ndarray, after: np.ndarray, kernel: np.ndarray, half: int) -> np.ndarray:
    """``tel`` with the centred averages of its v, omega (columns 1, 2) appended, from ``before`` and ``after``."""
    x = np.vstack([before, tel[:, 1:3], after])
    x = np.where(np.isfinite(x), x, 0.0)  # a non-finite step (excluded itself) must not spread to its neighbours
    n = np.convolve(np.ones(x.shape[0]), kernel, mode="same")
    a = before.shape[0]
    cols = [np.convolve(x[:, j], kernel, mode="same")[a : a + tel.shape[0]] / n[a : a + tel.shape[0]] for j in (0, 1)]
    return np.column_stack([tel, *cols])


class _TorqueReports:
    """The wheels' Get_Torques reports (ODrive 0.6, command 0x1C, received: Torque_Target, Torque_Estimate [N m at
    the motor]) from the log's CAN frames, as the wheel's N m (times gear_ratio x direction, the inverse of the
    drive I/O's wheel-to-motor map). ``which``: 0 Torque_Target (the drive's setpoint after its own limits: the
    torque-mode velocity limit, its torque limit), 1 Torque_Estimate (the drive's configured Kt times its measured
    Iq: its current loop's lag and voltage limit included).

    The drives report at their own rate (the emulator's 100 Hz, ODrive's ``torques_msg_rate_ms``), often slower than
    the steps: what is interpolated between reports is each report's difference from the command in effect when it
    was made (the step before it), added to every step's command: at the control rate that is the report itself,
    at a slower rate the step-to-step content of the command is kept and the drive's own departures from it
    (clamps, lag) are followed at the reports' rate. State carried across chunks: the last step and the last
    chunk's steps and the last four chunks' reports, per wheel."""

    def __init__(self, wheels: WheelsConfig, which: int) -> None:
        ws = (wheels.right, wheels.left)
        self.ids = tuple((w.node_id << 5) | int(Cmd.GET_TORQUES) for w in ws)
        self.factor = tuple(w.gear_ratio * w.direction for w in ws)
        self.which = which
        self.t: list[np.ndarray] = [np.zeros(0), np.zeros(0)]  # report log times [s]
        self.diff: list[np.ndarray] = [np.zeros(0), np.zeros(0)]  # report - command in effect [N m]
        self.steps = (np.zeros(0), np.zeros((0, 2)))  # the last chunk's steps: log time, commanded wheel torques
        self.pending = [(np.zeros(0), np.zeros(0)), (np.zeros(0), np.zeros(0))]  # reports after the last step
        self.count = [0, 0]
        self.departed = [0, 0]  # reports off the command (DEPART_REL, DEPART_ABS)
        self.off: list[np.ndarray] = [np.zeros(0, bool), np.zeros(0, bool)]  # each report's: off the command
        self.lag = [-1, -1]  # steps between a report and the command it reflects (-1: not yet known)
        self.parts: list[deque[tuple[np.ndarray, np.ndarray, np.ndarray]]] = [deque(maxlen=4), deque(maxlen=4)]

    def add(self, fr: Frames | None, step_t: np.ndarray, cmd: np.ndarray) -> None:
        """A chunk's received frames, and its steps' log times and commanded wheel torques (k, 2: right, left). A
        report after the last step known waits for the next chunk's steps (the recorder writes the frames and the
        telemetry in separate blocks: a chunk's frames may run ahead of its telemetry)."""
        st = np.concatenate([self.steps[0], step_t])
        sc = np.concatenate([self.steps[1], cmd])
        for i in range(2):
            t_rep, vals = self.pending[i]
            if fr is not None and len(fr):
                sel = (fr.can_id == self.ids[i]) & (fr.dlc == GET_TORQUES_06.size) & ~fr.rtr & ~fr.tx
                got = np.ascontiguousarray(fr.data[sel]).view("<f4").astype(float)  # (k, 2)
                t_rep = np.concatenate([t_rep, fr.t[sel]])
                vals = np.concatenate([vals, got[:, self.which] * self.factor[i]])
            ready = t_rep <= st[-1] if st.size else np.zeros(t_rep.size, bool)
            j = np.searchsorted(st, t_rep, side="left") - 1  # the last step before each report
            # The lag the most of the chunk's reports agree with (a chunk holds about a second: the lag may drift
            # by a step, a report stamped at a step's instant falling either side of it); with too few, the last.
            if ready.sum() >= LAG_REPORTS:
                self.lag[i] = self._best_lag(vals[ready], sc[:, i], j[ready])
            elif self.lag[i] < 0:  # not yet known: wait for more
                self.pending[i] = (t_rep, vals)
                continue
            self.pending[i] = (t_rep[~ready], vals[~ready])
            t_rep, vals, j = t_rep[ready], vals[ready], j[ready] - self.lag[i]
            keep = np.isfinite(vals) & (j >= 0)
            jk, vk = j[keep], vals[keep]
            d = vk - sc[jk, i]
            # Off the command: off the commands of the steps either side too (a report at a step's instant).
            tol = DEPART_REL * np.abs(vk) + DEPART_ABS
            off = np.abs(d) > tol
            for side in (-1, 1):
                off &= np.abs(vk - sc[np.clip(jk + side, 0, st.size - 1), i]) > tol
            self.count[i] += int(keep.sum())
            self.departed[i] += int(off.sum())
            # This chunk's reports and the three chunks' before (the steps are one chunk late, _with_reports, and
            # one more with ``smooth``).
            parts = self.parts[i]
            parts.append((t_rep[keep], d, off))
            self.t[i] = np.concatenate([p[0] for p in parts])
            self.diff[i] = np.concatenate([p[1] for p in parts])
            self.off[i] = np.concatenate([p[2] for p in parts])
        if step_t.size:  # the reports of the next chunk may reach back into this one's steps
            self.steps = (step_t, cmd)

    @staticmethod
    def _best_lag(vals: np.ndarray, cmd: np.ndarray, j: np.ndarray) -> int:
        """The number of steps (0 .. :data:`MAX_REPORT_LAG`) between a report and the command it reports: the one
        with the least median difference (the bus's and the drive's latency; in lockstep two steps; the median:
        reports where the drive clamps do not count)."""
        err = []
        for lag in range(MAX_REPORT_LAG + 1):
            jj = j - lag
            ok = jj >= 0
            err.append(float(np.median(np.abs(vals[ok] - cmd[jj[ok]]))) if ok.any() else math.inf)
        return int(np.argmin(err))

    def seen(self) -> bool:
        """Reports from both wheels so far."""
        return self.count[0] > 0 and self.count[1] > 0

    def at(self, t: np.ndarray, cmd: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """At the steps of log times ``t`` with commands ``cmd`` (k, 2): each wheel's applied torque, the command
        plus the reports' difference (linear between reports, held after the last); the steps without a report
        within :data:`REPORT_GAP` before them; the steps next to a report off the command (the report before or
        after them: between two reports the drive's torque is known only at their instants)."""
        out = []
        stale = np.zeros(t.size, bool)
        off = np.zeros(t.size, bool)
        for i in range(2):
            ti, di, oi = self.t[i], self.diff[i], self.off[i]
            if ti.size == 0:
                out.append(cmd[:, i].copy())
                stale[:] = True
                continue
            j = np.searchsorted(ti, t, side="right") - 1
            before = np.maximum(j, 0)
            stale |= (j < 0) | (t - ti[before] > REPORT_GAP)
            off |= oi[before] | oi[np.minimum(j + 1, ti.size - 1)]
            out.append(cmd[:, i] + np.interp(t, ti, di))
        return out[0], out[1], stale, off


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
    torque: str = "auto",
    iv: bool = False,
    smooth: float = 0.0,
    slip_speed: float = SLIP_SPEED,
) -> Identification:
    """Identify theta from the flight log at ``path`` (the steps with ``t_start <= t < t_end``); see the module.
    ``friction``: the per-wheel friction terms too; ``scrub``: the chassis' scrub torque T_s (both need r and b
    from the log's configuration). ``torque``: which torque the fit pairs with the motion (:data:`TORQUE_SOURCES`):
    ``commanded`` (the telemetry's tau_v, tau_omega), ``target``/``estimate`` (the drives' Get_Torques reports in
    the log's CAN frames, :class:`_TorqueReports`), ``auto`` (``estimate`` if both wheels report, else
    ``commanded``)."""
    _check_options(slip_speed, smooth, torque, coulomb_width, scrub_width, lowpass, delay, lowpass_order)
    with LogFile(path) as log:
        # An unfinished file's metadata is met as it is walked: the settings are read at the first telemetry.
        s = law_settings(log.metadata, alpha, period)
        inv_b = 1.0
        f: IdentificationFilter | None = None
        fric: _FrictionFilter | None = None
        lp: _RowLowpass | None = None
        delayed: deque[tuple[float, float]] | None = None
        acc = _Accumulator(3 + (4 if friction else 0) + (1 if scrub else 0), iv)
        # The instruments' own filters (``iv``): the same rows from the kinematic law's v_d, omega_d.
        fz: IdentificationFilter | None = None
        fric_z: _FrictionFilter | None = None
        lp_z: _RowLowpass | None = None
        delayed_z: deque[tuple[float, float]] | None = None
        prev_z = [0.0, 0.0, 0.0]
        pending_z: list[np.ndarray] = []
        excluded = {
            "status": 0,
            "stale_feedback": 0,
            "slip": 0,
            "saturation": 0,
            "stale_torque": 0,
            "drive_clamp": 0,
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
        reports: _TorqueReports | None = None
        used = torque  # the source used, once decided (auto: at the first telemetry)
        holder: list[_TorqueReports | None] = []
        chunks = _with_reports(log, torque, holder, lambda: law_settings(log.metadata, alpha, period).wheels)
        half = 0
        if smooth > 0.0:
            h0 = law_settings(log.metadata, alpha, period).period
            half = round(smooth / (h0 if math.isfinite(h0) else 1e-3))
        for tel in _smoothed(chunks, half):
            reports = holder[0] if holder else None
            t = tel[:, 0]
            if f is None:
                s = law_settings(log.metadata, alpha, period)
                inv_b = 1.0 / s.b if s.b else 1.0
                h = s.period
                if not math.isfinite(h):
                    dt = np.diff(t)
                    h = float(np.median(dt)) if dt.size else 1e-3
                    s.period = h
                if (friction or scrub) and (s.r is None or s.b is None):
                    raise LogError(
                        f"{path}: friction terms need the wheel radius r and half-track b, and the log's"
                        " configuration has no [robot] table"
                    )
                widths = (coulomb_width if friction else None, scrub_width if scrub else None)
                stages = (lowpass, lowpass_order, round(delay / h))
                f, fric, lp, delayed = _pipeline(s, h, acc.p + 1, widths, stages)
                if iv:  # the instruments' rows go through the same stages
                    fz, fric_z, lp_z, delayed_z = _pipeline(s, h, acc.p + 1, widths, stages)
                if reports is not None:
                    if torque == "auto":
                        used = "target" if reports.seen() and s.r is not None and s.b is not None else "commanded"
                    elif s.r is None or s.b is None:
                        raise LogError(
                            f"{path}: the drives' torque reports need the wheel radius r and half-track b, and the"
                            " log's configuration has no [robot] table"
                        )
                    if used == "commanded":
                        reports = holder[0] = None
            steps += t.size
            ok = _usable(tel, s, excluded, stale_periods, slip_speed, reports, used, (t_start, t_end))
            usable_n += int(ok.sum())
            if ok.any():
                t_lo = min(t_lo, float(t[ok][0]))
                t_hi = max(t_hi, float(t[ok][-1]))
            restart = np.diff(t, prepend=t_last if math.isfinite(t_last) else t[0]) > 1.5 * s.period
            t_last = float(t[-1])
            cols = tel[:, [1, 2, 3, 4, 15, 16]] if half > 0 else tel[:, 1:5]
            rows = _rows(f, cols, ok, restart, prev, inv_b, fric, lp, delayed)
            if fz is not None:  # the instruments: v_d, omega_d in place of the measured v, omega
                zcols = tel[:, [11, 12, 3, 4]]
                zcols = np.where(np.isfinite(zcols), zcols, 0.0)
                pending_z.append(_rows(fz, zcols, ok, restart, prev_z, inv_b, fric_z, lp_z, delayed_z))
            # Blocks of ``block`` seconds of steps for the sandwich (a chunk holds about a second).
            if not math.isfinite(block_start):
                block_start = float(t[0])
            pending.append(rows)
            if float(t[-1]) - block_start >= block:
                acc.add(np.vstack(pending), np.vstack(pending_z) if iv else None)
                pending = []
                pending_z = []
                block_start = float(t[-1])
        if pending:
            acc.add(np.vstack(pending), np.vstack(pending_z) if iv else None)
        check_readable(log, log.summary_counts() or {TOPIC_TELEMETRY: steps})
        widths = (coulomb_width if friction else None, scrub_width if scrub else None)
        res = _solve(acc, log, s, steps, usable_n, excluded, (t_lo, t_hi), poor_rel, str(path), widths)
        res.torque_source = _torque_source(used, s.kind, reports)
        res.settings["torque"] = used
        res.settings["lowpass"] = lowpass
        res.settings["lowpass_order"] = lowpass_order if lowpass > 0.0 else None
        res.settings["delay"] = round(delay / s.period) * s.period if math.isfinite(s.period) else delay
        res.settings["iv"] = iv
        res.settings["smooth"] = half * s.period if half else 0.0
        return res


def _pipeline(
    s: LawSettings,
    h: float,
    columns: int,
    widths: tuple[float | None, float | None],
    stages: tuple[float, int, int],
) -> tuple[IdentificationFilter, _FrictionFilter | None, _RowLowpass | None, deque[tuple[float, float]] | None]:
    """The stages one set of rows goes through (:func:`_rows`): the law's filter at period ``h`` [s]; the friction
    columns' filter where ``widths`` (Coulomb, scrub tanh widths [rad/s], None: that term off) asks for one; the
    ``stages`` (low-pass corner [rad/s] (0: none), its order, the torque's lag [steps]) as the low-pass over the
    ``columns`` of a row and the delay line of the torque."""
    coulomb, scrub = widths
    lowpass, order, lag = stages
    f = IdentificationFilter(s.alpha, h)
    fric = None
    if coulomb is not None or scrub is not None:
        assert s.r is not None and s.b is not None  # checked by the caller, with the log's name
        fric = _FrictionFilter(
            f, s.r, s.b, coulomb if coulomb is not None else COULOMB_WIDTH, coulomb is not None, scrub
        )
    lp = _RowLowpass(lowpass, h, order, columns) if lowpass > 0.0 else None
    delayed = deque([(0.0, 0.0)] * (lag + 1), maxlen=lag + 1) if lag > 0 else None
    return f, fric, lp, delayed


def _check_options(
    slip_speed: float,
    smooth: float,
    torque: str,
    coulomb_width: float,
    scrub_width: float,
    lowpass: float,
    delay: float,
    lowpass_order: int,
) -> None:
    """:func:`identify_log`'s options, each refused with its name and range."""
    if not (slip_speed >= 0.0 and math.isfinite(slip_speed)):
        raise ValueError(f"slip_speed: must be finite and >= 0 m/s (0: no slip flags), got {slip_speed!r}")
    if not (smooth >= 0.0 and math.isfinite(smooth)):
        raise ValueError(f"smooth: must be finite and >= 0 s (0: none), got {smooth!r}")
    if torque not in TORQUE_SOURCES:
        raise ValueError(f"torque: must be one of {', '.join(TORQUE_SOURCES)}, got {torque!r}")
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


def _usable(
    tel: np.ndarray,
    s: LawSettings,
    excluded: dict[str, int],
    stale_periods: float,
    slip_speed: float,
    reports: _TorqueReports | None,
    used: str,
    window: tuple[float, float],
) -> np.ndarray:
    """Which steps of a telemetry chunk the fit may use, each exclusion counted in ``excluded`` by its cause: a
    non-ok status, stale feedback, slip flags, saturated commands, a missing or clamped torque report, non-finite
    values, outside the ``window`` [s]. With the drives' estimates (``used == "estimate"``) their torque replaces
    the commanded tau_bar in ``tel`` in place."""
    t = tel[:, 0]
    ok = np.ones(t.size, bool)
    bad_status = tel[:, 7] != Status.OK
    excluded["status"] += int(bad_status.sum())
    ok &= ~bad_status
    age = np.fmax(tel[:, 8], tel[:, 9])  # NaN (no bus) is not stale
    stale = ok & (age > stale_periods * s.period * 1e6)
    excluded["stale_feedback"] += int(stale.sum())
    ok &= ~stale
    if slip_speed > 0.0 and s.r is not None and s.b is not None:
        slip = ok & slip_flags(tel[:, 1], tel[:, 2], tel[:, 13], tel[:, 14], s.r, s.b, slip_speed)
        excluded["slip"] += int(slip.sum())
        ok &= ~slip
    if s.r is not None and s.b is not None and s.kind not in VELOCITY_LOOP_KINDS:
        half_r = 0.5 * s.r
        t_r = half_r * (tel[:, 3] + tel[:, 4] / s.b)
        t_l = half_r * (tel[:, 3] - tel[:, 4] / s.b)
        tol = 1e-5 * (np.abs(tel[:, 5]) + np.abs(tel[:, 6])) + 1e-6
        sat = ok & ((np.abs(t_r - tel[:, 5]) > tol) | (np.abs(t_l - tel[:, 6]) > tol))
        excluded["saturation"] += int(sat.sum())
        ok &= ~sat
    if reports is not None and s.r is not None and s.b is not None:
        # The drives' reports over each step's period (its middle), in place of the commanded tau_bar.
        rep_r, rep_l, no_rep, off = reports.at(tel[:, 10], tel[:, 5:7])
        stale_t = ok & no_rep
        excluded["stale_torque"] += int(stale_t.sum())
        ok &= ~stale_t
        if used == "target":  # the drive clamped: its torque over the step is not known, the step is out
            clamp = ok & off
            excluded["drive_clamp"] += int(clamp.sum())
            ok &= ~clamp
        else:  # the drive's measured torque, between reports the command plus their difference
            tel[:, 3] = (rep_r + rep_l) / s.r
            tel[:, 4] = s.b * (rep_r - rep_l) / s.r
    fin = np.isfinite(tel[:, 1:5]).all(axis=1)
    excluded["nonfinite"] += int((ok & ~fin).sum())
    ok &= fin
    win = (t >= window[0]) & (t < window[1])
    excluded["outside_window"] += int((ok & ~win).sum())
    ok &= win
    return ok


def _torque_source(used: str, kind: str, reports: _TorqueReports | None) -> str:
    """What the fit's torque was, in one phrase (``Identification.torque_source``)."""
    if reports is not None:
        field_name = "Torque_Target" if used == "target" else "Torque_Estimate"
        velocity = kind in VELOCITY_LOOP_KINDS
        what = "the drives' torques as the loop recorded them" if velocity else "the torques commanded"
        return (
            f"{what}, corrected by the drives' reports (0.6 Get_Torques {field_name}:"
            f" {reports.count[0]} right, {reports.count[1]} left; {sum(reports.departed)} off the command)"
        )
    if kind in VELOCITY_LOOP_KINDS:  # the drives' own velocity loops: the record holds what they report
        return f"the drives' reported torques as the loop recorded them (Get_Torques Torque_Target, kind = {kind})"
    return "the torques commanded, as sent after the drives' limits (the log has no Get_Torques reports)"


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
    base: dict[str, Any] = dict(
        path=path,
        steps=steps,
        usable=usable,
        excluded=excluded,
        torque_source="",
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
    sv = np.linalg.svd(Ra, compute_uv=False)
    cond_raw = float(sv[0] / sv[-1]) if sv[-1] > 0 else math.inf
    if acc.iv:  # theta = (Z^T A)^-1 Z^T y (instrumental variables)
        theta = np.linalg.lstsq(acc.za, acc.zy, rcond=None)[0]
    colnorm = np.linalg.norm(Ra, axis=0)
    colnorm[colnorm == 0] = 1.0
    sv_eq = np.linalg.svd(Ra / colnorm, compute_uv=False)
    cond = float(sv_eq[0] / sv_eq[-1]) if sv_eq[-1] > 0 else math.inf
    AtA = acc.za if acc.iv else Ra.T @ Ra
    try:
        inv = np.linalg.inv(AtA)
    except np.linalg.LinAlgError:
        inv = np.full((p, p), math.inf)
    # The residual sum of squares at theta: |[A | y] [theta; -1]|^2 = |R [theta; -1]|^2.
    rss = float(np.sum((R @ np.append(theta, -1.0)) ** 2))
    dof = max(acc.n - p, 1)
    s2 = rss / dof
    iid = inv @ acc.zz @ inv.T if acc.iv else inv
    se_iid = np.sqrt(np.abs(np.diag(iid)) * s2)
    meat = np.zeros((p, p))
    for ata, aty in acc.blocks:
        g = aty - ata @ theta
        meat += np.outer(g, g)
    nb = len(acc.blocks)
    corr = nb / (nb - 1) if nb > 1 else 1.0  # small-sample factor of the cluster sandwich
    se = np.sqrt(np.abs(np.diag(inv @ meat @ inv.T)) * corr)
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
