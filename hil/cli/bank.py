"""``wmr-rt bank --robot ROBOT.toml``: the controller's model bank from the robot's physical parameters.

Reads the robot as built (Table 1's quantities) and what is uncertain about it (ranges of the platform's mass,
centre of mass and inertia, a payload's mass, offset and inertia; ``configs/bank-*.toml``), spreads N models over
the set of true thetas (hil/bank.py) and writes them as a complete file: the ``--base`` scenario or robot
configuration (default the shipped ``paper-multi``) with the robot's geometry, the robot as built as ``[plant]``
(scenarios only) and the new ``[controller.bank]``. ``wmr-rt sim OUT.toml`` or ``wmr-rt run --config OUT.toml``
takes it as it is. ``--fragment`` writes the ``[controller.bank]`` table alone.

``--check`` runs the offline simulator over robots across the set (``--points`` along its diagonal and, with two
or more uncertain quantities, along its crossed diagonal), for the single-model controller (one initial
estimate: ``[bank] single``, else the robot as built) and for each spread of ``--compare``, and prints the RMS of
||h~|| (the true position error of Pa) over the first ``--initial`` seconds from the base's start and over
``--window`` seconds after a payload step at ``--step-at`` (the robot as built until then, that robot after, as
tools/payload_step.py steps theta). ``--csv`` writes the same figures, one row per robot.
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import datetime
import json
import math
import re
import sys
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from hil.bank import (
    DEFAULT_SPREAD,
    SPREADS,
    FrictionRanges,
    RobotSpec,
    Theta,
    check_points,
    coverage,
    load_robot_spec,
    loaded_platform,
    make_bank,
    theta_at,
    uncertain_axes,
)
from hil.bank import bank_toml as bank_fragment
from hil.cli import bank_check
from hil.cli.args import cpus
from hil.plant import DiffDrivePlant
from hil.scenario import Scenario, resolve, scenario_from_dict
from hil.simulator import SimulationError, simulate
from wmr_rt.cli.args import duration_arg, int_range_arg
from wmr_rt.cli.outputs import OutputError, check_writable
from wmr_rt.config.controller import MAX_MODELS
from wmr_rt.config.loader import ConfigError, build, read_toml
from wmr_rt.config.robot import robot_config_from_dict
from wmr_rt.law.controller import Controller


def _spreads_arg(text: str) -> tuple[str, ...]:
    names = tuple(s.strip() for s in text.split(",") if s.strip())
    if not names:
        raise argparse.ArgumentTypeError(f"expected spreads separated by commas ({', '.join(SPREADS)}), got {text!r}")
    for s in names:
        if s not in SPREADS:
            raise argparse.ArgumentTypeError(f"unknown spread {s!r} (expected {', '.join(SPREADS)})")
    return tuple(dict.fromkeys(names))


def register(subparsers: Any) -> None:
    """Add the ``bank`` subcommand."""
    p: argparse.ArgumentParser = subparsers.add_parser(
        "bank",
        help="the model bank from the robot's physical parameters and their uncertainty",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "--robot", default=None, metavar="ROBOT.toml", help="the robot as built and its uncertainty (required)"
    )
    p.add_argument(
        "--spread",
        choices=SPREADS,
        default=DEFAULT_SPREAD,
        help=f"how the models cover the set (default {DEFAULT_SPREAD})",
    )
    p.add_argument(
        "--models",
        type=int_range_arg(1, MAX_MODELS, "number of models"),
        default=None,
        help="models in the bank (default [bank] models of the robot file, else 10)",
    )
    p.add_argument(
        "--digits", type=int_range_arg(0, 9, "number of digits"), default=3, help="decimals of theta (default 3)"
    )
    p.add_argument(
        "--base",
        default="paper-multi",
        metavar="FILE",
        help="the scenario (shipped name or file) or robot configuration the output keeps the other tables of "
        "(default paper-multi)",
    )
    fr = p.add_argument_group("friction", "the friction terms in the law (D83): theta of 7, the ranges covered")
    fr.add_argument(
        "--viscous",
        type=float,
        nargs=2,
        default=None,
        metavar=("LO", "HI"),
        help="each wheel's viscous coefficient f_v [N m s/rad] (sets [friction] viscous)",
    )
    fr.add_argument(
        "--coulomb",
        type=float,
        nargs=2,
        default=None,
        metavar=("LO", "HI"),
        help="each wheel's Coulomb coefficient f_c [N m] (sets [friction] coulomb)",
    )
    p.add_argument("-o", "--output", type=Path, default=None, metavar="OUT.toml", help="write here (default stdout)")
    p.add_argument("--fragment", action="store_true", help="write only the [controller.bank] table")
    c = p.add_argument_group("check", "the bank against the single model in the offline simulator")
    c.add_argument("--check", action="store_true", help="simulate and print the table (with no -o: the table only)")
    c.add_argument(
        "--compare",
        type=_spreads_arg,
        default=None,
        metavar="SPREAD,...",
        help="the spreads to check beside the single model (default: --spread)",
    )
    c.add_argument(
        "--points", type=int_range_arg(1, 50, "number of points"), default=5, help="robots per diagonal (default 5)"
    )
    c.add_argument(
        "--random",
        type=int_range_arg(0, 1000, "number of robots"),
        default=0,
        help="also this many robots drawn uniformly from the set (default 0)",
    )
    c.add_argument("--seed", type=int_range_arg(0, 2**32 - 1, "seed"), default=1, help="of --random (default 1)")
    c.add_argument("--initial", type=duration_arg, default=5.0, help="the first window from rest [s] (default 5)")
    c.add_argument("--step-at", type=duration_arg, default=10.0, help="time of the payload step [s] (default 10)")
    c.add_argument("--window", type=duration_arg, default=10.0, help="seconds after the step measured (default 10)")
    c.add_argument("--csv", type=Path, default=None, metavar="FILE", help="the figures as CSV (implies --check)")
    c.add_argument(
        "--jobs",
        type=int_range_arg(1, cpus(), "number of processes"),
        default=min(2, cpus()),
        help="simulations in parallel (default 2 or the CPUs)",
    )
    p.set_defaults(func=run)
    sub = p.add_subparsers(dest="bank_action", metavar="check", required=False)
    ck = sub.add_parser(
        "check",
        help="whether a theta (or `wmr-rt identify --json`'s) is covered by a bank",
        description=bank_check.__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    bank_check.add_arguments(ck)
    ck.set_defaults(func=bank_check.run)


# --- the output file ----------------------------------------------------------------------------------------------


def base_kind(base: dict[str, Any]) -> str:
    """``scenario`` (it has ``[plant]``) or ``robot`` (a robot configuration for ``wmr-rt run``)."""
    return "scenario" if "plant" in base else "robot"


def output_doc(base: dict[str, Any], spec: RobotSpec, models: Sequence[Sequence[float]], spread: str) -> dict[str, Any]:
    """The base's tables with the robot's geometry, the robot as built as ``[plant]`` (scenarios), and the bank."""
    doc = copy.deepcopy(base)
    if not isinstance(doc.get("controller"), dict):
        raise ConfigError("--base: missing table [controller]")
    g = spec.robot
    doc["robot"] = {"r": g.r, "b": g.b, "a": g.a}
    if base_kind(base) == "scenario":
        doc["name"] = f"{spec.name}-{spread}"
        doc["description"] = f"{spec.description or spec.name}: {len(models)} models, spread {spread} (wmr-rt bank)"
        doc["plant"] = dataclasses.asdict(spec.plant)
    doc["controller"]["bank"] = {"models": [list(th) for th in models], "initial_active": 1}
    if spec.friction is not None:
        with_friction_law(doc["controller"], spec.friction)
    return doc


def with_friction_law(ctl: dict[str, Any], fr: FrictionRanges) -> None:
    """``[controller]`` with the friction terms in the law (D83): ``[controller.dynamic] friction = true``, its
    ``coulomb_width``, Gamma's friction entries [gamma_v, gamma_v, gamma_c, gamma_c], and an enabled projection box
    extended with [0, max] per friction entry (a base whose Gamma or box has 7 entries already keeps its own)."""
    dyn = ctl.setdefault("dynamic", {})
    dyn["friction"] = True
    dyn["coulomb_width"] = fr.coulomb_width
    g_v, g_c = fr.gamma
    if isinstance(dyn.get("Gamma"), list) and len(dyn["Gamma"]) == 3:
        dyn["Gamma"] = [*dyn["Gamma"], g_v, g_v, g_c, g_c]
    proj = ctl.get("projection")
    if isinstance(proj, dict) and proj.get("enabled") and len(proj.get("theta_min", ())) == 3:
        f_v, f_c = fr.box_max()
        proj["theta_min"] = [*proj["theta_min"], 0.0, 0.0, 0.0, 0.0]
        proj["theta_max"] = [*proj.get("theta_max", ()), f_v, f_v, f_c, f_c]


def apply_friction_options(
    spec: RobotSpec, viscous: Sequence[float] | None, coulomb: Sequence[float] | None
) -> RobotSpec:
    """``--viscous LO HI`` and ``--coulomb LO HI``: the robot's ``[friction]`` ranges, set or replaced (the other
    keys of its table kept; a range not given: [0, 0], none). Checked as the table is."""
    if viscous is None and coulomb is None:
        return spec
    table: dict[str, Any] = {}
    if spec.friction is not None:
        table = {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(spec.friction).items()}
    table.setdefault("viscous", [0.0, 0.0])
    table.setdefault("coulomb", [0.0, 0.0])
    if viscous is not None:
        table["viscous"] = list(viscous)
    if coulomb is not None:
        table["coulomb"] = list(coulomb)
    fr = build(FrictionRanges, table, "--viscous/--coulomb", "friction")
    return dataclasses.replace(spec, friction=fr)


def validate_doc(doc: dict[str, Any], source: str) -> None:
    """Load ``doc`` as ``wmr-rt sim`` or ``wmr-rt run`` would (:class:`ConfigError` naming the key)."""
    if base_kind(doc) == "scenario":
        scenario_from_dict(doc, source)
    else:
        robot_config_from_dict(doc, source)


_BARE_KEY = re.compile(r"^[A-Za-z0-9_-]+$")


def _key(k: str) -> str:
    return k if _BARE_KEY.match(k) else _string(k)


def _string(s: str) -> str:
    return json.dumps(s, ensure_ascii=False).replace("\x7f", "\\u007f")


def _value(v: Any, inline: bool = False) -> str:
    """A TOML value; a list of lists one row a line, except ``inline`` (inside an inline table: one line)."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        return _string(v)
    if isinstance(v, datetime.datetime | datetime.date | datetime.time):
        return v.isoformat()
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{_key(k)} = {_value(x, True)}" for k, x in v.items()) + " }" if v else "{}"
    if isinstance(v, list):
        if v and all(isinstance(x, list) for x in v) and not inline:
            return "[\n" + "".join(f"  {_value(x)},\n" for x in v) + "]"
        return "[" + ", ".join(_value(x, inline) for x in v) + "]"
    raise TypeError(f"cannot write {type(v).__name__} as TOML")  # a programming error


