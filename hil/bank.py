"""A bank of identification models from the robot's physical parameters and their uncertainty.

The controller's bank (``[controller.bank] models``, eq. (36)) is N initial estimates theta_hat_j(0) of
theta = [m, I, m_c d] (11). Here they come from what is known about the robot: Table 1's quantities as built
(``[plant]``), ranges for the platform's own uncertain quantities (``[uncertainty]``: m_c, d, I_c) and a payload
(``[payload]``: mass, offset of its centre of mass ahead of P0 along the heading, inertia about its own centre).

The loaded robot is the platform with the payload rigidly added (parallel-axis theorem); its Table 1 quantities
are :func:`loaded_platform`, and theta follows from (9), (11) (:func:`wmr_rt.law.dynamics.theta_from_physical`):

    m_c' = m_c + p,   m_c' d' = m_c d + p d_p,   I_c' + m_c' d'^2 = I_c + m_c d^2 + I_p + p d_p^2

    theta = [m_c' + 2 m_w,  I_c' + 2 I_m + m_c' d'^2 + 2 m_w b^2,  m_c' d']

Every uncertain quantity spans [lo, hi]; the box of them is the uncertainty set, its image under the relations the
set of true thetas. Spreads of N models over it (:data:`SPREADS`):

- ``line``: the paper's (section 4): N models evenly spaced in theta between the all-low and the all-high corner;
- ``grid``: a product grid over the uncertain quantities (counts per quantity chosen so that their product is at
  most N, the finest where theta moves most), each node mapped through the relations;
- ``cover``: greedy farthest-point selection (the 2-approximation of the k-centre problem) from a dense grid of
  the box, starting at the all-low corner: it minimises the covering radius.

Distances in theta are measured per component in units of that component's span over the set (the L-infinity
norm of the normalised difference); the covering radius of a bank (:func:`coverage`) is the largest such distance
from a robot of the set (a dense grid of the box) to its nearest model. Model 1, the one active at t = 0, is the
all-low corner in every spread (the paper's bank starts at its model 1, its lightest).

With a ``[friction]`` table (or ``wmr-rt bank --viscous LO HI --coulomb LO HI``) the law carries the friction terms
(``[controller.dynamic] friction = true``, decision D83): theta = [m, I, m_c d, f_v,R, f_v,L, f_c,R, f_c,L], and the
per-wheel viscous and Coulomb coefficients are two more uncertain quantities (``friction.viscous`` [N m s/rad],
``friction.coulomb`` [N m] at the wheel, the same for both wheels): every spread, the covering radius and the checks
then work in the 7 entries of theta.

Pure: no simulation here (``wmr-rt bank --check`` in hil/cli/bank.py runs the closed loop). A design-time tool: its
users are the harness's ``wmr-rt bank`` and ``wmr-rt bank check`` (hil/cli/bank.py, hil/cli/bank_check.py), so it
lives in the harness, not in the robot's control law; its output, ``[controller.bank]``, is what the robot reads.
"""

from __future__ import annotations

import functools
import itertools
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from wmr_rt.config.controller import (
    FRICTION_RANGES,
    MAX_MODELS,
    N_THETA,
    N_THETA_FRICTION,
    THETA_RANGES,
    RobotGeometry,
    robot_geometry_from_table,
)
from wmr_rt.config.loader import ConfigError, build, check_root, in_range, quantity, range_text, read_toml
from wmr_rt.law.dynamics import PhysicalParams, theta_from_physical

__all__ = [
    "DEFAULT_SPREAD",
    "QUANTITIES",
    "SPREADS",
    "Axis",
    "BankSpec",
    "FrictionRanges",
    "PayloadRanges",
    "PlatformRanges",
    "RobotSpec",
    "axes",
    "bank_toml",
    "check_points",
    "coverage",
    "distance_to_set",
    "grid_counts",
    "load_robot_spec",
    "loaded_platform",
    "make_bank",
    "nearest_model",
    "robot_spec_from_dict",
    "round_models",
    "theta_at",
    "theta_scale",
    "uncertain_axes",
]

