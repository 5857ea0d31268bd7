"""Cubic splines with numpy (configure time only): the natural spline and the rest-to-rest spline.

A spline over knots ``t_0 < ... < t_S`` is stored per segment as ``q(t) = a + b tau + c tau^2 + d tau^3`` with
``tau = t - t_k`` on ``[t_k, t_{k+1}]``: an ``(S, 4)`` array ``[a, b, c, d]`` per coordinate. Both kinds are C2
(value, slope and curvature continuous at every knot) and are found from the knots' second derivatives ``M_k`` by
one tridiagonal solve (Thomas algorithm: every system here is diagonally dominant):

- :func:`natural_spline`: interpolates every point, ``M = 0`` at both ends.
- :func:`rest_to_rest_spline`: interpolates every point and starts and ends with zero velocity AND zero
  acceleration, so that holding the end points before and after (zero derivatives) stays C2. Two conditions per
  end are two more than a cubic spline has free, so two free knots are added, at the middle of the first and of the
  last interval, whose values are not prescribed (Biagiotti & Melchiorri, *Trajectory Planning for Automatic
  Machines and Robots*, section 4.4.4). With two points, the free knots sit at one and two thirds.

The evaluation in the control step is elsewhere (:class:`wmr_rt.path.trajectory.FileTrajectory`): Horner on Python
floats taken from these arrays once.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

F64 = NDArray[np.float64]


def solve_tridiagonal(sub: F64, diag: F64, sup: F64, rhs: F64) -> F64:
    """Solve the tridiagonal system (``sub[0]`` and ``sup[-1]`` unused) for every column of ``rhs`` (n x m)."""
    n = diag.shape[0]
    c = np.zeros(n)
    d = np.zeros_like(rhs)
    c[0] = sup[0] / diag[0]
    d[0] = rhs[0] / diag[0]
    for i in range(1, n):
        den = diag[i] - sub[i] * c[i - 1]
        c[i] = sup[i] / den
        d[i] = (rhs[i] - sub[i] * d[i - 1]) / den
    x = np.empty_like(rhs)
    x[-1] = d[-1]
    for i in range(n - 2, -1, -1):
        x[i] = d[i] - c[i] * x[i + 1]
    return x


def _second_derivatives(knots: F64, alpha: F64, beta: F64) -> F64:
    """The knots' second derivatives M (M_0 = M_K = 0) of the C2 spline whose knot values are
    ``q_k = alpha_k + beta_k M_k`` (beta is zero where the value is prescribed). ``alpha``: (K+1, m)."""
    n_knots = knots.shape[0]
    m = np.zeros_like(alpha)
    if n_knots < 3:
        return m
    h = np.diff(knots)
    hl, hr = h[:-1], h[1:]  # the intervals left and right of each interior knot
    # Continuity of the slope at interior knot k, with q_j = alpha_j + beta_j M_j moved to the left:
    # (h_{k-1} - 6 beta_{k-1}/h_{k-1}) M_{k-1} + (2(h_{k-1} + h_k) + 6 beta_k (1/h_{k-1} + 1/h_k)) M_k
    #   + (h_k - 6 beta_{k+1}/h_k) M_{k+1} = 6 ((alpha_{k+1} - alpha_k)/h_k - (alpha_k - alpha_{k-1})/h_{k-1})
    sub = hl - 6.0 * beta[:-2] / hl
    diag = 2.0 * (hl + hr) + 6.0 * beta[1:-1] * (1.0 / hl + 1.0 / hr)
    sup = hr - 6.0 * beta[2:] / hr
    slope = np.diff(alpha, axis=0) / h[:, None]
    rhs = 6.0 * (slope[1:] - slope[:-1])
    m[1:-1] = solve_tridiagonal(sub, diag, sup, rhs)
    return m


def _coefficients(knots: F64, q: F64, m: F64) -> F64:
    """Per-segment ``[a, b, c, d]`` from knot values q and second derivatives M: shape (S, 4, m)."""
    h = np.diff(knots)[:, None]
    q0, q1 = q[:-1], q[1:]
    m0, m1 = m[:-1], m[1:]
    a = q0
    b = (q1 - q0) / h - h * (2.0 * m0 + m1) / 6.0
    c = 0.5 * m0
    d = (m1 - m0) / (6.0 * h)
    return np.stack([a, b, c, d], axis=1)


def natural_spline(knots: F64, values: F64) -> F64:
    """The natural cubic spline through ``(knots[k], values[k])`` (values: (n, m), n >= 2): (n-1, 4, m)."""
    beta = np.zeros(knots.shape[0])
    m = _second_derivatives(knots, values, beta)
    return _coefficients(knots, values, m)


def rest_to_rest_knots(knots: F64) -> tuple[F64, NDArray[np.intp]]:
    """The knots of :func:`rest_to_rest_spline` (the given ones and the two free ones), and the index of each given
    knot among them."""
    n = knots.shape[0]
    if n == 2:
        t0, t1 = float(knots[0]), float(knots[1])
        full = np.array([t0, t0 + (t1 - t0) / 3.0, t0 + 2.0 * (t1 - t0) / 3.0, t1])
        return full, np.array([0, 3])
    first = 0.5 * (knots[0] + knots[1])
    last = 0.5 * (knots[-2] + knots[-1])
    full = np.concatenate([knots[:1], [first], knots[1:-1], [last], knots[-1:]])
    idx = np.concatenate([[0], np.arange(2, n), [n + 1]])
    return full, idx


def rest_to_rest_spline(knots: F64, values: F64) -> tuple[F64, F64]:
    """The C2 spline through ``(knots[k], values[k])`` (values: (n, m), n >= 2) with zero first and second
    derivatives at both ends. Returns its knots (the given ones and two free ones) and coefficients (S, 4, m)."""
    full, idx = rest_to_rest_knots(knots)
    k_last = full.shape[0] - 1
    h = np.diff(full)
    alpha = np.zeros((full.shape[0], values.shape[1]))
    alpha[idx] = values
    beta = np.zeros(full.shape[0])
    # The free knots: zero velocity (and M = 0) at an end gives q_1 = q_0 + h_0^2 M_1 / 6, and the same at the end.
    alpha[1] = values[0]
    beta[1] = h[0] * h[0] / 6.0
    alpha[k_last - 1] = values[-1]
    beta[k_last - 1] = h[-1] * h[-1] / 6.0
    m = _second_derivatives(full, alpha, beta)
    q = alpha + beta[:, None] * m
    return full, _coefficients(full, q, m)


def evaluate(knots: F64, coef: F64, t: F64, derivative: int = 0) -> F64:
    """Vectorised evaluation (checks and tests): the ``derivative``-th derivative at times ``t`` (clamped to the
    knots' span), shape (len(t), m)."""
    seg = np.clip(np.searchsorted(knots, t, side="right") - 1, 0, coef.shape[0] - 1)
    tau = (np.clip(t, knots[0], knots[-1]) - knots[seg])[:, None]
    a, b, c, d = coef[seg, 0], coef[seg, 1], coef[seg, 2], coef[seg, 3]
    if derivative == 0:
        out: F64 = a + tau * (b + tau * (c + tau * d))
    elif derivative == 1:
        out = b + tau * (2.0 * c + 3.0 * tau * d)
    elif derivative == 2:
        out = 2.0 * c + 6.0 * tau * d
    else:
        raise ValueError(f"derivative must be 0, 1 or 2, got {derivative}")
    return out


def segment_samples(knots: F64, per_segment: int) -> tuple[F64, NDArray[np.intp]]:
    """``per_segment + 1`` evenly spaced times on every segment (both ends included) and each one's segment."""
    s = knots.shape[0] - 1
    frac = np.linspace(0.0, 1.0, per_segment + 1)
    h = np.diff(knots)
    t = (knots[:-1, None] + h[:, None] * frac[None, :]).ravel()
    seg = np.repeat(np.arange(s), per_segment + 1)
    return t, seg


def peak_speed_per_segment(knots: F64, coef: F64, per_segment: int = 32) -> F64:
    """max |q'| of a planar spline (coef: (S, 4, 2)) on each segment, from ``per_segment + 1`` samples."""
    frac = np.linspace(0.0, 1.0, per_segment + 1)[None, :]
    tau = np.diff(knots)[:, None] * frac
    b, c, d = coef[:, 1, :], coef[:, 2, :], coef[:, 3, :]
    vx = b[:, None, 0] + tau * (2.0 * c[:, None, 0] + 3.0 * tau * d[:, None, 0])
    vy = b[:, None, 1] + tau * (2.0 * c[:, None, 1] + 3.0 * tau * d[:, None, 1])
    peak: F64 = np.max(np.hypot(vx, vy), axis=1)
    return peak


def peak_accel_per_segment(knots: F64, coef: F64) -> F64:
    """max |q''| of a planar spline on each segment: exact, since q'' is linear on a segment (its norm is convex, so
    its largest value is at an end)."""
    h = np.diff(knots)
    c, d = coef[:, 2, :], coef[:, 3, :]
    start = np.hypot(2.0 * c[:, 0], 2.0 * c[:, 1])
    end = np.hypot(2.0 * c[:, 0] + 6.0 * h * d[:, 0], 2.0 * c[:, 1] + 6.0 * h * d[:, 1])
    peak: F64 = np.maximum(start, end)
    return peak