def _is_table_array(v: Any) -> bool:
    return isinstance(v, list) and bool(v) and all(isinstance(x, dict) for x in v)


def dumps_toml(doc: dict[str, Any], comments: Sequence[str] = ()) -> str:
    """TOML text of ``doc`` (as :func:`tomllib.load` gives it: tables, arrays, scalars), ``comments`` on top."""
    lines = [f"# {c}" if c else "#" for c in comments]

    def table(t: dict[str, Any], path: list[str]) -> None:
        scalars = [(k, v) for k, v in t.items() if not isinstance(v, dict) and not _is_table_array(v)]
        if path and (scalars or not any(isinstance(v, dict) for v in t.values())):
            if lines:
                lines.append("")
            lines.append("[" + ".".join(_key(p) for p in path) + "]")
        lines.extend(f"{_key(k)} = {_value(v)}" for k, v in scalars)
        for k, v in t.items():
            if isinstance(v, dict):
                table(v, [*path, k])
        for k, v in t.items():
            if _is_table_array(v):
                for item in v:
                    lines.append("")
                    lines.append("[[" + ".".join(_key(p) for p in [*path, k]) + "]]")
                    lines.extend(f"{_key(kk)} = {_value(vv)}" for kk, vv in item.items())

    table(doc, [])
    return "\n".join(lines) + "\n"