Theta = tuple[float, ...]  # [m, I, m_c d], with [friction] then [f_v,R, f_v,L, f_c,R, f_c,L]
FloatArray = NDArray[np.float64]

SPREADS = ("line", "grid", "cover")
#: The spread ``wmr-rt bank`` writes unless told otherwise, chosen by the measured tracking errors of
#: ``wmr-rt bank --check`` on two robots (/work/runs/decision-bank.md).
DEFAULT_SPREAD = "line"
#: Candidate robots of the dense grid (cover's candidates, coverage's test set): at most about this many.
DENSE_POINTS = 4096

_TOP_LEVEL = ("name", "description", "robot", "plant", "uncertainty", "payload", "friction", "bank")


def _range_field(unit: str, lo: float, hi: float, default: tuple[float, ...] | None = None) -> Any:
    meta = {**quantity(unit, lo, hi), "length": 2}
    if default is None:
        return field(metadata=meta)
    return field(default=default, metadata=meta)


def _check_order(obj: Any, where: str, names: Sequence[str]) -> None:
    for name in names:
        r = getattr(obj, name)
        if r and not r[0] <= r[1]:
            raise ConfigError(f"{where} {name}: the range [lo, hi] needs lo <= hi, got {list(r)}")


@dataclass(frozen=True)
class PlatformRanges:
    """``[uncertainty]``: ranges [lo, hi] of the platform's own quantities (in place of ``[plant]``'s value; each
    must contain it). An absent key is known exactly."""

    m_c: tuple[float, ...] = _range_field("kg", 0.01, 1e4, ())
    d: tuple[float, ...] = _range_field("m", -10.0, 10.0, ())
    I_c: tuple[float, ...] = _range_field("kg m^2", 1e-4, 1e4, ())

    def validate(self, where: str) -> None:
        _check_order(self, where, ("m_c", "d", "I_c"))


@dataclass(frozen=True)
class PayloadRanges:
    """``[payload]``: what the robot carries, unknown to the controller; each a number or a range [lo, hi]."""

    mass: tuple[float, ...] = _range_field("kg", 0.0, 1e4)
    # Its centre of mass ahead of P0 along the heading (negative: behind the axle) [m].
    offset: tuple[float, ...] = _range_field("m", -10.0, 10.0, (0.0, 0.0))
    # About its own centre of mass, vertical axis (0: a point mass) [kg m^2].
    inertia: tuple[float, ...] = _range_field("kg m^2", 0.0, 1e4, (0.0, 0.0))

    def validate(self, where: str) -> None:
        _check_order(self, where, ("mass", "offset", "inertia"))


@dataclass(frozen=True)
class FrictionRanges:
    """``[friction]``: each wheel's viscous and smoothed Coulomb friction, tau_f = f_v q' + f_c tanh(q' / w) (D83), as
    ranges [lo, hi] (or a number: known) the bank's models cover; the same for both wheels. With it the bank's models
    have 7 entries and the written configuration turns ``[controller.dynamic] friction`` on (Gamma's friction entries
    ``gamma``, the projection box's friction bounds [0, ``max``] when the box is on)."""

    viscous: tuple[float, ...] = _range_field("N m s/rad at the wheel", 0.0, 1e4)
    coulomb: tuple[float, ...] = _range_field("N m at the wheel", 0.0, 1e4)
    # The Coulomb term's tanh width w [rad/s of the wheel], written to [controller.dynamic] coulomb_width.
    coulomb_width: float = field(default=0.5, metadata=quantity("rad/s of the wheel", 0.0, 1e3, lo_open=True))
    # Gamma's friction entries [viscous, Coulomb] (each for both wheels), written to [controller.dynamic] Gamma.
    gamma: tuple[float, ...] = field(default=(0.05, 2.0), metadata={**quantity("", 0.0, 1e4), "length": 2})
    # The projection box's upper bounds [viscous, Coulomb] (0: twice the range's high end, 1 if that is 0).
    max: tuple[float, ...] = field(default=(0.0, 0.0), metadata={**quantity("", 0.0, 1e4), "length": 2})

    def validate(self, where: str) -> None:
        _check_order(self, where, ("viscous", "coulomb"))
        for i, name in enumerate(("viscous", "coulomb")):
            top = getattr(self, name)[1]
            if self.max[i] and self.max[i] < top:
                raise ConfigError(f"{where} max: entry {i} ({name}) {self.max[i]!r} is below the range's {top!r}")

    def box_max(self) -> tuple[float, float]:
        """The projection box's upper friction bounds [viscous, Coulomb]: ``max``, else twice the range's high end
        (1 for a range [0, 0]: the box needs room above its lower bound 0)."""
        v_hi, c_hi = self.viscous[1], self.coulomb[1]
        return (self.max[0] or (2.0 * v_hi if v_hi > 0.0 else 1.0), self.max[1] or (2.0 * c_hi if c_hi > 0.0 else 1.0))

    def nominal(self) -> tuple[float, float]:
        """The middle of each range [viscous, Coulomb]."""
        return (0.5 * (self.viscous[0] + self.viscous[1]), 0.5 * (self.coulomb[0] + self.coulomb[1]))


