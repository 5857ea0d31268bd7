"""Reference trajectories of the point Pa with closed-form first and second derivatives.

``eval_into(t, out)`` writes ``[x_d, y_d, x_d_dot, y_d_dot, x_d_ddot, y_d_ddot]`` (m, m/s, m/s^2) into the
caller's 6-element list: no allocation beyond the float results, so it can run inside the control step.
The second derivative feeds the analytic v_d_dot of the kinematic law (no numerical differentiation).
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from bisect import bisect_right
from typing import Any, Protocol

from wmr_rt.path.trajectory_file import PathSpline

X, Y, XD, YD, XDD, YDD = range(6)


class Trajectory(ABC):
    """A reference h_d(t) = [x_d, y_d] for Pa, twice differentiable."""

    @abstractmethod
    def eval_into(self, t: float, out: list[float]) -> None:
        """Write h_d, h_d_dot, h_d_ddot at time t [s] into ``out[0:6]``."""

    # The session's hooks, in the order it calls them (set-up and reports, never the step). A closed-form or file
    # reference needs none of them; the live reference (:mod:`wmr_rt.path.live_reference`) takes its stream here.

    def open(self) -> str:
        """At the session's configure, before the bus opens: take what the reference needs from outside (a
        socket). Returns a line for the user ("" for none); raises OSError naming what could not be opened (the
        session refuses the start)."""
        return ""

    def own_threads(self) -> list[tuple[str, int]]:
        """(name, native id) of the threads the reference runs, for the real-time set-up."""
        return []

    def start(self, x_a: float, y_a: float, phi: float, a: float, odometry: Any = None) -> None:  # noqa: B027
        """At activation, bring-up done: the robot's P_a (x_a, y_a) [m], its heading ``phi`` [rad], ``a`` [m] and
        its odometry (updated by each step before the reference is read)."""

    def counters(self) -> dict[str, float]:
        """The reference's own counters, for the run's report and log (none here)."""
        return {}

    def warnings(self) -> list[str]:
        """After the run: lines on what the reference dropped (none here)."""
        return []

    def refusal(self) -> tuple[float, str] | None:
        """After the run: ``(loop time [s], what)`` of the first input the reference refused, having brought
        itself to rest (a controlled stop: status REFERENCE_REFUSED); None if it refused nothing."""
        return None

    def close(self) -> None:  # noqa: B027 - a reference without resources releases nothing
        """At shutdown, however the run ended: release what :meth:`open` took."""


class FigureEight(Trajectory):
    """Eq. (56): x_r = x_g + R sin(2 omega_r t), y_r = y_g + R sin(omega_r t)."""

    def __init__(self, x_g: float, y_g: float, omega_r: float, R: float) -> None:
        self.x_g, self.y_g, self.omega_r, self.R = x_g, y_g, omega_r, R

    def eval_into(self, t: float, out: list[float]) -> None:
        w = self.omega_r
        R = self.R
        s2 = math.sin(2.0 * w * t)
        c2 = math.cos(2.0 * w * t)
        s1 = math.sin(w * t)
        c1 = math.cos(w * t)
        out[0] = self.x_g + R * s2
        out[1] = self.y_g + R * s1
        out[2] = 2.0 * R * w * c2
        out[3] = R * w * c1
        out[4] = -4.0 * R * w * w * s2
        out[5] = -R * w * w * s1


class Circle(Trajectory):
    """x = x_c + radius cos(omega t + phase), y = y_c + radius sin(omega t + phase)."""

    def __init__(self, x_c: float, y_c: float, radius: float, omega: float, phase: float = 0.0) -> None:
        self.x_c, self.y_c, self.radius, self.omega, self.phase = x_c, y_c, radius, omega, phase

    def eval_into(self, t: float, out: list[float]) -> None:
        w = self.omega
        rho = self.radius
        ang = w * t + self.phase
        c = math.cos(ang)
        s = math.sin(ang)
        out[0] = self.x_c + rho * c
        out[1] = self.y_c + rho * s
        out[2] = -rho * w * s
        out[3] = rho * w * c
        out[4] = -rho * w * w * c
        out[5] = -rho * w * w * s


class Line(Trajectory):
    """(x0, y0) + speed t (cos heading, sin heading)."""

    def __init__(self, x0: float, y0: float, heading: float, speed: float) -> None:
        self.x0, self.y0 = x0, y0
        self.vx = speed * math.cos(heading)
        self.vy = speed * math.sin(heading)

    def eval_into(self, t: float, out: list[float]) -> None:
        out[0] = self.x0 + self.vx * t
        out[1] = self.y0 + self.vy * t
        out[2] = self.vx
        out[3] = self.vy
        out[4] = 0.0
        out[5] = 0.0


class ExciteShape(Protocol):
    """What :class:`Excite` reads of its figure (:class:`~wmr_rt.config.controller.ExciteConfig` has it): the path
    unit knows nothing of the configuration's classes (tests/test_layout.py)."""

    @property
    def x_c(self) -> float: ...
    @property
    def y_c(self) -> float: ...
    @property
    def half_width(self) -> float: ...
    @property
    def half_height(self) -> float: ...
    @property
    def omega(self) -> float: ...
    @property
    def speed_variation(self) -> float: ...
    @property
    def omega_m(self) -> float: ...