def _header(spec: RobotSpec, spread: str, models: Sequence[Sequence[float]], base: str | None) -> list[str]:
    rest = f"; other tables from {base}" if base is not None else ""
    lines = [
        f"Written by wmr-rt bank from {spec.source}: {len(models)} models, spread {spread}{rest}.",
        "theta = [m, I, m_c d] of (11) per model, from the robot as built and these ranges:"
        if spec.friction is None
        else "theta = [m, I, m_c d, f_v,R, f_v,L, f_c,R, f_c,L] per model ((11) and the friction terms, D83), from the"
        " robot as built and these ranges:",
    ]
    for a in uncertain_axes(spec):
        lines.append(f"  {a.label} in [{a.lo:g}, {a.hi:g}] {a.unit}")
    lines.append(
        f"covering radius {coverage(spec, models):.3f} (the farthest robot of the set from its nearest model, "
        "per component of theta, in units of that component's span over the set)"
    )
    return lines


# --- the check ----------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Case:
    """One closed-loop run of the check: the scenario (its [plant] the truth from t = 0), and a step."""

    scenario: Scenario
    duration: float
    theta_after: tuple[float, float, float] | None  # the plant's [m, I, m_c d] from ``step_at`` on (None: no step)
    step_at: float
    window: tuple[float, float]  # [s]: the RMS and peak of ||h~|| over this span