@dataclass(frozen=True)
class BankSpec:
    """``[bank]``: how many models, and the single-model controller's initial estimate for the comparison."""

    models: int = field(default=10, metadata=quantity("", 1, MAX_MODELS))
    # theta_hat(0) of the single model [m, I, m_c d] (with [friction], 7 entries); empty: the robot as built
    # (``[plant]``, and the middle of the friction ranges).
    single: tuple[float, ...] = ()

    def validate(self, where: str) -> None:
        if not self.single:
            return
        if len(self.single) not in (N_THETA, N_THETA_FRICTION):
            raise ConfigError(
                f"{where} single: expected 3 entries [m, I, m_c d] (7 with [friction]: then f_v,R, f_v,L, f_c,R,"
                " f_c,L),"
                f" got {len(self.single)}"
            )
        _check_theta(self.single, f"{where} single")


def _check_theta(th: Sequence[float], loc: str) -> None:
    for i, (what, lo, hi, lo_open) in enumerate((THETA_RANGES + FRICTION_RANGES)[: len(th)]):
        meta = quantity(what[0], lo, hi, lo_open=lo_open)
        if not in_range(th[i], meta):
            raise ConfigError(f"{loc}: entry {i} ({what[1]}): must be in {range_text(meta)}, got {th[i]!r}")


@dataclass(frozen=True)
class RobotSpec:
    """A validated robot description for ``wmr-rt bank --robot``."""

    name: str
    description: str
    source: str
    robot: RobotGeometry
    plant: PhysicalParams
    uncertainty: PlatformRanges
    payload: PayloadRanges | None
    bank: BankSpec
    friction: FrictionRanges | None = None

    @property
    def n_theta(self) -> int:
        """Entries of theta: 3, 7 with ``[friction]``."""
        return N_THETA if self.friction is None else N_THETA_FRICTION

    @property
    def theta_nominal(self) -> Theta:
        """theta of the robot as built (``[plant]``, no payload; with ``[friction]``, the middle of its ranges)."""
        th = theta_from_physical(self.plant, self.robot.b)
        if self.friction is None:
            return th
        f_v, f_c = self.friction.nominal()
        return (*th, f_v, f_v, f_c, f_c)

    @property
    def single(self) -> Theta:
        """The single-model controller's theta_hat(0): ``[bank] single``, else the robot as built."""
        s = self.bank.single
        if not s:
            return self.theta_nominal
        if len(s) != self.n_theta:
            raise ConfigError(
                f"{self.source}: [bank] single: {len(s)} entries, but the bank's models have {self.n_theta}"
                + (" ([friction] is given)" if self.friction is not None else " (no [friction] table)")
            )
        return tuple(s)