class Excite(Trajectory):
    """``kind = "excite"`` (:class:`~wmr_rt.config.controller.ExciteConfig`): a figure-eight at a varying rate,
    x = x_c + A sin(2 phi), y = y_c + B sin(phi), phi = omega t + (k omega / omega_m) sin(omega_m t)."""

    def __init__(self, cfg: ExciteShape) -> None:
        self.x_c, self.y_c = cfg.x_c, cfg.y_c
        self.A, self.B = cfg.half_width, cfg.half_height
        self.w = cfg.omega
        self.k = cfg.speed_variation
        self.wm = cfg.omega_m

    def eval_into(self, t: float, out: list[float]) -> None:
        w = self.w
        wm = self.wm
        kw = self.k * w
        sm = math.sin(wm * t)
        cm = math.cos(wm * t)
        phi = w * t + (kw / wm) * sm
        dphi = w + kw * cm
        ddphi = -kw * wm * sm
        A = self.A
        B = self.B
        s2 = math.sin(2.0 * phi)
        c2 = math.cos(2.0 * phi)
        s1 = math.sin(phi)
        c1 = math.cos(phi)
        out[0] = self.x_c + A * s2
        out[1] = self.y_c + B * s1
        out[2] = 2.0 * A * c2 * dphi
        out[3] = B * c1 * dphi
        out[4] = -4.0 * A * s2 * dphi * dphi + 2.0 * A * c2 * ddphi
        out[5] = -B * s1 * dphi * dphi + B * c1 * ddphi


class FileTrajectory(Trajectory):
    """A fitted waypoint file (:mod:`wmr_rt.path.trajectory_file`): a C2 piecewise cubic in t, holding its first point
    before its first knot and its last point from its last knot on (zero derivatives there).

    The coefficients become Python floats here, once; :meth:`eval_into` finds the segment with a cursor (t only
    grows in the loop: the common case is the same segment or the next one, found without any allocation) and
    falls back to a bisection when t jumps. Segment 0 is the hold before the start, segment S+1 the hold after the
    end, 1..S the spline's.
    """

    def __init__(self, spline: PathSpline) -> None:
        self.spline = spline
        knots = [float(k) for k in spline.knots]
        s = len(knots) - 1
        inf = math.inf
        # Segment p covers [lo[p], hi[p]); its polynomial is in tau = t - org[p].
        self._lo_of = [-inf, *knots[:-1], knots[-1]]
        self._hi_of = [knots[0], *knots[1:], inf]
        self._org_of = [knots[0], *knots[:-1], knots[-1]]
        self._next_of = [*range(1, s + 2), s + 1]  # preallocated successors: no int is made while stepping
        cx = spline.coef_x.tolist()
        cy = spline.coef_y.tolist()
        x0, y0 = float(spline.waypoints[0, 0]), float(spline.waypoints[0, 1])
        x1, y1 = float(spline.waypoints[-1, 0]), float(spline.waypoints[-1, 1])
        # Per segment: a, b, c, d, 2c, 3d, 6d of x, then of y (the derivatives' Horner forms need no products with
        # constants in the step).
        zero = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
        self._coef_of = [
            (x0, *zero, y0, *zero),
            *(
                (ax, bx, cx_, dx, 2.0 * cx_, 3.0 * dx, 6.0 * dx, ay, by, cy_, dy, 2.0 * cy_, 3.0 * dy, 6.0 * dy)
                for (ax, bx, cx_, dx), (ay, by, cy_, dy) in zip(cx, cy, strict=True)
            ),
            (x1, *zero, y1, *zero),
        ]
        self._load(0)

    def _load(self, p: int) -> None:
        self._seg = p
        self._lo = self._lo_of[p]
        self._hi = self._hi_of[p]
        self._org = self._org_of[p]
        (
            self._ax,
            self._bx,
            self._cx,
            self._dx,
            self._c2x,
            self._d3x,
            self._d6x,
            self._ay,
            self._by,
            self._cy,
            self._dy,
            self._c2y,
            self._d3y,
            self._d6y,
        ) = self._coef_of[p]

    def _seek(self, t: float) -> None:
        p = self._next_of[self._seg]
        if self._lo_of[p] <= t < self._hi_of[p]:  # the next segment: the loop's usual crossing
            self._load(p)
            return
        # t jumped (or is before the segment): bisect. This makes an int, the only allocation, and only on a jump.
        self._load(min(max(bisect_right(self._lo_of, t) - 1, 0), len(self._lo_of) - 1))

    def eval_into(self, t: float, out: list[float]) -> None:
        if not self._lo <= t < self._hi:
            self._seek(t)
        dt = t - self._org
        c2x = self._c2x
        c2y = self._c2y
        out[0] = self._ax + dt * (self._bx + dt * (self._cx + dt * self._dx))
        out[1] = self._ay + dt * (self._by + dt * (self._cy + dt * self._dy))
        out[2] = self._bx + dt * (c2x + dt * self._d3x)
        out[3] = self._by + dt * (c2y + dt * self._d3y)
        out[4] = c2x + dt * self._d6x
        out[5] = c2y + dt * self._d6y
