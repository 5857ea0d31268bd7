"""``wmr-rt bank check BANK.toml --theta M,I,MCD`` (or ``--from identify.json``): is this robot covered by the bank?

BANK.toml is a scenario or robot configuration with ``[controller.bank]`` (what ``wmr-rt bank -o`` writes); a
scenario naming its ``robot_config`` is followed to it. Checked: whether theta lies inside the projection box
(``[controller.projection]``, when enabled: the compact set the estimates are kept in), and, with ``--robot
SPEC.toml`` (the bank's input: the robot as built and its uncertainty), whether theta lies in the uncertainty set and
within the bank's covering radius (:func:`hil.bank.coverage`, the same measure: the normalised L-infinity
distance to the nearest model). With ``--from`` (``wmr-rt identify --json``'s output), theta's box of +-``--sigmas``
standard errors is checked too (all its corners).

``--write-spec OUT.toml`` writes a bank input around the identified theta: SPEC.toml's robot with ``[plant]`` the
identified robot (m_c, d, I_c from theta with SPEC's wheels) and ``[uncertainty]`` the ranges theta +-
``--sigmas`` standard errors imply (at least ``--min-rel`` of each), for ``wmr-rt bank --robot OUT.toml``.
Exit status 0: covered; 1: not covered; 2: an error.
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import sys
from pathlib import Path
from typing import Any

from hil.bank import RobotSpec, coverage, distance_to_set, load_robot_spec, nearest_model, theta_scale
from hil.scenario import resolve
from wmr_rt.config.controller import ControllerConfig, controller_config_from_table
from wmr_rt.config.loader import ConfigError, read_toml
from wmr_rt.law.dynamics import THETA_PARAMS

NAMES = THETA_PARAMS  # the law's names of theta (11)


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The ``check`` subcommand's arguments."""
    p.add_argument("bank_file", metavar="BANK.toml", help="a scenario or robot configuration with [controller.bank]")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--theta", default=None, metavar="M,I,MCD", help="theta = [m, I, m_c d] (kg, kg m^2, kg m)")
    src.add_argument("--from", dest="from_json", type=Path, default=None, metavar="IDENTIFY.json",
                     help="theta and its standard errors from `wmr-rt identify --json`")  # fmt: skip
    p.add_argument("--robot", dest="check_robot", default=None, metavar="SPEC.toml",
                   help="the bank's input (robot as built, uncertainty): the set and its covering radius")  # fmt: skip
    p.add_argument("--sigmas", type=float, default=3.0, help="standard errors either side of theta (default 3)")
    p.add_argument("--min-rel", type=float, default=0.05, help="--write-spec: least relative half-range (default 0.05)")
    p.add_argument("--write-spec", type=Path, default=None, metavar="OUT.toml",
                   help="a bank input around theta (needs --robot)")  # fmt: skip
    p.add_argument("--json", action="store_true", help="one JSON object")


def load_bank(path: str) -> ControllerConfig:
    """The ``[controller]`` of a scenario or robot configuration (following a scenario's ``robot_config``)."""
    p = resolve(path) if not Path(path).is_file() else Path(path)
    data = read_toml(p)
    if "controller" not in data and isinstance(data.get("robot_config"), str):
        p = (p.parent / data["robot_config"]).resolve()
        data = read_toml(p)
    if "controller" not in data:
        raise ConfigError(f"{p}: no [controller] table (a bank lives in [controller.bank])")
    return controller_config_from_table(data["controller"], str(p))


def parse_theta(args: argparse.Namespace) -> tuple[list[float], list[float] | None]:
    if args.theta is not None:
        try:
            th = [float(x) for x in args.theta.split(",")]
        except ValueError:
            raise ConfigError(f"--theta: expected three numbers M,I,MCD, got {args.theta!r}") from None
        if len(th) != 3:
            raise ConfigError(f"--theta: expected three numbers M,I,MCD, got {args.theta!r}")
        return th, None
    try:
        d = json.loads(args.from_json.read_text())
        # m, I, m_c d: the bank's three (a fit with --friction has the friction coefficients after them)
        th = [float(x) for x in d["theta"][:3]]
        se = [float(x) for x in d["stderr"][:3]]
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise ConfigError(f"--from {args.from_json}: not `wmr-rt identify --json` output ({exc})") from None
    if len(th) != 3 or not all(math.isfinite(x) for x in th) or d.get("poor") or d.get("unphysical"):
        why = f"not excited: {d.get('poor')}; not physical: {d.get('unphysical')}"
        raise ConfigError(f"--from {args.from_json}: no usable theta ({why})")
    return th, se


def check(
    cfg: ControllerConfig, theta: list[float], se: list[float] | None, spec: RobotSpec | None, sigmas: float
) -> dict[str, Any]:
    """The checks as a dict (``covered``: every check that could be made passed)."""
    models = [list(m) for m in cfg.bank.models]
    out: dict[str, Any] = {"theta": theta, "stderr": se, "models": len(models)}
    ok = True
    proj = cfg.projection
    if proj.enabled:
        inside = [lo <= x <= hi for x, lo, hi in zip(theta, proj.theta_min, proj.theta_max, strict=True)]
        out["projection"] = {"theta_min": list(proj.theta_min), "theta_max": list(proj.theta_max), "inside": inside}
        ok &= all(inside)
    else:
        out["projection"] = None
    if spec is not None:
        radius = coverage(spec, models)
        j, dist = nearest_model(spec, models, theta)
        to_set = distance_to_set(spec, theta)
        out.update(radius=radius, nearest=j + 1, distance=dist, distance_to_set=to_set, scale=list(theta_scale(spec)))
        ok &= dist <= radius
        if se is not None:
            corners = [
                [t + s * sigmas * e for t, s, e in zip(theta, signs, se, strict=True)]
                for signs in itertools.product((-1.0, 1.0), repeat=3)
            ]
            worst = max(nearest_model(spec, models, c)[1] for c in corners)
            out["worst_corner_distance"] = worst
            out["uncertainty_covered"] = worst <= radius
    out["covered"] = bool(ok)
    return out


