"""The per-wheel friction basis: one source of truth for the law (opt-in, ``[controller.dynamic] friction``) and
for identification (``wmr-rt identify --friction``). An extension of the paper's model (decisions D80, D83;
derivation in docs/law-friction.md), not in Onat & Ozkan.

Each wheel i in {R, L}, at wheel speed q'_i [rad/s], carries viscous and smoothed Coulomb friction,

    tau_f,i = f_v,i q'_i + f_c,i tanh(q'_i / w),   q'_R = (v + b omega) / r,   q'_L = (v - b omega) / r,

linear in theta_f = [f_v,R, f_v,L, f_c,R, f_c,L]. Through B_bar = (1/r) [[1, 1], [b, -b]] of (8) it adds to
tau_bar = [tau_v, tau_omega] the columns

    Y_f = (1/r) [[q'_R, q'_L, s_R, s_L], [b q'_R, -b q'_L, b s_R, -b s_L]],   s_i = tanh(q'_i / w)

(:data:`COLUMN_WHEEL`, :data:`COLUMN_SIGN`: column k belongs to wheel ``COLUMN_WHEEL[k]``, and its tau_omega row
entry is ``COLUMN_SIGN[k] * b`` times its tau_v row entry). The transpose maps a body vector x = [x_v, x_omega] to
the wheels: Y_f^T x = [q'_R x_R, q'_L x_L, s_R x_R, s_L x_L] with x_R = (x_v + b x_omega) / r, x_L = (x_v - b
x_omega) / r (that is, B_bar^T x).

:class:`FrictionBasis` evaluates the basis [q'_R, q'_L, s_R, s_L] at a body velocity into preallocated floats (the
control step's path: no allocation); :func:`friction_columns` is the readable array reference of Y_f.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

#: The friction parameters theta_f, in the order they follow [m, I, m_c d] in theta.
FRICTION_PARAMS = ("f_v,R", "f_v,L", "f_c,R", "f_c,L")
#: Their units: viscous [N m s/rad] and Coulomb [N m] coefficients at the wheel.
FRICTION_UNITS = ("N m s/rad", "N m s/rad", "N m", "N m")
#: The number of friction parameters (theta has 3 + N_FRICTION entries with friction on).
N_FRICTION = 4
#: The wheel of each friction column: 0 right, 1 left.
COLUMN_WHEEL = (0, 1, 0, 1)
#: The sign of b in each column's tau_omega row: tau_omega row = sign * b * tau_v row.
COLUMN_SIGN = (1.0, -1.0, 1.0, -1.0)
#: The Coulomb term's tanh width w [rad/s of the wheel] (a modelling choice, D80): below it the term is linear.
COULOMB_WIDTH = 0.5

_tanh = math.tanh  # a module global: cheaper per step than the attribute of math


def check_width(width: float) -> float:
    """``width`` if it is a usable tanh width (finite, > 0 rad/s); else ValueError naming it."""
    if not (isinstance(width, int | float) and math.isfinite(width) and width > 0.0):
        raise ValueError(f"coulomb_width: must be finite and > 0 rad/s, got {width!r}")
    return float(width)


class FrictionBasis:
    """The basis [q'_R, q'_L, tanh(q'_R / w), tanh(q'_L / w)] of the friction columns at a body velocity.

    :meth:`update` overwrites the float attributes ``q_R``, ``q_L``, ``s_R``, ``s_L``; the columns of Y_f are these
    over r (tau_v row) and times +-b / r (tau_omega row).
    """

    __slots__ = ("b", "inv_r", "inv_w", "q_L", "q_R", "r", "s_L", "s_R", "width")

    def __init__(self, r: float, b: float, width: float = COULOMB_WIDTH) -> None:
        self.r = r
        self.b = b
        self.inv_r = 1.0 / r
        self.width = check_width(width)
        self.inv_w = 1.0 / self.width
        self.q_R = 0.0
        self.q_L = 0.0
        self.s_R = 0.0
        self.s_L = 0.0

    def update(self, v: float, w: float) -> None:
        """The basis at body velocity (v [m/s], omega [rad/s]): wheel speeds q'_i [rad/s] and tanh(q'_i / w)."""
        bw = self.b * w
        inv_r = self.inv_r
        q_R = (v + bw) * inv_r
        q_L = (v - bw) * inv_r
        inv_w = self.inv_w
        self.q_R = q_R
        self.q_L = q_L
        self.s_R = _tanh(q_R * inv_w)
        self.s_L = _tanh(q_L * inv_w)


def wheel_basis(v: float, w: float, r: float, b: float, width: float = COULOMB_WIDTH) -> tuple[float, ...]:
    """[q'_R, q'_L, s_R, s_L] at body velocity (v, omega) (:class:`FrictionBasis` as a tuple)."""
    fb = FrictionBasis(r, b, width)
    fb.update(v, w)
    return (fb.q_R, fb.q_L, fb.s_R, fb.s_L)


def columns_of_basis(basis: tuple[float, ...] | list[float], r: float, b: float) -> NDArray[np.float64]:
    """Y_f (2 x 4) from a basis [x_0..x_3] (the plain one, or filtered): row tau_v x_k / r, row tau_omega
    sign_k b x_k / r."""
    inv_r = 1.0 / r
    out = np.empty((2, N_FRICTION))
    for k in range(N_FRICTION):
        out[0, k] = basis[k] * inv_r
        out[1, k] = COLUMN_SIGN[k] * b * basis[k] * inv_r
    return out


def friction_columns(v: float, w: float, r: float, b: float, width: float = COULOMB_WIDTH) -> NDArray[np.float64]:
    """Y_f of the module docstring at body velocity (v, omega), shape (2, 4): Y_f theta_f = B_bar tau_f."""
    return columns_of_basis(wheel_basis(v, w, r, b, width), r, b)