def run_case(case: Case) -> tuple[float, float, float, int]:
    """(RMS ||h~|| [m], peak ||h~|| [m], int (e_v^2 + e_w^2) dt, switches) over the case's window."""
    sc = case.scenario
    k_step = round(case.step_at / sc.controller.period)
    after = case.theta_after

    def step(k: int, ctrl: Controller, plant: DiffDrivePlant) -> None:
        if k == k_step and after is not None:
            plant.set_theta(after)

    try:
        res = simulate(sc, duration=case.duration, on_step=step if after is not None else None)
    except SimulationError as exc:
        raise ConfigError(str(exc)) from None
    t = res.col("t")
    eh = np.hypot(res.col("x_d") - res.col("x"), res.col("y_d") - res.col("y"))
    lo, hi = case.window
    keep = (t >= lo - 1e-12) & (t <= hi + 1e-12)
    sq = res.col("e_v") ** 2 + res.col("e_omega") ** 2
    active = res.col("active_model")[keep]
    return (
        float(np.sqrt(np.mean(eh[keep] ** 2))),
        float(eh[keep].max()),
        float(np.trapezoid(sq[keep], t[keep])),
        int(np.count_nonzero(np.diff(active))),
    )


@dataclass(frozen=True)
class CheckRow:
    """The figures of one robot of the set: per controller (single, then the spreads), both windows."""

    label: str
    values: dict[str, float]  # the uncertain quantities
    theta: Theta
    initial: dict[str, tuple[float, float, float, int]]
    step: dict[str, tuple[float, float, float, int]]


def _scenario_tables(doc: dict[str, Any]) -> dict[str, Any]:
    keep = ("name", "description", "robot", "plant", "controller", "trajectory", "initial", "sim")
    out = {k: copy.deepcopy(doc[k]) for k in keep if k in doc}
    out.setdefault("name", "bank-check")
    out["sim"] = {"duration": 1.0}  # every case names its own
    return out