def spec_around(spec: RobotSpec, theta: list[float], se: list[float], sigmas: float, min_rel: float) -> dict[str, Any]:
    """A bank input (the TOML tables) around ``theta`` +- ``sigmas`` ``se``: SPEC's robot and wheels, the platform
    that makes theta, the ranges of m_c, d, I_c the box implies (each at least ``min_rel`` of its value)."""
    p = spec.plant
    b = spec.robot.b

    def half(i: int) -> float:
        return max(sigmas * abs(se[i]), min_rel * abs(theta[i]))

    def platform(m: float, inertia: float, mcd: float) -> tuple[float, float, float]:
        m_c = m - 2.0 * p.m_w
        d = mcd / m_c
        return m_c, d, inertia - 2.0 * p.I_m - m_c * d * d - 2.0 * p.m_w * b * b

    m_c, d, I_c = platform(*theta)
    if m_c <= 0.0 or I_c <= 0.0:
        raise ConfigError(f"theta {theta} with the spec's wheels (m_w {p.m_w}, I_m {p.I_m}) leaves no platform")
    corners = [
        platform(*(t + s * half(i) for i, (t, s) in enumerate(zip(theta, signs, strict=True))))
        for signs in itertools.product((-1.0, 1.0), repeat=3)
    ]
    rng = {k: [min(c[i] for c in corners), max(c[i] for c in corners)] for i, k in enumerate(("m_c", "d", "I_c"))}
    rng["m_c"][0] = max(rng["m_c"][0], 0.01)
    rng["I_c"][0] = max(rng["I_c"][0], 1e-4)
    return {
        "name": f"{spec.name}-identified",
        "description": f"{spec.name} as identified: theta {theta} +- {sigmas} standard errors (wmr-rt bank check)",
        "robot": {"r": spec.robot.r, "b": b, "a": spec.robot.a},
        "plant": {"m_c": m_c, "m_w": p.m_w, "I_c": I_c, "I_w": p.I_w, "I_m": p.I_m, "d": d},
        "uncertainty": rng,
        "bank": {"models": spec.bank.models},
    }


def render(res: dict[str, Any], bank_file: str) -> list[str]:
    th = ", ".join(f"{n} {x:.5g}" for n, x in zip(NAMES, res["theta"], strict=True))
    lines = [f"bank check: {bank_file} ({res['models']} models) against theta = [{th}]"]
    pr = res["projection"]
    if pr is None:
        lines.append("  projection: off (no compact set to check against)")
    else:
        rows = zip(NAMES, res["theta"], pr["theta_min"], pr["theta_max"], pr["inside"], strict=True)
        outside = [f"{n} {x:.5g} not in [{lo:.5g}, {hi:.5g}]" for n, x, lo, hi, ok in rows if not ok]
        lines.append("  projection box: inside" if not outside else "  projection box: OUTSIDE: " + "; ".join(outside))
    if "radius" in res:
        lines.append(
            f"  nearest model {res['nearest']} at {res['distance']:.3f} against the covering radius {res['radius']:.3f}"
            f" (normalised L-inf distance); distance to the uncertainty set {res['distance_to_set']:.3f}"
        )
        if "worst_corner_distance" in res:
            lines.append(
                f"  with its uncertainty (the +-sigmas box): farthest corner at {res['worst_corner_distance']:.3f}:"
                f" {'covered' if res['uncertainty_covered'] else 'NOT covered'}"
            )
    else:
        lines.append("  covering radius: needs --robot SPEC.toml (the bank's input)")
    if not res["covered"]:
        verdict = "NOT covered: generate a bank around theta (--write-spec)"
    elif "radius" in res:
        verdict = "covered"
    else:
        verdict = "inside the compact set (covering radius not checked: give --robot)"
    lines.append(f"  verdict: {verdict}")
    return lines


def run(args: argparse.Namespace) -> int:
    cfg = load_bank(args.bank_file)
    theta, se = parse_theta(args)
    spec = load_robot_spec(args.check_robot) if args.check_robot else None
    res = check(cfg, theta, se, spec, args.sigmas)
    if args.write_spec is not None:
        if spec is None:
            raise ConfigError("--write-spec needs --robot SPEC.toml (the wheels and geometry)")
        from hil.cli.bank import dumps_toml

        doc = spec_around(spec, theta, se or [0.0, 0.0, 0.0], args.sigmas, args.min_rel)
        text = dumps_toml(doc, [f"Written by wmr-rt bank check from {spec.source} and theta {theta}."])
        args.write_spec.write_text(text)
        load_robot_spec(args.write_spec)  # it loads as a bank input
        res["spec"] = str(args.write_spec)
    if args.json:
        print(json.dumps(res))
    else:
        print("\n".join(render(res, args.bank_file)))
        if args.write_spec is not None:
            print(f"  wrote {args.write_spec}: now `wmr-rt bank --robot {args.write_spec} -o BANK.toml`")
    sys.stdout.flush()
    return 0 if res["covered"] else 1