class Axis:
    """One quantity of the loaded robot: its table and key, its range [lo, hi] and unit."""

    __slots__ = ("hi", "key", "lo", "table", "unit")

    def __init__(self, table: str, key: str, lo: float, hi: float, unit: str) -> None:
        self.table = table
        self.key = key
        self.lo = lo
        self.hi = hi
        self.unit = unit

    @property
    def label(self) -> str:
        """``payload.mass``, ``uncertainty.d``."""
        return f"{self.table}.{self.key}"

    @property
    def uncertain(self) -> bool:
        """Whether the range is more than a point."""
        return self.hi > self.lo

    def at(self, s: float) -> float:
        """The value at fraction ``s`` of the range (0: lo, 1: hi)."""
        return self.lo if s <= 0.0 else self.hi if s >= 1.0 else self.lo + s * (self.hi - self.lo)


#: The quantities of the loaded robot, in the order of :func:`axes`.
QUANTITIES = (
    ("uncertainty", "m_c", "kg"),
    ("uncertainty", "d", "m"),
    ("uncertainty", "I_c", "kg m^2"),
    ("payload", "mass", "kg"),
    ("payload", "offset", "m"),
    ("payload", "inertia", "kg m^2"),
)
#: With ``[friction]``, then these (each wheel's coefficient, both wheels alike).
FRICTION_QUANTITIES = (
    ("friction", "viscous", "N m s/rad"),
    ("friction", "coulomb", "N m"),
)


def axes(spec: RobotSpec) -> list[Axis]:
    """Every quantity of :data:`QUANTITIES` (and with ``[friction]`` :data:`FRICTION_QUANTITIES`) with its range (a
    known one: lo = hi)."""
    out = []
    quantities = QUANTITIES if spec.friction is None else QUANTITIES + FRICTION_QUANTITIES
    for table, key, unit in quantities:
        if table == "friction":
            assert spec.friction is not None
            r = getattr(spec.friction, key)
            lo, hi = r[0], r[1]
        elif table == "uncertainty":
            r = getattr(spec.uncertainty, key)
            lo, hi = (r[0], r[1]) if r else (getattr(spec.plant, key),) * 2
        else:
            r = getattr(spec.payload, key) if spec.payload is not None else (0.0, 0.0)
            lo, hi = r[0], r[1]
        out.append(Axis(table, key, lo, hi, unit))
    return out


def uncertain_axes(spec: RobotSpec) -> list[Axis]:
    """The quantities whose range is more than a point."""
    return [a for a in axes(spec) if a.uncertain]


def loaded_platform(spec: RobotSpec, values: Mapping[str, float]) -> PhysicalParams:
    """Table 1's quantities of the loaded robot: the platform (``m_c``, ``d``, ``I_c``; absent keys: ``[plant]``'s)
    with the payload (``mass``, ``offset``, ``inertia``; absent: none) rigidly added, by the parallel-axis theorem.
    The wheels (m_w, I_w, I_m) are the robot's as built."""
    p = spec.plant
    m_c = values.get("m_c", p.m_c)
    d = values.get("d", p.d)
    I_c = values.get("I_c", p.I_c)
    mass = values.get("mass", 0.0)
    if mass == 0.0:
        return PhysicalParams(m_c=m_c, m_w=p.m_w, I_c=I_c, I_w=p.I_w, I_m=p.I_m, d=d)
    offset = values.get("offset", 0.0)
    inertia = values.get("inertia", 0.0)
    total = m_c + mass
    d_new = (m_c * d + mass * offset) / total
    # About the new centre of mass: each body's own inertia plus its mass times its squared distance from it.
    I_new = I_c + m_c * (d - d_new) ** 2 + inertia + mass * (offset - d_new) ** 2
    return PhysicalParams(m_c=total, m_w=p.m_w, I_c=I_new, I_w=p.I_w, I_m=p.I_m, d=d_new)