def _scenario(doc: dict[str, Any], plant: dict[str, float], models: Sequence[Sequence[float]], label: str) -> Scenario:
    d = _scenario_tables(doc)
    d["plant"] = plant
    d["controller"]["bank"] = {"models": [list(th) for th in models], "initial_active": 1}
    return scenario_from_dict(d, label)


def check(
    spec: RobotSpec,
    doc: dict[str, Any],
    banks: dict[str, list[Theta]],
    points: int,
    initial: float,
    step_at: float,
    window: float,
    jobs: int,
    random: int = 0,
    seed: int = 1,
) -> list[CheckRow]:
    """Simulate every controller of ``banks`` (its name -> its models) on the robots of :func:`check_points` and the
    robot as built; rows in that order (``nominal`` first)."""
    robots = check_points(spec, points, random, seed)
    nominal_plant = dataclasses.asdict(spec.plant)
    cases: list[Case] = []
    for label, vals in robots:
        plant = dataclasses.asdict(loaded_platform(spec, vals))
        full = theta_at(spec, vals)
        theta = (full[0], full[1], full[2])  # the plant's: friction, if any, is the base's plant's own
        for name, models in banks.items():
            src = f"{spec.name} {label} {name}"
            cases.append(Case(_scenario(doc, plant, models, src), initial, None, 0.0, (0.0, initial)))
            cases.append(
                Case(
                    _scenario(doc, nominal_plant, models, src),
                    step_at + window,
                    theta,
                    step_at,
                    (step_at, step_at + window),
                )
            )
    if jobs > 1:
        with ProcessPoolExecutor(max_workers=jobs) as pool:
            results = list(pool.map(run_case, cases, chunksize=2))
    else:
        results = [run_case(c) for c in cases]
    rows = []
    it = iter(results)
    for label, vals in robots:
        ini: dict[str, tuple[float, float, float, int]] = {}
        stp: dict[str, tuple[float, float, float, int]] = {}
        for name in banks:
            ini[name] = next(it)
            stp[name] = next(it)
        rows.append(CheckRow(label, vals, theta_at(spec, vals), ini, stp))
    return rows


def format_check(
    spec: RobotSpec,
    rows: Sequence[CheckRow],
    banks: dict[str, list[Theta]],
    initial: float,
    step_at: float,
    window: float,
) -> str:
    """The check's table: RMS ||h~|| per robot and controller, both windows, then the worst and the mean."""
    names = list(banks)
    w = 10
    head1 = f"{'':12}{'':27}" + f"{f'RMS |h~| [m], 0-{initial:g} s from rest':^{w * len(names)}}"
    head1 += "  " + f"{f'RMS |h~| [m], {step_at:g}-{step_at + window:g} s after the step':^{w * len(names)}}"
    head2 = f"{'robot':12}{'theta_true [m, I, m_c d]':27}" + "".join(f"{n:>{w}}" for n in names)
    head2 += "  " + "".join(f"{n:>{w}}" for n in names)
    cov = "  ".join(f"{n} {coverage(spec, banks[n]):.3f} ({len(banks[n])})" for n in names)
    lines = [
        f"bank check: {spec.source}; the robot as built until {step_at:g} s, then each robot of the set",
        f"covering radius (models): {cov}",
        head1,
        head2,
        "-" * len(head2),
    ]
    for r in rows:
        th = "[" + ", ".join(f"{x:.2f}" for x in r.theta) + "]"
        line = f"{r.label:12}{th:27}" + "".join(f"{r.initial[n][0]:>{w}.3e}" for n in names)
        line += "  " + "".join(f"{r.step[n][0]:>{w}.3e}" for n in names)
        lines.append(line)
    lines.append("-" * len(head2))
    for what, f in (("worst", max), ("mean", lambda xs: sum(xs) / len(xs))):
        line = f"{what:12}{'':27}" + "".join(f"{f([r.initial[n][0] for r in rows]):>{w}.3e}" for n in names)
        line += "  " + "".join(f"{f([r.step[n][0] for r in rows]):>{w}.3e}" for n in names)
        lines.append(line)
    return "\n".join(lines)