def theta_at(spec: RobotSpec, values: Mapping[str, float]) -> Theta:
    """theta = [m, I, m_c d] (11) of the loaded robot with these quantities (:func:`loaded_platform`); with
    ``[friction]``, then [f_v, f_v, f_c, f_c] (``viscous``, ``coulomb``; absent: the range's low end)."""
    th = theta_from_physical(loaded_platform(spec, values), spec.robot.b)
    if spec.friction is None:
        return th
    f_v = values.get("viscous", spec.friction.viscous[0])
    f_c = values.get("coulomb", spec.friction.coulomb[0])
    return (*th, f_v, f_v, f_c, f_c)


def _values(ax: Sequence[Axis], fractions: Sequence[float]) -> dict[str, float]:
    return {a.key: a.at(s) for a, s in zip(ax, fractions, strict=True)}


def _corner(spec: RobotSpec, s: float) -> Theta:
    ax = axes(spec)
    return theta_at(spec, _values(ax, [s] * len(ax)))


@functools.lru_cache(maxsize=16)
def _dense(spec: RobotSpec) -> FloatArray:
    """theta of a dense product grid over the uncertain quantities (about :data:`DENSE_POINTS` robots), shape
    (n, 3), read-only; the all-low corner first."""
    ax = axes(spec)
    unc = [i for i, a in enumerate(ax) if a.uncertain]
    k = len(unc)
    if k == 0:
        one = np.array([_corner(spec, 0.0)])
        one.setflags(write=False)
        return one
    per = max(2, min(65, math.floor(DENSE_POINTS ** (1.0 / k) + 1e-9)))
    steps = np.linspace(0.0, 1.0, per)
    rows = []
    for combo in itertools.product(steps, repeat=k):
        fr = [0.0] * len(ax)
        for i, s in zip(unc, combo, strict=True):
            fr[i] = float(s)
        rows.append(theta_at(spec, _values(ax, fr)))
    out = np.array(rows)
    out.setflags(write=False)
    return out


def theta_scale(spec: RobotSpec) -> FloatArray:
    """The span of each theta component over the set (1 where it does not vary): the unit of distance."""
    th = _dense(spec)
    span = th.max(axis=0) - th.min(axis=0)
    return np.where(span > 1e-12 * np.maximum(1.0, np.abs(th).max(axis=0)), span, 1.0)


def _distances(models: FloatArray, points: FloatArray, scale: FloatArray) -> FloatArray:
    """Normalised L-infinity distance from each point to its nearest model, shape (points,)."""
    out = np.empty(len(points))
    block = max(1, 1_000_000 // max(1, len(models)))  # points per block: a few MB at a time
    for i in range(0, len(points), block):
        diff = np.abs(points[i : i + block, None, :] - models[None, :, :]) / scale
        out[i : i + block] = diff.max(axis=2).min(axis=1)
    return out


def coverage(spec: RobotSpec, models: Sequence[Sequence[float]]) -> float:
    """The covering radius of ``models`` over the set: the largest normalised distance from a robot of the set
    (a dense grid of the box) to its nearest model. 0.1: every robot is within a tenth of the set's span of some
    model, in every component of theta."""
    return float(_distances(np.array(models, dtype=float), _dense(spec), theta_scale(spec)).max())


def nearest_model(spec: RobotSpec, models: Sequence[Sequence[float]], theta: Sequence[float]) -> tuple[int, float]:
    """The model nearest ``theta`` (index from 0) and its distance, in :func:`coverage`'s measure (the normalised
    L-infinity distance): ``theta`` is covered as the set's robots are when the distance is at most the radius."""
    m = np.array(models, dtype=float)
    diff = (np.abs(m - np.asarray(theta, dtype=float)[None, :]) / theta_scale(spec)).max(axis=1)
    j = int(diff.argmin())
    return j, float(diff[j])


def distance_to_set(spec: RobotSpec, theta: Sequence[float]) -> float:
    """The distance, in :func:`coverage`'s measure, from ``theta`` to the nearest robot of the set (its dense grid):
    about 0 inside the set, up to the grid's spacing (a few hundredths)."""
    return float(_distances(_dense(spec), np.array([theta], dtype=float), theta_scale(spec))[0])


def _line(spec: RobotSpec, n: int) -> list[Theta]:
    lo = np.array(_corner(spec, 0.0))
    hi = np.array(_corner(spec, 1.0))
    if n == 1:
        mid = 0.5 * (lo + hi)
        return [tuple(float(x) for x in mid)]
    out: list[Theta] = []
    for j in range(n):
        th = lo + (j / (n - 1)) * (hi - lo)
        out.append(tuple(float(x) for x in th))
    return out


def _effect(spec: RobotSpec, axis_index: int) -> float:
    """How far theta moves (normalised: the largest span of a component) as one quantity goes over its range, the
    largest over the corners of the other uncertain quantities (a payload's offset moves theta most when it is
    heaviest)."""
    ax = axes(spec)
    others = [i for i, a in enumerate(ax) if a.uncertain and i != axis_index]
    scale = theta_scale(spec)
    best = 0.0
    for corner in itertools.product((0.0, 1.0), repeat=len(others)):
        fr = [0.0] * len(ax)
        for i, c in zip(others, corner, strict=True):
            fr[i] = c
        rows = []
        for s in np.linspace(0.0, 1.0, 17):
            fr[axis_index] = float(s)
            rows.append(theta_at(spec, _values(ax, fr)))
        th = np.array(rows)
        best = max(best, float(((th.max(axis=0) - th.min(axis=0)) / scale).max()))
    return best


def grid_counts(spec: RobotSpec, n: int) -> list[int]:
    """Nodes per uncertain quantity (in the order of :func:`uncertain_axes`) of the ``grid`` spread: one each (the
    centre), then one more where the grid is coarsest in theta (a quantity's effect on theta over its range, divided
    by twice its count: the farthest a robot can be from its nearest node along it), while the product stays at
    most ``n``."""
    ax = axes(spec)
    unc = [i for i, a in enumerate(ax) if a.uncertain]
    counts = [1] * len(unc)
    effect = [_effect(spec, i) for i in unc]
    while True:
        order = sorted(range(len(unc)), key=lambda j: -effect[j] / (2 * counts[j]))
        for j in order:
            if math.prod(counts) // counts[j] * (counts[j] + 1) <= n:
                counts[j] += 1
                break
        else:
            return counts


def _grid(spec: RobotSpec, n: int) -> list[Theta]:
    """A cell-centred product grid (node i of c at (i + 1/2) / c of the range: every robot of the box within half a
    cell of a node), the lowest node first."""
    ax = axes(spec)
    unc = [i for i, a in enumerate(ax) if a.uncertain]
    counts = grid_counts(spec, n)
    out = []
    for combo in itertools.product(*(range(c) for c in counts)):
        fr = [0.0] * len(ax)
        for i, j, c in zip(unc, combo, counts, strict=True):
            fr[i] = (j + 0.5) / c
        out.append(theta_at(spec, _values(ax, fr)))
    return out


def _cover(spec: RobotSpec, n: int) -> list[Theta]:
    """Greedy farthest-point selection from the dense grid, model 1 the all-low corner, then minimax refinement:
    each other model moves to the member of its cell (the robots nearest to it) that is nearest to the cell's
    farthest robot, until none moves. Neither step lengthens the covering radius."""
    cand = _dense(spec)
    scale = theta_scale(spec)
    chosen = [0]  # the all-low corner
    dist = (np.abs(cand - cand[0]) / scale).max(axis=1)
    while len(chosen) < min(n, len(cand)):
        j = int(np.argmax(dist))
        if dist[j] <= 0.0:
            break
        chosen.append(j)
        dist = np.minimum(dist, (np.abs(cand - cand[j]) / scale).max(axis=1))
    for _ in range(100):
        d = (np.abs(cand[:, None, :] - cand[None, chosen, :]) / scale).max(axis=2)
        cell = d.argmin(axis=1)
        moved = False
        for m in range(1, len(chosen)):
            members = np.flatnonzero(cell == m)
            if members.size < 2:
                continue
            # The candidate centres: the cell's members, at most 128 of them evenly through it.
            tries = members[:: max(1, members.size // 128)]
            reach = (np.abs(cand[tries][:, None, :] - cand[members][None, :, :]) / scale).max(axis=2).max(axis=1)
            best = int(tries[int(np.argmin(reach))])
            if reach.min() < d[members, m].max() - 1e-12 and best not in chosen:
                chosen[m] = best
                moved = True
        if not moved:
            break
    rest = sorted(chosen[1:], key=lambda j: tuple(cand[j]))
    return [tuple(float(x) for x in cand[j]) for j in [chosen[0], *rest]]


def make_bank(spec: RobotSpec, spread: str, n: int | None = None, digits: int = 3) -> list[Theta]:
    """The bank's models theta_hat_j(0) for ``spread`` (:data:`SPREADS`), ``n`` models (default ``[bank] models``),
    rounded to ``digits`` decimals (``grid`` places the largest product grid of at most ``n``). Model 1 is the
    all-low corner (``grid``: its lowest node). Raises :class:`ConfigError` when the set is a single robot."""
    n = spec.bank.models if n is None else n
    if not 1 <= n <= MAX_MODELS:
        raise ConfigError(f"--models: must be in 1..{MAX_MODELS}, got {n}")
    if not uncertain_axes(spec):
        raise ConfigError(
            f"{spec.source}: no uncertain quantity: give a range [lo, hi] in [uncertainty] (m_c, d, I_c) or "
            "[payload] (mass, offset, inertia)"
        )
    if spread == "line":
        models = _line(spec, n)
    elif spread == "grid":
        models = _grid(spec, n)
    elif spread == "cover":
        models = _cover(spec, n)
    else:
        raise ConfigError(f"--spread: expected one of {', '.join(SPREADS)}, got {spread!r}")
    out = round_models(models, digits)
    for j, th in enumerate(out, start=1):
        _check_theta(th, f"{spec.source}: model {j} {list(th)}")
    return out


def round_models(models: Sequence[Sequence[float]], digits: int) -> list[Theta]:
    """Each entry rounded to ``digits`` decimals (-0.0 written as 0.0)."""
    return [tuple(round(x, digits) + 0.0 for x in th) for th in models]


def check_points(spec: RobotSpec, n: int = 5, random: int = 0, seed: int = 1) -> list[tuple[str, dict[str, float]]]:
    """Robots of the set to check a bank against, each (label, the uncertain quantities): the robot as built
    (``nominal``, its [plant] with no payload); ``n`` along the diagonal from the all-low to the all-high corner
    (``diag 0.25``: every quantity a quarter of its range up); with two or more uncertain quantities, ``n`` along
    the crossed diagonal (the first uncertain quantity low to high, the others high to low: a heavy payload behind
    the axle, a light one ahead); and ``random`` drawn uniformly from the box (``rand 03``; numpy's default
    generator seeded with ``seed``: the same robots every run). Robots with the same theta appear once, under the
    first label."""
    ax = axes(spec)
    unc = [i for i, a in enumerate(ax) if a.uncertain]
    fractions = [j / (n - 1) for j in range(n)] if n > 1 else [0.5]
    out: list[tuple[str, dict[str, float]]] = []
    seen: list[Theta] = []

    def add(label: str, vals: dict[str, float]) -> None:
        th = theta_at(spec, vals)
        if any(max(abs(a - b) for a, b in zip(th, s, strict=True)) < 1e-9 for s in seen):
            return
        seen.append(th)
        out.append((label, vals))

    def at(fr: Sequence[float]) -> dict[str, float]:
        vals = _values(ax, fr)
        return {a.key: vals[a.key] for a in ax if a.uncertain}

    add("nominal", {})
    for s in fractions:
        add(f"diag {s:.2f}", at([s if a.uncertain else 0.0 for a in ax]))
    if len(unc) >= 2:
        for s in fractions:
            fr = [0.0] * len(ax)
            for i in unc:
                fr[i] = s if i == unc[0] else 1.0 - s
            add(f"cross {s:.2f}", at(fr))
    rng = np.random.default_rng(seed)
    for j in range(random):
        u = rng.random(len(unc))
        fr = [0.0] * len(ax)
        for i, x in zip(unc, u, strict=True):
            fr[i] = float(x)
        add(f"rand {j + 1:02d}", at(fr))
    return out


def bank_toml(models: Sequence[Sequence[float]], initial_active: int = 1, comments: Sequence[str] = ()) -> str:
    """The ``[controller.bank]`` table in the project's format (``configs/robot.toml``), with ``comments`` above."""
    lines = [f"# {c}" if c else "#" for c in comments]
    lines.append("[controller.bank]")
    lines.append("models = [")
    lines.extend("  [" + ", ".join(_num(x) for x in th) + "]," for th in models)
    lines.append("]")
    lines.append(f"initial_active = {initial_active}")
    return "\n".join(lines) + "\n"


def _num(x: float) -> str:
    return repr(float(x))


def _as_range_table(table: Any, source: str, name: str) -> dict[str, Any]:
    """A table whose numbers may be given as a number or [lo, hi]: numbers become [x, x]."""
    if not isinstance(table, dict):
        raise ConfigError(f"{source}: [{name}] must be a table")
    out: dict[str, Any] = {}
    for k, v in table.items():
        out[k] = [v, v] if isinstance(v, int | float) and not isinstance(v, bool) else v
    return out


def robot_spec_from_dict(data: dict[str, Any], source: str) -> RobotSpec:
    """Validate a parsed robot description. Errors are :class:`ConfigError` naming the file, table and key."""
    check_root(data, source, _TOP_LEVEL, ("robot", "plant"))
    for key in ("name", "description"):
        if key in data and not isinstance(data[key], str):
            raise ConfigError(f"{source}: {key}: expected a string, got {data[key]!r}")
    if not isinstance(data["plant"], dict):
        raise ConfigError(f"{source}: [plant] must be a table")
    robot = robot_geometry_from_table(data["robot"], source)
    plant = build(PhysicalParams, data["plant"], source, "plant")
    unc = build(
        PlatformRanges, _as_range_table(data.get("uncertainty", {}), source, "uncertainty"), source, "uncertainty"
    )
    for key in ("m_c", "d", "I_c"):
        r = getattr(unc, key)
        x = getattr(plant, key)
        if r and not r[0] <= x <= r[1]:
            raise ConfigError(
                f"{source}: [uncertainty] {key}: the range {list(r)} must contain [plant] {key} = {x!r} "
                "(the robot as built is one of the set)"
            )
    payload = None
    if "payload" in data:
        payload = build(PayloadRanges, _as_range_table(data["payload"], source, "payload"), source, "payload")
    bank_table = data.get("bank", {})
    if not isinstance(bank_table, dict):
        raise ConfigError(f"{source}: [bank] must be a table")
    bank = build(BankSpec, bank_table, source, "bank")
    friction = None
    if "friction" in data:
        table = _as_range_table(data["friction"], source, "friction")
        for key in ("coulomb_width",):  # a number, not a range
            if isinstance(table.get(key), list) and len(table[key]) == 2 and table[key][0] == table[key][1]:
                table[key] = table[key][0]
        friction = build(FrictionRanges, table, source, "friction")
    spec = RobotSpec(
        name=str(data.get("name", Path(source).stem)),
        description=str(data.get("description", "")),
        source=source,
        robot=robot,
        plant=plant,
        uncertainty=unc,
        payload=payload,
        bank=bank,
        friction=friction,
    )
    th = spec.theta_nominal
    if not (th[0] > 0.0 and th[1] > 0.0):
        raise ConfigError(f"{source}: [plant] gives a non-positive mass or inertia: theta = {th}")
    return spec


def load_robot_spec(path: str | Path) -> RobotSpec:
    """Load and validate a robot description file."""
    return robot_spec_from_dict(read_toml(path), str(path))