def write_check_csv(path: Path, spec: RobotSpec, rows: Sequence[CheckRow], banks: dict[str, list[Theta]]) -> None:
    """One row per robot: its quantities, theta, and per controller both windows' figures."""
    quantities = [a.key for a in uncertain_axes(spec)]
    cols = ["robot", *quantities, "theta_1", "theta_2", "theta_3"]
    for n in banks:
        for win in ("initial", "step"):
            cols += [f"{n}_{win}_rms_h", f"{n}_{win}_peak_h", f"{n}_{win}_iae2", f"{n}_{win}_switches"]
    out = [",".join(cols)]
    for r in rows:
        cells = [r.label, *(repr(r.values.get(q, float("nan"))) for q in quantities), *(repr(x) for x in r.theta)]
        for n in banks:
            for fig in (r.initial[n], r.step[n]):
                cells += [repr(fig[0]), repr(fig[1]), repr(fig[2]), str(fig[3])]
        out.append(",".join(cells))
    try:
        path.write_text("\n".join(out) + "\n")
    except OSError as exc:
        raise OutputError(f"CSV file {path}: cannot be written ({exc.strerror or exc})") from None


# --- the command --------------------------------------------------------------------------------------------------


def run(args: argparse.Namespace) -> int:
    """Build the bank, write it, and with ``--check`` simulate and print the table. Every input and output is
    checked before anything is written or simulated; errors are one line (``wmr-rt: error: ...``, exit 2)."""
    if args.robot is None:
        raise ConfigError("wmr-rt bank: --robot ROBOT.toml is required (or `wmr-rt bank check BANK.toml ...`)")
    spec = apply_friction_options(load_robot_spec(args.robot), args.viscous, args.coulomb)
    base_path = resolve(args.base)
    base = read_toml(base_path)
    models = make_bank(spec, args.spread, args.models, args.digits)
    doc = output_doc(base, spec, models, args.spread)
    shown = str(args.output) if args.output is not None else f"wmr-rt bank --robot {args.robot}"
    validate_doc(doc, shown)
    do_check = args.check or args.csv is not None
    if args.output is not None:
        check_writable(args.output, "output file")
    if args.csv is not None:
        check_writable(args.csv, "CSV file")
    comments = _header(spec, args.spread, models, None if args.fragment else args.base)
    text = bank_fragment(models, 1, comments) if args.fragment else dumps_toml(doc, comments)
    if args.output is not None:
        try:
            args.output.write_text(text)
        except OSError as exc:
            raise OutputError(f"output file {args.output}: cannot be written ({exc.strerror or exc})") from None
        print(f"wrote {args.output}: {len(models)} models, spread {args.spread}", file=sys.stderr)
    elif not do_check:
        sys.stdout.write(text)
    if not do_check:
        return 0
    compare = args.compare if args.compare is not None else (args.spread,)
    n = len(models)
    banks: dict[str, list[Theta]] = {"single": [spec.single]}
    for s in compare:
        banks[s] = models if s == args.spread else make_bank(spec, s, n, args.digits)
    robots = len(check_points(spec, args.points, args.random, args.seed))
    print(
        f"checking {len(banks)} controllers on {robots} robots ({args.jobs} process{'es' if args.jobs > 1 else ''})",
        file=sys.stderr,
    )
    rows = check(
        spec, doc, banks, args.points, args.initial, args.step_at, args.window, args.jobs, args.random, args.seed
    )
    print(format_check(spec, rows, banks, args.initial, args.step_at, args.window))
    if args.csv is not None:
        write_check_csv(args.csv, spec, rows, banks)
        print(f"wrote {args.csv}", file=sys.stderr)
    return 0
